"""The `sysid` identification manoeuvre: torque programs that make the car's parameters observable.

`hil fit` can only recover what the log excites, so the plan is a sequence
of blocks, each aimed at some parameters (DESIGN.md, "Cars that differ from
the model"):

- straight: common-mode torque reversals between two speeds (a relay on u).
  Every reversal is a slew-limited ramp the motors follow with their lag
  (T_m); the large amplitudes push the wheels to the longitudinal friction
  limit on low-grip cars (mu through eta mu Fz).
- steps, chirp: differential torque at a regulated moderate speed. The yaw
  moment is known (b/2 x the torque difference / R_w), so dr/dt gives Iz,
  and the tyres' answer (yaw damping, lateral acceleration, its lag) gives
  C_alpha.
- drift: short entries past the friction limit (the pulse of the paper's
  drift initiation), each caught by a yaw-rate damper before the envelope
  (|r| < r_max, |beta| < beta_max): the saturated rear tyres give mu.
- brake: speed down to standstill; the plan then ends with a stop segment.

Each block is one or more controller Segments of kind "sysid" carrying a
`Program`. `command` is pure: the torque request from the segment time and
the measured u and r, with the same anti-windup speed PI as the accelerate
phase for the common mode, so the car stays inside the supervisor's
envelope whatever its parameters. The controller's slew limit and tau_max
clip apply afterwards, as for every phase.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Sequence

from .sat import sat

Vec4 = tuple[float, float, float, float]

YAW_ACC_TAU = 0.03  # s, low-pass of the yaw acceleration a drift pulse's switch looks ahead with
PROGRAMS = ("relay", "steps", "chirp", "pulse", "recover", "brake")
BLOCKS = ("straight", "steps", "chirp", "drift", "brake")


class SysidError(ValueError):
    """The [sysid] table of the controller parameter file is unusable."""


@dataclass(frozen=True)
class SpeedLoop:
    """Common-mode PI on u (N m per wheel), as the accelerate phase's, with its own bound."""

    kp: float = 1.0
    ki: float = 0.5
    c_max: float = 0.4


@dataclass(frozen=True)
class Program:
    """What one sysid segment commands.

    program: relay (all wheels +-amp, reversed when u leaves [u_lo, u_hi]),
    steps (differential +-amp, square wave of `period`), chirp (differential
    amp sin, frequency f0 -> f1 over the segment), pulse (differential amp,
    no common mode, growing at `rate` up to amp_max until |r| >= switch_r: each car enters
    its drift at the smallest torque that starts one, so a low-grip car does not overshoot), recover (differential
    -k_r r bounded by amp: a yaw damper), brake (speed PI to zero).
    sign: turn direction of the differential programs (+1: r > 0, CCW).
    Differential torque d: right wheels +d, left -d.
    """

    program: str
    amp: float = 0.0
    u_lo: float = 0.0
    u_hi: float = 0.0
    period: float = 1.0
    f0: float = 0.0
    f1: float = 0.0
    sign: float = 1.0
    rate: float = 0.0      # pulse: N m/s the differential grows by, up to amp_max
    amp_max: float = 0.0
    switch_r: float = math.inf
    lead: float = 0.0      # pulse: the switch looks this far ahead along the measured yaw acceleration ...
    arm_r: float = 0.0     # ... once |r| has reached arm_r (the first torque step alone spins up fast)
    k_r: float = 0.0
    speed: SpeedLoop = SpeedLoop()


def _speed_pi(sp: SpeedLoop, u_ref: float, u: float, z: float, dt: float) -> tuple[float, float]:
    e = u_ref - u
    zn = z + e * dt
    c = sp.kp * e + sp.ki * zn
    if abs(c) > sp.c_max:  # saturated: do not integrate (anti-windup)
        zn = z
        c = sat(sp.kp * e + sp.ki * zn, sp.c_max)
    return c, zn


def _diff(c: float, d: float) -> Vec4:
    return (c - d, c + d, c - d, c + d)


def command(seg: Any, s: Any, m: Any, dt: float) -> tuple[Vec4, float, float]:
    """Raw torque request of a sysid segment (seg.sysid: Program) and the new integrators (z_u, z_r).

    s: the controller state (t_seg, z_u, tau_c); m: the measurement (u, r).
    z_u: the speed PI's integrator (the relay's latched direction); z_r: a pulse's yaw acceleration.
    """
    pr: Program = seg.sysid
    t = s.t_seg
    kind = pr.program
    if kind == "relay":
        # the relay's direction is latched in z_u (0 at the segment start: accelerate first)
        if m.u > pr.u_hi:
            go = -1.0
        elif m.u < pr.u_lo:
            go = 1.0
        else:
            go = -1.0 if s.z_u < 0.0 else 1.0
        t4 = go * pr.amp
        return (t4, t4, t4, t4), go, 0.0
    if kind == "pulse":
        d = min(pr.amp + pr.rate * t, max(pr.amp_max, pr.amp))
        # z_r: the measured yaw acceleration, low-passed (30 ms), for the look-ahead of `finished`
        dr = 0.0 if math.isnan(s.r_prev) else (m.r - s.r_prev) / dt
        z_r = s.z_r + (dr - s.z_r) * min(1.0, dt / YAW_ACC_TAU)
        return _diff(0.0, math.copysign(d, pr.sign)), 0.0, z_r
    u_ref = 0.0 if kind == "brake" else seg.u
    c, z = _speed_pi(pr.speed, u_ref, m.u, s.z_u, dt)
    if kind == "brake":
        return _diff(c, 0.0), z, 0.0
    if kind == "steps":
        ph = (t / pr.period) % 1.0 if pr.period > 0 else 0.0
        d = pr.amp if ph < 0.5 else -pr.amp
    elif kind == "chirp":
        dur = max(seg.duration, 1e-9)
        phase = 2.0 * math.pi * (pr.f0 * t + 0.5 * (pr.f1 - pr.f0) * t * t / dur)
        d = pr.amp * math.sin(phase)
    elif kind == "recover":
        d = sat(-pr.k_r * m.r, pr.amp)
        return _diff(c, d), z, 0.0
    else:
        raise SysidError(f"unknown sysid program {kind!r}; known: {', '.join(PROGRAMS)}")
    return _diff(c, math.copysign(1.0, pr.sign) * d), z, 0.0


def finished(seg: Any, s: Any, m: Any) -> bool:
    """Early end of a sysid segment (before its duration): a drift pulse once r, looked `lead` ahead along
    its measured rate of change (s.z_r), reaches switch_r. The look-ahead ends a fast spin-up (low grip,
    slow motors) early enough that the yaw damper catches it inside the envelope."""
    pr: Program = seg.sysid
    if pr.program != "pulse":
        return False
    sg = math.copysign(1.0, pr.sign)
    r = m.r * sg
    return r >= pr.switch_r or (r >= pr.arm_r and r + pr.lead * s.z_r * sg >= pr.switch_r)


# --------------------------------------------------------------------------- plan
def relay_band(amp: float, u_min: float, u_max: float, slew: float, k_acc: float, t_m: float) -> tuple[float, float]:
    """Relay switching speeds so the speed stays in [u_min, u_max] despite the slew-limited reversal.

    A reversal from +amp to -amp at `slew` keeps accelerating for amp/slew s, overshooting by
    k_acc amp^2 / (2 slew) (k_acc = 4 / (R_w m): m/s^2 per N m of common mode), and the motors follow
    the command a lag later: another k_acc amp T_m, taken twice (a car may be twice as slow as its profile).
    """
    over = k_acc * amp * (amp / (2.0 * slew) + 2.0 * t_m)
    lo, hi = u_min + over, u_max - over
    if lo > hi:
        lo = hi = 0.5 * (u_min + u_max)
    return lo, hi


def _get(d: dict, key: str, where: str, kind=float):
    try:
        v = d[key]
    except KeyError:
        raise SysidError(f"[{where}] is missing {key!r}") from None
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SysidError(f"[{where}] {key} = {v!r}: not a finite number")
        return float(v)
    return v


def _check_keys(d: dict, allowed: Sequence[str], where: str) -> None:
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise SysidError(f"unknown keys in [{where}]: {', '.join(extra)}; allowed: {', '.join(allowed)}")


def build(table: dict, p: Any, slew: float, segment_cls: Any, over: dict | None = None) -> list:
    """The sysid plan's segments from the [sysid] table (and overrides of its top-level keys).

    p: the agent's VehicleParams (nominal mass and wheel radius size the relay band);
    slew: the controller's command slew [N m/s]; segment_cls: controller.Segment.
    Overrides of keys the table does not have are ignored (plan_overrides apply to every manoeuvre).
    """
    t = dict(table)
    for k, v in (over or {}).items():
        if k in t and isinstance(t[k], dict) and isinstance(v, dict):
            t[k] = {**t[k], **v}  # e.g. {"straight": {"amps": [0.3]}}
        elif k in t and not isinstance(t[k], dict):
            t[k] = v
    top = ("u", "blocks", "speed", "straight", "steps", "chirp", "drift", "brake", "stop_s")
    _check_keys(t, top, "sysid")
    u = _get(t, "u", "sysid")
    blocks = _get(t, "blocks", "sysid", kind=list)
    if not isinstance(blocks, (list, tuple)) or not blocks or any(b not in BLOCKS for b in blocks):
        raise SysidError(f"[sysid] blocks = {blocks!r}: a non-empty list of {', '.join(BLOCKS)}")
    sp_t = dict(t.get("speed", {}))
    _check_keys(sp_t, [f.name for f in fields(SpeedLoop)], "sysid.speed")
    sp = SpeedLoop(**{k: float(v) for k, v in sp_t.items()})
    segs: list = []

    def seg(dur: float, prog: Program, u_ref: float = u) -> None:
        segs.append(segment_cls("sysid", float(dur), u=u_ref, sysid=prog))

    for b in blocks:
        d = dict(t.get(b, {}))
        w = f"sysid.{b}"
        if b == "straight":
            _check_keys(d, ("amps", "u_min", "u_max", "seconds_each"), w)
            k_acc = 4.0 / (p.Rw * p.m)
            for a in _get(d, "amps", w, kind=list):
                lo, hi = relay_band(float(a), _get(d, "u_min", w), _get(d, "u_max", w), slew, k_acc, p.T_m)
                seg(_get(d, "seconds_each", w), Program("relay", amp=float(a), u_lo=lo, u_hi=hi, speed=sp),
                    u_ref=0.5 * (lo + hi))
        elif b == "steps":
            _check_keys(d, ("amps", "speeds", "period", "seconds_each"), w)
            for v in _get(d, "speeds", w, kind=list):
                for a in _get(d, "amps", w, kind=list):
                    seg(_get(d, "seconds_each", w), Program("steps", amp=float(a), period=_get(d, "period", w),
                                                            speed=sp), u_ref=float(v))
        elif b == "chirp":
            _check_keys(d, ("amp", "f0", "f1", "seconds", "speeds"), w)
            for v in _get(d, "speeds", w, kind=list):
                seg(_get(d, "seconds", w), Program("chirp", amp=_get(d, "amp", w), f0=_get(d, "f0", w),
                                                   f1=_get(d, "f1", w), speed=sp), u_ref=float(v))
        elif b == "drift":
            _check_keys(d, ("entries", "diff", "diff_max", "diff_rate", "switch_r", "lead", "arm_r", "pulse_s", "k_r",
                            "damp_max", "recover_s", "settle_s", "u"), w)
            ud = _get(d, "u", w)
            for i in range(int(_get(d, "entries", w))):
                sg = 1.0 if i % 2 == 0 else -1.0
                seg(_get(d, "settle_s", w), Program("steps", amp=0.0, speed=sp), u_ref=ud)
                seg(_get(d, "pulse_s", w), Program("pulse", amp=_get(d, "diff", w), amp_max=_get(d, "diff_max", w),
                                                   rate=_get(d, "diff_rate", w), sign=sg, lead=_get(d, "lead", w), arm_r=_get(d, "arm_r", w),
                                                   switch_r=_get(d, "switch_r", w)), u_ref=ud)
                seg(_get(d, "recover_s", w), Program("recover", amp=_get(d, "damp_max", w), k_r=_get(d, "k_r", w),
                                                     speed=sp), u_ref=ud)
        elif b == "brake":
            _check_keys(d, ("seconds", "c_max"), w)
            seg(_get(d, "seconds", w), Program("brake", speed=SpeedLoop(sp.kp, sp.ki, _get(d, "c_max", w))),
                u_ref=0.0)
    segs.append(segment_cls("stop", _get(t, "stop_s", "sysid")))
    return segs
