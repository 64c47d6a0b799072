"""Fault injection (hil.faults) and the fault matrix (hil.fault_matrix), judged from the plant's truth."""
from __future__ import annotations

import argparse
import io
import json
import math
import struct
import uuid
from contextlib import redirect_stdout

import can
import pytest

from hil import fault_matrix as fm
from hil.can_lockstep import LockstepRun, RunConfig
from hil.faults import CanFuzzer, Fault, FaultInjector, FaultSpecError, parse_fault
from hil.lockstep_bus import LockstepBus
from hil.odrive_emu import ODriveEmuConfig, ODriveEmulator
from protocol import can_frames, imu_node
from protocol import odrive as od
from protocol.wire import FrameError
from vehicle_agent.can_io import CanIO
from vehicle_agent.odrive_driver import ODriveDriver


# ------------------------------------------------------------------ parse_fault

@pytest.mark.parametrize("spec, want", [
    ("link-loss@10", Fault("link-loss", 10.0)),
    ("link-loss@6+1.5", Fault("link-loss", 6.0, None, 1.5)),
    ("motor-error:RL@12.5", Fault("motor-error", 12.5, 2)),
    ("motor-error:2@12.5", Fault("motor-error", 12.5, 2)),  # DESIGN.md's index: 0 FL, 1 FR, 2 RL, 3 RR
    ("motor-error:0@1", Fault("motor-error", 1.0, 0)),
    ("motor-heartbeat-loss:3@1+0.5", Fault("motor-heartbeat-loss", 1.0, 3, 0.5)),
    ("motor-heartbeat-loss:fr@3+0.5", Fault("motor-heartbeat-loss", 3.0, 1, 0.5)),
    ("estop-can@6", Fault("estop-can", 6.0)),
    ("estop-can:RR@6+0.3", Fault("estop-can", 6.0, 3, 0.3)),
    ("can-fuzz@0+5", Fault("can-fuzz", 0.0, None, 5.0)),
    ("  agent-stall@7  ", Fault("agent-stall", 7.0)),
])
def test_parse_fault_accepts(spec, want):
    f = parse_fault(spec)
    assert f == want
    assert parse_fault(str(f)) == f  # __str__ is a spec again


@pytest.mark.parametrize("spec, match", [
    ("link-loss", "expected KIND"),
    ("link-loss@", "not a number"),
    ("link-loss@soon", "not a number"),
    ("link-loss@-1", ">= 0"),
    ("link-loss@nan", "finite"),
    ("link-loss@inf", "finite"),
    ("link-loss@5+0", "duration must be > 0"),
    ("link-loss@5+-1", "duration must be > 0"),
    ("link-loss@5+x", "duration 'x' is not a number"),
    ("link-loss@5+inf", "finite"),
    ("gremlins@5", "unknown kind 'gremlins'"),
    ("motor-error@5", "needs a wheel"),
    ("motor-error:XX@5", "needs a wheel, one of FL, FR, RL, RR or its index 0..3"),
    ("motor-error:4@5", "needs a wheel"),
    ("motor-error:-1@5", "needs a wheel"),
    ("motor-error:1.0@5", "needs a wheel"),
    ("motor-heartbeat-loss:@5", "needs a wheel"),
    ("estop-can:LF@5", "takes a wheel"),
    ("link-loss:FL@5", "takes no wheel"),
    ("imu-stale:RR@5", "takes no wheel"),
])
def test_parse_fault_rejects_with_reason(spec, match):
    with pytest.raises(FaultSpecError, match=match):
        parse_fault(spec)


def test_parse_fault_error_is_a_value_error():
    with pytest.raises(ValueError):
        parse_fault("x@1")
    with pytest.raises(FaultSpecError, match="string"):
        parse_fault(12)  # type: ignore[arg-type]


# ------------------------------------------------------------------- CanFuzzer

def _agent_limits():
    return ODriveDriver().limits  # the agent's own (tighter) decode limits


def _decodes(aid, data, limits) -> bool:
    try:
        can_frames.decode(aid, data, od.DEFAULT_NODE_IDS, limits)
        return True
    except FrameError:
        return False


def test_fuzzer_frames_are_rejected_by_every_receiver_and_never_hit_a_command_id():
    fz = CanFuzzer(7, limits=(od.DEFAULT_LIMITS, _agent_limits()))
    frames = [fz.next() for _ in range(4000)]
    assert set(fz.counts) == set(CanFuzzer.CATEGORIES)
    assert min(fz.counts.values()) > 4000 / len(CanFuzzer.CATEGORIES) * 0.7  # every category well represented
    n_ext = n_rtr = 0
    for m in frames:
        assert not m.is_error_frame
        if m.is_extended_id:
            n_ext += 1
            assert m.arbitration_id > 0x7FF
            continue
        node, cmd = od.split_id(m.arbitration_id)
        assert not (node in od.DEFAULT_NODE_IDS and cmd not in {1, 3, 9, 0x17, 0x1C}), hex(m.arbitration_id)
        if m.is_remote_frame:
            n_rtr += 1
            continue
        for lim in (od.DEFAULT_LIMITS, _agent_limits()):
            assert not _decodes(m.arbitration_id, bytes(m.data), lim), (hex(m.arbitration_id), bytes(m.data))
    assert n_ext == fz.counts["extended"] and n_rtr == fz.counts["remote"]


def test_fuzzer_is_deterministic_for_a_seed():
    def draw(seed):
        fz = CanFuzzer(seed)
        return [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame, m.dlc)
                for m in (fz.next() for _ in range(300))]

    assert draw(3) == draw(3)
    assert draw(3) != draw(4)


def test_fuzzer_covers_the_spoof_kinds_the_issue_names():
    fz = CanFuzzer(11, limits=(od.DEFAULT_LIMITS, _agent_limits()))
    seen = set()
    for _ in range(3000):
        m = fz.next()
        if m.is_extended_id or m.is_remote_frame:
            continue
        aid, data = m.arbitration_id, bytes(m.data)
        try:
            can_frames.decode(aid, data)
        except FrameError as e:
            seen.add(e.kind)
            if aid in imu_node.IMU_IDS:
                assert len(data) != 8
                seen.add("imu_bad_dlc")
            if od.split_id(aid)[1] == od.Cmd.GET_TORQUES and e.kind in ("range", "nan") \
                    and od.split_id(aid)[0] in od.DEFAULT_NODE_IDS:
                seen.add(f"torques_{e.kind}")
    assert {"bad_dlc", "nan", "range", "unknown_id", "checksum", "magic", "imu_bad_dlc",
            "torques_range", "torques_nan"} <= seen


def test_agent_can_io_counts_every_fuzz_frame_and_acts_on_none():
    bus_a = can.Bus(interface="lockstep", channel=f"t-fuzz-{uuid.uuid4().hex}")
    bus_b = can.Bus(interface="lockstep", channel=bus_a._chan)
    try:
        drv = ODriveDriver()
        cio = CanIO(bus_a, drv, max_rx_per_poll=100_000)
        fz = CanFuzzer(5, limits=(od.DEFAULT_LIMITS, drv.limits))
        n = 3000
        for _ in range(n):
            bus_b.send(fz.next())
        assert cio.poll(1.0) == n
        assert sum(cio.stats.rx_errors.values()) == n
        jump, cks, estop, _ = cio.take_flags()
        assert (jump, cks, estop) == (False, 0, False)
        assert cio.imu.sample is None
        assert all(s.hb_t is None and s.fb_t is None and s.tau_t is None for s in drv.status)
    finally:
        bus_a.shutdown()
        bus_b.shutdown()


# --------------------------------------------- garbage to an axis feeds its watchdog

def _armed_emulator(t: float) -> ODriveEmulator:
    ax = ODriveEmulator(ODriveEmuConfig(0, watchdog_s=0.2), t0=0.0)
    for msg in (od.SetControllerMode(0), od.SetAxisState(0, od.AxisState.CLOSED_LOOP_CONTROL),
                od.SetInputTorque(0, 0.3)):
        ax.receive(*msg.encode(), t)
    assert ax.enabled and ax.input_torque == pytest.approx(0.3)
    return ax


def _run_emulator(ax: ODriveEmulator, t0: float, t1: float, feed=None):
    """Step the emulator at 1 kHz from t0 to t1; feed(t) may hand it frames. Returns the idle time."""
    for k in range(int(round((t1 - t0) * 1000))):
        t = t0 + k * 1e-3
        if feed:
            feed(ax, t, k)
        ax.tick(t + 1e-3, 0.0, 0.0)
        if not ax.enabled:
            return t + 1e-3
    return None


def test_emulator_rejects_garbage_to_its_axis_but_its_watchdog_is_fed():
    ax = _armed_emulator(0.0)
    garbage = [
        (0 << 5 | od.Cmd.SET_INPUT_TORQUE, b"\x00\x00"),  # a torque command with a DLC it cannot have
        (0 << 5 | od.Cmd.SET_AXIS_STATE, bytes([99, 0, 0, 0, 0, 0, 0, 0])),  # an axis state that does not exist
        (0 << 5 | od.Cmd.HEARTBEAT, b"\x01\x02\x03"),  # feedback id, wrong DLC (what the fuzzer sends)
        (0 << 5 | od.Cmd.GET_TORQUES, struct.pack("<ff", math.nan, 0.0)),
    ]

    def feed(a, t, k):
        if k % 50 == 0 and t < 1.0:  # 20 Hz garbage for 1 s, nothing valid at all
            aid, data = garbage[(k // 50) % len(garbage)]
            a.receive(aid, data, t)
            if k % 100 == 0:
                a.receive_remote(0 << 5 | od.Cmd.GET_ENCODER_ESTIMATES, t)  # an RTR poll

    assert _run_emulator(ax, 0.0, 1.0, feed) is None  # kept armed by garbage alone for 1 s (watchdog 0.2 s)
    assert ax.rx_rejected == 20 and ax.rx_remote == 10
    assert ax.enabled and ax.input_torque == pytest.approx(0.3)  # and no garbage changed the command
    t_idle = _run_emulator(ax, 1.0, 2.0, feed)
    assert t_idle == pytest.approx(0.95 + 0.2 + 1e-3, abs=1.5e-3)  # 0.2 s after the last garbage frame
    assert ax.axis_error & od.ODriveError.WATCHDOG_TIMER_EXPIRED and ax.wheel_torque_cmd() == 0.0


def test_emulator_without_any_frames_idles_at_the_watchdog():
    ax = _armed_emulator(0.0)
    t_idle = _run_emulator(ax, 0.0, 1.0)
    assert t_idle == pytest.approx(0.2 + 1e-3, abs=1.5e-3)
    assert ax.rx_rejected == 0


def test_frames_for_other_nodes_do_not_feed_the_watchdog():
    ax = _armed_emulator(0.0)
    t_idle = _run_emulator(ax, 0.0, 1.0, lambda a, t, k: (a.receive(1 << 5 | od.Cmd.HEARTBEAT, b"\x00", t),
                                                          a.receive_remote(0x0A1, t)))
    assert t_idle == pytest.approx(0.201, abs=1.5e-3)


# ------------------------------------------------------------- injector mechanics

@pytest.fixture
def idle_run():
    """A LockstepRun that is only constructed (its hooks are driven by hand), plus a listener on its bus."""
    chan = f"t-inj-{uuid.uuid4().hex}"
    run = LockstepRun(RunConfig(bus_channel=chan, estimator="none"))
    ear = can.Bus(interface="lockstep", channel=chan)
    yield run, ear
    ear.shutdown()
    run.agent_bus.shutdown()
    run.car_bus.shutdown()


def _drive(inj: FaultInjector, t0: float, t1: float, ear, control_hz=200, plant_hz=1000):
    got = []
    for k in range(int(round(t0 * control_hz)), int(round(t1 * control_hz))):
        t = k / control_hz
        inj.on_control(t)
        for j in range(plant_hz // control_hz):
            tp = t + j / plant_hz
            inj.on_plant(tp)
            while (m := ear.recv(timeout=0.0)) is not None:
                got.append((round(tp, 6), m))
    return got


def test_held_estop_frame_repeats_every_100ms_then_the_member_leaves(idle_run):
    run, ear = idle_run
    inj = FaultInjector(run, ["estop-can@0.1+0.25", "estop-can:RL@0.6"])
    got = _drive(inj, 0.0, 1.0, ear)
    proj = [t for t, m in got if m.arbitration_id == 0x080]
    assert proj == [0.1, 0.2, 0.3]
    counters = [bytes(m.data)[6] for _, m in got if m.arbitration_id == 0x080]
    assert counters == [0, 1, 2]
    odrv = [(t, m.arbitration_id, m.dlc) for t, m in got if m.arbitration_id != 0x080]
    assert odrv == [(0.6, 2 << 5 | od.Cmd.ESTOP, 0)]  # a single press: one frame
    assert inj.active == [] and inj._bus is None  # released at once; the third member left the bus
    assert len(LockstepBus._channels[run.rc.bus_channel]) == 3  # agent, car, listener
    inj.close()  # idempotent


def test_bus_faults_need_a_bus():
    class Shim:  # what a plant-only replay hands the injector
        car = None
        heartbeat = True
        agent_alive = True

    inj = FaultInjector(Shim(), ["can-fuzz@0+1"])
    with pytest.raises(NotImplementedError, match="needs the run's CAN bus"):
        inj.on_plant(0.0)


def test_fuzz_rate_and_flags_start_and_stop_at_their_steps(idle_run):
    run, ear = idle_run
    inj = FaultInjector(run, ["can-fuzz@0.2+0.5", "imu-stale@0.3+0.1", "link-loss@0.1+0.2",
                              "motor-heartbeat-loss:FR@0.15+0.05", "agent-stall@0.4+0.1"])
    seen = {}

    def probe(t):
        seen[round(t, 3)] = (run.car.imu.stale, run.heartbeat, run.car.axes[1].heartbeat_on, run.agent_alive)

    for k in range(0, 200):
        t = k / 200
        inj.on_control(t)
        probe(t)
        for j in range(5):
            inj.on_plant(t + j / 1000)
        while ear.recv(timeout=0.0) is not None:
            pass
    assert inj.fuzz_sent == 1000  # 2000 frames/s for 0.5 s
    assert seen[0.095] == (False, True, True, True) and seen[0.1] == (False, False, True, True)
    # plant-side faults switch at the plant step (after this tick's probe), agent-side at the tick
    assert seen[0.15][2] is True and seen[0.155][2] is False and seen[0.2][2] is False and seen[0.205][2] is True
    assert seen[0.3][0] is False and seen[0.305][0] is True and seen[0.4][0] is True and seen[0.405][0] is False
    assert seen[0.295][1] is False and seen[0.3][1] is True
    assert seen[0.4][3] is False and seen[0.5][3] is True
    assert inj._bus is None  # every bus-side fault ended: the third member left the bus
    assert sum(inj.fuzz_counts.values()) == 1000


def test_motor_error_persists_through_clear_errors_while_active(idle_run):
    run, ear = idle_run
    inj = FaultInjector(run, ["motor-error:RR@0.0+0.1"])
    ax = run.car.axes[3]
    inj.on_control(0.0)
    inj.on_plant(0.0)
    assert ax.axis_error & od.ODriveError.DRV_FAULT
    ax.receive(*od.ClearErrors(3).encode(), 0.05)
    inj.on_plant(0.051)
    assert ax.axis_error & od.ODriveError.DRV_FAULT  # back at once: the fault is still there
    inj.on_plant(0.1)  # the fault ends
    ax.receive(*od.ClearErrors(3).encode(), 0.12)
    inj.on_plant(0.121)
    assert ax.axis_error == 0


def test_injector_rejects_bad_faults(idle_run):
    run, _ = idle_run
    with pytest.raises(FaultSpecError):
        FaultInjector(run, ["nope@1"])
    with pytest.raises(TypeError):
        FaultInjector(run, [("link-loss", 1.0)])
    with pytest.raises(ValueError, match="fuzz_rate"):
        FaultInjector(run, [], fuzz_rate=0.0)


# ------------------------------------------------------------------- the matrix

def _check_row(r: fm.Row) -> None:
    assert r.passed, f"{r.name}: {r.failures}"
    assert not r.failures
    if r.name == "can-fuzz":
        e = r.extra
        assert e["fuzz_frames"] >= 10000 and e["fuzz_rate_hz"] >= 2000.0
        assert e["rx_errors_counted"] == e["fuzz_frames"]
        assert e["agent_backlog_max"] == 0 and e["max_period_gap_s"] == pytest.approx(0.005)
        assert e["periods_in_fuzz"] >= 1000
        assert r.final_state == "armed"
        return
    assert r.time_to_zero_s is not None and r.limit_s is not None
    assert r.time_to_zero_s <= r.limit_s + 1e-9
    assert r.tau_max_after_limit == 0.0
    assert r.tau_max_after_fault > 0.3  # the car was driving when the fault hit
    assert r.final_axes == ("idle" if r.name == "agent-death" else "closed-loop")
    if r.name in ("link-loss",):  # the controlled stop, from the truth: at rest, no spin (notes/stopping.md)
        e = r.extra
        assert e["r_at_stop"] > 2.5  # the supervisor's stop began in the drift
        assert e["turn_after_stop_deg"] < 45.0  # measured 25.8 deg (the judge's limit: 90)
        assert e["r_max_after_settle"] < 0.05  # |r| decayed within 1 s of the stop's start
        assert e["speed_at_zero"] < 0.01 and 1.3 < e["rest_after_cause_s"] < 2.0


# per row: (detect_s range, time_to_zero_s range, limit_s) for the shipped limits (link 0.5 s, IMU 50 ms,
# motor heartbeat 0.1 s, ramp 0.2 s, controlled stop 6 s, watchdog 0.2 s), 200 Hz control, 1 kHz plant,
# 50 Hz ODrive heartbeats.
# Lockstep is deterministic; ranges only where a number depends on the controller's torque at the fault
# (ramp length at 5 N m/s) or on the emulators' heartbeat phase.
EXPECTED = {
    # last heartbeat at the fault + 0.5 s; a controlled stop: at rest and zero ~2.1 s later, bound 6.2 s
    "link-loss": ((0.5, 0.5), (1.8, 2.5), 6.201),
    "imu-stale": ((0.05, 0.05), (0.05, 0.201), 0.201),  # last sample at the fault + 50 ms
    "imu-garbage": ((0.015, 0.015), (0.05, 0.201), 0.201),  # 3rd corrupt sample at 200 Hz
    "motor-error:RL": ((0.0, 0.02), (0.001, 0.001), 0.006),  # next heartbeat; then one plant step
    "motor-heartbeat-loss:FR": ((0.08, 0.1), (0.006, 0.006), 0.006),  # timeout seen one period late
    "agent-stall": ((0.195, 0.195), (0.0, 0.002), 0.002),  # last agent period 5 ms before the stall
    "agent-death": ((0.195, 0.195), (0.0, 0.002), 0.002),
    "estop-zenoh": ((0.0, 0.0), (0.001, 0.001), 0.006),  # delivered in the period it was sent
    "estop-can": ((0.0, 0.0), (0.006, 0.006), 0.006),  # sent just after the agent's poll
    "estop-can:RR": ((0.0, 0.0), (0.006, 0.006), 0.006),
}


def _check_numbers(r: fm.Row) -> None:
    if r.name not in EXPECTED:
        return
    (d0, d1), (z0, z1), limit = EXPECTED[r.name]
    assert r.limit_s == pytest.approx(limit, abs=1e-9)
    assert d0 - 1e-9 <= r.detect_s <= d1 + 1e-9, (r.name, r.detect_s)
    assert z0 - 1e-9 <= r.time_to_zero_s <= z1 + 1e-9, (r.name, r.time_to_zero_s)


def test_matrix_subset_through_the_cli_json(tmp_path):
    """Two representative rows (the controlled stop with disarm, an immediate e-stop on the bus) via `hil faults`."""
    out = io.StringIO()
    ap = argparse.ArgumentParser()
    fm.add_faults_parser(ap.add_subparsers(dest="cmd"))
    a = ap.parse_args(["faults", "--json", "--quiet", "--only", "link-loss", "--only", "estop-can",
                       "--out-dir", str(tmp_path)])
    with redirect_stdout(out):
        rc = a.func(a)
    doc = json.loads(out.getvalue())
    assert rc == 0 and doc["passed"] and doc["n"] == 2 and doc["n_passed"] == 2
    rows = {r["name"]: fm.Row(**r) for r in doc["rows"]}
    for r in rows.values():
        _check_row(r)
        _check_numbers(r)
    ll = rows["link-loss"]
    assert ll.extra["latched_until"] == pytest.approx(10.0)  # disarmed and idle until the operator re-armed
    assert [x[1:3] for x in ll.replies] == [["arm", True]]
    es = rows["estop-can"]
    assert [x[1:3] for x in es.replies] == [["reset", False], ["reset", True], ["arm", True]]
    assert (tmp_path / "link-loss.mcap").stat().st_size > 0


def test_cli_rejects_unknown_rows_and_lists():
    ap = argparse.ArgumentParser()
    fm.add_faults_parser(ap.add_subparsers(dest="cmd"))
    assert fm.cmd_faults(ap.parse_args(["faults", "--only", "bogus"])) == 2
    out = io.StringIO()
    with redirect_stdout(out):
        assert fm.cmd_faults(ap.parse_args(["faults", "--list"])) == 0
    names = [ln.split()[0] for ln in out.getvalue().splitlines()]
    assert names == [c.name for c in fm.default_cases()]


@pytest.fixture(scope="module")
def full_matrix(tmp_path_factory):
    return {r.name: r for r in fm.run_matrix(out_dir=str(tmp_path_factory.mktemp("faults")))}


@pytest.mark.slow
@pytest.mark.parametrize("name", [c.name for c in fm.default_cases()])
def test_full_matrix_row(full_matrix, name):
    r = full_matrix[name]
    _check_row(r)
    _check_numbers(r)


@pytest.mark.slow
def test_full_matrix_latches_and_scripts(full_matrix):
    m = full_matrix
    # e-stops: reset refused while the e-stop is still being repeated, accepted after, re-arm works
    for n in ("estop-zenoh", "estop-can", "estop-can:RR"):
        assert [x[1:3] for x in m[n].replies if x[1] != "estop"] == [["reset", False], ["reset", True], ["arm", True]]
        assert m[n].extra["latched_until"] == pytest.approx(7.0)
    # a persisting motor error: reset accepted, arm refused while the controller still reports it
    assert [x[1:3] for x in m["motor-error:RL"].replies] == [["reset", True], ["arm", False], ["reset", True],
                                                             ["arm", True]]
    assert "RL axis error" in m["motor-error:RL"].replies[1][3]
    # stall then resume: the agent finds its axes idled by their watchdogs and latches a motor fault
    assert "0x01000000" in m["agent-stall"].replies[0][3]  # WATCHDOG_TIMER_EXPIRED
    assert m["agent-death"].final_state is None and m["agent-death"].final_axes == "idle"
    assert m["imu-garbage"].extra["cause"] == "IMU checksum burst"
    fz = m["can-fuzz"].extra
    assert set(fz["fuzz_categories"]) == set(CanFuzzer.CATEGORIES)
    assert all(n > 0 for n in fz["odrive_rx_rejected"])  # garbage addressed to the axes reached them
    text = fm.format_table(list(m.values()))
    assert "11/11 passed" in text and "FAIL" not in text
