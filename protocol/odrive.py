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
from typing import ClassVar

from .drivetrain import (
    motor_to_wheel_angle, motor_to_wheel_torque, motor_to_wheel_velocity, wheel_to_motor_torque,
    wheel_to_motor_velocity,
)
from .odrive_defs import (
    DEFAULT_LIMITS, DEFAULT_NODE_IDS, NODE_ID_MAX, RESERVED_NODE_IDS, AxisState, Cmd, ControlMode, InputMode,
    LimitBounds, Limits, ODriveError, ProcedureResult, Range, arbitration_id, split_id, validate_node_ids,
)
from .wire import FrameError, check_dlc, check_finite, is_int, pack_f32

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

def bounds(limits: Limits = DEFAULT_LIMITS) -> LimitBounds:
    """A Limits' field ranges as the codecs compare them: ``.tq``, ``.est``, ``.vel``, ``.volt``, ``.cur``
    (Range pairs widened to float32; computed once per Limits)."""
    return limits.bounds


_F32x2 = struct.Struct("<ff")
_F32 = struct.Struct("<f")
_ZERO4 = bytes(4)


# --- the codec of the float frames: one implementation each, used by the message classes, the frame
# builders and the receivers alike. A bad field raises the FrameError that says why (the first bad
# field, in field order): not finite, too large for a float32, or outside its (lo, hi) once rounded.

def _in_range(name: str, v32: float, r: Range) -> None:
    if not r[0] <= v32 <= r[1]:
        raise r.error(name, v32)


def pack_pair(na: str, nb: str, a, b, ba: Range, bb: Range) -> bytes:
    """Two float32 fields (8 bytes), each finite, representable and within its (lo, hi) after rounding."""
    data = pack_f32(na, a) + pack_f32(nb, b)
    a32, b32 = _F32x2.unpack(data)
    _in_range(na, a32, ba)
    _in_range(nb, b32, bb)
    return data


def unpack_pair(na: str, nb: str, data: bytes, ba: Range, bb: Range) -> tuple[float, float]:
    """The two float32 fields of an 8-byte payload, finite and within their bounds (FrameError otherwise)."""
    a, b = _F32x2.unpack(data)
    if ba[0] <= a <= ba[1] and bb[0] <= b <= bb[1] and a - a == 0.0 and b - b == 0.0:
        return a, b
    check_finite(na, a)
    check_finite(nb, b)
    if not ba[0] <= a <= ba[1]:
        raise ba.error(na, a)
    raise bb.error(nb, b)


def pack_torque(t, limits: "Limits") -> bytes:
    """Set_Input_Torque's payload: float32 torque in bytes 0-3, bytes 4-7 zero."""
    data = pack_f32("torque_nm", t)
    _in_range("torque_nm", _F32.unpack(data)[0], limits.bounds.tq)
    return data + _ZERO4


def unpack_torque(data: bytes, limits: "Limits") -> float:
    """Set_Input_Torque's torque (DLC 4 or 8), finite and within the limits."""
    (t,) = _F32.unpack_from(data)
    r = limits.bounds.tq
    if r[0] <= t <= r[1]:  # (False for NaN and +-inf)
        return t
    check_finite("torque_nm", t)
    raise r.error("torque_nm", t)


def pack_heartbeat(axis_error, axis_state, procedure_result, trajectory_done) -> bytes:
    """Heartbeat payload: u32 error, u8 state, u8 procedure result, u8 flags, one reserved zero byte."""
    e, st, res = axis_error, axis_state, procedure_result
    if not (e.__class__ is int and st.__class__ is int and res.__class__ is int
            and 0 <= e <= 0xFFFFFFFF and 0 <= st <= 0xFF and 0 <= res <= 0xFF):
        e, st, res = (_uint("axis_error", e, 32), _uint("axis_state", st, 8),
                      _uint("procedure_result", res, 8))
    return _HB8.pack(e, st, res, 1 if trajectory_done else 0, 0)


def unpack_heartbeat(data: bytes) -> tuple[int, int, int, bool]:
    err, state, result, flags = _HB.unpack_from(data)
    return err, state, result, bool(flags & 1)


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
class _F32Pair(OdriveMessage):
    """A frame of two float32 fields (DLC 8): PAIR names the fields and the Limits.bounds ranges of each."""

    PAIR: ClassVar[tuple[str, str, str, str]]  # (field a, field b, bounds of a, bounds of b)
    DLC = 8
    ACCEPT_DLC = (8,)

    @classmethod
    def pack(cls, a, b, limits: Limits = DEFAULT_LIMITS) -> bytes:
        """The payload of (a, b), checked like the message (the frame builders' and emulators' call)."""
        na, nb, ra, rb = cls.PAIR
        bd = limits.bounds
        return pack_pair(na, nb, a, b, getattr(bd, ra), getattr(bd, rb))

    @classmethod
    def unpack(cls, data: bytes, limits: Limits = DEFAULT_LIMITS) -> tuple[float, float]:
        """(a, b) of a payload, checked like the message (the driver's call, without building one)."""
        na, nb, ra, rb = cls.PAIR
        bd = limits.bounds
        return unpack_pair(na, nb, data, getattr(bd, ra), getattr(bd, rb))

    def payload(self, limits=DEFAULT_LIMITS):
        return self.pack(getattr(self, self.PAIR[0]), getattr(self, self.PAIR[1]), limits)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id, *cls.unpack(data, limits))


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
        return pack_heartbeat(self.axis_error, self.axis_state, self.procedure_result, self.trajectory_done)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id, *unpack_heartbeat(data))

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
class GetEncoderEstimates(_F32Pair):
    """0x09: motor position [rev] and velocity [rev/s], f32 each."""

    pos_rev: float = 0.0
    vel_rev_s: float = 0.0

    CMD = Cmd.GET_ENCODER_ESTIMATES
    PAIR = ("pos_rev", "vel_rev_s", "pos", "vel")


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

    def payload(self, limits=DEFAULT_LIMITS):
        return pack_torque(self.torque_nm, limits)

    @classmethod
    def from_payload(cls, node_id, data, limits=DEFAULT_LIMITS):
        return cls(node_id, unpack_torque(data, limits))


@dataclass(frozen=True)
class GetBusVoltageCurrent(_F32Pair):
    """0x17: DC bus voltage [V] and current [A], f32 each."""

    voltage_v: float = 0.0
    current_a: float = 0.0

    CMD = Cmd.GET_BUS_VOLTAGE_CURRENT
    PAIR = ("voltage_v", "current_a", "volt", "cur")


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
class GetTorques(_F32Pair):
    """0x1C (0.6 meaning): torque target and estimate [N m], f32 each."""

    target_nm: float = 0.0
    estimate_nm: float = 0.0

    CMD = Cmd.GET_TORQUES
    PAIR = ("target_nm", "estimate_nm", "tq", "est")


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


# --- frame builders for the cyclic traffic -------------------------------------
#
# ``X_frame(node, ...)`` == ``X(node, ...).encode(limits)``: the same codec, without building the
# frozen message (the emulators and the driver send thousands of these a second).

_ID_ENCODER, _ID_TORQUES, _ID_BUS, _ID_HEARTBEAT, _ID_INPUT_TORQUE = (
    int(Cmd.GET_ENCODER_ESTIMATES), int(Cmd.GET_TORQUES), int(Cmd.GET_BUS_VOLTAGE_CURRENT), int(Cmd.HEARTBEAT),
    int(Cmd.SET_INPUT_TORQUE))


def encoder_estimates_frame(node_id: int, pos_rev: float, vel_rev_s: float,
                            limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    data = GetEncoderEstimates.pack(pos_rev, vel_rev_s, limits)
    return arbitration_id(node_id, _ID_ENCODER), data


def torques_frame(node_id: int, target_nm: float, estimate_nm: float,
                  limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    data = GetTorques.pack(target_nm, estimate_nm, limits)
    return arbitration_id(node_id, _ID_TORQUES), data


def feedback_frames(node_id: int, pos_rev: float, vel_rev_s: float, target_nm: float, estimate_nm: float,
                    limits: Limits = DEFAULT_LIMITS) -> list[tuple[int, bytes]]:
    """The pair an axis sends every feedback period: encoder estimates, then torques."""
    return [encoder_estimates_frame(node_id, pos_rev, vel_rev_s, limits),
            torques_frame(node_id, target_nm, estimate_nm, limits)]


def bus_voltage_current_frame(node_id: int, voltage_v: float, current_a: float,
                              limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    data = GetBusVoltageCurrent.pack(voltage_v, current_a, limits)
    return arbitration_id(node_id, _ID_BUS), data


def heartbeat_frame(node_id: int, axis_error: int, axis_state: int, procedure_result: int = 0,
                    trajectory_done: bool = False) -> tuple[int, bytes]:
    data = pack_heartbeat(axis_error, axis_state, procedure_result, trajectory_done)
    return arbitration_id(node_id, _ID_HEARTBEAT), data


def input_torque_frame(node_id: int, torque_nm: float, limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    data = pack_torque(torque_nm, limits)
    return arbitration_id(node_id, _ID_INPUT_TORQUE), data


def decode_odrive(arbitration_id: int, data: bytes, node_ids=DEFAULT_NODE_IDS, limits: Limits = DEFAULT_LIMITS) -> OdriveMessage:
    """Decode one CANSimple frame addressed to/from a configured node."""
    # The common case first (a configured node, a known cmd, an accepted DLC); from_payload then
    # raises the FrameError of a bad value itself. Anything else gets its precise error below.
    if arbitration_id.__class__ is int and data.__class__ is bytes and arbitration_id <= 0x7FF:
        cls = MESSAGE_TYPES.get(arbitration_id & 0x1F)
        if cls is not None and (arbitration_id >> 5) in node_ids and len(data) in cls.ACCEPT_DLC:
            return cls.from_payload(arbitration_id >> 5, data, limits)
    node_id, cmd = split_id(arbitration_id)
    if node_id not in node_ids:
        raise FrameError(f"id 0x{arbitration_id:03X}: node {node_id} not configured (nodes {tuple(node_ids)})", "unknown_id")
    cls = MESSAGE_TYPES.get(cmd)
    if cls is None:
        raise FrameError(f"id 0x{arbitration_id:03X}: cmd 0x{cmd:02X} not in this bus' CANSimple set", "unknown_id")
    check_dlc(cls.__name__, data, cls.ACCEPT_DLC)
    return cls.from_payload(node_id, bytes(data), limits)
