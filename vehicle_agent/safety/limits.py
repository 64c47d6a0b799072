"""The supervisor's limits: defaults with their reasons, and the TOML file that tunes them
(a file can only tighten the vehicle profile's torque limit)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping, Union

from vehicle_agent.safety.states import SafetyConfigError, SafetyInputError


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the supervisor (SI units). Defaults and why:

    ==================  =======  ==============================================================
    field               default  reasoning
    ==================  =======  ==============================================================
    tau_max             0.8 N m  paper's simulation tau_max (nominal profile); ``for_profile``
                                 takes the active VehicleParams' (1.2 on hardware)
    rate_max            5 N m/s  paper's motor torque-rate bound taudot_max: the actuator cannot
                                 follow faster commands, and it sits above the controller's own
                                 slew (2.8 N m/s) so the supervisor never reshapes a healthy
                                 command, it only catches a broken one
    link_timeout        0.5 s    5 missed ground-station heartbeats at 10 Hz: Wi-Fi drops a few
                                 hundred ms routinely; at 2 m/s the car covers 1 m before the stop
    stop_ramp_s         0.2 s    issue spec; at rate_max a full 0.8 N m ramp takes 0.16 s
    imu_timeout         0.05 s   10 control periods at 200 Hz: the estimator dead-reckons blind
                                 beyond that and r (the one fed-back signal) is gone
    checksum_burst      3        one corrupt frame is noise on a CAN bus; three within
    checksum_window_s   0.1 s    100 ms means a failing node or harness
    motor_hb_timeout    0.1 s    5 heartbeat periods at 50 Hz: a dead node is idled within 0.1 s;
                                 0.06 s (3 periods) tripped the real-time HIL demo on a loaded
                                 host, where a 25 ms scheduling delay on top of the 20 ms period
                                 is normal (the ODrive's own watchdog is 0.2 s)
    closed_loop_grace_s 0.5 s    time an axis may take to report CLOSED_LOOP after arming
                                 (state change + next heartbeat; calibrated ODrive: ~20 ms)
    r_max               5 rad/s  the drift holds |r| = 2.8 rad/s; a late pulse switch overshoots
                                 r to ~6 and spins out (drift-control-findings.md), so trip on
                                 the way up, before the peak, with 2 rad/s above any hold transient
    beta_max            50 deg   drifts hold 20-30 deg and the known wrong attractor sits at
                                 42-44 deg (still a controlled drift); beyond 50 deg it is a spin
    beta_min_speed      0.5 m/s  below this beta = atan2(v, u) is noise (near standstill it can be
                                 anything), so |beta| is only judged above it
    speed_max           4 m/s    geofence: twice the 2 m/s drift speed, still stoppable in the
                                 lab arena (coast-down of a 7 kg car at ~0.85 g: < 1 m)
    estop_clear_s       0.5 s    a held e-stop button repeats at >= 10 Hz; reset is refused until
                                 the e-stop has been quiet this long
    controlled_stop_s   6.0 s    a controlled stop (link loss) may last this long from its cause
                                 before the ramp takes over: the stop phase needs ~2.2 s from a
                                 2 m/s drift and ~3.5 s from the 4 m/s geofence; the controller's
                                 own bound (controller_params.toml stop_s) is 5 s
    ==================  =======  ==============================================================
    """

    tau_max: float = 0.8
    rate_max: float = 5.0
    link_timeout: float = 0.5
    stop_ramp_s: float = 0.2
    imu_timeout: float = 0.05
    checksum_burst: int = 3
    checksum_window_s: float = 0.1
    motor_hb_timeout: float = 0.1
    closed_loop_grace_s: float = 0.5
    r_max: float = 5.0
    beta_max: float = math.radians(50.0)
    beta_min_speed: float = 0.5
    speed_max: float = 4.0
    estop_clear_s: float = 0.5
    controlled_stop_s: float = 6.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "checksum_burst":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise SafetyInputError(f"checksum_burst must be an int >= 1, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SafetyInputError(f"{f.name} must be a finite number, got {v!r}")
            if f.name == "beta_min_speed":
                if v < 0:
                    raise SafetyInputError(f"beta_min_speed must be >= 0, got {v!r}")
            elif v <= 0:
                raise SafetyInputError(f"{f.name} must be > 0, got {v!r}")

    @classmethod
    def for_profile(cls, params: Any, **overrides: Any) -> "SafetyLimits":
        """Limits for a vehicle profile (VehicleParams): tau_max from the profile."""
        kw = {"tau_max": float(params.tau_max)}
        kw.update(overrides)
        return cls(**kw)


DEFAULT_LIMITS_PATH = Path(__file__).parent.parent / "safety_limits.toml"


def load_limits(path: Union[str, Path, None] = None, params: Any = None) -> SafetyLimits:
    """Read ``[safety]`` from a TOML file (default: the shipped safety_limits.toml).

    With ``params`` (a VehicleParams), tau_max is the profile's; a tau_max in
    the file can only lower it (a config file must not raise a torque limit
    above what the vehicle profile allows).
    """
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise SafetyConfigError("reading safety limits needs Python >= 3.11 or the 'tomli' package") from None
    p = Path(path) if path is not None else DEFAULT_LIMITS_PATH
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as e:
        raise SafetyConfigError(f"cannot read safety limits {p}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SafetyConfigError(f"{p}: not valid TOML: {e}") from None
    return limits_from_mapping(doc.get("safety", {}), params=params, source=str(p))


def limits_from_mapping(m: Mapping[str, Any], params: Any = None, source: str = "limits") -> SafetyLimits:
    known = {f.name for f in fields(SafetyLimits)}
    unknown = sorted(set(m) - known - {"beta_max_deg"})
    if unknown:
        raise SafetyConfigError(f"{source}: unknown safety limit(s) {', '.join(unknown)}; known: "
                                f"{', '.join(sorted(known | {'beta_max_deg'}))}")
    kw = dict(m)
    if "beta_max_deg" in kw:
        if "beta_max" in kw:
            raise SafetyConfigError(f"{source}: give beta_max (rad) or beta_max_deg, not both")
        deg = kw.pop("beta_max_deg")
        if isinstance(deg, bool) or not isinstance(deg, (int, float)):
            raise SafetyConfigError(f"{source}: beta_max_deg must be a number, got {deg!r}")
        kw["beta_max"] = math.radians(deg)
    if params is not None:
        kw["tau_max"] = min(float(params.tau_max), float(kw.get("tau_max", params.tau_max)))
    try:
        return SafetyLimits(**kw)
    except SafetyInputError as e:
        raise SafetyConfigError(f"{source}: {e}") from None


