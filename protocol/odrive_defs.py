"""ODrive CANSimple's numbers (firmware 0.6.x): command ids, axis states, modes, error bits, node ids, bus limits.

The vocabulary protocol.odrive's frames are written in (see its docstring
for where 0.6 differs from 0.5.x and from ODrive's own DBC); protocol.odrive
re-exports every name here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np

from .wire import FrameError, is_int


NODE_ID_MAX = 0x3F
#: Wheel index -> node id, FL, FR, RL, RR.
DEFAULT_NODE_IDS: tuple[int, int, int, int] = (0, 1, 2, 3)
#: Node 4's id block (0x080-0x09F) is the project's e-stop and IMU frames.
RESERVED_NODE_IDS = frozenset({4})


class Cmd(IntEnum):
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_TORQUE = 0x0E
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18
    GET_TORQUES = 0x1C


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class ProcedureResult(IntEnum):
    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    POLE_PAIR_CPR_MISMATCH = 5
    PHASE_RESISTANCE_OUT_OF_RANGE = 6
    PHASE_INDUCTANCE_OUT_OF_RANGE = 7
    UNBALANCED_PHASES = 8
    INVALID_MOTOR_TYPE = 9
    ILLEGAL_HALL_STATE = 10
    TIMEOUT = 11
    HOMING_WITHOUT_ENDSTOP = 12
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


class ODriveError(IntFlag):
    """0.6 ``ODrive.Error`` bits (heartbeat axis_error, Get_Error fields)."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


@dataclass(frozen=True)
class Limits:
    """Plausibility bounds applied on encode and decode (motor side, bus units).

    A frame outside them raises FrameError(kind="range"): the sender refuses
    to put it on the bus, the receiver refuses to act on it. The torque
    estimate gets a looser bound than the command because a measured torque
    overshoots a saturated setpoint a little and must still be delivered.
    """

    torque_abs_max: float = 1.2  # N m: Set_Input_Torque, Get_Torques.target
    torque_estimate_abs_max: float = 2.4  # N m: Get_Torques.estimate
    vel_abs_max: float = 200.0  # rev/s: Get_Encoder_Estimates.vel
    bus_voltage_max: float = 100.0  # V
    bus_current_abs_max: float = 200.0  # A

    def __post_init__(self) -> None:
        for name in ("torque_abs_max", "torque_estimate_abs_max", "vel_abs_max", "bus_voltage_max", "bus_current_abs_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Limits.{name} must be a finite positive number, got {v!r}")

    @cached_property
    def bounds(self) -> "LimitBounds":
        """The field ranges the codecs compare with (computed once: a frozen Limits never changes)."""
        return LimitBounds(self)

    @classmethod
    def for_wheel_torque(cls, tau_max_wheel: float, gear_ratio: float, margin: float = 1.0, **kw) -> "Limits":
        """Bounds for a car whose wheel torque limit is ``tau_max_wheel`` (N m)."""
        t = float(tau_max_wheel) / float(gear_ratio) * float(margin)
        return cls(torque_abs_max=t, torque_estimate_abs_max=2.0 * t, **kw)



@lru_cache(maxsize=256)
def _f32_ceil(limit: float) -> float:
    """Smallest float32 >= limit.

    Bounds are compared in float32, the precision on the wire: 1.2 N m goes
    out as 1.2000000477, and a receiver comparing that with the float64 1.2
    would reject a command exactly at the torque limit.
    """
    f = np.float32(limit)
    if float(f) < limit:
        f = np.nextafter(f, np.float32(np.inf))
    return float(f)


class Range(NamedTuple):
    """One field's bounds: (lo, hi) widened to float32 (the precision on the wire, see _f32_ceil) and the
    bounds as given, which the error message names."""

    lo: float
    hi: float
    given_lo: float
    given_hi: float

    def error(self, name: str, value: float) -> FrameError:
        return FrameError(f"{name}={value!r} outside [{self.given_lo:g}, {self.given_hi:g}]", "range")


class LimitBounds:
    """A Limits' field ranges, computed once per Limits object: ``.tq``, ``.est``, ``.vel``, ``.volt``,
    ``.cur`` and the unbounded ``.pos`` (a position only has to be finite)."""

    __slots__ = ("limits", "tq", "est", "vel", "volt", "cur", "pos")

    def __init__(self, limits: "Limits"):
        def b(lo: float, hi: float) -> Range:
            return Range(-_f32_ceil(-lo), _f32_ceil(hi), lo, hi)

        self.limits = limits
        t, e, v = limits.torque_abs_max, limits.torque_estimate_abs_max, limits.vel_abs_max
        self.tq, self.est, self.vel = b(-t, t), b(-e, e), b(-v, v)
        self.volt, self.cur = b(0.0, limits.bus_voltage_max), b(-limits.bus_current_abs_max, limits.bus_current_abs_max)
        self.pos = Range(-math.inf, math.inf, -math.inf, math.inf)


DEFAULT_LIMITS = Limits()


def arbitration_id(node_id: int, cmd: int) -> int:
    if node_id.__class__ is int and 0 <= node_id <= NODE_ID_MAX and node_id not in RESERVED_NODE_IDS:
        return node_id << 5 | cmd  # (an int: int | IntEnum is int.__or__)
    if not (is_int(node_id) and 0 <= node_id <= NODE_ID_MAX):
        raise FrameError(f"node_id {node_id!r} not in 0..{NODE_ID_MAX}", "unknown_id")
    if node_id in RESERVED_NODE_IDS:
        raise FrameError(f"node_id {node_id} is reserved for the project's frames", "unknown_id")
    return int(node_id) << 5 | int(cmd)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit CANSimple id."""
    return arbitration_id >> 5, arbitration_id & 0x1F


def validate_node_ids(node_ids) -> tuple[int, ...]:
    """Node-id config check: distinct ints in 0..63, none reserved. ValueError otherwise."""
    ids = tuple(node_ids)
    for n in ids:
        if not (is_int(n) and 0 <= n <= NODE_ID_MAX):
            raise ValueError(f"node id {n!r} not an int in 0..{NODE_ID_MAX}")
        if n in RESERVED_NODE_IDS:
            raise ValueError(f"node id {n} is reserved (ids 0x080-0x09F carry the e-stop and IMU frames)")
    if len(set(ids)) != len(ids):
        raise ValueError(f"node ids {ids} are not distinct")
    return ids
