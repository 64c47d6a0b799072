"""Precomputed drift-equilibrium map over a (u, beta) grid at one |r|.

The agent never solves online: it loads this map and interpolates. Turns
with r < 0 come from the r > 0 map by the mirror (swap left/right torques,
flip beta).

Why the map is not simply "the global minimum at every node": on the sim
profile the lowest-cost allocation hops between branches of near-equal cost
(e.g. near-symmetric front/rear swaps at large |beta|), so the torques jump
by up to ~0.7 N m between neighbouring nodes and a bilinear blend of them
is no equilibrium at all. The map is therefore built by continuation: a
walk from a seed node in which each node is warm-started from its solved
neighbours and keeps the candidate closest to them among those costing at
most (1 + gap_rel) x the node's global minimum (`equilibrium.solve`, cold).
Both costs are stored, so the price of smoothness is visible.

Every edge midpoint and cell centre is then checked: the interpolated
torque's residual, and how far (N m) the solver, warm-started there, moves
it. Where that exceeds seam_tol the map has a seam (a branch change or a
fold) and a query there raises MapSeam instead of returning a blend.

File: numpy .npz (no pickles) holding the grids, torques (NaN = no
equilibrium), costs, residuals, the midpoint checks and a JSON header with
the profile name, r, a copy and hash of the physics parameters and cost
weights; `load` refuses a map whose physics no longer matches the code.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import numbers
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import equilibrium as eq
from .params import PROFILES, SIM, VehicleParams

FORMAT = 1
DATA_DIR = Path(__file__).parent / "data"
DEFAULT_MAP = DATA_DIR / "eqmap_sim_r2.8.npz"
GAP_REL = 0.01      # a continued branch may cost up to 1 % above the node's global minimum
SEAM_TOL = 0.02     # N m: an interpolated torque further than this from an equilibrium is refused
# fields of VehicleParams that only map torques onto the CAN bus; they do not change an equilibrium
_NON_PHYSICS = {"name", "gear_ratio", "wheel_dir"}
_ARRAYS = ("u", "beta", "torques", "cost", "cost_global", "residual", "source")
_CHECKS = ("edge_u_err", "edge_u_res", "edge_b_err", "edge_b_res", "cell_err", "cell_res")


class MapError(ValueError):
    """A map query or file that cannot be answered/used."""


class StaleMap(MapError):
    """The file was built for different vehicle physics or cost weights than the code now has."""


class OutsideMap(MapError):
    """(u, beta) lies outside the map's grid."""


class MapSeam(MapError):
    """Interpolation at (u, beta) would blend two equilibrium branches (or cross a fold)."""


class InfeasibleCell(MapError, eq.InfeasibleEquilibrium):
    """A grid node around (u, beta) has no equilibrium."""


def physics_fingerprint(p: VehicleParams) -> dict:
    """Everything the stored torques depend on: the model's parameters and the cost weights."""
    d = {f.name: getattr(p, f.name) for f in dataclasses.fields(p) if f.name not in _NON_PHYSICS}
    d["_weights"] = [eq.W_TAU, eq.W_RHO, eq.GAMMA_RHO]
    return d


def physics_hash(p: VehicleParams) -> str:
    blob = json.dumps(physics_fingerprint(p), sort_keys=True, default=list).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class EquilibriumMap:
    """Equilibrium torques on a (u, beta) grid for yaw rate +r; arrays indexed [i_u, j_beta].

    checks: edge_u_* (nu-1, nb), edge_b_* (nu, nb-1), cell_* (nu-1, nb-1) midpoints;
    *_err = N m the solver moves the interpolated torque (inf: it found no equilibrium from
    there), *_res = max |g| of the interpolated torque; NaN where a corner is infeasible.
    """

    r: float
    u: np.ndarray            # (nu,) ascending, m/s
    beta: np.ndarray         # (nb,) ascending, rad (r > 0: drift has beta < 0)
    torques: np.ndarray      # (nu, nb, 4) N m, FL FR RL RR; NaN where no equilibrium
    cost: np.ndarray         # (nu, nb) J of the stored torques
    cost_global: np.ndarray  # (nu, nb) lowest J the cold solve finds
    residual: np.ndarray     # (nu, nb) max |g| of the stored torques
    source: np.ndarray       # (nu, nb) int8: 0 = the cold solve's torques, 1 = continued branch, -1 = infeasible
    meta: dict
    checks: dict = field(default_factory=dict)

    # ---------------------------------------------------------------- query
    def tau(self, u: float, beta: float, r_sign: int = +1) -> tuple[float, float, float, float]:
        """Bilinearly interpolated equilibrium torques (FL, FR, RL, RR) at (u, beta) for sign(r) = r_sign.

        Raises OutsideMap, InfeasibleCell or MapSeam (all MapError, a ValueError) rather than guess.
        """
        if r_sign not in (1, -1):
            raise MapError(f"r_sign must be +1 or -1, got {r_sign!r}")
        if not (isinstance(u, numbers.Real) and isinstance(beta, numbers.Real) and math.isfinite(u) and math.isfinite(beta)):
            raise MapError(f"u and beta must be finite numbers, got u={u!r}, beta={beta!r}")
        b = beta if r_sign > 0 else -beta
        lo_b, hi_b = float(self.beta[0]), float(self.beta[-1])
        where = f"u={u:.3f} m/s, beta={math.degrees(beta):.2f} deg, r={r_sign * self.r:+.2f} rad/s"
        if not (self.u[0] - 1e-12 <= u <= self.u[-1] + 1e-12 and lo_b - 1e-12 <= b <= hi_b + 1e-12):
            if r_sign < 0:
                lo_b, hi_b = -hi_b, -lo_b
            raise OutsideMap(f"{where} is outside the map: u {self.u[0]:.3f}..{self.u[-1]:.3f} m/s, "
                             f"beta {math.degrees(lo_b):.2f}..{math.degrees(hi_b):.2f} deg for this turn direction")
        i, fu = _locate(self.u, u)
        j, fb = _locate(self.beta, b)
        iu = [(i, 1.0 - fu), (i + 1, fu)] if 0.0 < fu < 1.0 else [(i + int(fu == 1.0), 1.0)]
        jb = [(j, 1.0 - fb), (j + 1, fb)] if 0.0 < fb < 1.0 else [(j + int(fb == 1.0), 1.0)]
        c = np.array([self.torques[a, k] for a, _ in iu for k, _ in jb])
        w = np.array([wa * wk for _, wa in iu for _, wk in jb])
        if np.isnan(c).any():
            raise InfeasibleCell(f"no equilibrium at {where}: a surrounding grid node has none")
        if len(iu) == 2 or len(jb) == 2:
            kind = "cell" if len(iu) == len(jb) == 2 else ("edge_u" if len(iu) == 2 else "edge_b")
            err = float(self.checks[kind + "_err"][iu[0][0], jb[0][0]])
            if not err <= self.meta["seam_tol"]:
                raise MapSeam(f"no interpolation at {where}: the grid nodes around it lie on different equilibrium "
                              f"branches (midpoint check {err:.3f} N m > {self.meta['seam_tol']} N m); "
                              f"use a set point at a grid node or away from the seam")
        t = w @ c
        return tuple(float(x) for x in (t if r_sign > 0 else eq.mirror_tau(t)))

    @property
    def profile(self) -> str:
        return self.meta["profile"]

    def feasible(self) -> np.ndarray:
        return np.isfinite(self.torques[..., 0])

    def summary(self) -> str:
        f = self.feasible()
        gap = (self.cost - self.cost_global) / self.cost_global
        tol = self.meta["seam_tol"]
        lines = [
            f"profile {self.profile}, r = +/-{self.r} rad/s, physics hash {self.meta['physics_hash']}",
            f"u {self.u[0]:.3f}..{self.u[-1]:.3f} m/s ({len(self.u)} nodes), "
            f"beta {math.degrees(self.beta[0]):.2f}..{math.degrees(self.beta[-1]):.2f} deg ({len(self.beta)} nodes) for r > 0",
            f"feasible nodes {int(f.sum())} of {f.size}; max node residual {np.nanmax(self.residual):.1e}",
            f"cost above the global minimum: max {100 * np.nanmax(gap):.2f} %, mean {100 * np.nanmean(gap):.3f} %; "
            f"nodes holding the cold solve's torques {int(np.sum(self.source == 0))} of {int(f.sum())}",
        ]
        for kind in ("edge_u", "edge_b", "cell"):
            e = self.checks.get(kind + "_err")
            g = self.checks.get(kind + "_res")
            if e is None:
                continue
            m = np.isfinite(g)
            ok = m & (e <= tol)
            if ok.any():
                lines.append(
                    f"{kind:6s} midpoints: {int(ok.sum())} usable, {int(m.sum() - ok.sum())} seams; on usable ones "
                    f"torque error median {np.median(e[ok]):.1e} max {np.max(e[ok]):.1e} N m, residual median "
                    f"{np.median(g[ok]):.1e} p90 {np.percentile(g[ok], 90):.1e} max {np.max(g[ok]):.1e}")
        if "build_s" in self.meta:
            lines.append(f"built in {self.meta['build_s']:.1f} s by: {self.meta.get('command') or '(api)'}")
        return "\n".join(lines)

    # ---------------------------------------------------------------- file
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays.update({k: np.asarray(self.checks[k], np.float32) for k in _CHECKS if k in self.checks})
        with open(path, "wb") as fh:
            np.savez_compressed(fh, header=np.array(json.dumps(self.meta, sort_keys=True, default=list)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path, p: VehicleParams | None = None) -> "EquilibriumMap":
        """Read a map; raise StaleMap if it was built for other physics than `p` (default: its named profile)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["header"]))
                arrays = {k: np.array(z[k]) for k in _ARRAYS}
                checks = {k: np.array(z[k], float) for k in _CHECKS}
        except FileNotFoundError:
            raise MapError(f"no equilibrium map at {path}") from None
        except (OSError, KeyError, ValueError) as exc:
            raise MapError(f"{path} is not an equilibrium map file ({exc})") from None
        if meta.get("format") != FORMAT:
            raise StaleMap(f"{path}: map format {meta.get('format')!r}, this code reads format {FORMAT}; rebuild it")
        if p is None:
            if meta.get("profile") not in PROFILES:
                raise StaleMap(f"{path}: built for profile {meta.get('profile')!r}, unknown here; pass its VehicleParams")
            p = PROFILES[meta["profile"]]
        if meta.get("physics_hash") != physics_hash(p):
            now = physics_fingerprint(p)
            then = meta.get("params", {})
            diff = sorted(k for k in set(now) | set(then)
                          if json.dumps(now.get(k), default=list) != json.dumps(then.get(k), default=list))
            detail = ", ".join(f"{k}: map {then.get(k)!r} vs now {now.get(k)!r}" for k in diff) or "hash differs"
            raise StaleMap(f"{path} is stale (built for other vehicle physics than profile {p.name!r}): {detail}; "
                           f"rebuild it with python -m vehicle_agent.eqmap build")
        nu, nb = len(arrays["u"]), len(arrays["beta"])
        want = {"torques": (nu, nb, 4), "cost": (nu, nb), "cost_global": (nu, nb), "residual": (nu, nb),
                "source": (nu, nb),
                "edge_u_err": (nu - 1, nb), "edge_b_err": (nu, nb - 1), "cell_err": (nu - 1, nb - 1)}
        for k, shape in want.items():
            got = (arrays.get(k) if k in arrays else checks[k]).shape
            if got != shape:
                raise MapError(f"{path}: {k} has shape {got}, expected {shape}")
        return cls(r=float(meta["r"]), meta=meta, checks=checks, **arrays)


def load_default(p: VehicleParams = SIM) -> EquilibriumMap:
    """The shipped sim-profile map for r = +/-2.8 rad/s."""
    return EquilibriumMap.load(DEFAULT_MAP, p)


# Maps of profile files (a fitted car's, `hil fit --out`), by physics hash: profiles.load_profile registers the
# map a profile names, and the plans look it up by the car's parameters (map_for), so a car that has a map never
# solves an equilibrium, whichever entry point loaded its profile.
_REGISTERED: dict[str, EquilibriumMap] = {}


def register(path: str | Path, p: VehicleParams) -> EquilibriumMap:
    """Load the map at path for the car p (StaleMap if built for other physics) and make map_for(p) return it."""
    m = EquilibriumMap.load(path, p)
    _REGISTERED[physics_hash(p)] = m
    return m


def map_for(p: VehicleParams) -> EquilibriumMap:
    """The map for p's physics: a registered one, else the shipped map (MapError/StaleMap if it is not p's)."""
    m = _REGISTERED.get(physics_hash(p))
    if m is not None:
        return m
    from .profiles import map_path  # a profile file's map (profiles itself imports nothing of eqmap)

    path = map_path(p)
    return register(path, p) if path is not None else load_default(p)


def _locate(grid: np.ndarray, x: float) -> tuple[int, float]:
    """Index of the interval holding x and the fraction within it (x already within the grid)."""
    n = len(grid)
    if n == 1:
        return 0, 0.0
    i = int(np.clip(np.searchsorted(grid, x, side="right") - 1, 0, n - 2))
    f = (x - grid[i]) / (grid[i + 1] - grid[i])
    return i, float(min(max(f, 0.0), 1.0))


# ------------------------------------------------------------------ build
def _solve_or_none(u, b, r, p, warm=None):
    try:
        return eq.solve(float(u), float(b), r, p, warm=warm)
    except eq.InfeasibleEquilibrium:
        return None


def _check_between(u, b, r, p, t_interp) -> tuple[float, float]:
    """(max |g|, distance in N m to the equilibrium the solver reaches from there) for an interpolated torque."""
    g = float(np.max(np.abs(eq.residual(p, u, b, r, t_interp))))
    e = _solve_or_none(u, b, r, p, warm=t_interp)
    err = float(np.max(np.abs(np.asarray(e.tau) - t_interp))) if e is not None else math.inf
    return g, err


def build_map(
    u_grid: Sequence[float], beta_grid: Sequence[float], r: float, p: VehicleParams = SIM,
    seed: tuple[float, float] | None = None, gap_rel: float = GAP_REL, seam_tol: float = SEAM_TOL,
    progress: Callable[[str], None] | None = None, command: str = "", seed_tau: Sequence[float] | None = None,
) -> EquilibriumMap:
    """Solve every node, walk the grid by continuation, then check every edge and cell midpoint.

    u_grid, beta_grid: ascending, m/s and rad, for r > 0 (the mirror serves r < 0).
    seed: (u, beta) the walk starts from; default the feasible node with the lowest cost.
    seed_tau: torques the seed node's equilibrium is warm-started from (default: its cold global
    minimum), so the walk follows that branch (hil fit: the branch of the profile the car was fitted from).
    At each node the walk takes, among the warm-started solutions from its solved neighbours
    and the node's global minimum, those costing at most (1 + gap_rel) x the global minimum,
    the one closest to its neighbours. Midpoints whose interpolated torque lies more than
    seam_tol N m from the equilibrium the solver reaches from it are marked as seams.
    """
    t0 = time.perf_counter()
    u = np.asarray(u_grid, float)
    b = np.asarray(beta_grid, float)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"build the map for r > 0 (the mirror gives r < 0), got r={r}")
    for name, g in (("u", u), ("beta", b)):
        if g.ndim != 1 or len(g) < 2 or not np.all(np.isfinite(g)) or not np.all(np.diff(g) > 0):
            raise ValueError(f"{name} grid must be finite, strictly ascending, with at least 2 nodes")
    nu, nb = len(u), len(b)
    say = progress or (lambda s: None)
    T = np.full((nu, nb, 4), np.nan)
    J = np.full((nu, nb), np.nan)
    src = np.full((nu, nb), -1, np.int8)
    Jg = np.full((nu, nb), np.nan)
    Tg = np.full((nu, nb, 4), np.nan)
    # 1) the global minimum at every node: reference for the cost gap, fallback at seams
    for i in range(nu):
        for j in range(nb):
            e = _solve_or_none(u[i], b[j], r, p)
            if e is not None:
                Tg[i, j], Jg[i, j] = e.tau, e.cost
        say(f"[1/3 global {i + 1:3d}/{nu}] u={u[i]:.3f} m/s: {int(np.isfinite(Jg[i]).sum())}/{nb} feasible "
            f"({time.perf_counter() - t0:.1f} s)")
    feas = np.isfinite(Jg)
    if not feas.any():
        raise eq.InfeasibleEquilibrium(f"no node of the grid has an equilibrium at r={r} rad/s")
    # 2) continuation: breadth first from the seed over feasible 4-neighbours, warm starts from solved ones
    if seed is None:
        start = tuple(int(x) for x in np.unravel_index(np.nanargmin(Jg), Jg.shape))
    else:
        start = (int(np.argmin(np.abs(u - seed[0]))), int(np.argmin(np.abs(b - seed[1]))))
        if not feas[start]:
            raise eq.InfeasibleEquilibrium(
                f"seed node u={u[start[0]]:.3f} m/s, beta={math.degrees(b[start[1]]):.2f} deg has no equilibrium")

    def nbrs(i, j):
        return [(a, c) for a, c in ((i, j + 1), (i, j - 1), (i + 1, j), (i - 1, j)) if 0 <= a < nu and 0 <= c < nb]

    walked = 0
    for s in [start] + [tuple(int(x) for x in ix) for ix in np.argwhere(feas)]:
        if np.isfinite(J[s]):
            continue                      # later entries only start walks on islands the first cannot reach
        T[s], J[s], src[s] = Tg[s], Jg[s], 0
        if seed_tau is not None and s == start:
            e = _solve_or_none(u[s[0]], b[s[1]], r, p, warm=seed_tau)
            if e is not None:
                T[s], J[s], src[s] = e.tau, e.cost, 1
        q = deque([s])
        while q:
            i, j = q.popleft()
            for a, c in nbrs(i, j):
                if not feas[a, c] or np.isfinite(J[a, c]):
                    continue
                solved = [T[x] for x in nbrs(a, c) if np.isfinite(J[x])]
                cands = [(Jg[a, c], Tg[a, c])]
                for w in solved:
                    e = _solve_or_none(u[a], b[c], r, p, warm=w)
                    if e is None or e.cost > Jg[a, c] * (1.0 + gap_rel):
                        continue
                    if np.max(np.abs(np.subtract(e.tau, Tg[a, c]))) > 1e-6:     # else: the cold solution again
                        cands.append((e.cost, np.asarray(e.tau)))
                jump = [max(float(np.max(np.abs(t - w))) for w in solved) for _, t in cands]
                k = min(range(len(cands)), key=lambda n: (round(jump[n], 4), cands[n][0]))
                J[a, c], T[a, c] = cands[k]
                src[a, c] = 0 if k == 0 else 1
                q.append((a, c))
                walked += 1
        say(f"[2/3 walk] {walked + 1} nodes from seed u={u[s[0]]:.3f} m/s, beta={math.degrees(b[s[1]]):.2f} deg "
            f"({time.perf_counter() - t0:.1f} s)")
    # 3) what interpolation is worth: every edge midpoint and cell centre
    res = np.full((nu, nb), np.nan)
    for i, j in np.argwhere(feas):
        res[i, j] = float(np.max(np.abs(eq.residual(p, float(u[i]), float(b[j]), r, T[i, j]))))
    checks = {}
    for name, shape, di, dj in (("edge_u", (nu - 1, nb), 1, 0), ("edge_b", (nu, nb - 1), 0, 1),
                                ("cell", (nu - 1, nb - 1), 1, 1)):
        err = np.full(shape, np.nan)
        gmax = np.full(shape, np.nan)
        for i, j in np.ndindex(*shape):
            c = T[i:i + di + 1, j:j + dj + 1].reshape(-1, 4)
            if np.isnan(c).any():
                continue
            gmax[i, j], err[i, j] = _check_between(0.5 * (u[i] + u[i + di]), 0.5 * (b[j] + b[j + dj]), r, p, c.mean(axis=0))
        checks[name + "_err"] = err
        checks[name + "_res"] = gmax
        say(f"[3/3 check] {name}: {int(np.isfinite(err).sum())} midpoints ({time.perf_counter() - t0:.1f} s)")
    build_s = time.perf_counter() - t0
    meta = {
        "format": FORMAT, "profile": p.name, "r": float(r), "physics_hash": physics_hash(p),
        "params": physics_fingerprint(p), "gap_rel": gap_rel, "seam_tol": seam_tol,
        "seed": [float(u[start[0]]), float(b[start[1]])], "build_s": round(build_s, 2), "command": command,
    }
    m = EquilibriumMap(r=float(r), u=u, beta=b, torques=T, cost=J, cost_global=Jg, residual=res, source=src,
                       meta=meta, checks=checks)
    say(f"done in {build_s:.1f} s")
    return m


# ------------------------------------------------------------------ CLI
def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    if not (step > 0 and hi > lo):
        raise ValueError(f"need max > min and step > 0, got {lo}..{hi} step {step}")
    n = int(round((hi - lo) / step))
    if abs(lo + n * step - hi) > 1e-9 * max(1.0, abs(hi)):
        raise ValueError(f"{lo}..{hi} is not a whole number of steps of {step}")
    return np.linspace(lo, hi, n + 1)


MAX_CLI_NODES = 100_000  # ~60x the shipped map (21 x 81); each node is a solve


def _parser() -> argparse.ArgumentParser:
    from protocol import argtypes as at
    from protocol.cli import OneLineParser

    from . import argtypes as car_types

    ap = OneLineParser(prog="python -m vehicle_agent.eqmap",
                       description="Build or inspect a precomputed drift-equilibrium map.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    bp = sub.add_parser("build", help="solve a (u, beta) grid at one yaw rate and write the map file")
    deg = at.float_range(-90.0, 90.0, "deg")
    bp.add_argument("--r", type=at.positive_float, required=True,
                    help="yaw rate |r*| [rad/s] (> 0); the mirror serves -r")
    bp.add_argument("--out", type=at.output_file, required=True, help="output file (.npz)")
    bp.add_argument("--profile", type=car_types.profile, default="sim",
                    help="vehicle profile: sim, hardware or a profile file (default sim)")
    bp.add_argument("--u-min", type=at.positive_float, default=1.5, help="lowest speed u* [m/s] (default 1.5)")
    bp.add_argument("--u-max", type=at.positive_float, default=2.5, help="highest speed u* [m/s] (default 2.5)")
    bp.add_argument("--u-step", type=at.positive_float, default=0.05, help="speed grid step [m/s] (default 0.05)")
    bp.add_argument("--beta-min-deg", type=deg, default=-40.0, help="lowest sideslip for r>0 [deg] (default -40)")
    bp.add_argument("--beta-max-deg", type=deg, default=0.0, help="highest sideslip for r>0 [deg] (default 0)")
    bp.add_argument("--beta-step-deg", type=at.positive_float, default=0.5,
                    help="sideslip grid step [deg] (default 0.5)")
    bp.add_argument("--seed-u", type=at.positive_float, help="speed of the node the continuation starts from [m/s] "
                    "(default: the lowest-cost feasible node)")
    bp.add_argument("--seed-beta-deg", type=deg, help="sideslip of the seed node [deg]; needs --seed-u")
    bp.add_argument("--gap-rel", type=at.nonneg_float, default=GAP_REL,
                    help=f"how much more a continued branch may cost than the node's global minimum, relative "
                         f"(default {GAP_REL})")
    bp.add_argument("--seam-tol", type=at.positive_float, default=SEAM_TOL,
                    help=f"largest distance [N m] of an interpolated torque from the equilibrium the solver reaches "
                         f"from it before the map refuses to interpolate there (default {SEAM_TOL})")
    bp.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    ip = sub.add_parser("info", help="print a map file's summary")
    ip.add_argument("path", help="map file (.npz)")
    qp = sub.add_parser("query", help="interpolate torques from a map file")
    qp.add_argument("path", help="map file (.npz)")
    qp.add_argument("--u", type=at.finite_float, required=True, help="speed u* [m/s]")
    qp.add_argument("--beta-deg", type=deg, required=True, help="sideslip beta* [deg]")
    qp.add_argument("--r-sign", type=int, choices=(1, -1), default=1, help="sign of r*: 1 (CCW) or -1 (CW)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Exit 0 done, 1 a map that cannot be built or read, 2 a bad command line."""
    from protocol.cli import guarded

    return guarded("python -m vehicle_agent.eqmap", _main, argv)


def _main(argv: list[str]) -> int:
    ap = _parser()
    a = ap.parse_args(argv)
    if a.cmd == "build":  # flag combinations are usage errors too: exit 2 before any solving
        if (a.seed_u is None) != (a.seed_beta_deg is None):
            ap.error("give both --seed-u and --seed-beta-deg, or neither")
        nodes = (abs(a.u_max - a.u_min) / a.u_step + 1) * (abs(a.beta_max_deg - a.beta_min_deg) / a.beta_step_deg + 1)
        if nodes > MAX_CLI_NODES:  # before _grid allocates it: --u-step 1e-9 would take the machine down
            ap.error(f"grid: {nodes:.3g} nodes; at most {MAX_CLI_NODES} (a larger --u-step / --beta-step-deg)")
        try:
            ug = _grid(a.u_min, a.u_max, a.u_step)
            bg = np.radians(_grid(a.beta_min_deg, a.beta_max_deg, a.beta_step_deg))
        except ValueError as exc:
            ap.error(f"grid: {exc}")
    try:
        if a.cmd == "build":
            seed = None if a.seed_u is None else (a.seed_u, math.radians(a.seed_beta_deg))
            cmdline = "python -m vehicle_agent.eqmap " + " ".join(argv)
            m = build_map(ug, bg, a.r, a.profile, seed=seed, gap_rel=a.gap_rel, seam_tol=a.seam_tol,
                          progress=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)),
                          command=cmdline)
            path = m.save(a.out)
            print(m.summary())
            print(f"wrote {path} ({path.stat().st_size} bytes)")
        elif a.cmd == "info":
            print(EquilibriumMap.load(a.path).summary())
        else:
            t = EquilibriumMap.load(a.path).tau(a.u, math.radians(a.beta_deg), a.r_sign)
            print(json.dumps({"tau": list(t)}))
    except (MapError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
