"""McapLogWriter: its private-internals fast path beside mcap's public Writer.add_message, per message.

The question (#15): once messages are cheap to encode, is the public mcap
API fast enough that the fast path into mcap's private internals can go?
Same payloads (the encoded example message of every stream, round robin),
same writer settings (zstd chunks, background flusher off); each repeat
runs both variants back to back, per-message medians in microseconds,
including close(). Also the recorder's whole per-message cost: validating
decode + write of the received bytes.

    python bench/bench_mcap_writer.py [--n 20000] [--repeats 5]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import keys  # noqa: E402
from protocol import messages as m  # noqa: E402
from protocol.mcap_log import McapLogWriter, summarize  # noqa: E402


def payloads():
    out = []
    for msg in m.example_messages().values():
        cls = type(msg)
        topic = keys.telemetry_key("car1", cls.stream) if cls.stream else f"bench/{cls.schema_name}"
        out.append((topic, cls, msg.encode()))
    return out


def run(path: str, fast: bool, n: int, items, decode: bool) -> float:
    McapLogWriter.fast_path = fast
    try:
        w = McapLogWriter(path, background_flush=False)
        t0 = time.perf_counter()
        k = len(items)
        for i in range(n):
            topic, cls, data = items[i % k]
            if decode:
                msg = cls.decode(data)
                w.write(topic, cls.schema_name, cls.schema_json, data, 1_000_000 + i * 1000, msg.t_ns, msg.seq)
            else:
                w.write_encoded(topic, cls.schema_name, data, 1_000_000 + i * 1000, i, cls.schema_json)
        w.close()
        return (time.perf_counter() - t0) / n * 1e6
    finally:
        McapLogWriter.fast_path = True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    items = payloads()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores at start")
    res: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as d:
        for r in range(a.repeats):
            for label, fast, dec in (("fast path, write_encoded", True, False), ("public API, write_encoded", False, False),
                                     ("fast path, decode + write", True, True), ("public API, decode + write", False, True)):
                p = os.path.join(d, f"{r}-{fast}-{dec}.mcap")
                res.setdefault(label, []).append(run(p, fast, a.n, items, dec))
        same = []
        for dec in (False, True):
            fa, pu = (open(os.path.join(d, f"0-{f}-{dec}.mcap"), "rb").read() for f in (True, False))
            same.append(fa == pu)
        s = summarize(os.path.join(d, "0-True-False.mcap"))
    print(f"{'variant':<28} {'us/message':>10}   (median of {a.repeats} x {a.n} messages, incl. close)")
    for label, runs in res.items():
        print(f"{label:<28} {statistics.median(runs):>10.2f}")
    for kind in ("write_encoded", "decode + write"):
        f, p = statistics.median(res[f"fast path, {kind}"]), statistics.median(res[f"public API, {kind}"])
        print(f"public / fast, {kind}: {p / f:.2f}x; at 1200 msg/s the difference is {(p - f) * 1200 / 1e4:.3f} % "
              f"of a core")
    print(f"files byte-identical (fast vs public): {same}; {s.message_count} messages, {s.chunk_count} chunks")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
