"""Drift equilibria of the paper (eqs. equilibrium_v .. equilibrium_optimization).

A steady drift is a relative equilibrium: (u, v, r) constant, tau_c = tau.
The four torques minimise the paper's cost subject to the three
steady-state equations and |tau_i| <= tau_max.

Why the cold solve is not just "multi-start SLSQP": the feasible set is a
curve (4 torques, 3 equations) and the friction circle puts kinks along it,
so the cost has many local minima; 24 fixed SLSQP starts missed the lowest
one at 15 of 110 feasible points of a u 1.5..2.5 m/s, beta -40..0 deg,
r = 2.8 rad/s grid (e.g. u 1.5, beta -30 deg: 1.978 instead of 1.940). The
cold solve therefore samples the whole feasible curve first (`_Point.scan`:
a 3-D grid over three longitudinal forces, the fourth from the force
balance, plus the 8 faces of the torque box, where minima with a wheel at
its friction limit sit on curve pieces shorter than a grid cell), projects
the sampled cells onto the curve, and polishes the lowest few with SLSQP on
an analytic Jacobian. Exact cost ties (end-for-end twins) go to the larger
rear torque (`_better`). The slip angles do not depend on tau, so they are
computed once per (u, beta, r); force-interval bounds reject impossible
points before any search (`_Point.infeasibility`).

A warm start (a neighbour's torques) runs one SLSQP from there and keeps
what it converges to: that follows a branch, which is what map building
and continuation want, and is not guaranteed to be the global minimum.

Turns with r < 0 are solved as the mirror of the r > 0 problem, so the
mirror property (swap left/right torques, flip beta and r) holds exactly;
the mirrored answer is still checked against the real residual.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .model import tire_forces, utilisation
from .params import SIM, VehicleParams

W_TAU = 0.25
W_RHO = 0.50
GAMMA_RHO = 6
RESIDUAL_TOL = 1e-6

SCAN_N = 41          # grid points per axis of the feasible-curve scan
POLISH_K = 6         # distinct scan candidates polished with SLSQP
_SLSQP = {"ftol": 1e-12, "maxiter": 200}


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
    """g_q(tau) of the paper: the three steady-state accelerations (reference form on model.tire_forces)."""
    v = u * math.tan(beta)
    fx, fy = tire_forces(p, u, v, r, tau)
    mz = sum(xi * fy[i] - yi * fx[i] for i, (xi, yi) in enumerate(p.wheel_xy))
    return np.array([sum(fx) / p.m + v * r, sum(fy) / p.m - u * r, mz / p.Iz])


def cost(p: VehicleParams, u: float, beta: float, r: float, tau: Sequence[float]) -> float:
    """J_q(tau) = w_tau ||tau/tau_max||^2 + w_rho sum rho_i^gamma (reference form)."""
    v = u * math.tan(beta)
    fx, fy = tire_forces(p, u, v, r, tau)
    rho = utilisation(p, fx, fy)
    t = np.asarray(tau) / p.tau_max
    return float(W_TAU * t @ t + W_RHO * sum(ri**GAMMA_RHO for ri in rho))


# ------------------------------------------------------------ one operating point
class _Point:
    """The problem at one (u, beta, r): slip angles fixed, value and analytic derivatives in tau.

    Tyre i gives Fx = sat(tau/Rw, eta mu Fz) and Fy = sat(lin_i, sqrt((mu Fz)^2 - Fx^2))
    with lin_i = -C_alpha alpha_i independent of tau. That is all the solver
    needs, and it is checked against `residual`/`cost` in the tests.
    """

    def __init__(self, p: VehicleParams, u: float, beta: float, r: float):
        self.p, self.u, self.r = p, u, r
        self.v = v = u * math.tan(beta)
        self.fmax = p.mu * p.Fz
        self.fxmax = p.eta * self.fmax
        self.xy = p.wheel_xy
        self.lin = [-p.C_alpha * math.atan2(v + r * xi, max(abs(u - r * yi), p.v_eps)) for xi, yi in self.xy]
        # required resultants: sum Fx = A, sum Fy = B, sum (x Fy - y Fx) = 0
        self.A = -p.m * v * r
        self.B = p.m * u * r
        # |tau| above Rw*eta*mu*Fz buys no force and costs w_tau: never optimal
        self.fb = min(self.fxmax, p.tau_max / p.Rw)
        self._key = None
        self._val = None

    def eval(self, tau) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(g, dg/dtau, J, dJ/dtau); the last point is cached because SLSQP asks for all four there."""
        key = (float(tau[0]), float(tau[1]), float(tau[2]), float(tau[3]))
        if key == self._key:
            return self._val
        p = self.p
        f2 = self.fmax * self.fmax
        fxmax = self.fxmax
        inv_rw = 1.0 / p.Rw
        tm2 = p.tau_max * p.tau_max
        G = np.empty((3, 4))
        dJ = np.empty(4)
        sfx = sfy = mz = J = 0.0
        for i in range(4):
            xi, yi = self.xy[i]
            t = key[i]
            fx, dfx = t * inv_rw, inv_rw
            if fx > fxmax:
                fx, dfx = fxmax, 0.0
            elif fx < -fxmax:
                fx, dfx = -fxmax, 0.0
            cap = math.sqrt(max(f2 - fx * fx, 0.0))
            lin = self.lin[i]
            if lin > cap:
                fy, dfy = cap, (-fx / cap * dfx if cap > 0.0 else 0.0)
            elif lin < -cap:
                fy, dfy = -cap, (fx / cap * dfx if cap > 0.0 else 0.0)
            else:
                fy, dfy = lin, 0.0
            sfx += fx
            sfy += fy
            mz += xi * fy - yi * fx
            G[0, i] = dfx / p.m
            G[1, i] = dfy / p.m
            G[2, i] = (xi * dfy - yi * dfx) / p.Iz
            s = (fx * fx + fy * fy) / f2          # rho^2
            J += W_TAU * t * t / tm2 + W_RHO * s ** (GAMMA_RHO // 2)
            dJ[i] = 2.0 * W_TAU * t / tm2 + W_RHO * (GAMMA_RHO // 2) * s ** (GAMMA_RHO // 2 - 1) * 2.0 * (fx * dfx + fy * dfy) / f2
        g = np.array([sfx / p.m + self.v * self.r, sfy / p.m - self.u * self.r, mz / p.Iz])
        self._key, self._val = key, (g, G, J, dJ)
        return self._val

    def gmax(self, tau) -> float:
        return float(np.max(np.abs(self.eval(tau)[0])))

    # -------------------------------------------------------------- necessary conditions
    def infeasibility(self) -> str | None:
        """Why no tau can balance the point, from force intervals alone (None if it may be feasible).

        Each tyre's Fx lies in [-fb, fb] and its Fy in an interval set by lin_i and the friction
        circle, so the sums have exact ranges; outside them no solver start can succeed.
        """
        f2 = self.fmax * self.fmax
        fy_lo = fy_hi = 0.0
        for lin in self.lin:
            hi = min(abs(lin), self.fmax)              # |Fy| at Fx = 0
            lo = min(abs(lin), math.sqrt(f2 - self.fb * self.fb))   # |Fy| at |Fx| = fb
            s = 1.0 if lin >= 0 else -1.0
            fy_lo += min(s * lo, s * hi)
            fy_hi += max(s * lo, s * hi)
        tol = 1e-9 * self.p.m
        if not fy_lo - tol <= self.B <= fy_hi + tol:
            return (f"needs lateral force m*u*r = {self.B:.2f} N but the tyres give {fy_lo:.2f}..{fy_hi:.2f} N "
                    f"at these slip angles")
        if abs(self.A) > 4 * self.fb + tol:
            return f"needs longitudinal force -m*v*r = {self.A:.2f} N but the tyres give at most {4 * self.fb:.2f} N"
        return None

    # -------------------------------------------------------------- curve scan
    def _phi(self, i: int, fx: np.ndarray) -> np.ndarray:
        cap = np.sqrt(np.maximum(self.fmax * self.fmax - fx * fx, 0.0))
        return np.clip(self.lin[i], -cap, cap)

    def _dphi(self, i: int, fx: np.ndarray) -> np.ndarray:
        f2 = self.fmax * self.fmax
        cap = np.sqrt(np.maximum(f2 - fx * fx, 1e-300))
        sat = np.abs(self.lin[i]) >= cap
        return np.where(sat, -np.sign(self.lin[i]) * fx / cap, 0.0)

    def _eqs(self, F: np.ndarray) -> np.ndarray:
        """Lateral and yaw balance (N, N m) for force rows F[..., 4] that already satisfy sum Fx = A."""
        e2 = -self.B
        e3 = 0.0
        for i, (xi, yi) in enumerate(self.xy):
            fy = self._phi(i, F[..., i])
            e2 = e2 + fy
            e3 = e3 + xi * fy - yi * F[..., i]
        return np.stack([e2, e3], axis=-1)

    def scan(self, n: int = SCAN_N, k: int = POLISH_K) -> list[np.ndarray]:
        """Torque vectors on the feasible curve, lowest cost first, mutually distinct.

        The curve is sampled twice: inside the box (a 3-D grid over three Fx, the fourth from the
        force balance) and on each of its 8 faces |Fx_i| = fb, where it pierces the box in
        isolated points (2-D grids). The face pass matters: minima with a wheel at its friction
        limit often sit on curve pieces far shorter than a grid cell. Candidates far apart in tau
        seed different local minima, so the polish sees every branch the grids resolve.
        """
        fb = self.fb
        pts = [self._scan_sub({}, n)]
        for i in range(4):
            for s in (-1.0, 1.0):
                pts.append(self._scan_sub({i: s * fb}, n + 20))
        F = np.concatenate(pts)
        if len(F) == 0:
            return []
        tau = F * self.p.Rw
        t2 = (tau / self.p.tau_max) ** 2
        fy = np.column_stack([self._phi(i, F[:, i]) for i in range(4)])
        rho2 = (F * F + fy * fy) / (self.fmax * self.fmax)
        J = W_TAU * t2.sum(axis=1) + W_RHO * (rho2 ** (GAMMA_RHO // 2)).sum(axis=1)
        picked: list[np.ndarray] = []
        sep = 3.0 * (2.0 * fb / (n - 1)) * self.p.Rw       # distinct = more than ~3 cells apart
        for j in np.argsort(J):
            t = tau[j]
            if all(np.max(np.abs(t - q)) > sep for q in picked):
                picked.append(t)
                if len(picked) == k:
                    break
        return picked

    def _scan_sub(self, fixed: dict[int, float], n: int) -> np.ndarray:
        """Points (rows of 4 Fx) on the feasible set with the wheels in `fixed` held at those forces.

        Grid the free wheels but the last, which closes sum Fx = A; flag cells where both the
        lateral and the yaw balance change sign; pull their centres onto the set by
        minimum-norm Gauss-Newton; keep the ones that converge inside the box.
        """
        fb = self.fb
        free = [i for i in range(4) if i not in fixed]
        grid_w, dep = free[:-1], free[-1]
        d = len(grid_w)
        ax = np.linspace(-fb, fb, n)
        G = np.meshgrid(*([ax] * d), indexing="ij")
        rest = self.A - sum(fixed.values())
        F = np.empty(G[0].shape + (4,))
        for i, v in fixed.items():
            F[..., i] = v
        for w, g in zip(grid_w, G):
            F[..., w] = g
        F[..., dep] = rest - sum(G)
        E = self._eqs(F)                                 # continuous past |Fx_dep| = fb as well

        def cells(a):
            return [a[tuple(slice(o, n - 1 + o) for o in off)] for off in np.ndindex(*([2] * d))]
        # keep cells that reach the box in the dependent wheel: a minimum on its bound must not be lost
        cand = np.logical_or.reduce(cells(np.abs(F[..., dep]) <= fb))
        for j in range(2):
            c = cells(E[..., j])
            cand &= (np.minimum.reduce(c) <= 0.0) & (np.maximum.reduce(c) >= 0.0)
        idx = np.argwhere(cand)
        if len(idx) == 0:
            return np.empty((0, 4))
        h = ax[1] - ax[0]
        X = self._project(ax[0] + (idx + 0.5) * h, fixed, grid_w, dep)
        F = np.empty((len(X), 4))
        for i, v in fixed.items():
            F[:, i] = v
        F[:, grid_w] = X
        F[:, dep] = rest - X.sum(axis=1)
        res = np.abs(self._eqs(F))
        ok = (np.abs(F[:, dep]) <= fb + h) & (res[:, 0] / self.p.m < 1e-3) & (res[:, 1] / self.p.Iz < 1e-3)
        # just outside in the dependent wheel: clip, and let the polish find the point on the bound
        return np.clip(F[ok], -fb, fb)

    def _project(self, X: np.ndarray, fixed: dict[int, float], grid_w: list[int], dep: int,
                 iters: int = 8) -> np.ndarray:
        """Minimum-norm Gauss-Newton on the lateral and yaw balance in the gridded forces."""
        fb = self.fb
        xd, yd = self.xy[dep]
        rest = self.A - sum(fixed.values())
        F = np.empty((len(X), 4))
        for i, v in fixed.items():
            F[:, i] = v
        for _ in range(iters):
            F[:, grid_w] = X
            F[:, dep] = rest - X.sum(axis=1)
            E = self._eqs(F)                                     # (M, 2)
            dd = self._dphi(dep, F[:, dep])
            Jm = np.empty((len(X), 2, len(grid_w)))
            for c, i in enumerate(grid_w):
                xi, yi = self.xy[i]
                di = self._dphi(i, F[:, i])
                Jm[:, 0, c] = di - dd
                Jm[:, 1, c] = xi * di - yi - (xd * dd - yd)
            JJ = Jm @ Jm.transpose(0, 2, 1)
            JJ = JJ + (1e-9 * (JJ[:, 0, 0] + JJ[:, 1, 1]) + 1e-12)[:, None, None] * np.eye(2)
            step = np.linalg.solve(JJ, E[..., None])                # (M, 2, 1)
            X = np.clip(X - (Jm.transpose(0, 2, 1) @ step)[..., 0], -fb, fb)
        return X


def infeasibility(u: float, beta: float, r: float, p: VehicleParams = SIM) -> str | None:
    """Why no torques can hold (u, beta, r), from the tyres' force intervals alone; None if they may.

    A necessary condition only (microseconds, no solver): None does not prove that the drift exists."""
    if r < 0:
        return infeasibility(u, -beta, -r, p)
    return _Point(p, float(u), float(beta), float(r)).infeasibility()


def _slsqp(pt: _Point, x0) -> tuple[np.ndarray, float, float]:
    """One SLSQP run from x0 with the analytic Jacobian; returns (tau, cost, max |g|)."""
    # Imported here, not at module level: scipy.optimize is ~1.3 s of import on a PC
    # and over a minute under emulation (the VM tier), and a running agent takes tau*
    # from the shipped map, so it never solves and should not pay for the solver.
    from scipy.optimize import minimize

    p = pt.p
    res = minimize(
        lambda t: pt.eval(t)[2], np.clip(np.asarray(x0, float), -p.tau_max, p.tau_max),
        jac=lambda t: pt.eval(t)[3], method="SLSQP", bounds=[(-p.tau_max, p.tau_max)] * 4,
        constraints=[{"type": "eq", "fun": lambda t: pt.eval(t)[0], "jac": lambda t: pt.eval(t)[1]}],
        options=_SLSQP,
    )
    tau = np.clip(res.x, -p.tau_max, p.tau_max)
    return tau, float(pt.eval(tau)[2]), pt.gmax(tau)


def _better(J: float, tau: np.ndarray, best) -> bool:
    """Lower cost wins; a tie (1e-9 relative) goes to the larger rear-axle torque.

    Ties are exact, not rare: with lf = lr and all four tyres sliding, turning the torque
    vector end for end (FL<->RR, FR<->RL) keeps every resultant and the cost, so the
    optimum comes in pairs. A fixed rule keeps cold solves (and maps) from flipping
    between the two; rear drive is the paper's hold.
    """
    if best is None:
        return True
    tie = 1e-9 * max(1.0, abs(best[1]))
    if J < best[1] - tie:
        return True
    return J <= best[1] + tie and tau[2] + tau[3] > best[0][2] + best[0][3] + 1e-9


def _cold(pt: _Point, tol: float, n: int = SCAN_N, k: int = POLISH_K):
    """Lowest-cost equilibrium over the scanned curve: best of (scan point, its polish) per candidate."""
    best = None
    for x0 in pt.scan(n, k):
        for tau in (x0, _slsqp(pt, x0)[0]):
            g = pt.gmax(tau)
            J = pt.eval(tau)[2]
            if g <= tol and _better(J, tau, best):
                best = (np.asarray(tau, float).copy(), J, g)
    return best


def solve(
    u: float, beta: float, r: float, p: VehicleParams = SIM,
    warm: Sequence[float] | None = None, tol: float = RESIDUAL_TOL,
) -> Equilibrium:
    """Lowest-cost equilibrium torques for (u, beta, r).

    With `warm`, one SLSQP from those torques runs first and its answer is
    returned if it converges (a local minimum on the warm start's branch);
    otherwise, and without `warm`, the global cold solve runs. Raises
    InfeasibleEquilibrium when no torque vector reaches a residual below `tol`,
    ValueError for non-finite input.
    """
    vals = (u, beta, r) + (tuple(warm) if warm is not None else ())
    if not all(isinstance(x, (int, float, np.floating, np.integer)) and math.isfinite(x) for x in vals):
        raise ValueError("u, beta, r (and warm torques) must be finite numbers")
    if warm is not None and len(warm) != 4:
        raise ValueError(f"warm must hold 4 torques (FL, FR, RL, RR), got {len(warm)}")
    u, beta, r = float(u), float(beta), float(r)
    if abs(beta) >= math.pi / 2:
        raise InfeasibleEquilibrium(f"no equilibrium: |beta| must be below 90 deg, got {math.degrees(beta):.1f} deg")
    if r < 0:
        e = solve(u, -beta, -r, p, None if warm is None else mirror_tau(warm), tol)
        tau = mirror_tau(e.tau)
        g = float(np.max(np.abs(residual(p, u, beta, r, tau))))
        if g > tol:
            raise InfeasibleEquilibrium(f"no equilibrium: mirrored solution fails the residual check ({g:.2e})")
        return Equilibrium(u, beta, r, tau, e.cost, g, True)
    pt = _Point(p, u, beta, r)
    where = (f"u={u} m/s, beta={math.degrees(beta):.2f} deg, r={r} rad/s "
             f"within |tau| <= {p.tau_max} N m")
    why = pt.infeasibility()
    if why is not None:
        raise InfeasibleEquilibrium(f"no equilibrium for {where}: {why}")
    best = None
    if warm is not None:
        tau, J, g = _slsqp(pt, warm)
        if g <= tol:
            best = (tau, J, g)
    if best is None:
        best = _cold(pt, tol)
    if best is None:
        raise InfeasibleEquilibrium(
            f"no equilibrium for {where} (beyond the friction or torque limit?)"
        )
    tau, J, _ = best
    tau = tuple(float(t) for t in tau)
    # report the reference residual and cost, not the solver's own arithmetic
    g = float(np.max(np.abs(residual(p, u, beta, r, tau))))
    return Equilibrium(u, beta, r, tau, cost(p, u, beta, r, tau), g, True)


def follow(u: float, beta: float, r: float, p_from: VehicleParams, p_to: VehicleParams, tau: Sequence[float],
           steps: int = 20) -> Equilibrium:
    """The equilibrium of car p_to on the branch of `tau` (an equilibrium of car p_from at the same point).

    Warm-started solves along the straight line between the two cars' physical fields. Why: the
    lowest-cost torques hop between branches of near-equal cost as a car's parameters change
    (drift-control-findings.md, "Cars that differ from the model"), while a pulse-hold controller
    tuned on one car captures the drift of that branch; an identified car keeps the branch of the
    profile it was identified from (tests/test_fit.py, the closed loop on a fitted car).
    Raises InfeasibleEquilibrium when a car on the way has no equilibrium at the point.
    """
    from .params import FIELDS

    e = None
    for k in range(1, steps + 1):
        lam = k / steps
        p = p_to if k == steps else p_from.with_(
            **{f: (1.0 - lam) * getattr(p_from, f) + lam * getattr(p_to, f) for f in FIELDS})
        e = solve(u, beta, r, p, warm=tau)
        tau = e.tau
    return e


def main(argv: list[str] | None = None) -> int:
    """Exit 0 with the torques, 1 if no equilibrium exists, 2 for a bad command line."""
    from protocol.cli import guarded

    return guarded("python -m vehicle_agent.equilibrium", _main, argv)


def _main(argv: list[str]) -> int:
    from protocol import argtypes as at
    from protocol.cli import OneLineParser

    from . import argtypes as car_types
    from .params import field_names, with_overrides

    ap = OneLineParser(prog="python -m vehicle_agent.equilibrium",
                       description="Solve the paper's drift equilibrium for (u, beta, r) on a car: does this drift "
                       "exist, and with which torques? Exit 0 with the torques, 1 if no equilibrium exists.")
    ap.add_argument("--u", type=at.positive_float, required=True, help="longitudinal speed u* [m/s] (> 0)")
    ap.add_argument("--beta-deg", type=at.float_range(-90.0, 90.0, "deg"), required=True,
                    help="sideslip beta* [deg]; CCW drift (r>0) has beta<0")
    ap.add_argument("--r", type=at.finite_float, required=True, help="yaw rate r* [rad/s], positive CCW")
    ap.add_argument("--profile", type=car_types.profile, default="sim",
                    help="vehicle profile: sim (tau_max 0.8), hardware (1.2) or a profile file (.toml)")
    ap.add_argument("--param", type=car_types.field_assignment, action="append", default=[], metavar="NAME=VALUE",
                    help=f"change one physical field of the profile (repeatable); NAME one of {field_names()}")
    ap.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    a = ap.parse_args(argv)
    p = with_overrides(a.profile, dict(a.param))  # both checked at parse time (params.FIELDS)
    try:
        e = solve(a.u, math.radians(a.beta_deg), a.r, p)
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
