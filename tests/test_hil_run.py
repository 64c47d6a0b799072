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
def test_run_over_can_meets_paper(tmp_path, scenario, seed):
    """The whole agent (UKF included, as shipped) over CAN meets the paper's table."""
    out = _run(tmp_path, scenario, seed)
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
