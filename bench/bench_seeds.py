"""The paper's table over many seeds: worst case and median of each metric, lockstep sim and over CAN.

Usage: python bench/bench_seeds.py [--seeds 20] [--runner sim|run|both]
A figure-eight that falls into a wrong drift on some seed shows up here as a
sideslip RMSE of ~10 deg and a FAIL.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from multiprocessing import Pool

from hil import metrics
from hil.report import report

KEYS = ("yaw_rate_rmse", "beta_rmse_deg", "u_rmse", "yaw_rate_max", "beta_max_deg", "u_max")


def one(job):
    runner, scenario, seed = job
    out = tempfile.mktemp(suffix=".mcap")
    if runner == "sim":
        from hil.sim_run import run_sim

        run_sim(scenario, out, seed=seed)
    else:
        from hil.can_lockstep import LockstepRun, RunConfig

        LockstepRun(RunConfig(scenario=scenario, seed=seed), out=out).run()
    _, t = report(out)
    t["fails"] = metrics.meets_paper(t, scenario)
    return runner, scenario, seed, t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--runner", choices=["sim", "run", "both"], default="both")
    a = ap.parse_args(argv)
    runners = ["sim", "run"] if a.runner == "both" else [a.runner]
    jobs = [(r, s, k) for r in runners for s in ("circle", "figure-eight") for k in range(a.seeds)]
    print(f"command: python bench/bench_seeds.py --seeds {a.seeds} --runner {a.runner}")
    with Pool(2) as pool:
        res = pool.map(one, jobs)
    for r in runners:
        for s in ("circle", "figure-eight"):
            rows = [t for rr, ss, _, t in res if rr == r and ss == s]
            nfail = sum(1 for t in rows if t["fails"])
            print(f"\n{r} {s}: {len(rows)} seeds, {nfail} fail the paper's table")
            print(f"  {'metric':<16}{'median':>10}{'worst':>10}{'paper':>10}")
            for k in KEYS:
                xs = [t[k] for t in rows]
                print(f"  {k:<16}{statistics.median(xs):>10.4f}{max(xs):>10.4f}{metrics.PAPER[s][k]:>10.4f}")
            tq = [max(t["torque_max"]) for t in rows]
            print(f"  {'torque_max':<16}{statistics.median(tq):>10.4f}{max(tq):>10.4f}{0.1:>10.4f}")
            if any("beta_est_rmse_deg" in t for t in rows):
                be = [t["beta_est_rmse_deg"] for t in rows if "beta_est_rmse_deg" in t]
                print(f"  {'beta_est_rmse':<16}{statistics.median(be):>10.4f}{max(be):>10.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
