"""The nearest drift that exists on a car, when the commanded one does not (issue 12).

Rule (documented in README/controller_params.toml): keep u and beta, change
the yaw rate as little as possible, plus R_MARGIN of headroom (at the very
edge some torque or tyre sits at its limit, so a regulator has nothing
left to correct with). Why this one: u and beta are what the
manoeuvre is about (speed and attitude of the drift), and |r| is what the
friction budget pays for (the tyres must carry m u r laterally), so a car
with less grip than the profile first loses the top of |r|.

Used at plan build (start-up, never inside a control period): a profile on
which the commanded drift does not exist gets a plan with the nearest drift
and a note, instead of a start-up crash.
"""
from __future__ import annotations

import math

from . import equilibrium
from .params import VehicleParams

R_STEP = 0.05     # rad/s: scan step of |r| away from the commanded value
R_TOL = 0.005     # rad/s: bisection tolerance on the feasibility edge
R_MIN = 0.5       # rad/s: below this there is no drift worth the name
R_MARGIN = 0.05   # rad/s: headroom kept from the feasibility edge


def _solve(u: float, beta: float, r: float, p: VehicleParams):
    try:
        return equilibrium.solve(u, beta, r, p)
    except equilibrium.InfeasibleEquilibrium:
        return None


GRIP_GRID = tuple(round(0.6 + 0.025 * i, 3) for i in range(17))   # 0.60 .. 1.00


def edge_r(u: float, beta: float, r: float, p: VehicleParams) -> float:
    """Largest |r'| <= |r| (same sign) that passes the force-interval check on car p, R_MIN if none does.

    The check is necessary, not sufficient, so this is an upper bound of the feasible |r|; on the
    reference car it lies within ~0.02 rad/s of the solver's edge (bench/bench_mismatch.py cells)."""
    sign, a = (1.0 if r > 0 else -1.0), abs(r)
    if equilibrium.infeasibility(u, beta, a * sign, p) is None:
        return r
    lo, hi = R_MIN, a
    if equilibrium.infeasibility(u, beta, lo * sign, p) is not None:
        return sign * R_MIN
    while hi - lo > R_TOL / 5:
        mid = 0.5 * (lo + hi)
        if equilibrium.infeasibility(u, beta, mid * sign, p) is None:
            lo = mid
        else:
            hi = mid
    return sign * lo


def grip_table(u: float, beta: float, r: float, p: VehicleParams) -> tuple[tuple[float, float], ...]:
    """((k, edge |r| on the car with mu*k and C_alpha*k), ...) over GRIP_GRID: what the UKF's grip scale
    k says about which yaw rates this drift can have (built with the plan, looked up in flight)."""
    return tuple((k, abs(edge_r(u, beta, r, p.with_(mu=p.mu * k, C_alpha=p.C_alpha * k)))) for k in GRIP_GRID)


def edge_at(table: tuple[tuple[float, float], ...], k: float) -> float:
    """Linear interpolation of a grip_table at grip k (clamped to the grid)."""
    if k <= table[0][0]:
        return table[0][1]
    for (k0, r0), (k1, r1) in zip(table, table[1:]):
        if k <= k1:
            return r0 + (r1 - r0) * (k - k0) / (k1 - k0)
    return table[-1][1]


def nearest_drift(u: float, beta: float, r: float, p: VehicleParams, r_max: float = 6.0) -> equilibrium.Equilibrium:
    """The equilibrium (u, beta, r') with the smallest |r' - r| (same turn direction), R_MARGIN inside the edge.

    Scans |r'| outwards from |r| in both directions by R_STEP, then bisects
    the feasibility edge to R_TOL and steps R_MARGIN further in (if that is
    still feasible). Raises InfeasibleEquilibrium when none exists with
    R_MIN <= |r'| <= r_max.
    """
    e = _solve(u, beta, r, p)
    if e is not None:
        return e
    sign = 1.0 if r > 0 else -1.0
    a = abs(r)
    k = 1
    while a - k * R_STEP >= R_MIN or a + k * R_STEP <= r_max:
        for cand in (a - k * R_STEP, a + k * R_STEP):
            if not R_MIN <= cand <= r_max:
                continue
            e = _solve(u, beta, sign * cand, p)
            if e is None:
                continue
            bad, good = a + (k - 1) * R_STEP * (1 if cand > a else -1), cand
            while abs(good - bad) > R_TOL:
                mid = 0.5 * (good + bad)
                em = _solve(u, beta, sign * mid, p)
                if em is None:
                    bad = mid
                else:
                    good, e = mid, em
            inner = good + (R_MARGIN if cand > a else -R_MARGIN)
            em = _solve(u, beta, sign * inner, p) if R_MIN <= inner <= r_max else None
            return em or e
        k += 1
    raise equilibrium.InfeasibleEquilibrium(
        f"no drift with u={u} m/s, beta={math.degrees(beta):.1f} deg and {R_MIN} <= |r| <= {r_max} rad/s on this car")
