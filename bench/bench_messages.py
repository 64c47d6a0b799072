"""Encode+decode cost per message for every stream the agent publishes.

The agent publishes ~6 streams at 200 Hz (~1200 msg/s) on a shared 2-core
Jetson/laptop; this says what fraction of a core the wire format costs.
Prints the median over repeats of the per-message time in microseconds;
"checked" is the reference encoder (wire dict -> json) that the generated
text encoder ("encode") must match byte for byte (the same message every
time, so fields declared memo=True always find their text: a best case).

    python bench/bench_messages.py [--n 2000] [--repeats 7]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

from protocol import messages as m


def samples() -> dict[str, m.Message]:
    ex = m.example_messages()
    return {(cls.stream or {"drift.HilTruth": "truth", "drift.CanFrame": "frames", "drift.Command": "command"}[name]): msg
            for name, msg in ex.items() for cls in [type(msg)]}


def per_message_us(fn, n: int, repeats: int, best: bool = False) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return min(runs) if best else statistics.median(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (numbers scale with it)")
    print(f"{'stream':<11} {'bytes':>5} {'encode':>8} {'checked':>8} {'decode':>8} {'both':>8} {'(min)':>8}"
          f"  (us/message, median of {a.repeats}x{a.n}; min = least-disturbed run)")
    total = 0.0
    agent = ("state", "torque_cmd", "feedback", "safety", "can_stats", "event")
    for name, msg in samples().items():
        payload = msg.encode()
        cls = type(msg)
        assert cls.decode(payload) == msg and payload == msg._encode_checked()
        enc = per_message_us(msg.encode, a.n, a.repeats)
        chk = per_message_us(msg._encode_checked, a.n, a.repeats)
        dec = per_message_us(lambda: m.decode(name, payload), a.n, a.repeats)
        both = per_message_us(lambda: m.decode(name, msg.encode()), a.n, a.repeats)
        both_min = per_message_us(lambda: m.decode(name, msg.encode()), a.n, a.repeats, best=True)
        if name in agent:
            total += both
        print(f"{name:<11} {len(payload):>5} {enc:>8.2f} {chk:>8.2f} {dec:>8.2f} {both:>8.2f} {both_min:>8.2f}")
    print(f"agent's 6 streams at 200 Hz: {total * 200 / 1e6 * 100:.2f}% of one core for encode+decode")
    bench_log(a.n, a.repeats)


def bench_log(n: int, repeats: int) -> None:
    """Recorder side: MCAP write of an already-encoded payload, and read back."""
    import tempfile

    from protocol import keys
    from protocol.mcap_log import McapLogWriter, read_messages, summarize

    payloads = [(keys.telemetry_key("car1", name), type(msg).schema_name, msg.encode())
                for name, msg in samples().items() if type(msg).stream]
    runs_w, runs_e, runs_r = [], [], []
    with tempfile.TemporaryDirectory() as d:
        for k in range(repeats):
            path = os.path.join(d, f"b{k}.mcap")
            w = McapLogWriter(path)
            t0 = time.perf_counter()
            for i in range(n):
                for topic, sname, data in payloads:
                    w.write(topic, sname, None, data, i)
            w.close()
            runs_w.append((time.perf_counter() - t0) / (n * len(payloads)) * 1e6)
            w = McapLogWriter(path + ".e")
            t0 = time.perf_counter()
            for i in range(n):
                for topic, sname, data in payloads:
                    w.write_encoded(topic, sname, data, i)
            w.close()
            runs_e.append((time.perf_counter() - t0) / (n * len(payloads)) * 1e6)
            t0 = time.perf_counter()
            count = sum(1 for _ in read_messages(path))
            runs_r.append((time.perf_counter() - t0) / count * 1e6)
        size = os.path.getsize(path)
        chunks = summarize(path).chunk_count
    raw = sum(len(p[2]) for p in payloads) * n
    print(f"mcap write (bytes payload, zstd, incl. close): {statistics.median(runs_w):.2f} us/message")
    print(f"mcap write_encoded (same):                     {statistics.median(runs_e):.2f} us/message")
    print(f"mcap read_messages (JSON decode):              {statistics.median(runs_r):.2f} us/message")
    print(f"file {size} bytes for {raw} payload bytes ({raw / size:.1f}x), {chunks} chunks")


if __name__ == "__main__":
    main()
