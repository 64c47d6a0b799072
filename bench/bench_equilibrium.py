"""Equilibrium solve time: cold (global) and warm-started, median and p90 over repeats.

Cold is what a plan or the map builder pays once per operating point; warm
(from a neighbour 1 deg away) is what a map walk or a continuation pays per
node. The infeasible row is the early force-interval rejection. With
--baseline REV the same table is repeated for equilibrium.py at that git
revision (e.g. 98645ce: 24-start SLSQP with finite differences).

    python bench/bench_equilibrium.py [--repeats 7] [--baseline 98645ce]
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

from _baseline import module_at
from vehicle_agent import equilibrium as eq
from vehicle_agent.params import SIM

# (u m/s, beta deg, r rad/s); the paper's two hold points first
POINTS = [(2.0, -30.0, 2.8), (2.0, -20.0, 2.8), (1.5, -30.0, 2.8), (2.0, -40.0, 2.8), (2.4, -26.0, 2.8),
          (2.0, 30.0, -2.8), (2.0, -10.0, 2.8)]


def baseline_module(rev: str):
    """vehicle_agent/equilibrium.py as of git revision rev, as a module beside the current one."""
    return module_at(rev, "vehicle_agent/equilibrium.py")


def times(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def run(mod, repeats: int, label: str) -> None:
    print(f"\n{label}")
    print(f"{'u':>4} {'beta':>6} {'r':>5} | {'cold med':>9} {'p90':>8} | {'warm med':>9} {'p90':>8} | {'cost':>7}  result")
    for u, bdeg, r in POINTS:
        b = math.radians(bdeg)

        def cold():
            try:
                return mod.solve(u, b, r, SIM)
            except mod.InfeasibleEquilibrium:
                return None
        e = cold()
        tc = times(cold, repeats)
        if e is None:
            print(f"{u:4.1f} {bdeg:6.1f} {r:5.1f} | {1e3 * statistics.median(tc):7.1f}ms {1e3 * np.percentile(tc, 90):6.1f}ms |"
                  f" {'-':>9} {'-':>8} | {'-':>7}  infeasible")
            continue
        # warm: the neighbour's torques (1 deg further from zero sideslip) as the start
        nb = b + math.copysign(math.radians(1.0), b)
        w = mod.solve(u, nb, r, SIM).tau
        tw = times(lambda: mod.solve(u, b, r, SIM, warm=w), repeats)
        ew = mod.solve(u, b, r, SIM, warm=w)
        if np.max(np.abs(np.subtract(ew.tau, e.tau))) < 1e-6:
            same = "warm = cold"
        elif ew.cost < e.cost - 1e-7:
            same = f"warm beats cold (cost {ew.cost:.4f}): the cold solve missed the minimum"
        elif abs(ew.cost - e.cost) < 1e-7:
            same = "warm = the cold optimum's end-for-end twin (same cost)"
        else:
            same = f"warm stays on the neighbour's branch (cost {ew.cost:.4f})"
        print(f"{u:4.1f} {bdeg:6.1f} {r:5.1f} | {1e3 * statistics.median(tc):7.1f}ms {1e3 * np.percentile(tc, 90):6.1f}ms |"
              f" {1e3 * statistics.median(tw):7.2f}ms {1e3 * np.percentile(tw, 90):6.2f}ms | {e.cost:7.4f}  {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed solves per point and mode (default 7)")
    ap.add_argument("--baseline", metavar="REV", help="also time equilibrium.py from this git revision")
    a = ap.parse_args()
    print("command: python " + " ".join([sys.argv[0]] + sys.argv[1:]))
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (times scale with it)")
    print(f"scan grid {eq.SCAN_N}^3 + 8 faces, {eq.POLISH_K} candidates polished; repeats {a.repeats}")
    run(eq, a.repeats, "current vehicle_agent/equilibrium.py")
    if a.baseline:
        run(baseline_module(a.baseline), max(1, min(a.repeats, 3)), f"baseline {a.baseline}:vehicle_agent/equilibrium.py")


if __name__ == "__main__":
    main()
