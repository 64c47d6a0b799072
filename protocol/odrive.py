"""ODrive CANSimple frames, firmware 0.6.x numbering, for the four wheel motors.

Arbitration id = node_id << 5 | cmd_id (11-bit, classic CAN); payloads are
little-endian. Node ids default to 0..3 = FL, FR, RL, RR and are
configurable; node id 4 is reserved, because ids 0x080-0x09F carry the
project's own frames (see :mod:`protocol.can_frames`).

Checked against ODrive's published 0.6 definitions (the generated
``can_simple_messages.hpp`` in odriverobotics/ODriveArduino, the
odrive-cansimple-0.6.x DBC, the enums in ``ODriveEnums.h``). Where they
differ from what one might expect, or from 0.5.x:

* 0.5.x reuses ids: 0x03 was Get_Motor_Error and 0x1C Get_ADC_Voltage; in
  0.6 they are Get_Error (active_errors, disarm_reason) and Get_Torques.
  ODrive's repository DBC (tools/odrive-cansimple.dbc) is the 0.5.6 layout.
* Heartbeat: the trajectory-done flag is a single bit (bit 48, byte 6 bit 0)
  in ODrive's DBC, not a byte; byte 7 and bits 49-55 are reserved. We send
  byte 6 as 0/1 (so ``struct.unpack('<IBBB', data[:7])`` readers also work)
  and on receive read only bit 0, ignoring the reserved bits.
* Set_Axis_State and Set_Input_Torque are DLC 8 in ODrive's DBC, with the
  value in bytes 0-3 and bytes 4-7 zero. ODrive's own Python examples send
  Set_Axis_State with a 4-byte payload, so decode also accepts DLC 4 for
  these two (what the firmware tolerates); encode always sends DLC 8.
* Clear_Errors is DLC 1 in 0.6 (u8 ``identify``: non-zero also blinks the
  LED); 0.5.x sent it empty, so decode accepts DLC 0 (identify = 0) as well.
* Estop is DLC 0. The firmware answers it by disarming with
  ODriveError.ESTOP_REQUESTED; only Clear_Errors brings the axis back.
* Polled (RTR) requests are not modelled: this project uses the controllers'
  cyclic messages only (DESIGN.md: any frame to an axis feeds its watchdog).
* Other 0.6 cyclic messages (Get_Iq, Get_Temperature, Get_Powers, ...) are
  not part of this bus' contract and decode as ``unknown_id``.

Commands (what the agent sends, the HIL consumes) are checked strictly:
enum values must be known, torques within :class:`Limits`. Feedback enums
(heartbeat axis_state, procedure_result, error bits) are kept as plain ints
so a firmware that adds a state still delivers its heartbeat; use
``AxisState(value)`` where a name is wanted.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from typing import ClassVar

import numpy as np

from .drivetrain import (
    motor_to_wheel_angle, motor_to_wheel_torque, motor_to_wheel_velocity, wheel_to_motor_torque,
    wheel_to_motor_velocity,
)
from .odrive_defs import (
    DEFAULT_LIMITS, DEFAULT_NODE_IDS, NODE_ID_MAX, RESERVED_NODE_IDS, AxisState, Cmd, ControlMode, InputMode,
    Limits, ODriveError, ProcedureResult, arbitration_id, split_id, validate_node_ids,
)
from .wire import FrameError, check_dlc, is_int, pack_f32, unpack_f32

__all__ = [
    "Cmd",
    "AxisState",
    "ControlMode",
    "InputMode",
    "ProcedureResult",
    "ODriveError",
    "Limits",
    "DEFAULT_LIMITS",
    "DEFAULT_NODE_IDS",
    "NODE_ID_MAX",
    "RESERVED_NODE_IDS",
    "arbitration_id",
    "split_id",
    "validate_node_ids",
    "OdriveMessage",
    "Heartbeat",
    "Estop",
    "GetError",
    "SetAxisState",
    "GetEncoderEstimates",
    "SetControllerMode",
    "SetInputTorque",
    "GetBusVoltageCurrent",
    "ClearErrors",
    "GetTorques",
    "MESSAGE_TYPES",
    "decode_odrive",
    "bounds",
    "encoder_estimates_frame",
    "torques_frame",
    "feedback_frames",
    "bus_voltage_current_frame",
    "heartbeat_frame",
    "input_torque_frame",
    "wheel_to_motor_torque",
    "motor_to_wheel_torque",
    "wheel_to_motor_velocity",
    "motor_to_wheel_velocity",
    "motor_to_wheel_angle",
]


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


def _range(name: str, value: float, lo: float, hi: float) -> None:
    """value (already float32-rounded) within [lo, hi] widened to float32."""
    lo32, hi32 = -_f32_ceil(-lo), _f32_ceil(hi)
    if not lo32 <= value <= hi32:
        raise FrameError(f"{name}={value!r} outside [{lo:g}, {hi:g}]", "range")


class _Bounds:
    """A Limits' bounds exactly as _range widens them, computed once per Limits object.

    The fast paths below compare with these and hand anything outside, or
    anything odd, to the checked code, which raises the precise FrameError.
    """

    __slots__ = ("limits", "tq", "est", "vel", "volt", "cur")

    def __init__(self, limits: "Limits"):
        def b(lo: float, hi: float) -> tuple[float, float]:
            return -_f32_ceil(-lo), _f32_ceil(hi)

        self.limits = limits
        self.tq = b(-limits.torque_abs_max, limits.torque_abs_max)
        self.est = b(-limits.torque_estimate_abs_max, limits.torque_estimate_abs_max)
        self.vel = b(-limits.vel_abs_max, limits.vel_abs_max)
        self.volt = b(0.0, limits.bus_voltage_max)
        self.cur = b(-limits.bus_current_abs_max, limits.bus_current_abs_max)


_BOUNDS: dict[int, _Bounds] = {}


def _bounds(limits: "Limits") -> _Bounds:
    b = _BOUNDS.get(id(limits))
    if b is None or b.limits is not limits:  # (the entry keeps its Limits alive, so ids are not reused)
        if len(_BOUNDS) > 64:
            _BOUNDS.clear()
        b = _BOUNDS[id(limits)] = _Bounds(limits)
    return b


_F32x2 = struct.Struct("<ff")
_F32 = struct.Struct("<f")
_ZERO4 = bytes(4)


def _wire2(a, b):
    """(8 bytes, a32, b32) for two finite floats that fit float32, else None (take the checked path)."""
    if a.__class__ is float and b.__class__ is float and a - a == 0.0 and b - b == 0.0:
        try:
            data = _F32x2.pack(a, b)
        except (OverflowError, struct.error):
            return None
        a32, b32 = _F32x2.unpack(data)
        return data, a32, b32
    return None


def _wire(name: str, value: float) -> tuple[bytes, float]:
    """(float32 bytes, the float32 value a receiver will see)."""
    data = pack_f32(name, value)
    return data, unpack_f32(name, data, 0)


def _uint(name: str, value: int, bits: int) -> int:
    if not is_int(value):
        raise FrameError(f"{name}={value!r} is not an int", "range")
    if not 0 <= value < (1 << bits):
        raise FrameError(f"{name}={value!r} does not fit u{bits}", "range")
    return int(value)


def _enum(name: str, enum: type[IntEnum], value: int) -> IntEnum:
    try:
        return enum(value)
    except ValueError:
        raise FrameError(f"{name}={value!r} is not a known {enum.__name__}", "range") from None


_U32 = struct.Struct("<I")
_U32U32 = struct.Struct("<II")
_HB = struct.Struct("<IBBB")
_HB8 = struct.Struct("<IBBBB")  # _HB plus the reserved zero byte 7


@dataclass(frozen=True)
class OdriveMessage:
    """Base of the CANSimple messages: every one is addressed to/from one node."""

    node_id: int

    CMD: ClassVar[Cmd]
    DLC: ClassVar[int]  # what encode sends (ODrive's DBC length)
    ACCEPT_DLC: ClassVar[tuple[int, ...]]  # what decode takes

    def payload(self, limits: Limits = DEFAULT_LIMITS) -> bytes:
        raise NotImplementedError

    @classmethod
    def from_payload(cls, node_id: int, data: bytes, limits: Limits = DEFAULT_LIMITS) -> "OdriveMessage":
        raise NotImplementedError

    def encode(self, limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
        data = self.payload(limits)
        assert len(data) == self.DLC
        return arbitration_id(self.node_id, self.CMD), data


@dataclass(frozen=True)
class Heartbeat(OdriveMessage):
    """Cyclic status from the controller (0x01, DLC 8)."""

    axis_error: int = 0  # ODriveError bits
    axis_state: int = AxisState.IDLE  # AxisState value (int: unknown future states still decode)
    procedure_result: int = ProcedureResult.SUCCESS
    trajectory_done: bool = False

    CMD = Cmd.HEARTBEAT
    DLC = 8
    ACCEPT_DLC = (8,)

    def payload(self, limits=DEFAULT_LIMITS):
        e, st, res = self.axis_error, self.axis_state, self.procedure_result
        if (e.__class__ is int and st.__class__ is int and res.__class__ is int
                and 0 <= e <= 0xFFFFFFFF and 0 <= st <= 0xFF and 0 <= res <= 0xFF):
            return _HB8.pack(e, st, res, 1 if self.trajectory_done else 0, 0)
        return _HB.pack(
            _uint("axis_error", self.axis_error, 32),
            _uint("axis_state", self.axis_state, 8),
            _uint("procedure_result", self.procedure_result, 8),
            1 if self.trajectory_done else 0,
        ) + b"\x00"

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        err, state, result, flags = _HB.unpack_from(data)
        return cls(node_id, err, state, result, bool(flags & 1))

    @property
    def state(self) -> AxisState | None:
        try:
            return AxisState(self.axis_state)
        except ValueError:
            return None


@dataclass(frozen=True)
class Estop(OdriveMessage):
    """ODrive's own e-stop (0x02, DLC 0): the axis disarms with ESTOP_REQUESTED."""

    CMD = Cmd.ESTOP
    DLC = 0
    ACCEPT_DLC = (0,)

    def payload(self, limits=DEFAULT_LIMITS):
        return b""

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id)


@dataclass(frozen=True)
class GetError(OdriveMessage):
    """0x03 (0.6 meaning): active error bits and the bits that caused the last disarm."""

    active_errors: int = 0
    disarm_reason: int = 0

    CMD = Cmd.GET_ERROR
    DLC = 8
    ACCEPT_DLC = (8,)

    def payload(self, limits=DEFAULT_LIMITS):
        return _U32U32.pack(_uint("active_errors", self.active_errors, 32), _uint("disarm_reason", self.disarm_reason, 32))

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id, *_U32U32.unpack_from(data))


@dataclass(frozen=True)
class SetAxisState(OdriveMessage):
    """0x07: request an axis state (u32 in bytes 0-3)."""

    requested_state: int = AxisState.IDLE

    CMD = Cmd.SET_AXIS_STATE
    DLC = 8
    ACCEPT_DLC = (4, 8)

    def payload(self, limits=DEFAULT_LIMITS):
        state = _enum("requested_state", AxisState, _uint("requested_state", int(self.requested_state), 32))
        return _U32.pack(state) + bytes(4)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        (state,) = _U32.unpack_from(data)
        return cls(node_id, _enum("requested_state", AxisState, state))


@dataclass(frozen=True)
class GetEncoderEstimates(OdriveMessage):
    """0x09: motor position [rev] and velocity [rev/s], f32 each."""

    pos_rev: float = 0.0
    vel_rev_s: float = 0.0

    CMD = Cmd.GET_ENCODER_ESTIMATES
    DLC = 8
    ACCEPT_DLC = (8,)

    @staticmethod
    def _check(vel: float, limits: Limits) -> None:
        _range("vel_rev_s", vel, -limits.vel_abs_max, limits.vel_abs_max)

    def payload(self, limits=DEFAULT_LIMITS):
        w = _wire2(self.pos_rev, self.vel_rev_s)
        if w is not None:
            lo, hi = _bounds(limits).vel
            if lo <= w[2] <= hi:
                return w[0]
        p, _ = _wire("pos_rev", self.pos_rev)
        v, vel = _wire("vel_rev_s", self.vel_rev_s)
        self._check(vel, limits)
        return p + v

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        msg = cls(node_id, unpack_f32("pos_rev", data, 0), unpack_f32("vel_rev_s", data, 4))
        cls._check(msg.vel_rev_s, limits)
        return msg


@dataclass(frozen=True)
class SetControllerMode(OdriveMessage):
    """0x0B: control mode and input mode (u32 each). Torque drive = (TORQUE_CONTROL, PASSTHROUGH)."""

    control_mode: int = ControlMode.TORQUE_CONTROL
    input_mode: int = InputMode.PASSTHROUGH

    CMD = Cmd.SET_CONTROLLER_MODE
    DLC = 8
    ACCEPT_DLC = (8,)

    def payload(self, limits=DEFAULT_LIMITS):
        cm = _enum("control_mode", ControlMode, _uint("control_mode", int(self.control_mode), 32))
        im = _enum("input_mode", InputMode, _uint("input_mode", int(self.input_mode), 32))
        return _U32U32.pack(cm, im)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        cm, im = _U32U32.unpack_from(data)
        return cls(node_id, _enum("control_mode", ControlMode, cm), _enum("input_mode", InputMode, im))


@dataclass(frozen=True)
class SetInputTorque(OdriveMessage):
    """0x0E: motor torque setpoint [N m], f32 in bytes 0-3, bytes 4-7 zero."""

    torque_nm: float = 0.0

    CMD = Cmd.SET_INPUT_TORQUE
    DLC = 8
    ACCEPT_DLC = (4, 8)

    @staticmethod
    def _check(torque: float, limits: Limits) -> None:
        _range("torque_nm", torque, -limits.torque_abs_max, limits.torque_abs_max)

    def payload(self, limits=DEFAULT_LIMITS):
        t = self.torque_nm
        if t.__class__ is float and t - t == 0.0:
            try:
                data = _F32.pack(t)
            except (OverflowError, struct.error):
                pass
            else:
                lo, hi = _bounds(limits).tq
                if lo <= _F32.unpack(data)[0] <= hi:
                    return data + _ZERO4
        data, t = _wire("torque_nm", self.torque_nm)
        self._check(t, limits)
        return data + bytes(4)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        t = unpack_f32("torque_nm", data, 0)
        cls._check(t, limits)
        return cls(node_id, t)


@dataclass(frozen=True)
class GetBusVoltageCurrent(OdriveMessage):
    """0x17: DC bus voltage [V] and current [A], f32 each."""

    voltage_v: float = 0.0
    current_a: float = 0.0

    CMD = Cmd.GET_BUS_VOLTAGE_CURRENT
    DLC = 8
    ACCEPT_DLC = (8,)

    @staticmethod
    def _check(v: float, i: float, limits: Limits) -> None:
        _range("voltage_v", v, 0.0, limits.bus_voltage_max)
        _range("current_a", i, -limits.bus_current_abs_max, limits.bus_current_abs_max)

    def payload(self, limits=DEFAULT_LIMITS):
        w = _wire2(self.voltage_v, self.current_a)
        if w is not None:
            b = _bounds(limits)
            if b.volt[0] <= w[1] <= b.volt[1] and b.cur[0] <= w[2] <= b.cur[1]:
                return w[0]
        dv, v = _wire("voltage_v", self.voltage_v)
        di, i = _wire("current_a", self.current_a)
        self._check(v, i, limits)
        return dv + di

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        v, i = unpack_f32("voltage_v", data, 0), unpack_f32("current_a", data, 4)
        cls._check(v, i, limits)
        return cls(node_id, v, i)


@dataclass(frozen=True)
class ClearErrors(OdriveMessage):
    """0x18: clear errors (and leave ESTOP/disarm); u8 identify, DLC 1."""

    identify: int = 0

    CMD = Cmd.CLEAR_ERRORS
    DLC = 1
    ACCEPT_DLC = (0, 1)

    def payload(self, limits=DEFAULT_LIMITS):
        return bytes([_uint("identify", self.identify, 8)])

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id, data[0] if data else 0)


@dataclass(frozen=True)
class GetTorques(OdriveMessage):
    """0x1C (0.6 meaning): torque target and estimate [N m], f32 each."""

    target_nm: float = 0.0
    estimate_nm: float = 0.0

    CMD = Cmd.GET_TORQUES
    DLC = 8
    ACCEPT_DLC = (8,)

    @staticmethod
    def _check(target: float, estimate: float, limits: Limits) -> None:
        _range("target_nm", target, -limits.torque_abs_max, limits.torque_abs_max)
        _range("estimate_nm", estimate, -limits.torque_estimate_abs_max, limits.torque_estimate_abs_max)

    def payload(self, limits=DEFAULT_LIMITS):
        w = _wire2(self.target_nm, self.estimate_nm)
        if w is not None:
            b = _bounds(limits)
            if b.tq[0] <= w[1] <= b.tq[1] and b.est[0] <= w[2] <= b.est[1]:
                return w[0]
        dt, t = _wire("target_nm", self.target_nm)
        de, e = _wire("estimate_nm", self.estimate_nm)
        self._check(t, e, limits)
        return dt + de

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        t, e = unpack_f32("target_nm", data, 0), unpack_f32("estimate_nm", data, 4)
        cls._check(t, e, limits)
        return cls(node_id, t, e)


MESSAGE_TYPES: dict[int, type[OdriveMessage]] = {
    cls.CMD: cls
    for cls in (
        Heartbeat,
        Estop,
        GetError,
        SetAxisState,
        GetEncoderEstimates,
        SetControllerMode,
        SetInputTorque,
        GetBusVoltageCurrent,
        ClearErrors,
        GetTorques,
    )
}


def _fast_heartbeat(node_id, data, limits):
    err, state, result, flags = _HB.unpack_from(data)
    return Heartbeat(node_id, err, state, result, bool(flags & 1))


def _fast_encoder_estimates(node_id, data, limits):
    pos, vel = _F32x2.unpack(data)
    if pos - pos == 0.0 and vel - vel == 0.0:
        lo, hi = _bounds(limits).vel
        if lo <= vel <= hi:
            return GetEncoderEstimates(node_id, pos, vel)
    return None


def _fast_torques(node_id, data, limits):
    t, e = _F32x2.unpack(data)
    if t - t == 0.0 and e - e == 0.0:
        b = _bounds(limits)
        if b.tq[0] <= t <= b.tq[1] and b.est[0] <= e <= b.est[1]:
            return GetTorques(node_id, t, e)
    return None


def _fast_input_torque(node_id, data, limits):
    (t,) = _F32.unpack_from(data)
    if t - t == 0.0:
        lo, hi = _bounds(limits).tq
        if lo <= t <= hi:
            return SetInputTorque(node_id, t)
    return None


def _fast_bus(node_id, data, limits):
    v, i = _F32x2.unpack(data)
    if v - v == 0.0 and i - i == 0.0:
        b = _bounds(limits)
        if b.volt[0] <= v <= b.volt[1] and b.cur[0] <= i <= b.cur[1]:
            return GetBusVoltageCurrent(node_id, v, i)
    return None


# cmd -> (decoder of a well-formed frame or None, the DLCs it takes); the cyclic traffic of a run
_FAST_DECODE = {
    Cmd.HEARTBEAT: (_fast_heartbeat, (8,)),
    Cmd.GET_ENCODER_ESTIMATES: (_fast_encoder_estimates, (8,)),
    Cmd.GET_TORQUES: (_fast_torques, (8,)),
    Cmd.SET_INPUT_TORQUE: (_fast_input_torque, (4, 8)),
    Cmd.GET_BUS_VOLTAGE_CURRENT: (_fast_bus, (8,)),
}


def bounds(limits: Limits = DEFAULT_LIMITS) -> _Bounds:
    """A Limits' bounds as the checked code widens them to float32 (cached): ``.tq``, ``.est``,
    ``.vel``, ``.volt``, ``.cur`` are (lo, hi) pairs. For receivers with their own fast path."""
    return _bounds(limits)


# --- frame builders for the cyclic traffic -------------------------------------
#
# ``X_frame(node, ...)`` == ``X(node, ...).encode(limits)``, byte for byte and
# error for error, without building the frozen message (a few microseconds a
# frame at thousands of frames per second). Anything the quick test does not
# accept is handed to the message's own encode, which raises the precise
# FrameError.


def _quick_id(node_id, cmd: int):
    if node_id.__class__ is int and 0 <= node_id <= NODE_ID_MAX and node_id not in RESERVED_NODE_IDS:
        return node_id << 5 | cmd
    return None


def encoder_estimates_frame(node_id: int, pos_rev: float, vel_rev_s: float,
                            limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    aid = _quick_id(node_id, 0x09)
    if aid is not None:
        w = _wire2(pos_rev, vel_rev_s)
        if w is not None:
            lo, hi = _bounds(limits).vel
            if lo <= w[2] <= hi:
                return aid, w[0]
    return GetEncoderEstimates(node_id, pos_rev, vel_rev_s).encode(limits)


def torques_frame(node_id: int, target_nm: float, estimate_nm: float,
                  limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    aid = _quick_id(node_id, 0x1C)
    if aid is not None:
        w = _wire2(target_nm, estimate_nm)
        if w is not None:
            b = _bounds(limits)
            if b.tq[0] <= w[1] <= b.tq[1] and b.est[0] <= w[2] <= b.est[1]:
                return aid, w[0]
    return GetTorques(node_id, target_nm, estimate_nm).encode(limits)


def feedback_frames(node_id: int, pos_rev: float, vel_rev_s: float, target_nm: float, estimate_nm: float,
                    limits: Limits = DEFAULT_LIMITS) -> list[tuple[int, bytes]]:
    """The pair an axis sends every feedback period: encoder estimates, then torques."""
    return [encoder_estimates_frame(node_id, pos_rev, vel_rev_s, limits),
            torques_frame(node_id, target_nm, estimate_nm, limits)]


def bus_voltage_current_frame(node_id: int, voltage_v: float, current_a: float,
                              limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    aid = _quick_id(node_id, 0x17)
    if aid is not None:
        w = _wire2(voltage_v, current_a)
        if w is not None:
            b = _bounds(limits)
            if b.volt[0] <= w[1] <= b.volt[1] and b.cur[0] <= w[2] <= b.cur[1]:
                return aid, w[0]
    return GetBusVoltageCurrent(node_id, voltage_v, current_a).encode(limits)


def heartbeat_frame(node_id: int, axis_error: int, axis_state: int, procedure_result: int = 0,
                    trajectory_done: bool = False) -> tuple[int, bytes]:
    aid = _quick_id(node_id, 0x01)
    if (aid is not None and axis_error.__class__ is int and axis_state.__class__ is int
            and procedure_result.__class__ is int and 0 <= axis_error <= 0xFFFFFFFF and 0 <= axis_state <= 0xFF
            and 0 <= procedure_result <= 0xFF):
        return aid, _HB8.pack(axis_error, axis_state, procedure_result, 1 if trajectory_done else 0, 0)
    return Heartbeat(node_id, axis_error, axis_state, procedure_result, trajectory_done).encode()


def input_torque_frame(node_id: int, torque_nm: float, limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    aid = _quick_id(node_id, 0x0E)
    if aid is not None and torque_nm.__class__ is float and torque_nm - torque_nm == 0.0:
        try:
            data = _F32.pack(torque_nm)
        except (OverflowError, struct.error):
            pass
        else:
            lo, hi = _bounds(limits).tq
            if lo <= _F32.unpack(data)[0] <= hi:
                return aid, data + _ZERO4
    return SetInputTorque(node_id, torque_nm).encode(limits)


def decode_odrive(arbitration_id: int, data: bytes, node_ids=DEFAULT_NODE_IDS, limits: Limits = DEFAULT_LIMITS) -> OdriveMessage:
    """Decode one CANSimple frame addressed to/from a configured node."""
    # Fast path: a well-formed frame of the cyclic set. Anything it does not
    # accept (wrong DLC, NaN, out of range, unknown node or cmd) goes through
    # the checked code below, which raises the FrameError saying why.
    if arbitration_id.__class__ is int and data.__class__ in (bytes, bytearray):
        fast = _FAST_DECODE.get(arbitration_id & 0x1F)
        if fast is not None and len(data) in fast[1] and (arbitration_id >> 5) in node_ids:
            m = fast[0](arbitration_id >> 5, data, limits)
            if m is not None:
                return m
    node_id, cmd = split_id(arbitration_id)
    if node_id not in node_ids:
        raise FrameError(f"id 0x{arbitration_id:03X}: node {node_id} not configured (nodes {tuple(node_ids)})", "unknown_id")
    cls = MESSAGE_TYPES.get(cmd)
    if cls is None:
        raise FrameError(f"id 0x{arbitration_id:03X}: cmd 0x{cmd:02X} not in this bus' CANSimple set", "unknown_id")
    check_dlc(cls.__name__, data, cls.ACCEPT_DLC)
    return cls.from_payload(node_id, bytes(data), limits)
