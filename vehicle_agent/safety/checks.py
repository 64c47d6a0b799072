"""The judgments: is a motor, the link, the IMU or the envelope wrong at this step, and why
(the reason text is what the operator reads)."""
from __future__ import annotations

import math
from typing import Optional

from vehicle_agent.safety.inputs import SafetyInputs
from vehicle_agent.safety.limits import SafetyLimits
from vehicle_agent.safety.states import T_EPS, WHEELS


def age(t: float, ts: Optional[float]) -> float:
    if ts is None or not math.isfinite(ts):
        return math.inf
    return t - ts


def fmt_age(a: float) -> str:
    return "never received" if math.isinf(a) else f"{a:.3f} s old"


def motor_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    t, hb, err, limit = inp.t, inp.motor_hb_t, inp.motor_error, lim.motor_hb_timeout + T_EPS
    isfinite = math.isfinite
    for i in range(4):  # the usual answer, quickly: no error and every heartbeat fresh (as age below)
        ts = hb[i]
        if err[i] or ts is None or not isfinite(ts) or t - ts > limit:
            break
    else:
        return None
    bad = []
    for i, w in enumerate(WHEELS):
        if inp.motor_error[i]:
            bad.append(f"{w} axis error 0x{inp.motor_error[i]:08X}")
        a = age(inp.t, inp.motor_hb_t[i])
        if a > lim.motor_hb_timeout + T_EPS:
            bad.append(f"{w} heartbeat {fmt_age(a)} (> {lim.motor_hb_timeout:.3f} s)")
    return "; ".join(bad) if bad else None


def link_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[tuple[str, float]]:
    """(reason, time the link counted as lost) or None."""
    a = age(inp.t, inp.link_alive_t)
    if a > lim.link_timeout + T_EPS:
        t_cause = inp.t if math.isinf(a) else inp.link_alive_t + lim.link_timeout
        return f"ground-station heartbeat {fmt_age(a)} (> {lim.link_timeout:.3f} s)", t_cause
    return None


def checksum_burst_count(times: tuple[float, ...], t: float, lim: SafetyLimits) -> int:
    return sum(1 for e in times if t - e <= lim.checksum_window_s + T_EPS)


def imu_problem(inp: SafetyInputs, times: tuple[float, ...], lim: SafetyLimits) -> Optional[tuple[str, float]]:
    a = age(inp.t, inp.imu_last_valid_t)
    if a > lim.imu_timeout + T_EPS:
        t_cause = inp.t if math.isinf(a) else inp.imu_last_valid_t + lim.imu_timeout
        return f"IMU stale: last valid frame {fmt_age(a)} (> {lim.imu_timeout:.3f} s)", t_cause
    if inp.imu_counter_jump:
        return "IMU frame counter jumped (frames lost or IMU node reset)", inp.t
    n = checksum_burst_count(times, inp.t, lim)
    if n >= lim.checksum_burst:
        return (f"IMU checksum error burst: {n} errors within {lim.checksum_window_s:.3f} s "
                f"(limit {lim.checksum_burst})"), inp.t
    return None


def envelope_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    if not (math.isfinite(inp.r) and math.isfinite(inp.beta_est) and math.isfinite(inp.speed)):
        return f"state estimate not finite (r={inp.r}, beta={inp.beta_est}, speed={inp.speed})"
    bad = []
    if abs(inp.r) > lim.r_max:
        bad.append(f"|r| {abs(inp.r):.2f} rad/s > {lim.r_max:.2f}")
    speed = abs(inp.speed)  # a signed u from the estimator works too
    if speed >= lim.beta_min_speed and abs(inp.beta_est) > lim.beta_max:
        bad.append(f"|beta| {math.degrees(abs(inp.beta_est)):.1f} deg > {math.degrees(lim.beta_max):.1f}")
    if speed > lim.speed_max:
        bad.append(f"speed {speed:.2f} m/s > geofence {lim.speed_max:.2f}")
    return "envelope: " + "; ".join(bad) if bad else None
