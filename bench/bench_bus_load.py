"""Bus load of a logged run: bits of every frame per control period at 1 Mbit/s.

Counts each frame on can/<vid>/frames (both directions: one bus) with
worst-case bit stuffing (protocol.bitcount.frame_bits_worst_case) and with
the exact stuffed bitstream (frame_bits_exact), per 5 ms control period.
Usage: python bench/bench_bus_load.py [run.mcap]   (default: a fresh 8 s lockstep circle)
"""
from __future__ import annotations

import sys
import tempfile
from collections import Counter, defaultdict

import numpy as np

from protocol import bitcount, can_frames
from protocol.mcap_log import read_messages

BITRATE = 1_000_000


def load_table(path: str, period_s: float = 0.005) -> dict:
    per_worst: dict[int, int] = defaultdict(int)
    per_exact: dict[int, int] = defaultdict(int)
    names = can_frames.id_map()
    by_name: Counter = Counter()
    t0 = None
    for _, _, _, d in read_messages(path, topics=None):
        if "dir" not in d or "dlc" not in d:
            continue
        t0 = d["t_ns"] if t0 is None else t0
        k = int((d["t_ns"] - t0) // int(period_s * 1e9))
        data = bytes.fromhex(d["data"])
        per_worst[k] += bitcount.frame_bits_worst_case(len(data))
        per_exact[k] += bitcount.frame_bits_exact(d["id"], data)
        by_name[names.get(d["id"], hex(d["id"])).split("_", 1)[-1]] += 1
    n = max(per_worst) + 1
    w = np.array([per_worst.get(i, 0) for i in range(n)]) / (BITRATE * period_s)
    e = np.array([per_exact.get(i, 0) for i in range(n)]) / (BITRATE * period_s)
    dur = n * period_s
    return {"periods": n, "worst_mean": float(w.mean()), "worst_p99": float(np.percentile(w, 99)),
            "worst_max": float(w.max()), "exact_mean": float(e.mean()), "exact_max": float(e.max()),
            "frames_per_s": {k: v / dur for k, v in sorted(by_name.items())}}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv:
        path = argv[0]
    else:
        from hil.can_lockstep import LockstepRun, RunConfig

        path = tempfile.mktemp(suffix=".mcap")
        LockstepRun(RunConfig(scenario="circle", seed=1, estimator="none", plan_overrides={"hold_s": 3.0}),
                    out=path).run()
    t = load_table(path)
    print(f"bus load at 1 Mbit/s over {t['periods']} control periods of 5 ms ({path})")
    print(f"  worst-case stuffing: mean {t['worst_mean']:.1%}  p99 {t['worst_p99']:.1%}  max {t['worst_max']:.1%}")
    print(f"  exact bitstream:     mean {t['exact_mean']:.1%}  max {t['exact_max']:.1%}")
    print("  frames/s by type: " + ", ".join(f"{k} {v:.0f}" for k, v in t["frames_per_s"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
