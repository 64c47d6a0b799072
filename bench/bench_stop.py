"""How the manoeuvres end (issue 19): the stop phase over seeds, judged from the truth channel.

Usage: python bench/bench_stop.py [--seeds 6] [--hold 3.0]
Each run is `hil run` (lockstep over CAN, the UKF in the loop) with shortened holds: the end of a manoeuvre
(after its last hold), an operator `stop` 1.5 s into the hold and a link loss in the hold (the supervisor's
controlled stop). Columns: truth speed below 0.05 m/s this long after the stop began, the car's further turn,
|r| from 1 s on, the lowest truth u (a negative one is reversing), the agent's phase idle (or disarmed) after.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from multiprocessing import Pool

KINDS = ("end:circle", "end:figure-eight", "cmd-stop", "link-loss")


def one(job):
    from hil import metrics
    from hil.can_lockstep import LockstepRun, RunConfig
    from hil.faults import parse_fault
    from protocol import keys
    from protocol.mcap_log import read_messages

    kind, seed, hold = job
    out = tempfile.mktemp(suffix=".mcap")
    scen = kind.split(":")[1] if kind.startswith("end:") else "circle"
    t_at = 4.0 + min(hold, 1.5)  # 1.5 s into the circle's hold (it starts at ~4.1 s)
    faults = [parse_fault(f"link-loss@{t_at - 0.5:g}")] if kind == "link-loss" else []
    run = LockstepRun(RunConfig(scenario=scen, seed=seed, plan_overrides={"hold_s": hold if kind.startswith("end")
                                                                          else 10.0}, faults=faults), out=out)
    if kind == "cmd-stop":
        hook = run.injector.on_control

        def on_control(t):
            if abs(t - t_at) < 1e-9:
                run.link.submit("stop", t)
            hook(t)

        run.injector.on_control = on_control
    run.run()
    truth = [d for _, _, _, d in read_messages(out, topics=[keys.hil_truth_key("car0")])]
    states = [d for _, _, _, d in read_messages(out, topics=[keys.telemetry_key("car0", "state")])]
    if kind.startswith("end"):
        t0 = max(s["t_ns"] for s in states if s["phase"] == "hold") + 5_000_000
    elif kind == "cmd-stop":
        t0 = round(t_at * 1e9)
    else:
        t0 = min(s["t_ns"] for s in states if s["safety_state"] == "stopping")
    m = metrics.stop_summary(truth, t0)
    t_idle = next(s["t_ns"] for s in states if s["t_ns"] > t0 and s["phase"] == "idle")
    m["t_idle_s"] = (t_idle - t0) / 1e9
    return kind, seed, m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--hold", type=float, default=3.0)
    a = ap.parse_args(argv)
    print(f"command: python bench/bench_stop.py --seeds {a.seeds} --hold {a.hold:g}")
    jobs = [(k, s, a.hold) for k in KINDS for s in range(a.seeds)]
    with Pool(2) as pool:
        res = pool.map(one, jobs)
    cols = ("t_rest_s", "t_idle_s", "turn_deg", "r_max_after_settle", "u_min")
    print(f"{'stop':<18}" + "".join(f"{c + ' med/max':>28}" for c in cols) + "  all at rest for good")
    for k in KINDS:
        ms = [m for kk, _, m in res if kk == k]
        row = f"{k:<18}"
        for c in cols:
            xs = [m[c] for m in ms]
            worst = min(xs) if c == "u_min" else max(xs)
            row += f"{statistics.median(xs):>19.3f} / {worst:>6.3f}"
        print(row + f"  {all(m['at_rest_for_good'] for m in ms)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
