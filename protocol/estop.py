"""The project's E-STOP frame (id 0x080, DLC 8).

Why 0x080: every 11-bit id is some CANSimple node's id, so "outside
ODrive's range" means outside the configured nodes' blocks. Node 4's block
(0x080-0x09F) is reserved for the project, and 0x080 is its lowest id: it
wins arbitration against everything on the bus except the motor
controllers' own traffic (0x000-0x07F). That costs at most the motor frames
already queued in one control period (a few hundred microseconds at
1 Mbit/s), and the frame that actually stops a motor is ODrive's own Estop
(cmd 0x02: 0x002, 0x022, 0x042, 0x062), which outranks all of its node's
other traffic; this frame tells every *other* bus participant (agent,
logger, HIL, a second computer) that an e-stop is in force and who raised it.

Payload: bytes 0-3 the magic ``b"ESTP"`` (0x45 0x53 0x54 0x50), byte 4
source (:class:`EstopSource`), byte 5 reason (:class:`EstopReason`), byte 6
a rolling counter (the sender increments it per frame, so a log shows
repeats), byte 7 CRC-8/SAE-J1850 over bytes 0-6. A misconfigured node
babbling at 0x080 passes both checks with probability 2^-40. Unknown
source/reason values are accepted: a frame that passes magic and CRC is an
e-stop whatever its informational fields say.

Semantics (implemented by the safety supervisor, the HIL and any other
receiver; not by this codec):

* Latching. The first valid frame latches e-stop in the receiver: torque
  setpoints go to zero, the agent sends ODrive Estop to every axis and stops
  sending anything else to them. Losing the bus or the sender does not
  release the latch.
* Asserted = repeated. While a source holds its e-stop it re-sends the frame
  every 100 ms, so a receiver that (re)boots late still latches.
* Reset. There is no reset frame: nothing on the bus can clear an e-stop.
  The latch clears only on an explicit operator arm command (Zenoh
  ``cmd/arm``) and only once no valid e-stop frame has been seen for 0.5 s
  (the source has released it). Re-arming the motors is then the normal
  sequence: Clear_Errors, Set_Controller_Mode, Set_Axis_State
  CLOSED_LOOP_CONTROL.
* A frame at 0x080 that fails magic or CRC is not an e-stop (FrameError
  "magic" / "checksum"); receivers count and report it.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from .wire import FrameError, check_dlc, crc8, is_int

__all__ = ["ESTOP_ID", "ESTOP_MAGIC", "EstopSource", "EstopReason", "DriftEstop", "decode_estop"]

ESTOP_ID = 0x080
ESTOP_MAGIC = b"ESTP"


class EstopSource(IntEnum):
    UNKNOWN = 0
    GROUND_STATION = 1  # operator e-stop relayed by the agent
    VEHICLE_AGENT = 2  # the onboard safety supervisor
    HIL = 3  # the virtual plant (scenario fault)
    RC_LINK = 4  # a hardware radio kill switch
    BUTTON = 5  # an on-car button node


class EstopReason(IntEnum):
    UNSPECIFIED = 0
    OPERATOR = 1
    LINK_LOSS = 2  # ground link / heartbeat lost
    LIMIT = 3  # a supervised limit exceeded (speed, yaw rate, torque)
    FAULT = 4  # controller / sensor fault
    TEST = 5


@dataclass(frozen=True)
class DriftEstop:
    source: int = EstopSource.UNKNOWN
    reason: int = EstopReason.UNSPECIFIED
    counter: int = 0

    ARB_ID = ESTOP_ID
    DLC = 8

    def encode(self) -> tuple[int, bytes]:
        for name in ("source", "reason", "counter"):
            v = getattr(self, name)
            if not is_int(v) or not 0 <= v <= 255:
                raise FrameError(f"estop.{name}={v!r} not a u8", "range")
        body = ESTOP_MAGIC + bytes([int(self.source), int(self.reason), int(self.counter)])
        return ESTOP_ID, body + bytes([crc8(body)])

    @classmethod
    def from_payload(cls, data: bytes) -> "DriftEstop":
        check_dlc("DriftEstop", data, (8,))
        if data[:4] != ESTOP_MAGIC:
            raise FrameError(f"e-stop magic {data[:4].hex()} != {ESTOP_MAGIC.hex()}", "magic")
        want = crc8(data[:7])
        if data[7] != want:
            raise FrameError(f"e-stop CRC 0x{data[7]:02X}, computed 0x{want:02X}", "checksum")
        return cls(data[4], data[5], data[6])


def decode_estop(arbitration_id: int, data: bytes) -> DriftEstop:
    if arbitration_id != ESTOP_ID:
        raise FrameError(f"id 0x{arbitration_id:03X} is not the e-stop frame", "unknown_id")
    return DriftEstop.from_payload(bytes(data))
