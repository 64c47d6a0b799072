"""Drift equilibria of the paper (eqs. equilibrium_v .. equilibrium_optimization).

A steady drift is a relative equilibrium: (u, v, r) constant, tau_c = tau.
The four torques are chosen by SLSQP minimising the paper's cost subject to
the three steady-state equations and |tau_i| <= tau_max. Multi-start over
common- and differential-mode guesses finds the lowest-cost solution; a
warm start (a neighbour's torques) makes map building cheap.

Turns with r < 0 are solved as the mirror of the r > 0 problem, so the
mirror property (swap left/right torques, flip beta and r) holds exactly;
the mirrored answer is still checked against the real residual.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.optimize import minimize

from .model import tire_forces, utilisation
from .params import SIM, VehicleParams

W_TAU = 0.25
W_RHO = 0.50
GAMMA_RHO = 6
RESIDUAL_TOL = 1e-6


class InfeasibleEquilibrium(ValueError):
    """No torque vector within the bounds satisfies the steady-state equations."""


@dataclass(frozen=True)
class Equilibrium:
    u: float
    beta: float
    r: float
    tau: tuple[float, float, float, float]
    cost: float
    residual: float
    converged: bool

    @property
    def v(self) -> float:
        return self.u * math.tan(self.beta)

    def to_json(self) -> dict:
        return {"tau": list(self.tau), "cost": self.cost, "residual": self.residual, "converged": self.converged}


def mirror_tau(tau: Sequence[float]) -> tuple[float, float, float, float]:
    """Swap left and right wheels: FL<->FR, RL<->RR."""
    return (tau[1], tau[0], tau[3], tau[2])


def residual(p: VehicleParams, u: float, beta: float, r: float, tau: Sequence[float]) -> np.ndarray:
    """g_q(tau) of the paper: the three steady-state accelerations."""
    v = u * math.tan(beta)
    fx, fy = tire_forces(p, u, v, r, tau)
    mz = sum(xi * fy[i] - yi * fx[i] for i, (xi, yi) in enumerate(p.wheel_xy))
    return np.array([sum(fx) / p.m + v * r, sum(fy) / p.m - u * r, mz / p.Iz])


def cost(p: VehicleParams, u: float, beta: float, r: float, tau: Sequence[float]) -> float:
    """J_q(tau) = w_tau ||tau/tau_max||^2 + w_rho sum rho_i^gamma."""
    v = u * math.tan(beta)
    fx, fy = tire_forces(p, u, v, r, tau)
    rho = utilisation(p, fx, fy)
    t = np.asarray(tau) / p.tau_max
    return float(W_TAU * t @ t + W_RHO * sum(ri**GAMMA_RHO for ri in rho))


def _starts(p: VehicleParams) -> list[np.ndarray]:
    """Guesses spanning common-mode and differential-mode distributions (for r > 0)."""
    t = p.tau_max
    out = []
    for cm in (-0.25, 0.0, 0.25, 0.5):
        for dm in (0.0, 0.25, 0.5):
            for rear in (0.0, 0.3):
                # positive differential = right wheels more torque = CCW yaw
                out.append(np.array([cm - dm, cm + dm, cm - dm + rear, cm + dm + rear]) * t)
    return [np.clip(s, -0.95 * t, 0.95 * t) for s in out]


def _solve_once(p, u, beta, r, x0):
    bounds = [(-p.tau_max, p.tau_max)] * 4
    cons = {"type": "eq", "fun": lambda tau: residual(p, u, beta, r, tau)}
    res = minimize(
        lambda tau: cost(p, u, beta, r, tau), x0, method="SLSQP", bounds=bounds,
        constraints=[cons], options={"ftol": 1e-12, "maxiter": 200},
    )
    tau = np.clip(res.x, -p.tau_max, p.tau_max)
    g = float(np.max(np.abs(residual(p, u, beta, r, tau))))
    return tau, float(cost(p, u, beta, r, tau)), g


def solve(
    u: float, beta: float, r: float, p: VehicleParams = SIM,
    warm: Sequence[float] | None = None, tol: float = RESIDUAL_TOL,
) -> Equilibrium:
    """Lowest-cost equilibrium torques for (u, beta, r).

    With `warm`, only that start is tried first; the full multi-start runs
    only if the warm start fails to converge. Raises InfeasibleEquilibrium
    when no start reaches a residual below `tol`.
    """
    if not all(math.isfinite(x) for x in (u, beta, r)):
        raise ValueError("u, beta and r must be finite")
    if abs(beta) >= math.pi / 2:
        raise InfeasibleEquilibrium(f"|beta| must be below 90 deg, got {math.degrees(beta):.1f} deg")
    if r < 0:
        e = solve(u, -beta, -r, p, None if warm is None else mirror_tau(warm), tol)
        tau = mirror_tau(e.tau)
        g = float(np.max(np.abs(residual(p, u, beta, r, tau))))
        if g > tol:
            raise InfeasibleEquilibrium(f"mirrored solution fails the residual check ({g:.2e})")
        return Equilibrium(u, beta, r, tau, e.cost, g, True)
    best = None
    tries = [np.asarray(warm, float)] if warm is not None else []
    for attempt in (tries, _starts(p)):
        for x0 in attempt:
            tau, J, g = _solve_once(p, u, beta, r, x0)
            if g <= tol and (best is None or J < best[1] - 1e-12):
                best = (tau, J, g)
        if best is not None:
            break
    if best is None:
        raise InfeasibleEquilibrium(
            f"no equilibrium for u={u} m/s, beta={math.degrees(beta):.2f} deg, r={r} rad/s "
            f"within |tau| <= {p.tau_max} N m (beyond the friction or torque limit?)"
        )
    tau, J, g = best
    return Equilibrium(u, beta, r, tuple(float(t) for t in tau), J, g, True)


def main(argv: list[str] | None = None) -> int:
    from .params import profile

    ap = argparse.ArgumentParser(prog="python -m vehicle_agent.equilibrium",
                                 description="Solve the paper's drift equilibrium for (u, beta, r).")
    ap.add_argument("--u", type=float, required=True, help="longitudinal speed u* [m/s]")
    ap.add_argument("--beta-deg", type=float, required=True, help="sideslip beta* [deg]; CCW drift (r>0) has beta<0")
    ap.add_argument("--r", type=float, required=True, help="yaw rate r* [rad/s], positive CCW")
    ap.add_argument("--profile", default="sim", help="vehicle profile: sim (tau_max 0.8) or hardware (1.2)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    a = ap.parse_args(argv)
    try:
        e = solve(a.u, math.radians(a.beta_deg), a.r, profile(a.profile))
    except (InfeasibleEquilibrium, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(e.to_json()))
    else:
        t = ", ".join(f"{n}={x:+.4f}" for n, x in zip(("FL", "FR", "RL", "RR"), e.tau))
        print(f"u={a.u} m/s beta={a.beta_deg} deg r={a.r} rad/s -> tau [N m]: {t}; cost {e.cost:.4f}, max residual {e.residual:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
