"""The ground station's recording cost per second of telemetry, without Zenoh: LogSink fed from a log.

The payloads of a logged run (default: the golden circle log, the agent's
streams and HIL truth at their real rates, ~1,000 msg/s; CAN frames are
left out as in `hil demo`, which does not publish them) are handed to
ground_station.recorder.LogSink as the writer thread would, with their
log times as receive times, writing MCAP and (unless --rerun off) a Rerun
.rrd. CPU time of the whole process (time.process_time: every thread,
Rerun's and zstd's included) divided by the log's duration is the
fraction of a core the recorder needs at those rates. Medians of repeats.

    python bench/bench_recorder.py [--log tests/data/circle.mcap] [--repeats 5] [--rerun save|off]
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

from ground_station.recorder import LogSink  # noqa: E402
from protocol.mcap_log import McapLogWriter, read_messages  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def load(path: str, frames: bool) -> list[tuple[str, bytes, int]]:
    out = []
    for topic, _, t, payload in read_messages(path, decode=False):
        if "/foxglove/" in topic or "/cmd/" in topic or (topic.startswith("can/") and not frames):
            continue  # derived by the recorder itself, or not telemetry it receives
        out.append((topic, bytes(payload), t))
    return out


def once(items, d: str, k: str, rerun: str, mods=None) -> tuple[float, int]:
    """One replay; mods: (recorder module, rerun_view module) to use, default the current ones."""
    if mods is None:
        from ground_station import rerun_view

        mods = (sys.modules[LogSink.__module__], rerun_view)
    view = None
    if rerun != "off":
        view = mods[1].RerunView(f"save:{os.path.join(d, f'{k}.rrd')}")
    w = McapLogWriter(os.path.join(d, f"{k}.mcap"))
    sink = mods[0].LogSink(w, view=view, out=lambda s: None, clock=lambda: items[-1][2])
    handle, tick = sink.handle, sink.tick
    c0 = time.process_time()
    for topic, payload, t in items:
        handle(topic, payload, t)
        tick(t)
    sink.finish({})
    return time.process_time() - c0, sink.stats.written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", default=str(REPO / "tests/data/circle.mcap"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rerun", default="save", choices=("save", "off"))
    ap.add_argument("--frames", action="store_true", help="also feed the log's CAN frames")
    ap.add_argument("--baseline", default="", metavar="REV",
                    help="also run ground_station/{recorder,rerun_view}.py of this git revision, alternating")
    a = ap.parse_args()
    items = load(a.log, a.frames)
    span_s = (items[-1][2] - items[0][2]) / 1e9
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {len(items)} messages over "
          f"{span_s:.1f} s of {a.log} ({len(items) / span_s:.0f} msg/s), rerun {a.rerun}")
    variants = {"current": None}
    if a.baseline:
        from bench._baseline import module_at

        variants[a.baseline] = (module_at(a.baseline, "ground_station/recorder.py"),
                                module_at(a.baseline, "ground_station/rerun_view.py"))
    cpu: dict[str, list[float]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.repeats):
            for v, mods in variants.items():
                c, n = once(items, d, f"{v}{k}", a.rerun, mods)
                cpu[v].append(c)
    for v, cs in cpu.items():
        med = statistics.median(cs)
        print(f"{v:>8}: CPU {med:.3f} s (median of {a.repeats}: {', '.join(f'{c:.3f}' for c in cs)}) for {n} "
              f"messages: {med / span_s:.3f} of a core at these rates, {med / n * 1e6:.1f} us/message")
    if a.baseline:
        print(f"{a.baseline} / current: {statistics.median(cpu[a.baseline]) / statistics.median(cpu['current']):.2f}x")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
