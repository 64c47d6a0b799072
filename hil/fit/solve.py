"""Solving the shooting problem, its 1-sigma intervals, and the verdict on what the log identifies.

Two passes of scipy.optimize.least_squares (trust-region reflective, sparse finite-difference
Jacobian grouped by the problem's sparsity): the first with nominal noise levels, the second with
each channel's noise level re-estimated from the first pass's residuals, so the weights, and hence
the intervals, are the data's own.

Intervals: the covariance of the free parameters is the global block of (J^T J)^-1 (the window
start states are nuisance parameters and are marginalised with it), and also a cluster-robust
"sandwich" A^-1 (sum_w g_w g_w^T) A^-1 with g_w = J_w^T r_w summed per window, which stays honest
when the residuals inside a window are correlated (IMU bias drift, discretisation). The reported std
is the larger of the two.

Verdict (never a confident number for something the log does not excite): a free parameter is not
identified when its Jacobian column is (numerically) zero -- the log never exercises it, e.g. no tyre
reached the friction limit, so mu changes no prediction --, when it lies in a near-null direction of
the reduced information matrix (rank-deficient: only a combination of parameters is seen), when its
1-sigma interval exceeds max_rel_std of its value, or when it ended on its search bound.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from vehicle_agent.params import VehicleParams

from .logread import CarLog
from .shooting import Problem, Sigmas

DEFAULT_FREE = ("mu", "C_alpha", "T_m", "Iz", "m")
# The noise levels are re-estimated from the residuals, but never below these. The torque feedback of the
# virtual car is exact to float32 (residual RMS ~1e-8 N m): what is left then is the discretisation of the
# motor lag (one RK4 step per control period against the plant's five), which biases T_m by ~1e-5 relative.
# 1e-3 N m (0.1 % of tau_max, the resolution a real motor controller's torque estimate does not beat)
# keeps T_m's interval wider than that bias instead of claiming a precision the model does not have.
SIGMA_FLOOR = Sigmas(omega=1e-3, gyro=1e-5, accel=1e-4, tau=1e-3)
ZERO_SENSITIVITY = 1e-9  # column norm relative to the largest free column: "changes no prediction"
RANK_TOL = 1e-10  # eigenvalue of the normalised reduced information below this x the largest: rank-deficient


@dataclass
class Estimate:
    name: str
    value: float
    std: float  # 1 sigma, same units as value (NaN when not identified)
    identified: bool
    why: str = ""  # why not identified
    std_jacobian: float = math.nan
    std_cluster: float = math.nan

    def as_dict(self) -> dict:
        if not self.identified:
            return {"value": None, "std": None, "identified": False, "why": self.why}
        return {"value": self.value, "std": self.std, "identified": True}


@dataclass
class FitResult:
    params: VehicleParams  # the fitted car (fields not identified stay at the base profile's values)
    base: VehicleParams
    estimates: dict[str, Estimate]
    corr_names: list[str]
    corr: np.ndarray
    biases: dict[str, float]
    sigmas: dict[str, float]
    rms: dict[str, float]
    n_windows: int
    n_samples: int
    duration_s: float
    logs: list[str]
    has_accel: bool
    seconds: float
    nfev: int
    problem: Optional[Problem] = field(default=None, repr=False)
    z: Optional[np.ndarray] = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return all(e.identified for e in self.estimates.values())

    @property
    def unidentified(self) -> list[Estimate]:
        return [e for e in self.estimates.values() if not e.identified]


def _rms_sigmas(pb: Problem, z: np.ndarray) -> Sigmas:
    parts = pb.residual_parts(z)

    def rms(*arrs):
        a = np.concatenate([np.ravel(x) for x in arrs])
        a = a[np.isfinite(a)]
        return float(np.sqrt(np.mean(a * a))) if a.size else math.nan

    est = Sigmas(omega=rms(parts["omega"]), gyro=rms(parts["gyro"]), accel=rms(parts["ax"], parts["ay"]),
                 tau=rms(parts["tau"]))
    fl, old = SIGMA_FLOOR, pb.sigmas
    pick = lambda new, floor, prev: max(new, floor) if math.isfinite(new) else prev
    return Sigmas(omega=pick(est.omega, fl.omega, old.omega), gyro=pick(est.gyro, fl.gyro, old.gyro),
                  accel=pick(est.accel, fl.accel, old.accel), tau=pick(est.tau, fl.tau, old.tau))


def _solve(pb: Problem, z0: np.ndarray, sparsity, max_nfev: int):
    from scipy.optimize import least_squares

    lo, hi = pb.bounds()
    z0 = np.clip(z0, lo, hi)
    return least_squares(pb.residuals, z0, jac_sparsity=sparsity, bounds=(lo, hi), x_scale=pb.x_scale(),
                         method="trf", tr_solver="lsmr", max_nfev=max_nfev, ftol=1e-8, xtol=1e-8, gtol=1e-8, verbose=0)


def covariances(J, r: np.ndarray, clusters: np.ndarray, n_clusters: int, keep: np.ndarray, n_global: int):
    """(classical, cluster-robust, reduced information) of the global columns `keep` of the shooting problem.

    J: sparse Jacobian of the scaled residuals r at the optimum; columns n_global.. are the window
    start states, three per cluster (window), nonzero only on that window's rows. They are
    marginalised through their 3x3 blocks (the information matrix is block-arrow), so nothing larger
    than the global block is ever inverted. Global columns not in keep (judged unidentifiable) are held
    fixed. Classical: s^2 S^-1, S the Schur complement (the information about the globals with the
    window states unknown), s^2 = 2 cost / (m - n). Cluster-robust: S^-1 (sum_w g_w g_w^T) S^-1 with
    g_w the window's efficient score.
    """
    from scipy.sparse import csr_matrix

    J = csr_matrix(J)
    m = J.shape[0]
    Jg = J[:, keep].toarray()
    Jn = J[:, n_global:].tocoo()
    k = Jn.col - 3 * clusters[Jn.row]
    if np.any((k < 0) | (k > 2)):
        raise AssertionError("a window-state column touches another window's rows")
    Jl = np.zeros((m, 3))
    Jl[Jn.row, k] = Jn.data
    W = n_clusters
    Ann = np.zeros((W, 3, 3))
    np.add.at(Ann, clusters, Jl[:, :, None] * Jl[:, None, :])
    Agn = np.zeros((W, Jg.shape[1], 3))
    np.add.at(Agn, clusters, Jg[:, :, None] * Jl[:, None, :])
    Ainv = np.linalg.inv(Ann)
    T = Agn @ Ainv  # (W, g, 3)
    S = Jg.T @ Jg - np.einsum("wgk,whk->gh", T, Agn)
    sg = np.zeros((W, Jg.shape[1]))
    np.add.at(sg, clusters, Jg * r[:, None])
    sn = np.zeros((W, 3))
    np.add.at(sn, clusters, Jl * r[:, None])
    g = sg - np.einsum("wgk,wk->wg", T, sn)
    Si = np.linalg.pinv(S, rcond=1e-15, hermitian=True)
    n = len(keep) + 3 * W
    s2 = float(r @ r) / max(m - n, 1)
    B = g.T @ g * (W / max(W - 1, 1))
    return s2 * Si, Si @ B @ Si, S


def _reduced_information(S: np.ndarray, n_phys: int) -> np.ndarray:
    """Information about the first n_phys globals with the others (the IMU biases) marginalised too."""
    Spp = S[:n_phys, :n_phys]
    Spb = S[:n_phys, n_phys:]
    Sbb = S[n_phys:, n_phys:]
    if Sbb.size == 0:
        return Spp
    return Spp - Spb @ np.linalg.pinv(Sbb, rcond=1e-15, hermitian=True) @ Spb.T


def fit(logs: Sequence[CarLog], base: VehicleParams, free: Sequence[str] = DEFAULT_FREE, window_s: float = 0.5,
        max_rel_std: float = 0.25, max_nfev: int = 60) -> FitResult:
    """Fit the free fields of `base` to the logs; see the module docstring for the verdict.

    Runs on one core: BLAS threads are limited to one for the call (on a shared 2-core host a
    threaded OpenBLAS spends 30x the time of one thread in the long vector operations of lsmr).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _fit(logs, base, free, window_s, max_rel_std, max_nfev)


def _fit(logs, base, free, window_s, max_rel_std, max_nfev) -> FitResult:
    t0 = time.process_time()
    pb = Problem(logs, base, free, window_s=window_s)
    S = pb.sparsity()
    r1 = _solve(pb, pb.z0(), S, max_nfev)
    pb.sigmas = _rms_sigmas(pb, r1.x)
    r2 = _solve(pb, r1.x, S, max_nfev)
    z = r2.x
    nf = len(pb.free)
    L = pb.layout
    J = r2.jac
    from scipy.sparse import csr_matrix

    J = csr_matrix(J)
    col = np.sqrt(np.asarray(J.multiply(J).sum(axis=0)).ravel())
    why: dict[str, str] = {}
    ref = max(col[:nf].max() if nf else 0.0, 1e-300)
    for i, f in enumerate(pb.free):
        if col[i] <= ZERO_SENSITIVITY * ref:
            why[f] = ("rank-deficient Jacobian: the log never excites it (no prediction changes with it)"
                      + (" -- no tyre reached the friction limit" if f in ("mu", "eta") else ""))
    lo, hi = pb.bounds()
    for i, f in enumerate(pb.free):
        if f not in why and (z[i] <= lo[i] * (1 + 1e-6) or z[i] >= hi[i] * (1 - 1e-6)):
            why[f] = f"ended on its search bound ({z[i] * getattr(base, f):.4g})"
    keep_phys = [i for i, f in enumerate(pb.free) if f not in why]
    keep = np.array(keep_phys + list(range(nf, L.n_global)), int)
    clusters = pb.row_clusters()
    cov_j, cov_c, S_info = covariances(J, r2.fun, clusters, pb.win.n, keep, L.n_global)
    nk = len(keep_phys)
    if nk:
        F = _reduced_information(S_info, nk)
        d = np.sqrt(np.maximum(np.diag(F), 1e-300))
        Fn = F / np.outer(d, d)
        ev, evec = np.linalg.eigh(Fn)
        for k in np.nonzero(ev < RANK_TOL * ev.max())[0]:
            for j in np.nonzero(np.abs(evec[:, k]) > 0.3)[0]:
                f = pb.free[keep_phys[j]]
                others = [pb.free[keep_phys[q]] for q in np.nonzero(np.abs(evec[:, k]) > 0.3)[0] if q != j]
                why.setdefault(f, "rank-deficient Jacobian: only a combination with "
                               + (", ".join(others) or "the nuisance states") + " is seen")
    est: dict[str, Estimate] = {}
    p_fit = pb.params(z)
    for i, f in enumerate(pb.free):
        val = float(getattr(p_fit, f))
        b = float(getattr(base, f))
        if f in why:
            est[f] = Estimate(f, val, math.nan, False, why[f])
            continue
        j = keep_phys.index(i)
        sj = math.sqrt(max(cov_j[j, j], 0.0)) * b
        sc = math.sqrt(max(cov_c[j, j], 0.0)) * b
        s = max(sj, sc)
        if not s <= max_rel_std * abs(val):
            est[f] = Estimate(f, val, s, False, f"1-sigma interval +-{s:.3g} is wider than {100 * max_rel_std:.0f} % "
                              f"of the estimate {val:.4g} (base {b:.4g}): the log barely excites it",
                              std_jacobian=sj, std_cluster=sc)
        else:
            est[f] = Estimate(f, val, s, True, std_jacobian=sj, std_cluster=sc)
    ids = [f for f in pb.free if est[f].identified]
    idx = [keep_phys.index(pb.free.index(f)) for f in ids]
    sub = cov_c[np.ix_(idx, idx)] if idx else np.zeros((0, 0))
    dd = np.sqrt(np.maximum(np.diag(sub), 1e-300))
    corr = sub / np.outer(dd, dd) if idx else sub
    # the fitted car: unidentified fields at the base profile's values
    p_out = base.with_(**{f: est[f].value for f in ids}) if ids else base
    biases = {f"{b}[{li}]": float(z[c]) for (li, b), c in L.bias_index.items()}
    parts = pb.residual_parts(z)
    rms = {k: float(np.sqrt(np.nanmean(np.square(v)))) for k, v in parts.items() if np.isfinite(v).any()}
    return FitResult(params=p_out, base=base, estimates=est, corr_names=ids, corr=corr, biases=biases,
                     sigmas=pb.sigmas.as_dict(), rms=rms, n_windows=pb.win.n, n_samples=int(pb.win.length.sum()),
                     duration_s=float(sum(lg.duration_s for lg in logs)), logs=[lg.path for lg in logs],
                     has_accel=all(lg.has_accel for lg in logs), seconds=time.process_time() - t0,
                     nfev=int(r1.nfev + r2.nfev), problem=pb, z=z)
