"""Issue 3's acceptance: the agent's loop over real CAN frames against the emulated car."""
import math
import struct

import can
import cantools
import numpy as np
import pytest

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report
from protocol import can_frames, imu_node, messages, odrive as od
from protocol.mcap_log import read_messages
from protocol.wire import FrameError
from vehicle_agent.can_io import CanIO
from vehicle_agent.odrive_driver import ODriveDriver


def _run(tmp_path, scenario="circle", seed=1, name="run.mcap", **kw):
    out = tmp_path / name
    replies = LockstepRun(RunConfig(scenario=scenario, seed=seed, **kw), out=str(out)).run()
    assert all(ok for _, ok, _ in replies), replies
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["circle", "figure-eight"])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("controller", ["robust", "paper"])
def test_run_over_can_meets_paper(tmp_path, scenario, seed, controller):
    """The whole agent (UKF included, as shipped) over CAN meets the paper's table, with either hold law."""
    out = _run(tmp_path, scenario, seed, controller=controller)
    _, tab = report(str(out))
    assert metrics.meets_paper(tab, scenario) == []
    assert tab["beta_max_deg"] < 3.0
    assert tab["beta_est_rmse_deg"] < 1.0


@pytest.mark.slow
def test_realistic_imu_ukf_beats_the_paper_integrator(tmp_path):
    """Issue 4: UKF beta RMSE < 1 deg over the whole figure-eight, the integrator visibly worse (> 5 deg)."""
    out = _run(tmp_path, "figure-eight", 1, imu="realistic")
    _, tab = report(str(out))
    assert tab["beta_est_rmse_deg"] < 1.0
    assert tab["beta_int_rmse_deg"] > 5.0
    assert metrics.meets_paper(tab, "figure-eight") == []


@pytest.mark.slow
def test_ukf_under_plant_mismatch(tmp_path):
    """Issue 4: with the truth plant at mu 0.72 and C_alpha 37 (-15 %, -20 %) the UKF stays < 2.5 deg."""
    from vehicle_agent.params import SIM
    out = _run(tmp_path, "figure-eight", 1, imu="realistic", plant_params=SIM.with_(mu=0.72, C_alpha=37.0))
    _, tab = report(str(out))
    assert tab["beta_est_rmse_deg"] < 2.5
    assert tab["beta_est_hold_rmse_deg"] < 2.5


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    out = d / "short.mcap"
    run = LockstepRun(RunConfig(scenario="circle", seed=3, estimator="none"), out=str(out))
    plan = run.agent.plans["circle"]
    from dataclasses import replace
    segs = tuple(replace(s, duration=min(s.duration, 2.0)) for s in plan.segments)
    run.agent.plans["circle"] = replace(plan, segments=segs)
    run.run()
    return out


def test_every_logged_frame_decodes_with_the_dbc(short_log):
    db = cantools.database.load_file(str(can_frames.DBC_PATH))
    known = {m.frame_id for m in db.messages}
    n = 0
    kinds = set()
    for topic, schema, t, d in read_messages(str(short_log), topics=["can/car0/frames"]):
        data = bytes.fromhex(d["data"])
        assert d["dlc"] == len(data)
        assert d["id"] in known, hex(d["id"])
        m = db.decode_message(d["id"], data)
        assert isinstance(m, dict)
        kinds.add(db.get_message_by_frame_id(d["id"]).name.split("_", 1)[1])
        n += 1
    assert n > 5000
    assert {"Heartbeat", "Set_Input_Torque", "Get_Encoder_Estimates", "Get_Torques", "GYRO", "ACCEL",
            "STATUS"} <= kinds


def test_set_input_torque_frames_carry_the_logged_commands(short_log):
    cmds, frames = {}, {}
    for topic, schema, t, d in read_messages(str(short_log)):
        if schema == "drift.TorqueCmd":
            cmds[d["t_ns"]] = d["tau"]
        elif schema == "drift.CanFrame" and d["dir"] == "tx" and d["id"] & 0x1F == od.Cmd.SET_INPUT_TORQUE:
            node = d["id"] >> 5
            frames.setdefault(d["t_ns"], {})[node] = struct.unpack("<f", bytes.fromhex(d["data"])[:4])[0]
    checked = 0
    for t_ns, tau in cmds.items():
        if t_ns not in frames or len(frames[t_ns]) != 4:
            continue
        for node in range(4):
            assert frames[t_ns][node] == np.float32(tau[node])  # float32 on the wire, exactly
        checked += 1
    assert checked > 500


def test_logged_frames_match_the_message_codec(short_log):
    n = 0
    for topic, schema, t, d in read_messages(str(short_log), topics=["can/car0/frames"], decode=True):
        m = messages.CanFrame.from_dict(d)
        assert m.to_dict() == d
        n += 1
        if n > 200:
            break


@pytest.mark.slow
def test_same_seed_byte_identical_through_can(tmp_path):
    kw = dict(estimator="none")
    a = _run(tmp_path, seed=7, name="a.mcap", **kw)
    b = _run(tmp_path, seed=7, name="b.mcap", **kw)
    assert a.read_bytes() == b.read_bytes()


def test_bad_frames_rejected_counted_and_kind_reported():
    chan = "badframes"
    agent_bus = can.Bus(interface="lockstep", channel=chan)
    evil = can.Bus(interface="lockstep", channel=chan)
    io = CanIO(agent_bus, ODriveDriver())
    try:
        good_id, good = can_frames.encode(od.GetTorques(1, 0.1, 0.1))
        cases = [
            (can.Message(arbitration_id=good_id, data=good[:5], is_extended_id=False), "bad_dlc"),
            (can.Message(arbitration_id=(9 << 5) | od.Cmd.HEARTBEAT, data=bytes(8), is_extended_id=False),
             "unknown_id"),
            (can.Message(arbitration_id=good_id, data=struct.pack("<ff", math.nan, 0.0), is_extended_id=False),
             "nan"),
            (can.Message(arbitration_id=good_id, data=struct.pack("<ff", math.inf, 0.0), is_extended_id=False),
             "nan"),
            (can.Message(arbitration_id=good_id, data=struct.pack("<ff", 50.0, 0.0), is_extended_id=False),
             "range"),
        ]
        for m, kind in cases:
            before = io.stats.rx_errors[kind]
            evil.send(m)
            io.poll(0.0)
            assert io.stats.rx_errors[kind] == before + 1, kind
        assert io.driver.status[1].tau_t is None  # none of them was taken as feedback
        # an IMU counter jump: samples 0 then 5
        for c in (0, 5):
            s = imu_node.ImuSample(c, (0.0, 0.0, 0.1), (0.0, 0.0, 9.81))
            for fr in imu_node.sample_frames(s):
                aid, data = fr.encode()
                evil.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
        io.poll(0.01)
        jump, cks, _, _ = io.take_flags()
        assert jump and io.imu.missed == 4 and cks == 0
        # a corrupted IMU payload: checksum error counted, sample not taken
        good_count = io.imu.good
        frames = [fr.encode() for fr in imu_node.sample_frames(imu_node.ImuSample(6, (0, 0, 0.2), (0, 0, 9.8)))]
        aid, data = frames[0]
        frames[0] = (aid, bytes([data[0] ^ 1]) + data[1:])
        for aid, data in frames:
            evil.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
        io.poll(0.02)
        _, cks, _, _ = io.take_flags()
        assert cks == 1 and io.imu.good == good_count
    finally:
        agent_bus.shutdown()
        evil.shutdown()


def test_imu_frames_out_of_order_on_the_socket_are_not_a_counter_jump():
    """The VM tier's vcan0 once delivered a sample's status frame before its gyro and accel frames
    (two CPUs' receive backlogs), and the agent faulted the car on "IMU frame counter jumped". The
    agent joins a sample's frames by counter nibble: reordered samples are taken, none counted lost."""
    chan = "imu-reorder"
    agent_bus = can.Bus(interface="lockstep", channel=chan)
    imu = can.Bus(interface="lockstep", channel=chan)
    io = CanIO(agent_bus, ODriveDriver())
    try:
        orders = [(0, 1, 2), (2, 0, 1), (0, 2, 1), (1, 2, 0), (0, 1, 2)]
        for c, order in enumerate(orders, start=100):
            frames = [fr.encode() for fr in imu_node.sample_frames(
                imu_node.ImuSample(c, (0.0, 0.0, 0.01 * c), (0.0, 0.0, 9.81)))]
            for i in order:
                aid, data = frames[i]
                imu.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
            io.poll(0.005 * c)
            jump, cks, _, _ = io.take_flags()
            assert not jump and cks == 0, order
            assert io.imu.sample.counter == c and io.imu.sample.gyro[2] == pytest.approx(0.01 * c, abs=1e-4)
        assert (io.imu.good, io.imu.missed) == (len(orders), 0)
        assert not any(k.startswith("imu_") for k in io.stats.rx_errors)
    finally:
        agent_bus.shutdown()
        imu.shutdown()


def test_garbage_is_visible_in_can_stats_telemetry(tmp_path):
    out = tmp_path / "g.mcap"
    run = LockstepRun(RunConfig(scenario="circle", seed=2, estimator="none"), out=str(out))
    evil = can.Bus(interface="lockstep", channel=run.agent_bus.channel_info.split(":", 1)[1])
    orig = run.car.step

    def step():
        evil.send(can.Message(arbitration_id=0x7F0, data=b"\x01\x02", is_extended_id=False))
        orig()

    run.car.step = step
    from dataclasses import replace
    plan = run.agent.plans["circle"]
    run.agent.plans["circle"] = replace(plan, segments=tuple(replace(s, duration=min(s.duration, 1.0))
                                                            for s in plan.segments))
    run.run()
    evil.shutdown()
    stats = [d for _, s, _, d in read_messages(str(out)) if s == "drift.CanStats"]
    states = [d for _, s, _, d in read_messages(str(out)) if s == "drift.State"]
    assert stats[-1]["rx_errors"].get("unknown_id", 0) > 1000
    # the loop kept its rate: one state message per 5 ms period, no gaps
    ts = np.array([d["t_ns"] for d in states[:-1]])  # the last one is the shutdown message
    assert np.all(np.diff(ts) == 5_000_000)
    assert states[-1]["safety_state"] == "disarmed"


def _status_view(drv):
    return [repr(vars(s)) for s in drv.status]  # repr: NaN compares equal to NaN


def test_driver_fast_path_reads_like_the_checked_decoder():
    """ODriveDriver.handle's payload fast path (bytes) == the checked decode_odrive path (a bytearray
    skips the fast path): same status, same FrameError kinds, for good, odd and random payloads."""
    rng = np.random.default_rng(3)
    edges = [0.0, -0.0, 0.5, 1.68, 1.6800001, 2.4, 200.0, 200.00002, 1e30, math.nan, math.inf, -math.inf]
    payloads = [struct.pack("<ff", a, b) for a in edges for b in edges]
    payloads += [bytes(rng.integers(0, 256, 8, dtype=np.uint8)) for _ in range(300)]
    payloads += [bytes(4), bytes(7), b""]
    cmds = (od.Cmd.HEARTBEAT, od.Cmd.GET_ENCODER_ESTIMATES, od.Cmd.GET_TORQUES, od.Cmd.GET_ERROR)
    for wheel_dir, gear in (((1.0, -1.0, 1.0, -1.0), 1.0), ((1.0, 1.0, 1.0, 1.0), 4.0)):
        fast, checked = (ODriveDriver(gear_ratio=gear, wheel_dir=wheel_dir) for _ in range(2))
        n_ok = 0
        for k, data in enumerate(payloads):
            aid = (k % 4) << 5 | int(cmds[k % len(cmds)])
            t = 0.001 * k
            outcome = []
            for drv, d in ((fast, data), (checked, bytearray(data))):
                try:
                    outcome.append(("ok", drv.handle(aid, d, t)))
                except FrameError as e:
                    outcome.append(("err", e.kind))
            assert outcome[0] == outcome[1], (hex(aid), data.hex())
            n_ok += outcome[0][0] == "ok"
            assert _status_view(fast) == _status_view(checked), (hex(aid), data.hex())
        assert 50 < n_ok < len(payloads)  # both accepted and rejected frames were exercised


def test_emulator_torque_fast_path_acts_like_the_checked_decoder():
    from hil.odrive_emu import ODriveEmuConfig, ODriveEmulator

    def emu():
        e = ODriveEmulator(ODriveEmuConfig(2, direction=-1.0, gear_ratio=2.0))
        for fr in ODriveDriver().arm_frames()[6:9]:  # node 2: controller mode, zero torque, closed loop
            e.receive(*fr, 0.0)
        return e

    fast, checked = emu(), emu()
    assert fast.enabled
    aid = 2 << 5 | od.Cmd.SET_INPUT_TORQUE
    vals = [0.3, -0.84, 0.8400001, 1.2, 1.2000001, 5.0, math.nan, math.inf]
    frames = [(aid, struct.pack("<f", v) + bytes(4)) for v in vals] + [(aid, struct.pack("<f", 0.2)), (aid, bytes(5))]
    frames += [(1 << 5 | od.Cmd.SET_INPUT_TORQUE, struct.pack("<f", 0.5) + bytes(4))]  # another node's
    for k, (a, data) in enumerate(frames):
        fast.receive(a, data, 0.01 * k)
        checked.receive(a, bytearray(data), 0.01 * k)  # a bytearray takes the checked path
        assert repr(vars(fast)) == repr(vars(checked)), (k, data.hex())
    assert fast.rx_rejected == 4 and fast.wheel_torque_cmd() == pytest.approx(-0.4)  # 5.0, NaN, inf, DLC 5


def test_positional_can_message_is_the_keyword_one():
    """CanIO.send and VirtualCar._send build frames positionally (cheaper): pin python-can's order."""
    a = can.Message(0.0, 0x123, False, False, False, None, 3, b"\x01\x02\x03")
    b = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False)
    assert a.equals(b, timestamp_delta=None) and a.dlc == 3 and not a.is_extended_id and a.channel is None


def test_car_hands_frames_only_to_their_node():
    from hil.virtual_car import CarConfig, VirtualCar

    chan = "node-dispatch"
    car_bus, tx = can.Bus(interface="lockstep", channel=chan), can.Bus(interface="lockstep", channel=chan)
    try:
        car = VirtualCar(CarConfig(), car_bus)
        for n in (0, 2):
            tx.send(can.Message(arbitration_id=n << 5 | od.Cmd.SET_INPUT_TORQUE, data=bytes(8), is_extended_id=False))
        tx.send(can.Message(arbitration_id=3 << 5 | od.Cmd.HEARTBEAT, is_remote_frame=True, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x092, data=bytes(8), is_extended_id=False))  # IMU id: no axis
        car.step()
        assert [ax.rx_frames for ax in car.axes] == [1, 0, 1, 1] and car.axes[3].rx_remote == 1
        assert car.rx == 3 and car.rx_remote == 1
    finally:
        car_bus.shutdown()
        tx.shutdown()
