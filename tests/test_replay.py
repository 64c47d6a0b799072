"""Replay of the golden logs (tests/data): the CI regression check for the agent and the plant.

Identity is the criterion: the agent replay must send byte-identical frames,
the plant replay must reproduce the logged truth (zero error here; the CLI's
tolerances are in hil.replay.DEFAULT_TOLERANCES) and the emulators' frames.
If a change of the agent, controller or plant is intended, regenerate the
golden logs: python tests/data/regenerate.py.
"""
from __future__ import annotations

import json
import random
import tomllib
from pathlib import Path

import can
import pytest

from hil import replay as R
from vehicle_agent import manoeuvres

DATA = Path(__file__).parent / "data"
GOLDEN = ("circle", "figure-eight", "fault-link-loss")
HINT = "if this change is intended, run python tests/data/regenerate.py"

_cache: dict[str, R.ReplayLog] = {}


def golden(name: str) -> R.ReplayLog:
    """Each golden log is read once per session (reading is a third of a replay's time)."""
    if name not in _cache:
        _cache[name] = R.open_log(str(DATA / f"{name}.mcap"))
    return _cache[name]


def _args(argv):
    import argparse

    ap = argparse.ArgumentParser(prog="hil")
    R.add_replay_parser(ap.add_subparsers(dest="cmd"))
    return ap.parse_args(["replay", *argv])


def test_golden_logs_are_small_and_complete():
    for name in GOLDEN:
        p = DATA / f"{name}.mcap"
        assert p.stat().st_size < 2_000_000, name
        log = golden(name)
        assert log.truncation is None and log.shutdown_ns == log.steps[-1]
        assert len(log.steps) >= 1600 and len(log.truth) == len(log.steps)
        assert {c[1] for c in log.commands} >= {"heartbeat", "arm"}
    assert "link-loss@5.6" in golden("fault-link-loss").meta["faults"]


@pytest.mark.parametrize("name", GOLDEN)
def test_agent_replay_of_golden_log_is_identical(name):
    r = R.agent_replay(golden(name))
    assert r.identical, f"{name}: agent replay diverged; {HINT}\n{r.format()}"
    assert r.logged_frames == r.replayed_frames > 4000
    assert r.torque_max_diff == [0.0] * 4
    assert r.state_diff["phase"] is None and r.state_diff["safety_state"] is None
    assert r.state_diff["beta_est_max_diff"] == 0.0  # the UKF ran, on the same frames, to the same bits


@pytest.mark.parametrize("name", GOLDEN)
def test_plant_replay_of_golden_log_reproduces_truth(name):
    r = R.plant_replay(golden(name))
    assert r.passed, f"{name}: plant replay outside tolerances; {HINT}\n{r.format()}"
    assert all(e == 0.0 for e, _ in r.errors.values()), r.format()
    # the emulators are replayed too: every feedback frame the agent received comes out again, bit for bit
    assert r.feedback_compared > 20000
    assert r.feedback_identical == r.feedback_compared, f"{name}: emulator output changed; {HINT}\n{r.format()}"


def test_fault_log_replays_the_link_loss_stop():
    """Issue 19: the link-loss stop is the controlled one: from the truth, once the supervisor starts it
    in the drift, |r| decays, the car turns < 90 deg more and is at rest before the axes idle."""
    import math

    log = golden("fault-link-loss")
    hb = [t for t, v, _ in log.commands if v == "heartbeat"]
    assert max(hb) == 5_600_000_000  # the scenario's heartbeat stopped at the fault
    states = {s["t_ns"]: (s["safety_state"], s["phase"]) for s in log.states}
    assert states[6_100_000_000] == ("running", "hold") and states[6_105_000_000] == ("stopping", "hold")
    assert states[6_110_000_000] == ("stopping", "stop")  # the controller's stop phase from the next period
    t_idle = min(t for t, (st, _) in states.items() if t > 6_105_000_000 and st == "disarmed")
    assert all(states[t][0] == "stopping" for t in states if 6_105_000_000 <= t < t_idle)
    truth = [d for d in log.truth if 6_105_000_000 <= d["t_ns"] <= t_idle]
    assert truth[0]["r"] > 2.5  # drifting when the stop began
    assert max(abs(d["r"]) for d in truth if d["t_ns"] >= 7_105_000_000) < 0.05  # |r| decayed within 1 s
    assert math.degrees(max(abs(d["psi"] - truth[0]["psi"]) for d in truth)) < 90.0  # measured 25.7
    assert math.hypot(truth[-1]["u"], truth[-1]["v"]) < 0.05  # at rest when the axes idle
    assert 1.5e9 < t_idle - 6_105_000_000 < 2.5e9


def test_changed_gain_is_reported_as_a_regression(capsys):
    """The regression check failing: the circle's yaw gain changed, only the hold's frames may differ."""
    rc = R.cmd_replay(_args([str(DATA / "circle.mcap"), "--mode", "agent", "--set", "circle.gains.kp_r=0.8",
                             "--json"]))
    out, err = capsys.readouterr()
    assert rc == 1, out
    assert HINT in err and "REGRESSION" in err
    summary = json.loads(out.strip().splitlines()[-1])
    a = summary["agent"]
    assert not a["identical"] and a["differing_frames"] > 100
    # kp_r acts in the hold only (entered when the pulse brings |r| to 1.8): every frame before it is identical,
    # and the first difference comes once the slew limit, which the hold's first steps ride, lets go
    phase = {s["t_ns"]: s["phase"] for s in golden("circle").states}
    hold = min(t for t, ph in phase.items() if ph == "hold")
    assert 4.0 < hold / 1e9 < 5.3
    t_first = round(a["first_t"] * 1e9)
    assert phase[t_first] == "hold" and hold <= t_first < hold + 300_000_000
    assert 1e-4 < max(a["torque_rms_diff"]) < 0.2
    assert f"first diverging frame: t = {t_first / 1e9:.3f} s" in out
    assert "_Set_Input_Torque" in out and "SetInputTorque(" in out  # named and decoded, both sides
    assert "controller_overrides" in out


def test_changed_gain_through_the_api_names_the_frame():
    log = golden("fault-link-loss")
    r = R.agent_replay(log, R.ReplayOptions(controller_overrides={"controller": {"slew": 2.0}}))
    assert not r.identical
    f = r.first
    # the slew limit binds from the first accelerating step: the start at 0.8 s
    assert f.t_ns == 800_000_000 and f.logged.id & 0x1F == 0x0E and f.replayed.id == f.logged.id
    assert f.logged.data != f.replayed.data
    assert "Axis0_Set_Input_Torque" in R.describe_frame(f.logged)
    assert max(r.torque_rms_diff) > 1e-3


def test_bad_controller_override_is_a_clear_error(capsys):
    rc = R.cmd_replay(_args([str(DATA / "circle.mcap"), "--mode", "agent", "--set", "circle.gains.kp_rr=1"]))
    err = capsys.readouterr().err
    assert rc == 2 and "kp_rr" in err and "Traceback" not in err


def test_dump_toml_round_trips_the_controller_file():
    d = manoeuvres.load_params_file()
    assert tomllib.loads(R.dump_toml(d)) == d


# ---------------------------------------------------------------- truncation

def _cut(tmp_path, n: int) -> Path:
    src = DATA / "circle.mcap"
    out = tmp_path / f"cut-{n}.mcap"
    with open(src, "rb") as f:
        out.write_bytes(f.read(n))
    return out


def test_truncated_logs_give_a_clear_message_not_a_traceback(tmp_path, capsys):
    size = (DATA / "circle.mcap").stat().st_size
    rng = random.Random(7)
    cuts = [0, 5, 300] + [rng.randrange(1000, size) for _ in range(4)]
    readable = 0
    for n in cuts:
        p = _cut(tmp_path, n)
        try:
            log = R.open_log(str(p))
        except R.ReplayError as e:
            assert "no complete control step" in str(e) or "truncated" in str(e) or "empty" in str(e), str(e)
            rc = R.cmd_replay(_args([str(p)]))
            err = capsys.readouterr().err
            assert rc == 2 and err.startswith("hil replay: ") and "Traceback" not in err
            continue
        readable += 1
        assert "truncated" in log.truncation
        assert any("replaying the" in x for x in log.notes)
        full = golden("circle")
        assert log.steps == full.steps[:len(log.steps)] and len(log.steps) < len(full.steps)
    assert readable >= 3


def test_truncated_log_replays_its_complete_steps(tmp_path, capsys):
    size = (DATA / "circle.mcap").stat().st_size
    p = _cut(tmp_path, int(size * 0.3) + 17)  # mid-chunk
    rc = R.cmd_replay(_args([str(p), "--mode", "agent"]))
    out, err = capsys.readouterr()
    assert rc == 0, out
    assert "WARNING" in err and "truncated" in err
    assert "PASS: every sent frame identical" in out and "replaying the" in out


def test_not_a_log_is_a_clear_error(tmp_path, capsys):
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"hello, not mcap")
    assert R.cmd_replay(_args([str(p)])) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    q = tmp_path / "junk.txt"
    q.write_text("hello\n")
    assert R.cmd_replay(_args([str(q)])) == 2
    assert "not a CAN log" in capsys.readouterr().err
    assert R.cmd_replay(_args([str(tmp_path / "missing.log")])) == 2
    assert "no such file" in capsys.readouterr().err


# ------------------------------------------------------------------ captures

def _to_candump(log: R.ReplayLog, path: Path, until_ns: int, only: str | None = None) -> int:
    """The log's frames as a candump -L capture written by python-can's own can.Logger."""
    n = 0
    with can.Logger(str(path)) as w:
        for f in log.frames:
            if f.t_ns > until_ns or (only and f.dir != only):
                continue
            w.on_message_received(can.Message(timestamp=f.t_ns / 1e9, arbitration_id=f.id, data=f.data,
                                              is_extended_id=f.ext, is_error_frame=f.err, is_rx=f.dir == "rx",
                                              channel="vcan0"))
            n += 1
    return n


def test_candump_capture_decodes_and_replays_both_ways(tmp_path):
    log = golden("circle")
    cap = tmp_path / "circle.log"
    n = _to_candump(log, cap, until_ns=2_000_000_000)  # arm 0.6 s, start 0.8 s, 1.2 s of acceleration
    assert cap.read_text().startswith("(0.005000) vcan0 ")
    c = R.open_log(str(cap))
    assert c.kind == "capture" and len(c.frames) == n and c.truth == []
    dc = R.decode_check(c)
    assert dc.ok and dc.frames == n and dc.unknown_ids == {} and dc.has_both_directions, dc.format()
    assert (600_000_000, "arm", {}) in c.commands and (800_000_000, "circle", {}) in c.commands
    a = R.agent_replay(c)
    assert a.identical, a.format()
    assert a.logged_frames > 1000
    p = R.plant_replay(c, seed=int(log.meta["seed"]))
    assert not p.has_truth and not p.passed and "cannot be checked" in p.format()
    assert p.feedback_compared > 4000 and p.feedback_identical == p.feedback_compared
    assert p.final_state["u"] > 0.5  # it accelerated on the logged torques


def test_candump_capture_with_one_direction_replays_the_plant_only(tmp_path, capsys):
    log = golden("fault-link-loss")
    cap = tmp_path / "tx.log"
    _to_candump(log, cap, until_ns=1_500_000_000, only="tx")
    rc = R.cmd_replay(_args([str(cap), "--json"]))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "agent replay: skipped: agent replay needs both directions" in out
    s = json.loads(out.strip().splitlines()[-1])
    assert s["decode_ok"] and not s["plant"]["has_truth"]


def test_cut_candump_capture_is_reported_and_replayed(tmp_path, capsys):
    log = golden("circle")
    cap = tmp_path / "cut.log"
    _to_candump(log, cap, until_ns=1_000_000_000)
    text = cap.read_text()
    cap.write_text(text[: len(text) - 25])  # cut inside the last line
    c = R.open_log(str(cap))
    assert c.truncation and "unreadable after frame" in c.truncation
    rc = R.cmd_replay(_args([str(cap), "--mode", "plant"]))
    captured = capsys.readouterr()
    assert rc == 0 and "WARNING" in captured.err and "Traceback" not in captured.err


def test_capture_commands_can_be_given(tmp_path):
    log = golden("circle")
    cap = tmp_path / "c.log"
    _to_candump(log, cap, until_ns=1_000_000_000)
    c = R.open_log(str(cap), commands=[("arm", 0.6), ("circle", 0.8)], scenario="circle")
    assert [x[1] for x in c.commands if x[1] != "heartbeat"] == ["arm", "circle"]
    assert any("commands as given" in x for x in c.notes)


def test_real_time_like_capture_infers_the_step_grid(tmp_path, capsys):
    """Host clock offset, feedback spread over each period, sends 0.3-0.5 ms after the period starts."""
    log = golden("circle")
    rng = random.Random(3)
    cap = tmp_path / "rt.log"
    shift: dict[int, float] = {}
    with can.Logger(str(cap)) as w:
        for f in log.frames:
            if f.t_ns > 1_500_000_000:
                break
            t = f.t_ns / 1e9 + 1234.0021
            if f.dir == "rx":  # a step's feedback arrived during the period before it (order kept)
                t -= shift.setdefault(f.t_ns, rng.uniform(0.0002, 0.0045))
            else:
                t += 0.0003 + rng.uniform(0.0, 0.0002)
            w.on_message_received(can.Message(timestamp=t, arbitration_id=f.id, data=f.data, is_extended_id=False,
                                              channel="vcan0"))
    c = R.open_log(str(cap))
    assert any("phase 2.400 ms" in n for n in c.notes), c.notes
    a = R.agent_replay(c)
    assert a.identical, a.format()
    # the CLI counts a capture's agent replay only with --strict; a changed controller then fails it
    assert R.cmd_replay(_args([str(cap), "--mode", "agent", "--set", "controller.slew=2.0"])) == 0
    assert R.cmd_replay(_args([str(cap), "--mode", "agent", "--set", "controller.slew=2.0", "--strict"])) == 1
    out = capsys.readouterr().out
    assert "not counted in the verdict" in out and "first diverging frame: t = 1234.80" in out


def test_plant_side_faults_are_replayed_on_the_plant(tmp_path):
    """Faults that act on the car (an axis error, a silent heartbeat, a stale IMU) come from the metadata."""
    from hil.can_lockstep import LockstepRun, RunConfig
    from hil.faults import parse_fault

    out = tmp_path / "faults.mcap"
    faults = [parse_fault(s) for s in ("motor-error:RL@1.2", "motor-heartbeat-loss:FR@1.4", "imu-stale@1.9")]
    LockstepRun(RunConfig(scenario="circle", seed=5, tail_s=0.2, faults=faults, end_when_over=False,
                          plan_overrides={"accel_s": 1.0, "pulse_s": 0.3, "hold_s": 0.2, "stop_s": 0.3}),
                out=str(out)).run()
    log = R.open_log(str(out))
    assert R.agent_replay(log).identical
    r = R.plant_replay(log)
    assert r.faults == ["motor-error:RL@1.2", "motor-heartbeat-loss:FR@1.4", "imu-stale@1.9"]
    assert r.passed and r.feedback_identical == r.feedback_compared > 5000, r.format()
    log.meta = {k: v for k, v in log.meta.items() if k != "faults"}  # the same replay, blind to the faults
    r2 = R.plant_replay(log)
    assert r2.feedback_identical < r2.feedback_compared - 100
    t, logged, replayed = r2.first_feedback_diff
    assert 1.2 < t / 1e9 < 1.25  # the first control period after the axis error
    assert not r2.within_tolerance, r2.format()  # RL keeps its torque for a while: a different trajectory


def test_closed_loop_rerun_with_a_changed_gain_shows_the_table_deltas(tmp_path):
    """The run flown again from its metadata: identical up to the change, then the paper's table moves."""
    log = golden("circle")
    # the robust hold's beta weight: the golden log flies the robust law, which takes the hold over from the
    # paper's gains ~0.2 s in (a paper gain such as circle.gains.kp_r barely moves its table any more)
    opts = R.ReplayOptions(controller_overrides={"robust": {"s_beta_deg": 2.0}})
    cl = R.closed_loop_rerun(log, opts, out=str(tmp_path / "rerun.mcap"))
    hold = min(s["t_ns"] for s in log.states if s["phase"] == "hold")
    # the truth sample after the first differing torque frame (the replay puts that in the hold) is the first to move
    assert hold < cl.truth_first_diff_ns < hold + 305_000_000
    assert abs(cl.rerun["beta_rmse_deg"] - cl.logged["beta_rmse_deg"]) > 0.01
    text = cl.format()
    assert "sideslip rmse [deg]" in text and "delta" in text
