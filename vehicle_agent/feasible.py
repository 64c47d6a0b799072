"""The nearest drift that exists on a car, when the commanded one does not (issue 12).

Rule (documented in README/controller_params.toml): keep u and beta, change
the yaw rate as little as possible. Why this one: u and beta are what the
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


def _solve(u: float, beta: float, r: float, p: VehicleParams):
    try:
        return equilibrium.solve(u, beta, r, p)
    except equilibrium.InfeasibleEquilibrium:
        return None


def nearest_drift(u: float, beta: float, r: float, p: VehicleParams, r_max: float = 6.0) -> equilibrium.Equilibrium:
    """The equilibrium (u, beta, r') with the smallest |r' - r| (same turn direction).

    Scans |r'| outwards from |r| in both directions by R_STEP, then bisects
    the feasibility edge to R_TOL, so the answer lies within R_TOL of the
    true nearest drift. Raises InfeasibleEquilibrium when none exists with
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
            return e
        k += 1
    raise equilibrium.InfeasibleEquilibrium(
        f"no drift with u={u} m/s, beta={math.degrees(beta):.1f} deg and {R_MIN} <= |r| <= {r_max} rad/s on this car")
