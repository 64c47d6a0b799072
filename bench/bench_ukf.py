"""Cost of one SideslipUKF step (update + estimate + predict) at the 5 ms control period.

Variants run interleaved step by step on the same synthetic drift data, so
machine load hits all of them alike:

  kernel euler    the shipped configuration: the numerics compiled with numba (ukf_kernel.py)
  kernel rk4      the same with the heaviest integration scheme
  batched euler   the filterpy backend: filterpy's UKF with fx/hx on the whole sigma matrix
  batched rk2/rk4 the same with the heavier integration schemes
  per-point       filterpy's stock loop: fx and hx called once per sigma point
                  (euler, and rk4 as the naive implementation would be)
  trivial model   filterpy's stock UKF with the same dimensions and a linear
                  fx/hx, i.e. the floor set by filterpy's own bookkeeping
  shared euler    a cheaper sigma-point propagation (bench only, changes the
                  numbers): the update reuses the propagated sigma points
                  instead of redrawing them from the prior, and takes their
                  a_x, a_y from the model evaluation predict already made at the
                  start of the interval, so one model evaluation and one
                  Cholesky per step fewer; the cost is a 5 ms lag in the
                  predicted a_x, a_y and a sigma spread without Q
  at REV          (with --baseline REV) the shipped configuration of ukf.py at
                  that git revision, with the largest difference of its estimates

Every filter variant also gets its beta RMSE against the simulated truth
(after 2.5 s, i.e. in the drift), so a faster variant shows what it costs.

Wall time (perf_counter) includes preemption by other processes; CPU time
(thread_time) does not, and its minimum approximates the cost on an idle
core. The target is p99 < 1 ms wall per step.

    python bench/bench_ukf.py [--steps 2000] [--no-gc] [--baseline REV]
"""
from __future__ import annotations

import argparse
import gc
import math
import os
import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from _baseline import module_at
from vehicle_agent import equilibrium, model
from vehicle_agent.estimation import SideslipUKF, UkfMeasurement, UkfTuning
from vehicle_agent.estimation import ukf_filterpy
from vehicle_agent.estimation.linalg import add_reduce
from vehicle_agent.estimation.ukf_layout import DIM_Z, IBG, IBX, IBY, IR, IU
from vehicle_agent.params import SIM

DT = 0.005


def baseline_ukf(rev: str):
    """vehicle_agent/estimation/ukf.py as of git revision rev, as a module beside the current one."""
    return module_at(rev, "vehicle_agent/estimation/ukf.py")


def drift_data(n: int, seed: int) -> np.ndarray:
    """Sensor rows [gyro, ax, ay, w x4, tau x4, true beta]: accelerate, pulse, hold the -20 deg drift."""
    eq = equilibrium.solve(2.0, math.radians(-20), 2.8)
    diff = np.array([-1.0, 1.0, -1.0, 1.0])
    rng = np.random.default_rng(seed)
    yi = np.array([xy[1] for xy in SIM.wheel_xy])
    x = [0.0] * 10
    out = np.empty((n, 12))
    for k in range(n):
        t = k * DT
        if t < 2.0:
            tc = np.clip(np.full(4, 0.6 * (2.0 - x[3])), -0.4, 0.4)
        elif t < 2.2:
            tc = np.array([-0.4, 0.6, -0.4, 0.6])
        else:
            tc = np.clip(np.asarray(eq.tau) + 0.3 * (2.0 - x[3]) + 0.15 * (2.8 - x[5]) * diff, -0.8, 0.8)
        _, _, _, ax, ay = model.body_accel(SIM, x[3], x[4], x[5], x[6:10])
        out[k, :3] = (x[5] + 0.01, ax + 0.15, ay - 0.1)
        out[k, 3:7] = (x[3] - x[5] * yi) / SIM.Rw
        out[k, 7:11] = x[6:10]
        out[k, 11] = math.atan2(x[4], x[3])
        x = model.rk4_step(SIM, x, list(tc), DT)
    out[:, 0] += rng.normal(0, 0.0035, n)
    out[:, 1:3] += rng.normal(0, 0.15, (n, 2))
    out[:, 3:7] += rng.normal(0, 0.4, (n, 4))
    out[:, 7:11] += rng.normal(0, 0.005, (n, 4))
    return out


class Trivial:
    """filterpy's stock UKF, same dimensions (7 states, 7 measurements), linear fx/hx."""

    def __init__(self):
        pts = MerweScaledSigmaPoints(7, 1.0, 2.0, 0.0)
        self.kf = UnscentedKalmanFilter(7, 7, DT, hx=lambda x: x.copy(), fx=lambda x, dt: x, points=pts)
        self.kf.Q *= 1e-3
        self.kf.R *= 1e-2

    def step(self, s):
        self.kf.update(np.asarray(s[:7]))
        self.kf.predict()


class _NoRedrawKF(ukf_filterpy._BatchedUKF):
    """predict without filterpy's closing redraw: the update gets the propagated sigma points."""

    def predict(self, dt=None, UT=None, fx=None, **fx_args):
        self.compute_process_sigmas(self._dt if dt is None else dt, fx, **fx_args)
        self.x, self.P, _ = self._ut(self.sigmas_f, self.Q)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()


class _SharedModel(ukf_filterpy.SigmaModel):
    """The batched model that hands the update the accelerations its last predict computed."""

    def __init__(self, *a):
        super().__init__(*a)
        self._acc, self._acc_of = None, None

    def uvr_dot_rows(self, u, v, r, k, tau):
        tau_n = np.broadcast_to(tau, (u.shape[0], 4)) if k is None else tau[None, :] / k[:, None]
        F, _ = self.forces_rows(u, v, r, tau_n, 3)
        D = add_reduce(F, 2)
        D /= self._m_div
        if k is not None:
            D *= k
        self._acc = D[:2].copy()            # a_x, a_y at the start of the (last) substep
        D[0] += v * r
        D[1] -= u * r
        return D

    def fx_batch(self, X, dt, tau, nsub):
        X = super().fx_batch(X, dt, tau, nsub)
        self._acc_of = X                    # the sigma set those accelerations belong to
        return X

    def hx_batch(self, X, mask, tau):
        if X is not self._acc_of or not (mask[1] or mask[2]):
            return super().hx_batch(X, mask, tau)
        Z = np.empty((X.shape[0], DIM_Z))
        Z[:, 0] = X[:, IR] + X[:, IBG]
        Z[:, 1:3] = self._acc.T + X[:, IBX:IBY + 1]
        Z[:, 3:] = (X[:, IU][:, None] - X[:, IR][:, None] * self._yi[None, :]) / self.p.Rw
        return Z[:, mask]


class SharedPropagationUKF(SideslipUKF):
    """The 'shared euler' variant (see the module docstring); changes the estimates, bench only."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        m = _SharedModel(self.pm, self.p, self.t, self.grip)
        self.kf = _NoRedrawKF(dim_x=self.n, dim_z=DIM_Z, dt=self.dt, hx=m.hx_batch,
                              fx=m.fx_batch, points=self.kf.points_fn)
        self.reset()


class Real:
    def __init__(self, batched: bool, scheme: str, mod=None, cls=None, backend="filterpy"):
        self.m = mod
        if cls is not None:
            self.f = cls(SIM, UkfTuning.default().with_(scheme=scheme), DT, batched=batched, backend=backend)
        elif mod is None:
            self.f = SideslipUKF(SIM, UkfTuning.default().with_(scheme=scheme), DT, batched=batched,
                                 backend=backend)
        else:
            self.f = mod.SideslipUKF(SIM, mod.UkfTuning.default().with_(scheme=scheme), DT, batched=batched)
        self.out = []

    def step(self, s):
        M = UkfMeasurement if self.m is None else self.m.UkfMeasurement
        self.f.update(M(s[0], s[1], s[2], s[3:7], tau=s[7:11]))
        e = self.f.estimate()
        self.f.predict(s[7:11])
        self.out.append((e.u, e.v, e.r, e.beta, e.beta_std))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="steps per variant (5 ms each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-gc", action="store_true", help="disable the cyclic GC while timing")
    ap.add_argument("--baseline", metavar="REV", help="also time the shipped configuration of ukf.py at this revision")
    a = ap.parse_args(argv)
    if a.steps < 10:
        ap.error("--steps must be at least 10")
    data = drift_data(a.steps, a.seed)
    variants = {
        "kernel euler (shipped)": Real(True, "euler", backend="kernel"),
        "kernel rk4": Real(True, "rk4", backend="kernel"),
        "batched euler (filterpy backend)": Real(True, "euler"),
        "batched rk2": Real(True, "rk2"),
        "batched rk4": Real(True, "rk4"),
        "shared euler (cheaper, approximate)": Real(True, "euler", cls=SharedPropagationUKF),
        "per-point euler (filterpy loop)": Real(False, "euler"),
        "per-point rk4 (filterpy loop)": Real(False, "rk4"),
        "trivial model (filterpy floor)": Trivial(),
    }
    if a.baseline:
        variants[f"batched euler at {a.baseline}"] = Real(True, "euler", baseline_ukf(a.baseline))
    wall = {k: np.empty(a.steps) for k in variants}
    cpu = {k: np.empty(a.steps) for k in variants}
    if a.no_gc:
        gc.disable()
    try:
        for i, s in enumerate(data):
            for name, v in variants.items():
                c0 = time.thread_time_ns()
                t0 = time.perf_counter_ns()
                v.step(s)
                t1 = time.perf_counter_ns()
                c1 = time.thread_time_ns()
                wall[name][i] = (t1 - t0) / 1e3
                cpu[name][i] = (c1 - c0) / 1e3
    finally:
        gc.enable()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{a.steps} steps per variant, interleaved; load average {load:.2f} on {os.cpu_count()} cpus; "
          f"gc {'off' if a.no_gc else 'on'}")
    hdr = (f"{'variant':36s} {'wall med':>9s} {'wall p99':>9s} {'wall max':>9s} "
           f"{'cpu min':>8s} {'cpu med':>8s} {'cpu p99':>8s}  [us]  beta RMSE [deg]")
    print(hdr)
    print("-" * len(hdr))
    drift = np.arange(a.steps) * DT > 2.5
    for name, v in variants.items():
        w, c = wall[name], cpu[name]
        rmse = ""
        if isinstance(v, Real) and drift.any():
            beta = np.array([o[3] for o in v.out])
            rmse = f"{math.degrees(float(np.sqrt(np.mean((beta - data[:, 11])[drift] ** 2)))):8.3f}"
        print(f"{name:36s} {np.median(w):9.0f} {np.percentile(w, 99):9.0f} {w.max():9.0f} "
              f"{c.min():8.0f} {np.median(c):8.0f} {np.percentile(c, 99):8.0f}  {rmse}")
    if a.baseline:
        old = variants[f"batched euler at {a.baseline}"]
        diff = float(np.max(np.abs(np.array(old.out) - np.array(variants["kernel euler (shipped)"].out))))
        c_old, c_new = cpu[f"batched euler at {a.baseline}"], cpu["kernel euler (shipped)"]
        print(f"shipped vs {a.baseline}: cpu median x{np.median(c_old) / np.median(c_new):.2f} faster; "
              f"largest difference of (u, v, r, beta, beta_std) {diff:.1e} over {a.steps} steps")
    w = wall["kernel euler (shipped)"]
    ok = np.percentile(w, 99) < 1000.0
    print(f"shipped p99 wall {np.percentile(w, 99):.0f} us: {'meets' if ok else 'MISSES'} the 1 ms target; "
          f"speed-up over per-point (median) x{np.median(wall['per-point euler (filterpy loop)']) / np.median(w):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
