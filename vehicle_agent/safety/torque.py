"""Torque shaping (the property tests pin these):

* running: ``|tau| <= tau_max`` per wheel and ``|tau[k]-tau[k-1]| <=
  rate_max * (t[k]-t[k-1])``.
* stopping, controlled (link loss): the controller's request passes with the
  running limits (clamp, rate_max) while it brings the car to rest; it ends
  when the loop reports ``controller_stopped`` (then a ramp from ~0), when a
  cause that needs a ramp arrives (IMU, envelope, NaN torque, operator disarm:
  the ramp below, never back to controlled), or ``controlled_stop_s`` after
  its cause (then the ramp, so the stop deadline is cause + controlled_stop_s
  + stop_ramp_s).
* stopping, ramp: every wheel moves toward zero (never overshooting, never
  growing) at ``rate_max``, *faster only if needed* to reach exactly zero
  by the stop deadline (cause time + ``stop_ramp_s``; for a stale IMU the cause
  time is its last valid frame + ``imu_timeout``, not the step that noticed it).
  With tau_max=1.2 N m (hardware) and rate_max=5 N m/s a full-scale stop
  needs 6 N m/s, so that is the one place a ramp is steeper than rate_max.
* immediate faults, e-stop and shutdown: a step to zero in the same step.
* every other state: exactly zero.
"""
from __future__ import annotations

import math
from typing import Optional

from vehicle_agent.safety.limits import SafetyLimits
from vehicle_agent.safety.states import T_EPS, TAU_EPS, ZERO4, Vec4




def rate_limited(prev: Vec4, req: Vec4, dt: float, lim: SafetyLimits) -> Vec4:
    d = lim.rate_max * dt
    m = lim.tau_max
    out = []
    for p, q in zip(prev, req):  # sat(p + sat(sat(q, m) - p, d), m), written out (vehicle_agent.sat)
        target = m if q > m else (-m if q < -m else q)
        x = target - p
        x = p + (d if x > d else (-d if x < -d else x))
        out.append(m if x > m else (-m if x < -m else x))
    return tuple(out)  # type: ignore[return-value]


def finite4(v: Vec4) -> bool:
    isfinite = math.isfinite
    return isfinite(v[0]) and isfinite(v[1]) and isfinite(v[2]) and isfinite(v[3])


def ramp(prev: Vec4, t_prev: Optional[float], t: float, deadline: float, lim: SafetyLimits) -> Vec4:
    """Move each wheel toward zero at rate_max, steeper only if needed to land
    on zero exactly at the deadline; never overshoot, never grow."""
    if t >= deadline - T_EPS:
        return ZERO4
    dt = 0.0 if t_prev is None else t - t_prev
    remaining = deadline - (t if t_prev is None else t_prev)
    out = []
    for p in prev:
        a = min(abs(p), lim.tau_max)
        dec = max(lim.rate_max * dt, a * dt / remaining)
        m = a - dec
        out.append(math.copysign(m, p) if m > TAU_EPS else 0.0)
    return tuple(out)  # type: ignore[return-value]
