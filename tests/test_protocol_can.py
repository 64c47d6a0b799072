"""CAN wire protocol: codecs round-trip, reject bad frames by kind, agree with drift.dbc."""
from __future__ import annotations

import dataclasses
import math
import pickle
import struct

import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import bitcount, can_frames, estop, imu_node, odrive as od
from protocol.can_frames import DBC_PATH, FrameError, decode, encode, id_map
from protocol.wire import KINDS, crc8

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DB = cantools.database.load_file(str(DBC_PATH))

nodes = st.sampled_from(od.DEFAULT_NODE_IDS)
u8 = st.integers(0, 0xFF)
u32 = st.integers(0, 0xFFFFFFFF)


def f32(lim: float) -> st.SearchStrategy[float]:
    return st.floats(-lim, lim, width=32, allow_nan=False, allow_infinity=False)


# Every message type, as a strategy over its value space (within DEFAULT_LIMITS).
ODRIVE_STRATEGIES = {
    od.Heartbeat: st.builds(od.Heartbeat, nodes, u32, u8, u8, st.booleans()),
    od.Estop: st.builds(od.Estop, nodes),
    od.GetError: st.builds(od.GetError, nodes, u32, u32),
    od.SetAxisState: st.builds(od.SetAxisState, nodes, st.sampled_from(od.AxisState)),
    od.GetEncoderEstimates: st.builds(od.GetEncoderEstimates, nodes, f32(1e6), f32(200.0)),
    od.SetControllerMode: st.builds(od.SetControllerMode, nodes, st.sampled_from(od.ControlMode), st.sampled_from(od.InputMode)),
    od.SetInputTorque: st.builds(od.SetInputTorque, nodes, f32(1.0)),
    od.GetBusVoltageCurrent: st.builds(
        od.GetBusVoltageCurrent, nodes, st.floats(0, 64, width=32), f32(128.0)
    ),
    od.ClearErrors: st.builds(od.ClearErrors, nodes, u8),
    od.GetTorques: st.builds(od.GetTorques, nodes, f32(1.0), f32(2.0)),
}
assert set(ODRIVE_STRATEGIES) == set(od.MESSAGE_TYPES.values())

raw20 = st.integers(-(1 << 19), (1 << 19) - 1)
gyros = st.builds(lambda c, x, y, z: imu_node.ImuGyro(c, x * imu_node.GYRO_LSB, y * imu_node.GYRO_LSB, z * imu_node.GYRO_LSB), st.integers(0, 15), raw20, raw20, raw20)
accels = st.builds(lambda c, x, y, z: imu_node.ImuAccel(c, x * imu_node.ACCEL_LSB, y * imu_node.ACCEL_LSB, z * imu_node.ACCEL_LSB), st.integers(0, 15), raw20, raw20, raw20)
statuses = st.builds(imu_node.ImuStatus, u8, st.integers(0, 0x1F), st.integers(0, 0xFFFF), st.integers(-128, 127), u8, st.integers(0, 0xFFFF))
estops = st.builds(estop.DriftEstop, u8, u8, u8)
STRATEGIES = {cls.__name__: strat for cls, strat in ODRIVE_STRATEGIES.items()}
STRATEGIES.update(ImuGyro=gyros, ImuAccel=accels, ImuStatus=statuses, DriftEstop=estops)
ALL_MESSAGES = st.one_of(*STRATEGIES.values())
PER_TYPE = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- signal view of a message, in drift.dbc's names --------------------------

_FLAG_SIGNALS = ["Flag_Gyro_Saturated", "Flag_Accel_Saturated", "Flag_Self_Test_Failed", "Flag_Not_Calibrated", "Flag_Overrun"]


def signals(msg) -> dict:
    if isinstance(msg, od.Heartbeat):
        return {"Axis_Error": msg.axis_error, "Axis_State": msg.axis_state, "Procedure_Result": msg.procedure_result, "Trajectory_Done_Flag": int(msg.trajectory_done)}
    if isinstance(msg, od.Estop):
        return {}
    if isinstance(msg, od.GetError):
        return {"Active_Errors": msg.active_errors, "Disarm_Reason": msg.disarm_reason}
    if isinstance(msg, od.SetAxisState):
        return {"Axis_Requested_State": int(msg.requested_state)}
    if isinstance(msg, od.GetEncoderEstimates):
        return {"Pos_Estimate": msg.pos_rev, "Vel_Estimate": msg.vel_rev_s}
    if isinstance(msg, od.SetControllerMode):
        return {"Control_Mode": int(msg.control_mode), "Input_Mode": int(msg.input_mode)}
    if isinstance(msg, od.SetInputTorque):
        return {"Input_Torque": msg.torque_nm}
    if isinstance(msg, od.GetBusVoltageCurrent):
        return {"Bus_Voltage": msg.voltage_v, "Bus_Current": msg.current_a}
    if isinstance(msg, od.ClearErrors):
        return {"Identify": msg.identify}
    if isinstance(msg, od.GetTorques):
        return {"Torque_Target": msg.target_nm, "Torque_Estimate": msg.estimate_nm}
    if isinstance(msg, imu_node.ImuGyro):
        return {"Gyro_X": msg.x, "Gyro_Y": msg.y, "Gyro_Z": msg.z, "Gyro_Counter": msg.counter}
    if isinstance(msg, imu_node.ImuAccel):
        return {"Accel_X": msg.x, "Accel_Y": msg.y, "Accel_Z": msg.z, "Accel_Counter": msg.counter}
    if isinstance(msg, imu_node.ImuStatus):
        d = {"Counter": msg.counter, "T_Us": msg.t_us, "Temperature": msg.temperature_c, "CRC": msg.crc, "Reserved": msg.reserved}
        d.update({name: (msg.flags >> i) & 1 for i, name in enumerate(_FLAG_SIGNALS)})
        return d
    if isinstance(msg, estop.DriftEstop):
        b = msg.encode()[1]
        return {"Magic": int.from_bytes(estop.ESTOP_MAGIC, "little"), "Source": msg.source, "Reason": msg.reason, "Counter": msg.counter, "CRC": b[7]}
    raise AssertionError(msg)


def assert_kind(kind: str, fn, *args, **kw) -> FrameError:
    with pytest.raises(FrameError) as ei:
        fn(*args, **kw)
    assert ei.value.kind == kind, ei.value
    return ei.value


# --- round trips ---------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@PER_TYPE
@given(data=st.data())
def test_every_codec_round_trips(name, data):
    msg = data.draw(STRATEGIES[name])
    arb, data = encode(msg)
    assert 0 <= arb <= 0x7FF and len(data) == type(msg).DLC
    back = decode(arb, data)
    assert back == msg
    assert type(back) is type(msg)
    assert decode(arb, bytearray(data)) == msg  # python-can hands out bytearrays
    assert encode(back) == (arb, data)


def test_known_wire_bytes():
    """Hand-checked against ODrive's docs: id = node << 5 | cmd, little-endian."""
    assert encode(od.SetInputTorque(1, 0.5)) == (0x2E, bytes.fromhex("0000003f00000000"))
    assert encode(od.SetAxisState(2, od.AxisState.CLOSED_LOOP_CONTROL)) == (0x47, bytes.fromhex("0800000000000000"))
    assert encode(od.SetControllerMode(3, od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH)) == (0x6B, bytes.fromhex("0100000001000000"))
    assert encode(od.Estop(0)) == (0x02, b"")
    assert encode(od.ClearErrors(0)) == (0x18, b"\x00")
    hb = od.Heartbeat(3, od.ODriveError.ESTOP_REQUESTED, od.AxisState.IDLE, od.ProcedureResult.SUCCESS, True)
    assert encode(hb) == (0x61, bytes.fromhex("0000000201000100"))
    # ODrive's own example reader: error, state, result, traj_done = unpack('<IBBB', data[:7])
    assert struct.unpack("<IBBB", encode(hb)[1][:7]) == (0x02000000, 1, 0, 1)
    assert encode(estop.DriftEstop(estop.EstopSource.GROUND_STATION, estop.EstopReason.OPERATOR, 7))[1][:7] == b"ESTP\x01\x01\x07"


def test_odrive_short_forms_accepted():
    """ODrive's examples send Set_Axis_State as 4 bytes; 0.5.x sent Clear_Errors empty."""
    assert decode(0x07, struct.pack("<I", 8)) == od.SetAxisState(0, od.AxisState.CLOSED_LOOP_CONTROL)
    assert decode(0x0E, struct.pack("<f", -0.25)) == od.SetInputTorque(0, -0.25)
    assert decode(0x18, b"") == od.ClearErrors(0, 0)


def test_heartbeat_reads_only_the_trajectory_bit_and_keeps_unknown_states():
    base = bytes.fromhex("00000000") + bytes([8, 0])
    assert decode(0x01, base + b"\xfe\xff").trajectory_done is False
    assert decode(0x01, base + b"\x03\x00").trajectory_done is True
    hb = decode(0x01, bytes.fromhex("00000000") + bytes([200, 0, 0, 0]))
    assert hb.axis_state == 200 and hb.state is None
    assert decode(0x01, bytes.fromhex("00000000") + bytes([8, 0, 0, 0])).state is od.AxisState.CLOSED_LOOP_CONTROL


def test_configurable_node_ids():
    ids = (10, 11, 12, 13)
    arb, data = encode(od.GetTorques(12, 0.25, 0.5))
    assert arb == 12 << 5 | 0x1C
    assert decode(arb, data, node_ids=ids) == od.GetTorques(12, 0.25, 0.5)
    assert_kind("unknown_id", decode, *encode(od.GetTorques(0, 0.0, 0.0)), node_ids=ids)
    m = id_map(ids)
    assert len(m) == 44 and m[10 << 5 | 0x01] == "Axis10_Heartbeat" and (0 << 5 | 0x01) not in m
    for bad in ((0, 1, 2, 4), (0, 0, 1, 2), (0, 1, 2, 64), (0, 1, 2, True)):
        with pytest.raises(ValueError):
            decode(0x01, bytes(8), node_ids=bad)
    assert_kind("unknown_id", encode, od.Heartbeat(4))
    assert_kind("unknown_id", encode, od.Heartbeat(64))


# --- rejection by kind -------------------------------------------------------------


@pytest.mark.parametrize("cls", list(od.MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_wrong_dlc(cls):
    arb = od.arbitration_id(1, cls.CMD)
    bad = [n for n in range(0, 9) if n not in cls.ACCEPT_DLC]
    assert len(bad) >= 6
    for n in bad:
        e = assert_kind("bad_dlc", decode, arb, bytes(n))
        assert cls.__name__ in e.reason
    assert_kind("bad_dlc", decode, arb, bytes(9))


@pytest.mark.parametrize("arb", [imu_node.GYRO_ID, imu_node.ACCEL_ID, imu_node.STATUS_ID, estop.ESTOP_ID])
def test_wrong_dlc_project_frames(arb):
    for n in range(8):
        assert_kind("bad_dlc", decode, arb, bytes(n))


@pytest.mark.parametrize(
    "arb",
    [
        4 << 5 | 0x01,  # reserved node 4 / unassigned project id 0x081
        0x081,
        0x09F,
        5 << 5 | 0x01,  # unconfigured node 5
        63 << 5 | 0x09,
        0 << 5 | 0x00,  # Get_Version: not part of this bus
        1 << 5 | 0x0D,  # Set_Input_Vel
        2 << 5 | 0x14,  # Get_Iq
        0x800,
        -1,
    ],
)
def test_unknown_id(arb):
    assert_kind("unknown_id", decode, arb, bytes(8))


NAN_BITS = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf)] + [b"\x01\x00\xc0\x7f"]  # incl. a signalling NaN


FLOAT_SLOTS = [
    (od.GetEncoderEstimates, 0),
    (od.GetEncoderEstimates, 4),
    (od.SetInputTorque, 0),  # bytes 4-7 are padding
    (od.GetBusVoltageCurrent, 0),
    (od.GetBusVoltageCurrent, 4),
    (od.GetTorques, 0),
    (od.GetTorques, 4),
]


@pytest.mark.parametrize("cls,slot", FLOAT_SLOTS, ids=lambda x: getattr(x, "__name__", str(x)))
def test_nan_and_inf_rejected(cls, slot):
    arb = od.arbitration_id(2, cls.CMD)
    good = bytearray(encode(cls(2))[1])
    good[0:4] = struct.pack("<f", 12.0) if cls is od.GetBusVoltageCurrent else good[0:4]
    for nan in NAN_BITS:
        data = bytearray(good)
        data[slot : slot + 4] = nan
        assert_kind("nan", decode, arb, bytes(data))
    # and the sender refuses them too
    fields = [f.name for f in dataclasses.fields(cls) if f.name != "node_id"]
    for v in (math.nan, math.inf, -math.inf):
        kw = {fields[slot // 4]: v}
        assert_kind("nan", encode, cls(2, **kw))


def test_torque_range():
    arb = od.arbitration_id(0, od.Cmd.SET_INPUT_TORQUE)
    for t in (1.21, -1.21, 5.0, 3.0e38):
        assert_kind("range", decode, arb, struct.pack("<f", t) + bytes(4))
        assert_kind("range", encode, od.SetInputTorque(0, t))
    assert_kind("range", encode, od.SetInputTorque(0, 1e39))  # does not even fit float32
    # a command exactly at the limit survives the float32 trip in both directions
    for t in (1.2, -1.2):
        assert decode(*encode(od.SetInputTorque(0, t))).torque_nm == pytest.approx(t, abs=1e-7)
    big = od.Limits.for_wheel_torque(tau_max_wheel=1.2, gear_ratio=0.5)
    assert big.torque_abs_max == pytest.approx(2.4)
    assert decode(arb, struct.pack("<f", 2.0) + bytes(4), limits=big).torque_nm == 2.0
    assert_kind("range", decode, 0x1C, struct.pack("<ff", 0.0, 2.5))  # estimate bound 2.4
    assert decode(0x1C, struct.pack("<ff", 1.2, 2.3)) == od.GetTorques(0, np.float32(1.2), np.float32(2.3))
    assert_kind("range", decode, *encode(od.GetTorques(0, 1.3, 0.0), limits=big))
    assert_kind("range", decode, *encode(od.GetEncoderEstimates(0, 0.0, 250.0), limits=od.Limits(vel_abs_max=300)))
    assert_kind("range", encode, od.GetBusVoltageCurrent(0, -1.0, 0.0))


def test_enum_range():
    assert_kind("range", decode, 0x07, struct.pack("<I", 99) + bytes(4))
    assert_kind("range", decode, 0x0B, struct.pack("<II", 1, 42))
    assert_kind("range", decode, 0x0B, struct.pack("<II", 7, 1))
    assert_kind("range", encode, od.SetAxisState(0, 99))
    assert_kind("range", encode, od.Heartbeat(0, axis_error=1 << 32))
    assert_kind("range", encode, od.ClearErrors(0, 256))


def test_numpy_scalars_encode_like_python_numbers():
    assert encode(od.Heartbeat(np.int64(1), np.uint32(5), np.int8(8))) == encode(od.Heartbeat(1, 5, 8))
    assert encode(od.SetInputTorque(0, np.float32(0.25))) == encode(od.SetInputTorque(0, 0.25))
    assert encode(imu_node.ImuStatus(np.uint8(3), crc=np.int64(9))) == encode(imu_node.ImuStatus(3, crc=9))
    assert_kind("range", encode, od.ClearErrors(0, True))


def test_encode_rejects_non_messages():
    assert_kind("type", encode, "SetInputTorque")
    assert_kind("type", encode, od.OdriveMessage(0))


def test_frame_error_shape():
    e = FrameError("x", "checksum")
    assert (e.reason, e.kind) == ("x", "checksum") and isinstance(e, ValueError)
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.reason, e2.kind) == ("x", "checksum")
    with pytest.raises(ValueError):
        FrameError("x", "whatever")
    assert {"unknown_id", "bad_dlc", "nan", "range", "checksum", "counter", "magic"} <= KINDS


# --- IMU ---------------------------------------------------------------------------


def _sample(counter=5, gyro=(0.1, -2.5, 9.99), accel=(3.0, -39.2, 9.81), flags=0, t_us=1234, temp=31):
    return imu_node.ImuSample(counter, gyro, accel, flags, t_us, temp)


def _frames(sample):
    return [m.encode() for m in imu_node.sample_frames(sample)]


def test_crc8_catalogue_value():
    assert crc8(b"123456789") == 0x4B  # CRC-8/SAE-J1850 check value
    assert crc8(b"") == 0x00


def test_imu_resolution_and_range_beat_the_paper():
    assert imu_node.GYRO_LSB <= math.radians(0.004)
    assert imu_node.ACCEL_LSB <= 0.09e-3 * 9.80665
    assert imu_node.GYRO_MAX >= 10.0 and imu_node.ACCEL_MAX >= 4 * 9.80665
    s = imu_node.decode_sample(_frames(_sample()))
    assert s.gyro == pytest.approx((0.1, -2.5, 9.99), abs=imu_node.GYRO_LSB / 2)
    assert s.accel == pytest.approx((3.0, -39.2, 9.81), abs=imu_node.ACCEL_LSB / 2)
    assert (s.counter, s.t_us, s.temperature_c) == (5, 1234, 31)
    assert_kind("range", encode, imu_node.ImuGyro(0, 10.5, 0, 0))
    assert_kind("range", encode, imu_node.ImuAccel(0, 0, 0, -52.5))
    assert_kind("nan", encode, imu_node.ImuGyro(0, 0, math.nan, 0))
    (xyz, sat) = imu_node.clamp_axes((11.0, -0.5, -20.0), imu_node.GYRO_LSB)
    assert sat and xyz[1] == -0.5 and encode(imu_node.ImuGyro(0, *xyz))  # clamped reading is sendable
    assert imu_node.clamp_axes((1.0, 2.0, 3.0), imu_node.ACCEL_LSB) == ((1.0, 2.0, 3.0), False)


@SETTINGS
@given(st.integers(0, 255), f32(10.0), f32(10.0), f32(10.0), f32(52.0), f32(52.0), f32(52.0), st.integers(0, 31))
def test_imu_sample_round_trip_and_quantisation(c, gx, gy, gz, ax, ay, az, flags):
    s = imu_node.ImuSample(c, (gx, gy, gz), (ax, ay, az), flags, 65535, -40)
    got = imu_node.decode_sample(reversed(_frames(s)))
    assert np.max(np.abs(np.subtract(got.gyro, s.gyro))) <= imu_node.GYRO_LSB / 2 * (1 + 1e-9)
    assert np.max(np.abs(np.subtract(got.accel, s.accel))) <= imu_node.ACCEL_LSB / 2 * (1 + 1e-9)
    assert (got.counter, got.flags, got.t_us, got.temperature_c) == (c, flags, 65535, -40)
    assert imu_node.decode_sample(_frames(got)) == got  # decoded values are exactly on the grid


@SETTINGS
@given(st.integers(0, 2), st.integers(0, 63), st.integers(0, 255))
def test_imu_any_single_bit_flip_is_caught(frame, bit, counter):
    """Every single-bit error in a sample's 24 payload bytes gives checksum or counter."""
    frames = _frames(_sample(counter=counter))
    arb, data = frames[frame]
    bad = bytearray(data)
    bad[bit // 8] ^= 1 << (bit % 8)
    frames[frame] = (arb, bytes(bad))
    in_nibble = (frame < 2 and bit >= 60) or (frame == 2 and bit < 4)
    assert_kind("counter" if in_nibble else "checksum", imu_node.decode_sample, frames)


def test_imu_checksum_and_counter_errors():
    g, a, s = imu_node.sample_frames(_sample(counter=0x37))
    assert_kind("checksum", imu_node.check_sample, g, a, imu_node.ImuStatus(s.counter, s.flags, s.t_us, s.temperature_c, s.crc ^ 0x01))
    g2, a2, s2 = imu_node.sample_frames(_sample(counter=0x38, gyro=(0.2, 0, 0)))
    assert_kind("counter", imu_node.check_sample, g2, a, s)  # gyro from the next sample
    # a stale gyro frame from 16 samples back has the same nibble: only the CRC catches it
    g_old, _, _ = imu_node.sample_frames(_sample(counter=0x27, gyro=(0.3, 0, 0)))
    assert_kind("checksum", imu_node.check_sample, g_old, a, s)
    assert_kind("counter", imu_node.decode_sample, _frames(_sample())[:2])


def test_imu_assembler_counts_jumps_and_errors():
    asm = imu_node.ImuAssembler()
    out = []
    for c in [250, 251, 252, 254, 255, 0, 1, 5]:  # 253 lost, wrap 255 -> 0, 2..4 lost
        for m in imu_node.sample_frames(_sample(counter=c)):
            r = asm.push(decode(*encode(m)))
        out.append((r.counter, r.missed))
    assert out == [(250, 0), (251, 0), (252, 0), (254, 1), (255, 0), (0, 0), (1, 0), (5, 3)]
    # a corrupted sample raises, is counted, and does not move the counter reference
    g, a, s = imu_node.sample_frames(_sample(counter=6))
    asm.push(g)
    asm.push(imu_node.ImuAccel(a.counter, a.x + imu_node.ACCEL_LSB, a.y, a.z))
    assert_kind("checksum", asm.push, s)
    # a status without its data frames opens a sample that never completes: dropped, and the next
    # good sample shows the jump
    assert asm.push(imu_node.sample_frames(_sample(counter=7))[2]) is None
    for m in imu_node.sample_frames(_sample(counter=8)):
        r = asm.push(m)
    assert (r.counter, r.missed, asm.good, asm.bad, asm.dropped) == (8, 2, 9, 1, 1)
    # a lost status: sample 9 stays open until 10 closes; the jump shows
    for m in imu_node.sample_frames(_sample(counter=9))[:2]:
        assert asm.push(m) is None
    for m in imu_node.sample_frames(_sample(counter=10)):
        r = asm.push(m)
    assert (r.counter, r.missed, asm.dropped) == (10, 1, 2)


def _payloads(c: int, **kw) -> list[tuple[int, bytes]]:
    return [m.encode() for m in imu_node.sample_frames(_sample(counter=c, **kw))]


def test_imu_assembler_joins_a_samples_frames_in_any_order():
    """The VM tier's vcan0 delivered a status frame before the gyro and accel frames the kernel had
    stamped 2.6 ms earlier (two CPUs' receive backlogs). The nibbles and CRC bind a sample, not the
    arrival order: every order of one sample, and two samples interleaved, give good samples, none lost."""
    import itertools
    c = 40
    for perm in itertools.permutations(range(3)):
        for push in ("push", "push_frame"):
            asm = imu_node.ImuAssembler()
            got = []
            for k in range(3):  # three samples, each in this order
                frames = _payloads(c + k, gyro=(0.01 * k, 0.0, 0.5))
                for i in perm:
                    aid, data = frames[i]
                    r = asm.push(imu_node.decode_imu(aid, data)) if push == "push" else asm.push_frame(aid, data)
                    if r is not None:
                        got.append(r)
            assert [(s.counter, s.missed) for s in got] == [(c, 0), (c + 1, 0), (c + 2, 0)], (perm, push)
            assert [s.gyro[0] for s in got] == pytest.approx([0.0, 0.01, 0.02], abs=imu_node.GYRO_LSB)
            assert (asm.good, asm.bad, asm.dropped) == (3, 0, 0)
    # the next sample's gyro and accel before this sample's status (the capture's pattern, one later)
    a0, a1 = _payloads(60), _payloads(61)
    asm = imu_node.ImuAssembler()
    out = [asm.push_frame(*f) for f in (a0[0], a0[1], a1[0], a1[1], a0[2], a1[2])]
    assert [(s.counter, s.missed) for s in out if s is not None] == [(60, 0), (61, 0)]
    assert asm.dropped == 0


def test_imu_assembler_still_catches_a_wrong_frame_when_order_is_free():
    """Freedom of order must not let a stale or foreign frame into a sample: a gyro from 16 samples
    back has the right nibble and fails the CRC; a frame with a flipped nibble leaves its sample open,
    dropped when the next one closes, and the jump shows on it."""
    asm = imu_node.ImuAssembler()
    for f in _payloads(0x26):
        asm.push_frame(*f)
    stale = _payloads(0x17, gyro=(0.3, 0.0, 0.0))[0]
    g, a, s = _payloads(0x27)
    asm.push_frame(*s)
    asm.push_frame(*stale)
    assert_kind("checksum", asm.push_frame, *a)
    g, a, s = _payloads(0x28)
    bad_nibble = (g[0], g[1][:7] + bytes([g[1][7] ^ 0x10]))
    assert asm.push_frame(*bad_nibble) is None and asm.push_frame(*a) is None and asm.push_frame(*s) is None
    r = [asm.push_frame(*f) for f in _payloads(0x29)][-1]
    assert (r.counter, r.missed) == (0x29, 2)  # 0x27 (bad CRC) and 0x28 (incomplete) lost
    assert (asm.good, asm.bad) == (2, 1) and asm.dropped >= 1


# --- e-stop ------------------------------------------------------------------------


def test_estop_frame():
    m = estop.DriftEstop(estop.EstopSource.RC_LINK, estop.EstopReason.LINK_LOSS, 200)
    arb, data = encode(m)
    assert arb == 0x080
    assert decode(arb, data) == m
    assert_kind("magic", decode, arb, b"ESTQ" + data[4:])
    assert_kind("checksum", decode, arb, data[:7] + bytes([data[7] ^ 0x80]))
    assert_kind("checksum", decode, arb, data[:4] + bytes([data[4] ^ 1]) + data[5:])
    # unknown source / reason values still are an e-stop
    assert decode(*encode(estop.DriftEstop(250, 251, 0))).source == 250


@SETTINGS
@given(st.binary(min_size=8, max_size=8))
def test_random_garbage_is_not_an_estop(data):
    if data[:4] == estop.ESTOP_MAGIC and crc8(data[:7]) == data[7]:
        return  # the 2^-40 case: a genuinely valid frame
    with pytest.raises(FrameError) as ei:
        decode(estop.ESTOP_ID, data)
    assert ei.value.kind in ("magic", "checksum")


def test_id_plan():
    ids = id_map()
    assert len(ids) == 44
    odrive_ids = [i for i in ids if i < 0x080]
    assert len(odrive_ids) == 40 and max(odrive_ids) <= 0x07F
    assert all(i in can_frames.PROJECT_BLOCK for i in ids if i >= 0x080)
    assert min(i for i in ids if i >= 0x080) == estop.ESTOP_ID  # e-stop outranks the IMU
    assert imu_node.GYRO_ID < imu_node.ACCEL_ID < imu_node.STATUS_ID  # arbitration keeps sample order


# --- drive-train helpers --------------------------------------------------------------


@SETTINGS
@given(st.floats(-5, 5), st.floats(0.1, 20), st.sampled_from([1.0, -1.0]))
def test_drive_train_helpers_invert(x, g, d):
    m = od.wheel_to_motor_torque(x, g, d)
    assert m == pytest.approx(x / g * d)
    assert od.motor_to_wheel_torque(m, g, d) == pytest.approx(x, abs=1e-12)
    v = od.wheel_to_motor_velocity(x, g, d)
    assert v == pytest.approx(x * g * d / (2 * math.pi))
    assert od.motor_to_wheel_velocity(v, g, d) == pytest.approx(x, abs=1e-12)
    # power is conserved through the mapping (ideal gearbox)
    assert m * v * 2 * math.pi == pytest.approx(x * x, abs=1e-9)


def test_drive_train_helpers_arrays_and_errors():
    dirs = np.array([1.0, -1.0, 1.0, -1.0])
    tau = np.array([0.4, 0.4, -0.2, -0.2])
    np.testing.assert_allclose(od.wheel_to_motor_torque(tau, 2.0, dirs), [0.2, -0.2, -0.1, 0.1])
    np.testing.assert_allclose(od.motor_to_wheel_velocity(np.ones(4), 2.0, dirs), np.pi * dirs)
    assert od.motor_to_wheel_angle(1.0, 1.0, -1) == pytest.approx(-2 * math.pi)
    for g, d in ((0.0, 1), (-1.0, 1), (math.nan, 1), (1.0, 0.5), (1.0, 0), (1.0, np.array([1, 2]))):
        with pytest.raises(ValueError):
            od.wheel_to_motor_torque(1.0, g, d)


# --- the DBC agrees with the codecs -------------------------------------------------------


def test_dbc_lists_exactly_this_bus():
    assert {m.frame_id: m.name for m in DB.messages} == id_map()
    for m in DB.messages:
        assert not m.is_extended_frame
        msg = _default_message(m.frame_id)
        arb, data = encode(msg)
        assert (arb, m.length) == (m.frame_id, len(data)), m.name
    floats = {(m.name.split("_", 1)[1], s.name) for m in DB.messages for s in m.signals if s.is_float}
    assert ("Set_Input_Torque", "Input_Torque") in floats and ("Get_Torques", "Torque_Estimate") in floats
    assert len(floats) == 7


def _default_message(arb: int):
    if arb in can_frames.PROJECT_IDS:
        cls = can_frames.PROJECT_IDS[arb]
        return cls() if cls is estop.DriftEstop else cls(0, 0, 0, 0) if cls is not imu_node.ImuStatus else cls(0)
    node, cmd = od.split_id(arb)
    return od.MESSAGE_TYPES[cmd](node)


def _same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        assert a[k] == b[k], (k, a[k], b[k])  # exact: same float32 / same raw * scale


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@PER_TYPE
@given(data=st.data())
def test_ours_to_cantools(name, data):
    msg = data.draw(STRATEGIES[name])
    arb, payload = encode(msg)
    _same(DB.decode_message(arb, payload, decode_choices=False), signals(msg))


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@PER_TYPE
@given(data=st.data())
def test_cantools_to_ours(name, data):
    msg = data.draw(STRATEGIES[name])
    arb, _ = encode(msg)
    dbmsg = DB.get_message_by_frame_id(arb)
    data = dbmsg.encode(signals(msg), scaling=True, strict=True)
    assert len(data) == dbmsg.length
    back = decode(arb, data)
    assert back == msg
    _same(signals(back), signals(msg))


def test_cantools_decodes_a_whole_imu_sample_and_names_enums():
    for arb, data in _frames(_sample(counter=0x4C, flags=imu_node.ImuFlags.OVERRUN | imu_node.ImuFlags.GYRO_SATURATED)):
        d = DB.decode_message(arb, data)
        if arb == imu_node.STATUS_ID:
            assert (d["Counter"], d["Flag_Overrun"], d["Flag_Gyro_Saturated"], d["Flag_Accel_Saturated"]) == (0x4C, 1, 1, 0)
        else:
            assert d[("Gyro" if arb == imu_node.GYRO_ID else "Accel") + "_Counter"] == 0xC
    d = DB.decode_message(*encode(od.Heartbeat(2, 0, od.AxisState.CLOSED_LOOP_CONTROL)))
    assert str(d["Axis_State"]) == "CLOSED_LOOP_CONTROL"


# --- bit counting ------------------------------------------------------------------------


def test_worst_case_bits_known_values():
    assert bitcount.frame_bits_worst_case(8) == 135
    assert bitcount.frame_bits_worst_case(8, extended=True) == 160
    assert bitcount.frame_bits_worst_case(0) == 55
    assert [bitcount.frame_bits_worst_case(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert [bitcount.frame_bits_worst_case(n, True) for n in (0, 1, 4, 8)] == [80, 90, 120, 160]
    for bad in (-1, 9, 1.0, True):
        with pytest.raises(ValueError):
            bitcount.frame_bits_worst_case(bad)


def test_crc15_and_stuffing_rules():
    bits = [int(b) for ch in b"123456789" for b in format(ch, "08b")]
    assert bitcount.crc15(bits) == 0x059E  # CRC-15/CAN catalogue check value
    assert bitcount.stuff_bit_count([0] * 4) == 0
    assert bitcount.stuff_bit_count([0] * 5) == 1  # run completed by the last bit still stuffed
    assert bitcount.stuff_bit_count([0] * 10) == 2
    assert bitcount.stuff_bit_count([0] * 5 + [1] * 4) == 2  # the stuff bit (1) starts the next run
    assert bitcount.stuff_bit_count([0, 1] * 20) == 0


def test_exact_bits_hand_computed():
    # id 0, no data: 19 zero bits, CRC-15 of zeros = 0 -> 34 dominant bits -> 6 stuff bits
    assert bitcount.frame_bitstream(0x000, b"") == [0] * 34
    assert bitcount.frame_bits_exact(0x000, b"") == 34 + 6 + 13
    # DLC and id land where ISO 11898 puts them
    bits = bitcount.frame_bitstream(0x2E, bytes.fromhex("0000003f00000000"))
    assert bits[1:12] == [0, 0, 0, 0, 0, 1, 0, 1, 1, 1, 0] and bits[15:19] == [1, 0, 0, 0]
    assert len(bits) == 34 + 64
    assert len(bitcount.frame_bitstream(0x1ABCDE, bytes(3), extended=True)) == 54 + 24


@SETTINGS
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_exact_never_exceeds_worst_case(arb, data):
    exact = bitcount.frame_bits_exact(arb, data)
    assert 47 + 8 * len(data) <= exact <= bitcount.frame_bits_worst_case(len(data))


@SETTINGS
@given(st.integers(0, (1 << 29) - 1), st.binary(max_size=8))
def test_exact_never_exceeds_worst_case_extended(arb, data):
    assert bitcount.frame_bits_exact(arb, data, extended=True) <= bitcount.frame_bits_worst_case(len(data), True)


def test_bus_load():
    # four torque commands per 1 ms: 4 * 135 bits at 1 Mbit/s
    assert bitcount.bus_load([8] * 4, 1e-3) == pytest.approx(0.54)
    with pytest.raises(ValueError):
        bitcount.bus_load([8], 0.0)


def test_frames_cross_a_python_can_virtual_bus():
    """The (id, data) pairs are what python-can sends; a second receiver decodes them."""
    import can

    chan = "test_protocol_can_virtual"
    msgs = [
        od.SetInputTorque(0, 0.4),
        od.Heartbeat(1, 0, od.AxisState.CLOSED_LOOP_CONTROL),
        *imu_node.sample_frames(_sample(counter=3)),
        estop.DriftEstop(estop.EstopSource.VEHICLE_AGENT, estop.EstopReason.LIMIT, 1),
    ]
    with can.Bus(interface="virtual", channel=chan, receive_own_messages=False) as tx, can.Bus(
        interface="virtual", channel=chan, receive_own_messages=False
    ) as rx:
        for m in msgs:
            arb, data = encode(m)
            tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        got = []
        for _ in range(len(msgs)):
            f = rx.recv(timeout=1.0)
            assert f is not None and not f.is_error_frame and not f.is_remote_frame
            got.append(decode(f.arbitration_id, f.data))
    assert [encode(g) for g in got] == [encode(m) for m in msgs]  # floats come back float32 / on the LSB grid
    assert got[0] == od.SetInputTorque(0, np.float32(0.4)) and got[1] == msgs[1] and got[-1] == msgs[-1]
    asm = imu_node.ImuAssembler()
    assert [asm.push(m) for m in got[2:5]][-1].counter == 3


# --- the hot-path builders and readers agree with the message codecs -----------

def _outcome(fn, *args):
    """("ok", value) or ("err", FrameError kind) of a call."""
    try:
        return "ok", fn(*args)
    except FrameError as e:
        return "err", e.kind


odd_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-300.0, 300.0),
                       st.sampled_from([1.2, -1.2, 1.2000000476837158, 1.2000001, 2.4, 200.0, 200.00002, 3.5e38, 1e39]))
odd_nodes = st.one_of(nodes, st.sampled_from([4, 63, 64, -1]))


EDGES = [0.0, -0.0, 0.5, -0.84, 0.84, 0.8400001, 1.2, -1.2, 1.2000000476837158, 1.2000001, 1.68, 1.6800001,
         2.4, 2.4000001, 64.0, 100.0, 100.00001, 199.99, 200.0, 200.00002, -200.00002, 3.4e38, 3.5e38, 1e39,
         math.nan, math.inf, -math.inf]
AGENT_LIMITS = od.Limits.for_wheel_torque(0.8, 1.0, 1.05)


def test_frame_builders_equal_message_encode_on_the_edges():
    for n in (0, 3, 4, 64):
        for lim in (od.DEFAULT_LIMITS, AGENT_LIMITS):
            for a in EDGES:
                for b in EDGES:
                    _check_frame_builders(n, a, b, lim)


@PER_TYPE
@given(odd_nodes, odd_floats, odd_floats, st.sampled_from([od.DEFAULT_LIMITS, AGENT_LIMITS]))
def test_frame_builders_equal_message_encode(n, a, b, lim):
    _check_frame_builders(n, a, b, lim)


def _check_frame_builders(n, a, b, lim):
    # feedback_frames == the two builders, whichever argument is odd
    for args in ((1.5, a, b, 0.1), (a, 0.1, 0.1, b), (0.1, b, a, 0.1), (b, 0.1, 0.1, a), (1.5, 0.1, b, a)):
        def both(p=args[0], v=args[1], t=args[2], e=args[3]):
            return [od.encoder_estimates_frame(n, p, v, lim), od.torques_frame(n, t, e, lim)]
        assert _outcome(od.feedback_frames, n, *args, lim) == _outcome(both)
    pairs = [
        (od.encoder_estimates_frame, lambda *x: od.GetEncoderEstimates(*x[:3]).encode(x[3]), (n, a, b, lim)),
        (od.torques_frame, lambda *x: od.GetTorques(*x[:3]).encode(x[3]), (n, a, b, lim)),
        (od.bus_voltage_current_frame, lambda *x: od.GetBusVoltageCurrent(*x[:3]).encode(x[3]), (n, a, b, lim)),
        (od.input_torque_frame, lambda *x: od.SetInputTorque(*x[:2]).encode(x[2]), (n, a, lim)),
    ]
    for fast, ref, args in pairs:
        assert _outcome(fast, *args) == _outcome(ref, *args), fast.__name__


@PER_TYPE
@given(odd_nodes, st.one_of(u32, st.sampled_from([-1, 1 << 32, od.ODriveError.ESTOP_REQUESTED])),
       st.one_of(u8, st.sampled_from([256, od.AxisState.CLOSED_LOOP_CONTROL])), u8, st.booleans())
def test_heartbeat_frame_equals_message_encode(n, err, state, result, done):
    assert _outcome(od.heartbeat_frame, n, err, state, result, done) == \
        _outcome(lambda: od.Heartbeat(n, err, state, result, done).encode())


@PER_TYPE
@given(st.integers(0, 255), st.tuples(odd_floats, odd_floats, odd_floats), st.tuples(odd_floats, odd_floats, odd_floats),
       st.integers(0, 0x1F), st.one_of(st.integers(0, 0xFFFF), st.just(0x10000)), st.integers(-128, 127))
def test_sample_payloads_equal_sample_frames(c, g, a, flags, t_us, temp):
    def ref():
        return [m.encode() for m in imu_node.sample_frames(imu_node.ImuSample(c, g, a, flags, t_us, temp))]
    assert _outcome(imu_node.sample_payloads, c, g, a, flags, t_us, temp) == _outcome(ref)


def test_clamp_axes_saturates_like_the_sensor_and_says_so():
    lsb = imu_node.GYRO_LSB
    lo, hi = imu_node._RAW_MIN * lsb, imu_node._RAW_MAX * lsb  # noqa: SLF001 -- the 20-bit field's ends
    big = 11.0
    cases = [
        ((0.1, -0.2, 0.3), (0.1, -0.2, 0.3), False),
        ((big, -big, 0.0), (hi, lo, 0.0), True),
        ((math.nan, 0.0, 1.0), (math.nan, 0.0, 1.0), True),  # NaN passes through and counts as clipped
        ((math.inf, -math.inf, -0.0), (hi, lo, -0.0), True),  # -0.0 stays -0.0
        ([0.5, hi, lo], (0.5, hi, lo), False),  # any iterable of three; the ends themselves are not clipped
    ]
    for xyz, want, clipped in cases:
        got, sat = imu_node.clamp_axes(xyz, lsb)
        assert repr(got) == repr(want) and sat is clipped, (xyz, got, sat)
    assert hi == pytest.approx(imu_node.GYRO_MAX)
    with pytest.raises(ValueError):
        imu_node.clamp_axes((1.0, 2.0), lsb)


def _frame_stream(draw_ops):
    """IMU (id, payload) frames: good samples, dropped/duplicated/corrupted frames, wrong DLCs."""
    out = []
    for c, op in draw_ops:
        frames = [m.encode() for m in imu_node.sample_frames(_sample(counter=c))]
        if op == "drop_gyro":
            frames = frames[1:]
        elif op == "drop_accel":
            frames = [frames[0], frames[2]]
        elif op == "dup_gyro":
            frames = [frames[0]] + frames
        elif op == "flip":
            aid, d = frames[1]
            frames[1] = (aid, bytes([d[0] ^ 4]) + d[1:])
        elif op == "nibble":
            aid, d = frames[0]
            frames[0] = (aid, d[:7] + bytes([d[7] ^ 0x10]))
        elif op == "short":
            aid, d = frames[2]
            frames[2] = (aid, d[:6])
        elif op == "status_only":
            frames = frames[2:]
        out += frames
    return out


@PER_TYPE
@given(st.lists(st.tuples(st.integers(0, 255), st.sampled_from(
    ["ok", "ok", "ok", "drop_gyro", "drop_accel", "dup_gyro", "flip", "nibble", "short", "status_only"])),
    min_size=1, max_size=12), st.booleans())
def test_push_frame_equals_push_of_the_decoded_message(ops, mixed):
    """Same samples, same FrameError kinds, same counters; also when push and push_frame are mixed."""
    a, b = imu_node.ImuAssembler(), imu_node.ImuAssembler()
    for k, (aid, data) in enumerate(_frame_stream(ops)):
        ra = _outcome(lambda: a.push(imu_node.decode_imu(aid, data)))
        if mixed and k % 2:
            rb = _outcome(lambda: b.push(imu_node.decode_imu(aid, data)))
        else:
            rb = _outcome(b.push_frame, aid, data)
        assert ra == rb
    assert (a.good, a.bad, a._last) == (b.good, b.bad, b._last)


def test_imu_huge_finite_value_is_a_range_error():
    """value / lsb overflows to inf for a finite 1e308: a FrameError("range"), not an OverflowError."""
    for msg in (imu_node.ImuGyro(1, 1e308, 0.0, 0.0), imu_node.ImuAccel(1, 0.0, -1e308, 0.0)):
        with pytest.raises(FrameError) as e:
            msg.encode()
        assert e.value.kind == "range"
    with pytest.raises(FrameError) as e:
        imu_node.sample_payloads(1, (0.0, 0.0, 1e308), (0.0, 0.0, 9.81))
    assert e.value.kind == "range"
