"""The paper's pulse-hold drift controller (Section "Pulse-Hold Drift Control").

Phases: accelerate -> pulse -> hold (-> pulse -> hold for a figure-eight) ->
stop. During a hold the command is the equilibrium torque tau* plus two
saturated PI-D corrections (speed, yaw rate) spread over the wheels by
allocation vectors; every command is magnitude- and slew-limited (eqs.
command_magnitude_limit, command_rate_limit). The sideslip angle is not fed
back (open-beta regulator, as in the paper) unless `beta_feedback` is set.

The controller is pure: `step(cp, plan, state, meas, dt) -> (state, tau_cmd)`
with no clock and no I/O, so the same code runs in a unit test, in lockstep
HIL and on the car.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Optional, Sequence

from protocol import messages

from . import stop_phase, sysid
from .stop_phase import StopParams, StopState
from .sat import sat

Vec4 = tuple[float, float, float, float]
PHASES = messages.PHASES  # the phase names are the wire's, defined once there


@dataclass(frozen=True)
class Gains:
    """Hold-phase feedback gains and bounds (eqs. speed_feedback, yaw_feedback).

    Tuning notes live in vehicle_agent/controller_params.toml.
    """

    kp_u: float = 0.6
    ki_u: float = 1.0
    kd_u: float = 0.0
    kp_r: float = 0.3
    ki_r: float = 0.6
    kd_r: float = 0.0
    tau_u_bar: float = 0.3
    tau_r_bar: float = 0.3
    # integrator bounds as torque: |K_I z| <= this, so windup can never
    # override the feedforward allocation by more than the correction bound
    zi_u_bar: float = 0.2
    zi_r_bar: float = 0.2
    kp_beta: float = 0.0  # only with beta_feedback

    def z_bounds(self) -> tuple[float, float]:
        zu = self.zi_u_bar / self.ki_u if self.ki_u > 0 else 0.0
        zr = self.zi_r_bar / self.ki_r if self.ki_r > 0 else 0.0
        return zu, zr


@dataclass(frozen=True)
class Pulse:
    """Drift-initiation pulse: differential torque `diff` (right wheels +, left -
    for a CCW target), common-mode `common`, ended early when |r| reaches
    `switch_r` so the slew-limited torques reach tau* before r overshoots."""

    diff: float = 0.45
    common: float = 0.0
    switch_r: float = 1.8


@dataclass(frozen=True)
class Segment:
    """One phase of a manoeuvre.

    kind: "accelerate" (speed up straight to u), "pulse" (differential torque
    toward the sign of r until |r| reaches switch_r), "hold" (regulate the
    equilibrium (u, beta, r) with feedforward tau_star), "stop" (recover, brake
    to rest, hold, then idle: vehicle_agent/stop_phase.py; duration is its upper bound),
    "sysid" (an identification program, vehicle_agent/sysid.py; u is its speed target).
    """

    kind: str
    duration: float
    u: float = 0.0
    beta: float = 0.0
    r: float = 0.0
    tau_star: Vec4 = (0.0, 0.0, 0.0, 0.0)
    w_u: Vec4 = (0.25, 0.25, 0.25, 0.25)
    w_r: Vec4 = (0.0, 0.0, -1.0, 1.0)
    gains: "Gains | None" = None  # per-equilibrium gains; None -> ControllerParams.gains
    pulse: "Pulse | None" = None  # pulse shape; None -> ControllerParams.pulse
    sysid: Any = None  # sysid.Program of a "sysid" segment


@dataclass(frozen=True)
class ControllerParams:
    tau_max: float = 0.8
    slew: float = 2.8  # N m/s; ~0.1/T_m keeps |tau_cmd - tau| under 0.1 N m (drift-control-findings.md)
    gains: Gains = field(default_factory=Gains)
    # accelerate phase: PI on speed, common-mode torque, capped like the paper's ~0.4 N m peak
    acc_kp: float = 1.0
    acc_ki: float = 0.5
    acc_tau_max: float = 0.4
    pulse: Pulse = field(default_factory=Pulse)
    beta_feedback: bool = False
    stop: StopParams = field(default_factory=StopParams)  # the stop phase (stop_phase.py)


@dataclass(frozen=True)
class Plan:
    """A manoeuvre: an ordered list of segments."""

    name: str
    segments: tuple[Segment, ...]
    # what the plan build had to change, e.g. a drift that is not feasible on the profile (the agent
    # publishes these as events when the manoeuvre starts)
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class ControllerState:
    seg: int = 0
    t_seg: float = 0.0
    z_u: float = 0.0
    z_r: float = 0.0
    tau_c: Vec4 = (0.0, 0.0, 0.0, 0.0)
    u_prev: float = math.nan
    r_prev: float = math.nan
    done: bool = False
    stop: Optional[StopState] = None  # the stop phase's own state while in a stop segment


@dataclass(frozen=True)
class Measurement:
    """What the controller may use: measured u and bias-corrected r (beta only with beta_feedback).

    beta_std is the estimator's 1-sigma on beta; only the robust hold (vehicle_agent/robust_hold.py) reads it."""

    u: float
    r: float
    beta: float = math.nan
    beta_std: float = math.nan


def phase(plan: Plan, s: ControllerState) -> str:
    if s.done or s.seg >= len(plan.segments):
        return "idle"
    return plan.segments[s.seg].kind


def reference(plan: Plan, s: ControllerState) -> tuple[float, float, float]:
    """The active reference (u, beta, r) for telemetry: the next hold's while pulsing."""
    if s.done or s.seg >= len(plan.segments):
        return (0.0, 0.0, 0.0)
    seg = plan.segments[s.seg]
    if seg.kind == "pulse":
        nxt = next((g for g in plan.segments[s.seg:] if g.kind == "hold"), seg)
        return (nxt.u, nxt.beta, nxt.r)
    if seg.kind == "stop":
        return (s.stop.ref if s.stop else 0.0, 0.0, 0.0)
    return (seg.u, seg.beta, seg.r)


def pulse_command(pl: Pulse, r: float) -> Vec4:
    """The pulse's raw torques: right wheels +diff, left -diff for a CCW target r > 0 (mirrored for r < 0)."""
    d = math.copysign(pl.diff, r)
    c = pl.common
    return (c - d, c + d, c - d, c + d)


def _raw_command(cp: ControllerParams, seg: Segment, s: ControllerState, m: Measurement, dt: float):
    """Raw torque request for this segment and updated integrators."""
    g = seg.gains or cp.gains
    if seg.kind == "accelerate":
        e = seg.u - m.u
        z = s.z_u + e * dt
        t = cp.acc_kp * e + cp.acc_ki * z
        if abs(t) > cp.acc_tau_max:  # saturated: do not integrate (anti-windup)
            z = s.z_u
            t = sat(cp.acc_kp * e + cp.acc_ki * z, cp.acc_tau_max)
        return (t, t, t, t), z, 0.0
    if seg.kind == "pulse":
        return pulse_command(seg.pulse or cp.pulse, seg.r), 0.0, 0.0
    if seg.kind == "hold":
        e_u = seg.u - m.u
        e_r = seg.r - m.r
        if cp.beta_feedback and math.isfinite(m.beta):
            # beta too large in magnitude (more negative for r>0) -> ask for more yaw rate
            e_r += g.kp_beta * (seg.beta - m.beta) * (-1.0 if seg.r > 0 else 1.0)
        zu_max, zr_max = g.z_bounds()
        z_u = sat(s.z_u + e_u * dt, zu_max)
        z_r = sat(s.z_r + e_r * dt, zr_max)
        du = 0.0 if math.isnan(s.u_prev) else (m.u - s.u_prev) / dt
        dr = 0.0 if math.isnan(s.r_prev) else (m.r - s.r_prev) / dt
        d_u = sat(g.kp_u * e_u + g.ki_u * z_u - g.kd_u * du, g.tau_u_bar)
        d_r = sat(g.kp_r * e_r + g.ki_r * z_r - g.kd_r * dr, g.tau_r_bar)
        raw = tuple(seg.tau_star[i] + seg.w_u[i] * d_u + seg.w_r[i] * d_r for i in range(4))
        return raw, z_u, z_r
    if seg.kind == "sysid":
        return sysid.command(seg, s, m, dt)
    return (0.0, 0.0, 0.0, 0.0), 0.0, 0.0  # stop


def _advance(plan: Plan, cp: ControllerParams, s: ControllerState, m: Measurement) -> ControllerState:
    """Phase transitions, evaluated before the command of this step."""
    seg = plan.segments[s.seg]
    if seg.kind == "pulse":
        nxt = s.t_seg >= seg.duration or (m.r * math.copysign(1.0, seg.r) >= (seg.pulse or cp.pulse).switch_r)
    elif seg.kind == "stop":  # the stop law ends itself at rest; the duration is its bound
        nxt = s.t_seg >= seg.duration or (s.stop is not None and s.stop.sub == "idle")
    elif seg.kind == "sysid":
        nxt = s.t_seg >= seg.duration or sysid.finished(seg, s, m)
    else:  # accelerate, hold: their duration
        nxt = s.t_seg >= seg.duration
    if not nxt:
        return s
    if s.seg + 1 >= len(plan.segments):
        return replace(s, done=True)
    # integrators restart at each hold (t_q in the paper's integral states)
    return replace(s, seg=s.seg + 1, t_seg=0.0, z_u=0.0, z_r=0.0, u_prev=math.nan, r_prev=math.nan)


advance = _advance  # public for vehicle_agent.robust_hold, which shares the phase logic


def limit(cp: ControllerParams, tau_c: Vec4, raw: Sequence[float], dt: float) -> Vec4:
    """The command from a raw request: magnitude limit, then slew limit (eqs. command_*_limit)."""
    delta = cp.slew * dt
    return tuple(tau_c[i] + sat(sat(raw[i], cp.tau_max) - tau_c[i], delta) for i in range(4))


def step(cp: ControllerParams, plan: Plan, s: ControllerState, m: Measurement, dt: float):
    """One control period: returns (new_state, tau_cmd)."""
    if not s.done:
        s = _advance(plan, cp, s, m)
    if s.done:
        raw: Sequence[float] = (0.0, 0.0, 0.0, 0.0)
        z_u = z_r = 0.0
    else:
        raw, z_u, z_r = _raw_command(cp, plan.segments[s.seg], s, m, dt)
        if plan.segments[s.seg].kind == "stop":
            st, raw = stop_phase.step(cp.stop, s.stop, m.u, m.r, m.beta, dt)
            s = replace(s, stop=st)
    tau_c = limit(cp, s.tau_c, raw, dt)
    s = replace(s, t_seg=s.t_seg + dt, z_u=z_u, z_r=z_r, tau_c=tau_c, u_prev=m.u, r_prev=m.r)
    return s, tau_c
