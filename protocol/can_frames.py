"""The one entry point for CAN frames on this bus: ``encode`` and ``decode``.

Id map (11-bit, classic CAN, 1 Mbit/s). ``n`` = ODrive node id, default
0..3 = FL, FR, RL, RR (configurable; node 4 is reserved):

=============  =======================  ===  ===========  ==========
id             frame                    DLC  sender       module
=============  =======================  ===  ===========  ==========
n<<5 | 0x01    Heartbeat                8    ODrive       odrive
n<<5 | 0x02    Estop (ODrive)           0    agent        odrive
n<<5 | 0x03    Get_Error                8    ODrive       odrive
n<<5 | 0x07    Set_Axis_State           8    agent        odrive
n<<5 | 0x09    Get_Encoder_Estimates    8    ODrive       odrive
n<<5 | 0x0B    Set_Controller_Mode      8    agent        odrive
n<<5 | 0x0E    Set_Input_Torque         8    agent        odrive
n<<5 | 0x17    Get_Bus_Voltage_Current  8    ODrive       odrive
n<<5 | 0x18    Clear_Errors             1    agent        odrive
n<<5 | 0x1C    Get_Torques              8    ODrive       odrive
0x080          DRIFT_ESTOP              8    any          estop
0x090          IMU_GYRO                 8    IMU node     imu_node
0x091          IMU_ACCEL                8    IMU node     imu_node
0x092          IMU_STATUS               8    IMU node     imu_node
=============  =======================  ===  ===========  ==========

``protocol/drift.dbc`` describes the same frames for nodes 0..3
(:data:`DBC_PATH`), so cantools / SavvyCAN / ``candump | cantools decode``
read the bus. Decoding is stateless per frame; joining the IMU's three
frames into a checked sample is :class:`protocol.imu_node.ImuAssembler`.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Iterable

from . import estop as _estop
from . import imu_node as _imu
from . import odrive as _od
from .estop import DriftEstop
from .imu_node import ImuAccel, ImuGyro, ImuStatus
from .odrive import DEFAULT_LIMITS, DEFAULT_NODE_IDS, Limits, OdriveMessage
from .wire import FrameError, is_int

__all__ = [
    "Message",
    "FrameError",
    "encode",
    "decode",
    "DBC_PATH",
    "PROJECT_BLOCK",
    "PROJECT_IDS",
    "PROJECT_NAMES",
    "id_map",
]

DBC_PATH = Path(__file__).with_name("drift.dbc")
#: Node 4's id block, reserved for the project's own frames.
PROJECT_BLOCK = range(0x080, 0x0A0)
PROJECT_IDS = {_estop.ESTOP_ID: DriftEstop, _imu.GYRO_ID: ImuGyro, _imu.ACCEL_ID: ImuAccel, _imu.STATUS_ID: ImuStatus}
#: Message names as in drift.dbc.
PROJECT_NAMES = {_estop.ESTOP_ID: "DRIFT_ESTOP", _imu.GYRO_ID: "IMU_GYRO", _imu.ACCEL_ID: "IMU_ACCEL", _imu.STATUS_ID: "IMU_STATUS"}

Message = OdriveMessage | DriftEstop | ImuGyro | ImuAccel | ImuStatus


@lru_cache(maxsize=64)
def _nodes(node_ids: tuple[int, ...]) -> frozenset[int]:
    return frozenset(_od.validate_node_ids(node_ids))


_ODRIVE_TYPES = frozenset(_od.MESSAGE_TYPES.values())
_PROJECT_TYPES = frozenset((DriftEstop, ImuGyro, ImuAccel, ImuStatus))
_DEFAULT_NODES = frozenset(_od.validate_node_ids(DEFAULT_NODE_IDS))


def encode(msg: Message, limits: Limits = DEFAULT_LIMITS) -> tuple[int, bytes]:
    """(arbitration_id, data) of a message; FrameError if it must not go on the bus."""
    t = msg.__class__
    if t in _ODRIVE_TYPES:
        return msg.encode(limits)
    if t in _PROJECT_TYPES:
        return msg.encode()
    if isinstance(msg, OdriveMessage):
        if type(msg) not in _od.MESSAGE_TYPES.values():
            raise FrameError(f"{type(msg).__name__} is not a CANSimple message of this bus", "type")
        return msg.encode(limits)
    if isinstance(msg, (DriftEstop, ImuGyro, ImuAccel, ImuStatus)):
        return msg.encode()
    raise FrameError(f"cannot encode {type(msg).__name__}", "type")


def decode(
    arbitration_id: int,
    data: bytes,
    node_ids: Iterable[int] = DEFAULT_NODE_IDS,
    limits: Limits = DEFAULT_LIMITS,
) -> Message:
    """Message of one received data frame, or FrameError saying why not.

    ``node_ids``: the ODrive node ids on this bus (wheel order FL, FR, RL,
    RR by convention; any order is accepted here). A ValueError (not a
    FrameError) means the node-id configuration itself is wrong.
    """
    nodes = _DEFAULT_NODES if node_ids is DEFAULT_NODE_IDS else _nodes(tuple(node_ids))
    if arbitration_id.__class__ is not int:
        if not is_int(arbitration_id) or not 0 <= arbitration_id <= 0x7FF:
            raise FrameError(f"arbitration id {arbitration_id!r} is not an 11-bit id", "unknown_id")
        arbitration_id = int(arbitration_id)
    elif not 0 <= arbitration_id <= 0x7FF:
        raise FrameError(f"arbitration id {arbitration_id!r} is not an 11-bit id", "unknown_id")
    if len(data) > 8:
        raise FrameError(f"DLC {len(data)} > 8 on classic CAN", "bad_dlc")
    if arbitration_id in PROJECT_BLOCK:
        if arbitration_id == _estop.ESTOP_ID:
            return _estop.decode_estop(arbitration_id, data)
        if arbitration_id in _imu.IMU_IDS:
            return _imu.decode_imu(arbitration_id, data)
        raise FrameError(f"id 0x{arbitration_id:03X} is in the project block but unassigned", "unknown_id")
    return _od.decode_odrive(arbitration_id, data, nodes, limits)


def id_map(node_ids: Iterable[int] = DEFAULT_NODE_IDS) -> dict[int, str]:
    """arbitration id -> frame name (as in drift.dbc) for every frame on this bus."""
    nodes = _nodes(tuple(node_ids))
    out: dict[int, str] = {}
    for n in sorted(nodes):
        for cmd in _od.MESSAGE_TYPES:
            out[n << 5 | cmd] = f"Axis{n}_{_od.Cmd(cmd).name.title()}"
    out.update(PROJECT_NAMES)
    return dict(sorted(out.items()))
