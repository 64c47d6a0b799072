"""The stop phase of a manoeuvre: recover from the drift, brake to rest, hold, then idle.

The paper does not say how a manoeuvre ends. Zero torque after the last hold
leaves the car rolling on at drift speed (the model has no rolling
resistance and a torque-controlled ODrive at zero torque freewheels), so the
stop is a small controller of its own, in three sub-phases:

``recover``  Leave the drift before braking: braking while sliding sideways
             takes grip the rear tyres need to stop the rotation, and can
             spin the car. As in the hold, the speed is regulated on all four
             wheels (here to the speed at the stop's start) and the yaw rate
             on the rear pair (here to zero). The sideslip decays on its own
             once r does (the tyres' lateral forces damp v), so it is only a
             condition to leave the sub-phase, when the UKF provides it.
``brake``    A speed reference ramping down at ``decel`` (a share of the
             friction circle small enough to leave the tyres lateral grip),
             with the ramp's force as feedforward; the yaw loop keeps r at 0.
``rest``     Speed reference 0 until the measured speed has stayed below
             ``rest_u`` for ``rest_s``; then ``idle`` (the controller is done
             and the loop hands the axes back to the supervisor at zero torque).

The car has no brakes and the model's tyre force is torque / R_w at any
speed, so a braking torque held at standstill would drive the car backwards.
Every torque of ``brake`` and ``rest`` therefore fades linearly to zero as
|u| goes to zero (below ``fade_u``): near rest the speed loop is a pure
damper and the car creeps to a stop instead of reversing.

Pure: ``step(sp, state, u, r, beta, dt) -> (state, raw_torque)``; no clock, no
I/O. The controller applies its own magnitude and slew limits afterwards.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Optional

from .sat import sat

Vec4 = tuple[float, float, float, float]
SUB_PHASES = ("recover", "brake", "rest", "idle")


@dataclass(frozen=True)
class StopParams:
    """How a manoeuvre ends (tuning notes in controller_params.toml, [stop]).

    ``mass_rw`` (m * R_w, kg m: the summed wheel torque per m/s^2 of
    acceleration) comes from the vehicle profile, not from the file.
    """

    decel: float = 2.0  # m/s^2, braking deceleration
    recover_max_s: float = 1.5  # brake after this even if r or beta is not back inside the tolerances
    r_tol: float = 0.2  # rad/s
    beta_tol_deg: float = 5.0  # only when a sideslip estimate is given and |u| >= beta_min_u
    beta_min_u: float = 0.5  # m/s (the supervisor's and the scoring's beta_min_speed)
    settle_s: float = 0.1  # r (and beta) inside the tolerances this long -> brake
    kp_u: float = 1.0  # speed loop: N m of summed wheel torque per m/s
    ki_u: float = 1.0
    tau_u_bar: float = 0.4  # N m, bound of the summed speed correction
    zi_u_bar: float = 0.2
    kp_r: float = 0.6  # yaw loop on the rear pair: N m per rad/s
    ki_r: float = 1.0
    tau_r_bar: float = 0.4
    zi_r_bar: float = 0.2
    w_u: Vec4 = (0.25, 0.25, 0.25, 0.25)
    w_r: Vec4 = (0.0, 0.0, -1.0, 1.0)
    fade_u: float = 0.3  # m/s: below this every braking/rest torque fades linearly to 0 at standstill
    rest_u: float = 0.05  # m/s: at rest
    rest_s: float = 0.5  # hold at rest this long, then idle
    mass_rw: float = 7.0 * 0.048  # kg m, from the profile (manoeuvres.controller_params)

    def check(self, mu_g: float = math.inf, tau_max: float = math.inf) -> None:
        """ValueError unless every field is sane and the braking fits the friction circle and torque limit."""
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in vals):
                raise ValueError(f"[stop] {f.name} must be finite numbers, got {v!r}")
            if not isinstance(v, tuple) and v < 0:
                raise ValueError(f"[stop] {f.name} must be >= 0, got {v!r}")
            if isinstance(v, tuple) and len(v) != 4:
                raise ValueError(f"[stop] {f.name} must have 4 entries (FL, FR, RL, RR), got {len(v)}")
        for name in ("decel", "fade_u", "rest_u", "mass_rw"):
            if getattr(self, name) <= 0:
                raise ValueError(f"[stop] {name} must be > 0")
        if self.decel > 0.5 * mu_g:
            raise ValueError(f"[stop] decel {self.decel:g} m/s^2 exceeds half the friction circle "
                             f"(mu g / 2 = {0.5 * mu_g:.2f} m/s^2): braking that hard leaves too little lateral grip")
        per_wheel = self.mass_rw * self.decel * max(self.w_u) + self.tau_u_bar * max(self.w_u)
        if per_wheel > tau_max:
            raise ValueError(f"[stop] braking needs {per_wheel:.3f} N m per wheel > tau_max {tau_max:g} N m")


@dataclass(frozen=True)
class StopState:
    sub: str = "recover"
    t: float = 0.0  # s in this sub-phase
    t_ok: float = 0.0  # s the sub-phase's exit condition has held
    u_ref0: float = 0.0  # the speed held in recover / the brake ramp's start
    z_u: float = 0.0
    z_r: float = 0.0
    ref: float = 0.0  # this step's speed reference (telemetry)


def start(u: float) -> StopState:
    """The state at the first step of a stop: hold the current speed (never a negative one)."""
    return StopState(u_ref0=max(u, 0.0) if math.isfinite(u) else 0.0)


def u_ref(sp: StopParams, s: StopState) -> float:
    """The speed reference of this sub-phase (telemetry's ref.u during the stop)."""
    if s.sub == "recover":
        return s.u_ref0
    if s.sub == "brake":
        return max(s.u_ref0 - sp.decel * s.t, 0.0)
    return 0.0


def _advance(sp: StopParams, s: StopState, u: float, r: float, beta: float, dt: float) -> StopState:
    """Sub-phase transitions, evaluated before this step's command (as the controller's phases)."""
    if s.sub == "recover":
        judge_beta = math.isfinite(beta) and abs(u) >= sp.beta_min_u  # atan2(v, u) is noise near rest
        ok = abs(r) <= sp.r_tol and (not judge_beta or abs(beta) <= math.radians(sp.beta_tol_deg))
        t_ok = s.t_ok + dt if ok else 0.0
        if t_ok >= sp.settle_s - 1e-9 or s.t >= sp.recover_max_s - 1e-9:
            return StopState("brake", u_ref0=max(u, 0.0) if math.isfinite(u) else 0.0)
        return replace(s, t_ok=t_ok)
    if s.sub == "brake":
        if u_ref(sp, s) <= 0.0 and abs(u) <= sp.rest_u:
            return StopState("rest")
        return s
    if s.sub == "rest":
        t_ok = s.t_ok + dt if abs(u) <= sp.rest_u else 0.0
        if t_ok >= sp.rest_s - 1e-9:
            return StopState("idle")
        return replace(s, t_ok=t_ok)
    return s


def step(sp: StopParams, s: Optional[StopState], u: float, r: float, beta: float, dt: float):
    """One control period of the stop: (new state, raw wheel torques FL, FR, RL, RR)."""
    if s is None:
        s = start(u)
    else:
        s = _advance(sp, s, u, r, beta, dt)
    if s.sub == "idle":
        return s, (0.0, 0.0, 0.0, 0.0)
    ref = u_ref(sp, s)
    e_u, e_r = ref - u, -r
    zu_max = sp.zi_u_bar / sp.ki_u if sp.ki_u > 0 else 0.0
    zr_max = sp.zi_r_bar / sp.ki_r if sp.ki_r > 0 else 0.0
    z_r = sat(s.z_r + e_r * dt, zr_max)
    if s.sub == "recover":
        z_u = sat(s.z_u + e_u * dt, zu_max)
        d_u = sat(sp.kp_u * e_u + sp.ki_u * z_u, sp.tau_u_bar)
        d_r = sat(sp.kp_r * e_r + sp.ki_r * z_r, sp.tau_r_bar)
    else:
        # every term opposes the motion and vanishes with it: braking never reverses the car
        fade = min(abs(u) / sp.fade_u, 1.0)
        z_u = sat(s.z_u + e_u * dt, zu_max) if ref > 0.0 else 0.0  # no integrator on the final approach
        a_ff = -sp.decel * math.copysign(fade, u)
        d_u = sp.mass_rw * a_ff + fade * sat(sp.kp_u * e_u + sp.ki_u * z_u, sp.tau_u_bar)
        d_r = fade * sat(sp.kp_r * e_r + sp.ki_r * z_r, sp.tau_r_bar)
    raw = tuple(sp.w_u[i] * d_u + sp.w_r[i] * d_r for i in range(4))
    return replace(s, t=s.t + dt, z_u=z_u, z_r=z_r, ref=ref), raw
