"""Cost of one RK4 step of vehicle_agent.model, side by side in one run.

Rows: plain floats (rk4_step) vs numpy (rk4_step_batch with N = 1), and the
batch form per state for N = 13 (UKF sigma points of a 6-state filter) and
N = 100; then the plant-only real-time factor of a 1 kHz plant (rk4_step,
dt = 1 ms, nothing else in the loop). Medians over repeats, with p90. With
--baseline REV the float step of model.py at that git revision is timed too
and checked to give the same numbers.

    python bench/bench_model.py [--n 2000] [--repeats 7] [--baseline 98645ce]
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
from vehicle_agent import model
from vehicle_agent.params import SIM

DT = 1e-3
# a drifting state: u 2 m/s, beta -30 deg, r 2.8 rad/s, torques near the -30 deg equilibrium
X0 = [0.0, 0.0, 0.3, 2.0, 2.0 * math.tan(math.radians(-30)), 2.8, 0.64, -0.01, -0.16, 0.62]
TAU = [0.6, 0.0, -0.2, 0.65]


def baseline_model(rev: str):
    """vehicle_agent/model.py as of git revision rev, as a module beside the current one."""
    return module_at(rev, "vehicle_agent/model.py")


def per_call_us(fn, n: int, repeats: int) -> list[float]:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return runs


def row(name: str, runs: list[float], per: int = 1, ref: float | None = None) -> float:
    med = statistics.median(runs) / per
    p90 = float(np.percentile(runs, 90)) / per
    rel = f"{ref / med:6.2f}x" if ref else ""
    print(f"{name:<44} {med:9.2f} {p90:9.2f} {min(runs) / per:9.2f}  {rel}")
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="calls per timed run (default 2000)")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per row (default 7)")
    ap.add_argument("--baseline", metavar="REV", help="also time rk4_step of model.py at this git revision")
    a = ap.parse_args()
    print("command: python " + " ".join([sys.argv[0]] + sys.argv[1:]))
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (times scale with it)")
    p = SIM
    x1 = np.array([X0])
    t1 = np.array([TAU])
    f = model.rk4_step(p, X0, TAU, DT)
    b = model.rk4_step_batch(p, x1, t1, DT)[0]
    assert np.max(np.abs(np.asarray(f) - b)) < 1e-12, "float and batch RK4 disagree"
    rng = np.random.default_rng(0)
    print(f"\n{'one RK4 step, dt = 1 ms':<44} {'median':>9} {'p90':>9} {'min':>9}  speed vs rk4_step "
          f"(us per state; {a.repeats} x {a.n} calls; min = least-disturbed run)")
    ref = row("rk4_step (plain floats)", per_call_us(lambda: model.rk4_step(p, X0, TAU, DT), a.n, a.repeats))
    row("rk4_step_batch, N = 1", per_call_us(lambda: model.rk4_step_batch(p, x1, t1, DT), a.n, a.repeats), ref=ref)
    for n in (13, 100):
        xs = x1 + rng.normal(0.0, 0.02, (n, 10))
        xl = xs.tolist()
        m = max(10, a.n // max(1, n // 4))
        row(f"rk4_step_batch, N = {n} (per state)",
            per_call_us(lambda: model.rk4_step_batch(p, xs, t1, DT), m, a.repeats), per=n, ref=ref)
        row(f"rk4_step x {n} in a loop (per state)",
            per_call_us(lambda: [model.rk4_step(p, xi, TAU, DT) for xi in xl], m, a.repeats), per=n, ref=ref)
    if a.baseline:
        old = baseline_model(a.baseline)
        fo = old.rk4_step(p, X0, TAU, DT)
        same = max(abs(u - v) for u, v in zip(fo, f))
        row(f"rk4_step at {a.baseline} (plain floats)",
            per_call_us(lambda: old.rk4_step(p, X0, TAU, DT), a.n, a.repeats), ref=ref)
        print(f"  (max |difference| to the current rk4_step: {same:.1e})")

    # plant-only real-time factor: 1 s of simulated time at 1 kHz, nothing else in the loop
    def second():
        x = X0
        for _ in range(1000):
            x = model.rk4_step(p, x, TAU, DT)
    runs = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        second()
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    print(f"\nplant only, 1 kHz rk4_step: 1 s simulated in {1e3 * med:.1f} ms median "
          f"(p90 {1e3 * float(np.percentile(runs, 90)):.1f} ms, min {1e3 * min(runs):.1f} ms) "
          f"-> real-time factor {1.0 / med:.0f}x (best run {1.0 / min(runs):.0f}x)")


if __name__ == "__main__":
    main()
