"""The robust drift hold (issue 12): hold (u, beta, r) on a car that is not the model.

Why two stages. The paper's hold is open in beta: with the nominal
feedforward tau* it holds u and r on any car, and beta settles wherever the
true car's equilibrium for that (u, r) lies (5-12 deg off at mu +-6 %). A
linear-quadratic regulator with integral action on all three errors, using
all four torques (the fourth direction is the one the feedforward family
leaves free), holds the commanded drift on every car where it exists -- but
only from close by: its basin is far smaller than the tuned pulse-hold's
(drift-control-findings.md). So the paper's law captures (pulse, then its
hold) and hands over to the LQ law once the estimated beta is near the
reference, or after a settling time with a ramped beta reference, so the LQ
law always starts near its own reference.

The LQ law is in rate form: the state is (e_u, e_beta, e_r, tau_c - tau*,
z_u, z_beta, z_r) and the input is d tau_c / dt. The command is the
controller's own state, so the handover is bumpless by construction, and a
weight on the rate keeps the command under the slew limit the motors can
follow. Gains are designed once per hold on the nominal linearisation
(`design`), when the plan is built -- never inside a control period.

Degrading: if the estimator is off or its beta_std passes a threshold the
hold stays on (or returns to) the paper's law and says so in an event.

Feasibility: a torque saturated for a while with the error still there
means the commanded drift does not exist on this car; the reference yaw
rate then moves towards zero (same u and beta, smallest change of |r|: the
governor stops as soon as the car holds the drift unsaturated). The moved
reference is the one published and scored.

Learning: a figure-eight's second hold is the mirror of the first; the
torques that held the first one on this car (mirrored) replace the nominal
feedforward of the second, and a moved yaw rate carries over.

Pure: `step(...)` takes the measurement and dt and returns the new state
and the command; events come back in the state, the loop publishes them.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields, replace
from typing import Optional, Sequence

import numpy as np

from . import controller as ctl
from . import equilibrium
from .equilibrium import mirror_tau
from .feasible import R_MARGIN, edge_at, grip_table
from .model import body_accel
from .params import VehicleParams

Vec4 = tuple[float, float, float, float]
CONTROLLERS = ("robust", "paper")


@dataclass(frozen=True)
class RobustParams:
    """[robust] of controller_params.toml; tuning notes live there."""

    # LQ weights, as the size of each quantity that costs one unit (Bryson's rule)
    s_u: float = 0.02            # m/s
    s_beta_deg: float = 0.3      # deg
    s_r: float = 0.03            # rad/s
    s_tau: float = 0.3           # N m, deviation of the command from the feedforward
    s_zu: float = 0.01           # m, integral of the speed error
    s_zbeta_deg: float = 0.3     # deg s
    s_zr: float = 0.01           # rad
    s_rate: float = 1.4          # N m/s, command rate
    # handover from the paper's hold
    near_deg: float = 3.0        # hand over once |beta_est - beta*| is below this ...
    near_r: float = 0.3          # ... and |r - r*| [rad/s] ...
    near_u: float = 0.2          # ... and |u - u*| [m/s] below these,
    settle_s: float = 0.8        # or this long into the hold with beta settled, with a ramped beta reference
    settle_rate_deg_s: float = 8.0  # "beta settled": |d beta_est / dt| below this, u and r near, and
    settle_max_deg: float = 10.0    # |e_beta| below this (a drift settled further off is another attractor)
    rate_tau_s: float = 0.05     # filter time constant of that derivative
    min_s: float = 0.12          # never before this long into the hold (after the grip check)
    ramp_deg_s: float = 10.0     # beta reference ramp after a late handover
    z_max_deg: float = 20.0      # |z_beta| bound [deg s]; z_u, z_r scale with s_zu, s_zr
    # degrading
    beta_std_max_deg: float = 4.0
    abort_beta_deg: float = 15.0  # LQ law losing the drift (|beta - beta_ref| or |r - r_ref| above these):
    abort_r: float = 1.5          # back to the paper's law, which captures again ...
    max_aborts: int = 2           # ... and is handed over again once settled, at most this often per hold,
    retry_s: float = 1.0          # and no sooner than this after letting go
    # feasibility
    sat_s: float = 0.6           # a torque at its bound this long with the error there -> infeasible
    sat_err_deg: float = 1.0     # "the error is there": |e_beta| above this (or |e_r| above 0.05)
    governor_step: float = 0.05  # rad/s: |r_ref| moves down by this, then waits sat_s for the car to settle
    governor_max_drop: float = 0.6  # rad/s: and never further than this below the |r| it first moved from
    r_min: float = 1.0           # rad/s: nor below this
    grip_check_s: float = 0.10   # this long into the capture, ask the grip table with the UKF's grip k ...
    grip_margin: float = 0.03    # ... and move r only if the drift is infeasible even at grip k + this
    # a capture that does not slide: on a car with more grip than the profile the pulse turns the car
    # (|r| reaches switch_r) before the rear lets go, and the paper's hold then sits in a grip turn at a
    # fraction of the reference beta; the pulse's torques once more, until beta builds
    kick_after_s: float = 0.4    # this long into the hold (a healthy capture is at ~85 % of beta* by 0.25 s) ...
    kick_frac: float = 0.5       # ... with |beta_est| below this fraction of |beta*|: pulse again,
    kick_max_s: float = 0.6      # for at most this long, once per hold,
    kick_r_max: float = 3.5      # rad/s, and never with |r| above this
    # learning across holds
    learn: bool = True


@dataclass(frozen=True)
class HoldDesign:
    """The LQ law of one hold: equilibrium and gain K (4 x 10), from the nominal model."""

    u: float
    beta: float
    r: float
    tau_star: Vec4
    K: tuple[tuple[float, ...], ...]
    decay: float  # slowest closed-loop decay rate of the design model [1/s]
    grip: tuple[tuple[float, float], ...] = ()  # feasible.grip_table: (grip k, largest feasible |r|)
    # the same drift at smaller |r| (LADDER_STEP apart, down to governor_max_drop): (r, tau*, K) on the
    # nominal model, so a moved reference flies with its own feedforward and gain, not the 2.8 rad/s ones
    ladder: tuple[tuple[float, Vec4, tuple[tuple[float, ...], ...]], ...] = ()

    def mirrored(self, K, ladder=()) -> "HoldDesign":
        return replace(self, beta=-self.beta, r=-self.r, tau_star=mirror_tau(self.tau_star), K=K, ladder=ladder)

    def gain(self, r: float) -> tuple[tuple[float, ...], ...]:
        """K for the hold at yaw rate r (the design's own unless the reference was moved)."""
        return self.K if abs(r - self.r) < 1e-9 else self.at(r)[1]

    def at(self, r: float) -> tuple[Vec4, tuple[tuple[float, ...], ...]]:
        """(tau*, K) for the drift at yaw rate r: tau* interpolated between the rungs around |r|, K of the
        nearest rung (the design's own at r)."""
        rungs = ((self.r, self.tau_star, self.K),) + self.ladder
        a = abs(r)
        for (r0, t0, k0), (r1, t1, k1) in zip(rungs, rungs[1:]):
            if abs(r1) - 1e-9 <= a <= abs(r0) + 1e-9:
                w = (abs(r0) - a) / (abs(r0) - abs(r1))
                tau = tuple((1 - w) * x + w * y for x, y in zip(t0, t1))
                return tau, (k0 if w < 0.5 else k1)
        if a >= abs(self.r):
            return self.tau_star, self.K
        return rungs[-1][1], rungs[-1][2]   # below the ladder: its last rung


# ------------------------------------------------------------------ design (start-up only)
def _f(p: VehicleParams, s: np.ndarray, tau: np.ndarray) -> np.ndarray:
    u, b, r = s
    v = u * math.tan(b)
    du, dv, dr, _, _ = body_accel(p, u, v, r, tau)
    return np.array([du, (u * dv - v * du) / (u * u + v * v), dr])


def linearise(p: VehicleParams, u: float, beta: float, r: float, tau: Sequence[float],
              h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of d(u, beta, r)/dt at the point, central differences on the model."""
    s0, t0 = np.array([u, beta, r], float), np.array(tau, float)
    A, B = np.zeros((3, 3)), np.zeros((3, 4))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        A[:, j] = (_f(p, s0 + d, t0) - _f(p, s0 - d, t0)) / (2 * h)
    for j in range(4):
        d = np.zeros(4)
        d[j] = h
        B[:, j] = (_f(p, s0, t0 + d) - _f(p, s0, t0 - d)) / (2 * h)
    return A, B


def design(p: VehicleParams, u: float, beta: float, r: float, tau: Sequence[float], rp: RobustParams,
           dt: float) -> HoldDesign:
    """Discrete LQ gain of the rate-form regulator with integral action at one equilibrium."""
    from scipy.linalg import expm, solve_discrete_are

    A, B = linearise(p, u, beta, r, tau)
    n = 10
    Ac, Bc = np.zeros((n, n)), np.zeros((n, 4))
    Ac[0:3, 0:3], Ac[0:3, 3:7], Ac[7:10, 0:3] = A, B, np.eye(3)
    Bc[3:7, :] = np.eye(4)
    M = np.zeros((n + 4, n + 4))
    M[:n, :n], M[:n, n:] = Ac * dt, Bc * dt
    E = expm(M)
    Ad, Bd = E[:n, :n], E[:n, n:]
    sb, szb = math.radians(rp.s_beta_deg), math.radians(rp.s_zbeta_deg)
    Q = np.diag([1 / rp.s_u ** 2, 1 / sb ** 2, 1 / rp.s_r ** 2] + [1 / rp.s_tau ** 2] * 4
                + [1 / rp.s_zu ** 2, 1 / szb ** 2, 1 / rp.s_zr ** 2])
    R = np.eye(4) / rp.s_rate ** 2
    P = solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    lam = np.linalg.eigvals(Ad - Bd @ K)
    decay = float(np.min(-np.log(np.abs(lam)) / dt))
    return HoldDesign(u, beta, r, tuple(float(t) for t in tau), tuple(tuple(float(k) for k in row) for row in K),
                      decay)


LADDER_STEP = 0.1  # rad/s between the ladder's rungs (tau* is interpolated between them)


@functools.lru_cache(maxsize=32)
def _ladder(p: VehicleParams, u: float, beta: float, r: float, tau_star: Vec4, rp: RobustParams, dt: float):
    """The ladder of a hold (start-up only; cached: every run of a process with the same profile shares it)."""
    sign, rungs, warm = math.copysign(1.0, r), [], tau_star
    lo = max(rp.r_min, abs(r) - rp.governor_max_drop)
    k = 1
    while abs(r) - k * LADDER_STEP >= lo - 1e-9:
        rk = sign * (abs(r) - k * LADDER_STEP)
        try:
            e = equilibrium.solve(u, beta, rk, p, warm=warm)
        except equilibrium.InfeasibleEquilibrium:
            break
        rungs.append((rk, tuple(e.tau), design(p, u, beta, rk, tuple(e.tau), rp, dt).K))
        warm, k = e.tau, k + 1
    return tuple(rungs)


def _mirror_ladder(ladder):
    return tuple((-r, mirror_tau(t), _mirror_gain(K)) for r, t, K in ladder)


def design_plan(plan: ctl.Plan, p: VehicleParams, rp: RobustParams, dt: float) -> tuple[Optional[HoldDesign], ...]:
    """One design per hold segment (None elsewhere); a mirrored hold reuses the mirrored design."""
    out: list[Optional[HoldDesign]] = []
    first: Optional[HoldDesign] = None
    for seg in plan.segments:
        if seg.kind != "hold":
            out.append(None)
            continue
        if first is not None and abs(seg.u - first.u) < 1e-12 and abs(seg.beta + first.beta) < 1e-12 \
                and abs(seg.r + first.r) < 1e-12:
            out.append(first.mirrored(_mirror_gain(first.K), _mirror_ladder(first.ladder)))
            continue
        d = replace(design(p, seg.u, seg.beta, seg.r, seg.tau_star, rp, dt),
                    grip=grip_table(seg.u, seg.beta, seg.r, p),
                    ladder=_ladder(p, seg.u, seg.beta, seg.r, tuple(seg.tau_star), rp, dt))
        first = first or d
        out.append(d)
    return tuple(out)


def _mirror_gain(K) -> tuple[tuple[float, ...], ...]:
    """K of the mirrored hold: wheels swap left/right, beta and r (and their integrals) change sign."""
    Km = np.array(K)
    S = np.diag([1.0, -1.0, -1.0, 1, 1, 1, 1, 1.0, -1.0, -1.0])
    Pw = np.zeros((10, 10))
    Pw[:3, :3] = np.eye(3)
    Pw[7:, 7:] = np.eye(3)
    sw = [1, 0, 3, 2]
    for i in range(4):
        Pw[3 + i, 3 + sw[i]] = 1.0
    Pu = np.zeros((4, 4))
    for i in range(4):
        Pu[i, sw[i]] = 1.0
    Kn = Pu @ Km @ Pw @ S
    return tuple(tuple(float(k) for k in row) for row in Kn)


# ------------------------------------------------------------------ the law
@dataclass(frozen=True)
class RobustState:
    inner: ctl.ControllerState = field(default_factory=ctl.ControllerState)
    plan: Optional[ctl.Plan] = None   # the plan actually flown (moved references, learned feedforward)
    mode: str = "paper"               # "paper" (capture) | "lq" | "fallback" (estimate unusable)
    z: tuple[float, float, float] = (0.0, 0.0, 0.0)
    beta_ref: float = math.nan
    beta_prev: float = math.nan       # last beta estimate, for its filtered derivative
    beta_rate: float = 0.0            # rad/s
    sat_t: float = 0.0
    infeasible: bool = False
    grip_checked: bool = False
    r_floor: float = math.nan         # lowest |r| the governor may fly in this hold
    aborts: int = 0                   # times the LQ law let go in this hold
    kick_t: float = math.nan          # time spent re-pulsing in this hold (NaN: not yet)
    t_abort: float = -math.inf        # t_seg when it last did
    events: tuple[tuple[str, str], ...] = ()  # (level, text) raised by this step
    warned_fallback: bool = False


def start(plan: ctl.Plan) -> RobustState:
    return RobustState(plan=plan)


def reference(s: RobustState) -> tuple[float, float, float]:
    return ctl.reference(s.plan, s.inner) if s.plan is not None else (0.0, 0.0, 0.0)


def phase(s: RobustState) -> str:
    return ctl.phase(s.plan, s.inner) if s.plan is not None else "idle"


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _estimate_ok(rp: RobustParams, m: ctl.Measurement) -> bool:
    return math.isfinite(m.beta) and math.isfinite(m.beta_std) and m.beta_std <= math.radians(rp.beta_std_max_deg)


def _fmt(u: float, beta: float, r: float) -> str:
    return f"(u {u:.2f} m/s, beta {math.degrees(beta):.1f} deg, r {r:.2f} rad/s)"


def _handover(rp: RobustParams, d: HoldDesign, s: RobustState, m: ctl.Measurement, seg: ctl.Segment) -> RobustState:
    """Paper hold -> LQ law, bumpless: the command carries on; the integrators take the torque offset."""
    K = np.array(d.gain(seg.r))
    dtau = np.array(s.inner.tau_c) - np.array(seg.tau_star)
    z = np.linalg.lstsq(K[:, 7:10], -(K[:, 3:7] @ dtau), rcond=None)[0]
    return replace(s, mode="lq", z=tuple(float(x) for x in z), beta_ref=m.beta, sat_t=0.0,
                   events=s.events + (("info", f"robust hold engaged at beta {math.degrees(m.beta):.1f} deg, "
                                               f"{s.inner.t_seg:.2f} s into the hold"),))


def _lq_raw(rp: RobustParams, d: HoldDesign, seg: ctl.Segment, beta_ref: float, z_prev, tc, m: ctl.Measurement,
            dt: float):
    """Raw request of the LQ law from the current command tc, and its new integrators and beta reference."""
    step_b = math.radians(rp.ramp_deg_s) * dt
    b_ref = beta_ref + max(-step_b, min(step_b, _wrap(seg.beta - beta_ref)))
    e = (m.u - seg.u, _wrap(m.beta - b_ref), m.r - seg.r)
    xi = (*e, *(tc[i] - seg.tau_star[i] for i in range(4)), *z_prev)
    w = [-sum(k * x for k, x in zip(row, xi)) for row in d.gain(seg.r)]
    raw = tuple(tc[i] + w[i] * dt for i in range(4))
    zb = (rp.s_zu / rp.s_zbeta_deg * rp.z_max_deg, math.radians(rp.z_max_deg),
          rp.s_zr / rp.s_zbeta_deg * rp.z_max_deg)
    z = tuple(max(-zb[j], min(zb[j], z_prev[j] + e[j] * dt)) for j in range(3))
    return raw, z, b_ref, e


def _saturated_time(rp: RobustParams, cp: ctl.ControllerParams, sat_t: float, e, tau_c, dt: float) -> float:
    """How long the torque has been at its limit with the error there (decays when either goes)."""
    sat = any(abs(t) >= cp.tau_max - 1e-6 for t in tau_c)
    err = abs(e[1]) > math.radians(rp.sat_err_deg) or abs(e[2]) > 0.05
    return sat_t + dt if (sat and err) else max(0.0, sat_t - dt)


def _governor(rp: RobustParams, d: HoldDesign, s: RobustState, seg: ctl.Segment) -> RobustState:
    """Saturation has persisted for sat_s (s.sat_t): the drift does not exist here; move |r_ref| towards zero."""
    sat_t = s.sat_t
    sign = 1.0 if seg.r > 0 else -1.0
    floor = s.r_floor if math.isfinite(s.r_floor) else max(rp.r_min, abs(seg.r) - rp.governor_max_drop)
    r_new = sign * max(floor, abs(seg.r) - rp.governor_step)
    s = replace(s, sat_t=0.0, r_floor=floor)  # one step, then the car gets sat_s to show whether it holds
    if r_new == seg.r:
        return s
    events = s.events
    if not s.infeasible:
        events += (("warn", f"commanded drift {_fmt(seg.u, seg.beta, seg.r)} is not feasible on this car "
                            f"(torque at its limit for {sat_t:.1f} s with the error there): flying the nearest "
                            f"feasible drift, same u and beta, smaller |r|"),)
    return replace(s, plan=_with_segment(s.plan, s.inner.seg, r=r_new, tau_star=d.at(r_new)[0]), infeasible=True,
                   events=events)


def _with_segment(plan: ctl.Plan, k: int, **kw) -> ctl.Plan:
    segs = list(plan.segments)
    segs[k] = replace(segs[k], **kw)
    return replace(plan, segments=tuple(segs))


def _learn(rp: RobustParams, s: RobustState, k_done: int, e) -> RobustState:
    """At the end of a hold flown by the LQ law: hand its torques (and r) to the mirrored hold."""
    plan = s.plan
    seg = plan.segments[k_done]
    nxt = next((j for j in range(k_done + 1, len(plan.segments)) if plan.segments[j].kind == "hold"), None)
    if nxt is None:
        return s
    ns = plan.segments[nxt]
    if not (abs(ns.u - seg.u) < 1e-9 and abs(ns.beta + seg.beta) < 1e-9):
        return s
    converged = abs(e[1]) < math.radians(2.0) and abs(e[2]) < 0.1
    kw = {}
    if converged:
        kw["tau_star"] = mirror_tau(s.inner.tau_c)
    if s.infeasible:
        kw["r"] = -seg.r
    if not kw:
        return s
    plan = _with_segment(plan, nxt, **kw)
    # the pulse before it reports the next hold's reference
    if "r" in kw:
        for j in range(k_done + 1, nxt):
            if plan.segments[j].kind == "pulse":
                plan = _with_segment(plan, j, r=kw["r"])
    return replace(s, plan=plan)


def _grip_check(rp: RobustParams, d: HoldDesign, s: RobustState, seg: ctl.Segment, grip: float) -> RobustState:
    """Early in the capture: does the drift exist at the estimated grip? If not even at k + margin, fly the
    edge at k (same u and beta, smallest |r| change by the table; the governor refines it later)."""
    s = replace(s, grip_checked=True)
    if not (math.isfinite(grip) and d.grip):
        return s
    if edge_at(d.grip, grip + rp.grip_margin) >= abs(seg.r) - 1e-3:
        return s
    r_new = math.copysign(max(rp.r_min, edge_at(d.grip, grip) - R_MARGIN), seg.r)
    ev = ("warn", f"commanded drift {_fmt(seg.u, seg.beta, seg.r)} is not feasible at the estimated grip "
                  f"{grip:.2f}: flying the nearest feasible drift, r {r_new:.2f} rad/s (same u and beta)")
    return replace(s, plan=_with_segment(s.plan, s.inner.seg, r=r_new, tau_star=d.at(r_new)[0]), infeasible=True,
                   events=s.events + (ev,))


def _new_hold(s: RobustState) -> RobustState:
    """A new segment: the capture starts again, with nothing of the last hold's per-hold state."""
    return replace(s, mode="paper", z=(0.0, 0.0, 0.0), sat_t=0.0, infeasible=False, beta_prev=math.nan,
                   beta_rate=0.0, grip_checked=False, aborts=0, t_abort=-math.inf, r_floor=math.nan, kick_t=math.nan)


def _kicking(rp: RobustParams, seg: ctl.Segment, m: ctl.Measurement) -> bool:
    """The capture has not slid: |beta| still below kick_frac of the reference, |r| below kick_r_max."""
    return (math.isfinite(m.beta) and abs(m.beta) < rp.kick_frac * abs(seg.beta) and abs(m.r) < rp.kick_r_max
            and seg.beta * seg.r < 0)  # a drift: beta opposite to r


def _kick(rp: RobustParams, cp: ctl.ControllerParams, s: RobustState, seg: ctl.Segment, m: ctl.Measurement,
          tau: Vec4, tau_prev: Vec4, dt: float) -> tuple[RobustState, Vec4, bool]:
    """The pulse's command instead of the paper hold's while the capture has not slid (once per hold, decided
    at kick_after_s). Returns (state, command, kicking)."""
    t = s.inner.t_seg
    if rp.kick_max_s <= 0 or t < rp.kick_after_s or s.kick_t == math.inf:
        return s, tau, False
    if not _kicking(rp, seg, m) or (not math.isnan(s.kick_t) and s.kick_t >= rp.kick_max_s):
        return replace(s, kick_t=math.inf), tau, False   # slid (or never needed it): done for this hold
    tau_k = ctl.limit(cp, tau_prev, ctl.pulse_command(seg.pulse or cp.pulse, seg.r), dt)
    events = s.events
    if math.isnan(s.kick_t):
        events += (("info", f"capture has not slid (beta {math.degrees(m.beta):.1f} deg, {t:.2f} s into the "
                            f"hold): pulsing again"),)
    inner = replace(s.inner, tau_c=tau_k, z_u=0.0, z_r=0.0)
    return replace(s, inner=inner, kick_t=(0.0 if math.isnan(s.kick_t) else s.kick_t) + dt, events=events), tau_k, True


def step(rp: RobustParams, cp: ctl.ControllerParams, designs: Sequence[Optional[HoldDesign]], s: RobustState,
         m: ctl.Measurement, dt: float, grip: float = math.nan) -> tuple[RobustState, Vec4]:
    """One control period of the robust controller: (new state, tau_cmd). grip: the UKF's grip scale k."""
    if s.events:  # most periods raise none: skip the copy
        s = replace(s, events=())
    plan = s.plan
    if s.mode != "lq":
        k0 = s.inner.seg
        tau_prev = s.inner.tau_c
        inner, tau = ctl.step(cp, plan, s.inner, m, dt)
        s = replace(s, inner=inner)
        if inner.seg != k0:  # a new segment: the capture starts again
            s = _new_hold(s)
        if inner.done or plan.segments[inner.seg].kind != "hold" or designs[inner.seg] is None:
            return s, tau
        seg = plan.segments[inner.seg]
        if not _estimate_ok(rp, m):
            if s.mode != "fallback":
                why = ("the estimator is off" if not math.isfinite(m.beta) else
                       f"beta_std {math.degrees(m.beta_std):.1f} deg > {rp.beta_std_max_deg} deg")
                s = replace(s, mode="fallback", events=s.events + (
                    ("warn", f"robust hold falls back to the paper's open-beta law: {why}"),))
            return s, tau
        if s.mode == "fallback":
            return s, tau   # for the rest of this hold
        s, tau, kicking = _kick(rp, cp, s, seg, m, tau, tau_prev, dt)
        if kicking:
            return s, tau   # no handover while the pulse is on
        rate = s.beta_rate
        if math.isfinite(s.beta_prev):
            a = min(1.0, dt / rp.rate_tau_s)
            rate += a * (_wrap(m.beta - s.beta_prev) / dt - rate)
        s = replace(s, beta_prev=m.beta, beta_rate=rate)
        t = inner.t_seg
        if not s.grip_checked and t >= rp.grip_check_s and not s.infeasible:
            s = _grip_check(rp, designs[inner.seg], s, seg, grip)
            seg = s.plan.segments[inner.seg]
        near = (abs(_wrap(m.beta - seg.beta)) < math.radians(rp.near_deg) and abs(m.r - seg.r) < rp.near_r
                and abs(m.u - seg.u) < rp.near_u)
        settled = (t >= rp.settle_s and abs(rate) < math.radians(rp.settle_rate_deg_s)
                   and abs(_wrap(m.beta - seg.beta)) < math.radians(rp.settle_max_deg)
                   and abs(m.r - seg.r) < rp.near_r and abs(m.u - seg.u) < rp.near_u)
        if s.aborts:  # after letting go: only from a settled capture, and not at once
            near = False
            settled = settled and s.aborts < rp.max_aborts and t - s.t_abort >= rp.retry_s
        if t >= rp.min_s and (near or settled):
            s = _handover(rp, designs[inner.seg], s, m, seg)
        return s, tau
    # LQ mode
    inner = s.inner
    k0 = inner.seg
    inner = ctl.advance(plan, cp, inner, m)
    if inner.done or inner.seg != k0:
        e_last = (m.u - plan.segments[k0].u, _wrap(m.beta - plan.segments[k0].beta), m.r - plan.segments[k0].r)
        s = _learn(rp, replace(s, inner=inner), k0, e_last) if rp.learn else replace(s, inner=inner)
        s = _new_hold(s)
        # the next segment's first period runs the paper's law (pulse / stop) from the current command
        inner, tau = ctl.step(cp, s.plan, inner, m, dt)
        return replace(s, inner=inner), tau
    seg = plan.segments[inner.seg]
    lost = math.isfinite(m.beta) and (abs(_wrap(m.beta - s.beta_ref)) > math.radians(rp.abort_beta_deg)
                                      or abs(m.r - seg.r) > rp.abort_r)
    if lost or not _estimate_ok(rp, m):
        why = ("the estimate is gone" if not math.isfinite(m.beta) else
               f"the LQ law is losing the drift (beta {math.degrees(m.beta):.1f} deg, r {m.r:.2f} rad/s)" if lost
               else f"beta_std {math.degrees(m.beta_std):.1f} deg > {rp.beta_std_max_deg} deg")
        s = replace(s, inner=inner, mode="paper" if lost else "fallback", events=s.events + (
            ("warn", f"robust hold falls back to the paper's open-beta law: {why}"),))
        if lost:
            s = replace(s, aborts=s.aborts + 1, t_abort=inner.t_seg, beta_prev=math.nan, beta_rate=0.0)
        inner2, tau = ctl.step(cp, s.plan, replace(inner, z_u=0.0, z_r=0.0), m, dt)
        return replace(s, inner=inner2), tau
    d = designs[inner.seg]
    raw, z, b_ref, e = _lq_raw(rp, d, seg, s.beta_ref, s.z, inner.tau_c, m, dt)
    tau = ctl.limit(cp, inner.tau_c, raw, dt)
    inner = replace(inner, t_seg=inner.t_seg + dt, tau_c=tau, u_prev=m.u, r_prev=m.r)
    s = replace(s, inner=inner, z=z, beta_ref=b_ref, sat_t=_saturated_time(rp, cp, s.sat_t, e, tau, dt))
    if s.sat_t >= rp.sat_s:
        s = _governor(rp, d, s, seg)
    return s, tau


def robust_params(cfg: dict) -> RobustParams:
    """[robust] of the parameter file (all keys optional)."""
    from .manoeuvres import ParamsError

    d = dict(cfg.get("robust", {}))
    known = {f.name for f in fields(RobustParams)}
    extra = set(d) - known
    if extra:
        raise ParamsError(f"unknown keys in [robust]: {', '.join(sorted(extra))}")
    try:
        return RobustParams(**d)
    except TypeError as e:
        raise ParamsError(f"[robust]: {e}") from None
