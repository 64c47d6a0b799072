"""hil fit: identify a hidden car from its own sysid log, fly it with the fitted profile, refuse what a log cannot say.

The closed-loop runs are shared through module fixtures: one sysid run of a hidden car (the virtual car's
parameters differ from the agent's profile), one fit of it written as a profile, one straight run.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.fit.logread import LogError, agent_profile, read_log
from hil.fit.report import as_json, write_profile_and_map
from hil.fit.solve import fit
from hil.report import report
from hil.replay import read_metadata
from vehicle_agent import eqmap, manoeuvres
from vehicle_agent.params import SIM, physical_dict
from vehicle_agent.profiles import ProfileError, load_profile, resolve, write_profile

# a hidden car: every fitted field away from the agent's nominal profile (the box: mu 0.68-1.02,
# C_alpha 35-58, T_m x0.5-2, Iz +-20 %); on it the paper's figure-eight misses with the nominal profile
HIDDEN = SIM.with_(mu=0.8, C_alpha=50.0, T_m=0.025, Iz=0.16, name="hidden")
TOL = {"mu": 0.03, "C_alpha": 0.05, "T_m": 0.10, "Iz": 0.10, "m": 0.03}


def hil(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=timeout)


def strip_truth(src, dst) -> None:
    """A copy of a log as the car itself would have it: no hil/* channels, no plant parameters in the metadata."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo, compression=CompressionType.ZSTD)
        w.start(profile="drift-hil")
        sch, chan = {}, {}
        for schema, channel, m in r.iter_messages():
            if channel.topic.startswith("hil/"):
                continue
            if schema.id not in sch:
                sch[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in chan:
                chan[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sch[schema.id])
            w.add_message(chan[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
        for md in r.iter_metadata():
            w.add_metadata(md.name, {k: v for k, v in md.metadata.items() if not k.startswith("plant")})
        w.finish()


@pytest.fixture(scope="module")
def sysid_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "sysid.mcap"
    replies = LockstepRun(RunConfig(scenario="sysid", seed=11, imu="realistic", plant_params=HIDDEN),
                          out=str(out)).run()
    assert ("sysid", True, "start: torque commands pass through") in replies
    return out


@pytest.fixture(scope="module")
def fitted(sysid_log):
    log = read_log(str(sysid_log))
    res = fit([log], agent_profile(log))
    prof, emap = write_profile_and_map(res, sysid_log.with_name("car.toml"), command="test")
    return res, prof, emap


@pytest.fixture(scope="module")
def straight_log(tmp_path_factory):
    """Accelerating and braking in a straight line at a torque no tyre saturates at: nothing about grip or yaw."""
    out = tmp_path_factory.mktemp("straight") / "straight.mcap"
    LockstepRun(RunConfig(scenario="sysid", seed=5, imu="realistic", plant_params=HIDDEN,
                          plan_overrides={"blocks": ["straight", "brake"],
                                          "straight": {"amps": [0.3], "seconds_each": 10.0}}), out=str(out)).run()
    return out


# ------------------------------------------------------------------ the sysid manoeuvre
@pytest.mark.slow
def test_sysid_log_stays_in_the_envelope_and_ends_stopped(sysid_log):
    from protocol.mcap_log import read_messages

    events = [d["text"] for _, _, _, d in read_messages(str(sysid_log), topics=["drift/car0/telemetry/event"])]
    assert not any("faulted" in e or "envelope" in e for e in events), events
    log = read_log(str(sysid_log))
    live = np.nonzero(log.live)[0]
    assert log.t[live[-1]] - log.t[live[0]] <= 180.0
    u_end = SIM.Rw * log.omega[live[-1]].mean()
    assert abs(u_end) < 0.05  # braked to a stop before the stop segment


# ------------------------------------------------------------------ recovery
@pytest.mark.slow
def test_fit_recovers_the_hidden_car_with_honest_intervals(fitted):
    res, _, _ = fitted
    assert res.ok, [(e.name, e.why) for e in res.unidentified]
    for name, tol in TOL.items():
        e = res.estimates[name]
        truth = getattr(HIDDEN, name)
        assert abs(e.value - truth) <= tol * truth, (name, e.value, truth)
        assert 0.0 < e.std < 0.05 * truth, (name, e.std)
        assert abs(e.value - truth) <= 5.0 * e.std + 1e-12 * truth, (name, e.value, truth, e.std)
    assert res.corr.shape == (5, 5) and np.allclose(np.diag(res.corr), 1.0)
    assert np.all(np.abs(res.corr) <= 1.0 + 1e-9)
    js = as_json(res)
    assert set(js) >= {"mu", "C_alpha", "T_m", "Iz"} and js["mu"]["std"] == res.estimates["mu"].std


@pytest.mark.slow
def test_fit_uses_only_the_cars_channels(sysid_log, fitted, tmp_path):
    """The same log without the hil/* truth channels and the plant's parameters fits to the same numbers."""
    res, _, _ = fitted
    bare = tmp_path / "bare.mcap"
    strip_truth(sysid_log, bare)
    from protocol.mcap_log import read_messages

    assert not any(t.startswith("hil/") for t, _, _, _ in read_messages(str(bare), decode=False))
    assert not any(k.startswith("plant") for k in read_metadata(str(bare))["run"])
    r = hil("fit", str(bare), "--json")
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout)
    for name, e in res.estimates.items():
        assert js[name]["value"] == pytest.approx(e.value, rel=1e-9) and js[name]["std"] == pytest.approx(e.std, rel=1e-6)


# ------------------------------------------------------------------ profile round trip and the closed loop
@pytest.mark.slow
def test_profile_round_trip_reaches_the_agent_and_the_run_metadata(fitted, tmp_path):
    res, prof, emap = fitted
    p = load_profile(str(prof))
    assert p.eqmap == emap and emap.is_file()
    for name in TOL:
        assert getattr(p.params, name) == res.estimates[name].value  # exactly: TOML keeps every bit
    assert p.provenance["logs"] == res.logs and set(p.provenance["std"]) == set(TOL)
    m = eqmap.map_for(p.params)  # registered by load_profile: the plans read it, they never solve
    assert m.meta["physics_hash"] == eqmap.physics_hash(p.params)
    cfg = manoeuvres.load_params_file()
    u, b, r = 2.0, math.radians(float(cfg["figure-eight"]["beta_deg"])), float(cfg["figure-eight"]["r"])
    assert manoeuvres._tau_star(u, b, r, p.params) == m.tau(u, b, 1)
    out = tmp_path / "r.mcap"
    LockstepRun(RunConfig(scenario="figure-eight", params=resolve(str(prof)), plant_params=HIDDEN,
                          plan_overrides={"hold_s": 0.7}), out=str(out)).run()
    md = read_metadata(str(out))["run"]
    assert md["profile"] == "car"
    assert json.loads(md["profile_params"]) == physical_dict(p.params)


@pytest.mark.slow
def test_the_fitted_profile_flies_the_paper_figure_eight_and_the_nominal_one_does_not(fitted, tmp_path):
    """Identification alone, with the paper's open-beta law (--controller paper), independent of the robust hold."""
    _, prof, _ = fitted
    tabs = {}
    for label, params in (("nominal", SIM), ("fitted", resolve(str(prof)))):
        out = tmp_path / f"{label}.mcap"
        LockstepRun(RunConfig(scenario="figure-eight", params=params, plant_params=HIDDEN, controller="paper"),
                    out=str(out)).run()
        tabs[label] = report(str(out))[1]
    assert metrics.meets_paper(tabs["fitted"], "figure-eight") == [], tabs["fitted"]
    assert metrics.meets_paper(tabs["nominal"], "figure-eight") != []


# ------------------------------------------------------------------ honest failure
@pytest.mark.slow
def test_a_straight_log_names_what_it_cannot_identify(straight_log, tmp_path):
    out = tmp_path / "never.toml"
    r = hil("fit", str(straight_log), "--json", "--out", str(out))
    assert r.returncode == 1, r.stderr
    js = json.loads(r.stdout)
    for name in ("mu", "C_alpha", "Iz"):
        assert js[name]["value"] is None and js[name]["std"] is None and js[name]["why"]
        assert f"  {name}: " in r.stderr
    assert "no tyre reached the friction limit" in js["mu"]["why"]
    assert js["T_m"]["value"] == pytest.approx(HIDDEN.T_m, rel=0.01)  # what the log does say, it says
    assert "not identify mu, C_alpha, Iz" in r.stderr and not out.exists()


def test_fit_refuses_unusable_input_with_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    for args in ([str(tmp_path / "missing.mcap")], [str(junk)], ["x.mcap", "--free", "mu,grip"],
                 ["x.mcap", "--window", "-1"]):
        r = hil("fit", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    with pytest.raises(LogError, match="no such file"):
        read_log(str(tmp_path / "missing.mcap"))


# ------------------------------------------------------------------ bad profile files, everywhere
_BAD = {"unknown field": ('name = "x"\n[params]\ngrip = 1.0\n', "unknown vehicle parameter"),
        "negative mass": ('name = "x"\n[params]\nm = -7.0\n', "out of range"),
        "missing file": (None, "does not exist"),
        "missing eqmap": ('name = "x"\neqmap = "nothere.npz"\n', "does not exist")}
_CLIS = {"vehicle-agent": [sys.executable, "-m", "vehicle_agent.cli", "--can", "virtual:x", "--profile"],
         "hil sim": [sys.executable, "-m", "hil.cli", "sim", "circle", "--out", "x.mcap", "--profile"],
         "hil run": [sys.executable, "-m", "hil.cli", "run", "sysid", "--out", "x.mcap", "--profile"],
         "hil demo": [sys.executable, "-m", "hil.cli", "demo", "--manoeuvre", "sysid", "--profile"],
         "equilibrium": [sys.executable, "-m", "vehicle_agent.equilibrium", "--u", "2", "--beta-deg", "-30", "--r",
                         "2.8", "--profile"],
         "eqmap build": [sys.executable, "-m", "vehicle_agent.eqmap", "build", "--r", "2.8", "--out",
                         "x.npz", "--profile"],
         "hil fit": [sys.executable, "-m", "hil.cli", "fit", "/nonexistent/x.mcap", "--base"]}


@pytest.mark.parametrize("cli", sorted(_CLIS))
def test_a_bad_profile_file_exits_2_with_one_line(cli, tmp_path):
    kinds = sorted(_BAD)
    kind = kinds[sorted(_CLIS).index(cli) % len(kinds)]  # every CLI one kind, every kind several CLIs
    body, why = _BAD[kind]
    f = tmp_path / "car.toml"
    if body is not None:
        f.write_text(body)
    r = subprocess.run(_CLIS[cli] + [str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (cli, kind, r.stderr)
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert why in r.stderr and str(f) in r.stderr, r.stderr


def test_a_profile_whose_eqmap_is_another_cars_is_refused(tmp_path):
    """The map is matched to the car when a plan first asks for it (profiles imports nothing of eqmap)."""
    f = write_profile(tmp_path / "other.toml", SIM.with_(mu=0.9, name="other"), eqmap=str(eqmap.DEFAULT_MAP))
    prof = load_profile(str(f))
    with pytest.raises(eqmap.StaleMap, match="stale"):
        eqmap.map_for(prof.params)
    with pytest.raises(ProfileError, match="does not exist"):
        load_profile(str(write_profile(tmp_path / "gone.toml", SIM.with_(mu=0.9, name="gone"),
                                       eqmap=str(tmp_path / "missing.npz"))))


@pytest.mark.slow
def test_the_fast_reader_reads_what_the_careful_one_reads(sysid_log, tmp_path, monkeypatch):
    from hil.fit import logread

    fast = read_log(str(sysid_log))
    monkeypatch.setattr(logread, "_fast_messages", lambda path, wanted: None)
    slow = read_log(str(sysid_log))
    for k in ("t", "tau_cmd", "tau_meas", "omega", "gyro_z", "ax", "ay", "live"):
        assert np.array_equal(getattr(fast, k), getattr(slow, k), equal_nan=True), k
    assert fast.phase == slow.phase and fast.meta == slow.meta and fast.has_accel
    monkeypatch.undo()
    cut = tmp_path / "cut.mcap"  # a log whose writer died: no summary, the careful reader takes it
    cut.write_bytes(sysid_log.read_bytes()[: sysid_log.stat().st_size // 2])
    part = read_log(str(cut))
    assert 0.3 * fast.n < part.n < 0.7 * fast.n
    assert np.array_equal(part.omega, fast.omega[: part.n])


# ------------------------------------------------------------------ the sysid programs (pure)
def test_sysid_plan_is_under_three_minutes_and_ends_with_a_brake_and_a_stop():
    plan = manoeuvres.plan("sysid")
    assert plan.name == "sysid" and sum(s.duration for s in plan.segments) <= 180.0
    assert [s.kind for s in plan.segments[-2:]] == ["sysid", "stop"]
    assert plan.segments[-2].sysid.program == "brake" and plan.segments[-2].u == 0.0
    progs = {s.sysid.program for s in plan.segments if s.kind == "sysid"}
    assert progs == {"relay", "steps", "chirp", "pulse", "recover", "brake"}
    # plan overrides of the [sysid] table: a straight-only plan (the circle's hold_s is ignored here)
    short = manoeuvres.plan("sysid", hold_s=1.0, blocks=["straight"], straight={"amps": [0.3]})
    assert [s.sysid.program for s in short.segments[:-1]] == ["relay"] and short.segments[0].sysid.amp == 0.3
    with pytest.raises(manoeuvres.ParamsError, match="blocks"):
        manoeuvres.plan("sysid", blocks=["loop-the-loop"])


def test_sysid_programs_command_what_they_say():
    from vehicle_agent import controller as ctl
    from vehicle_agent import sysid

    def cmd(prog, u=2.0, r=0.0, t=0.0, z_u=0.0, z_r=0.0, r_prev=math.nan, u_ref=2.0, dur=10.0):
        seg = ctl.Segment("sysid", dur, u=u_ref, sysid=prog)
        s = ctl.ControllerState(t_seg=t, z_u=z_u, z_r=z_r, r_prev=r_prev)
        return sysid.command(seg, s, ctl.Measurement(u, r), 0.005)

    relay = sysid.Program("relay", amp=0.5, u_lo=1.0, u_hi=3.0)
    assert cmd(relay, u=0.5)[0] == (0.5,) * 4 and cmd(relay, u=3.5)[0] == (-0.5,) * 4
    assert cmd(relay, u=2.0, z_u=-1.0)[0] == (-0.5,) * 4  # inside the band: keeps braking
    tau, _, _ = cmd(sysid.Program("steps", amp=0.2, period=2.0, speed=sysid.SpeedLoop(c_max=0.0)), t=0.5)
    assert tau == (-0.2, 0.2, -0.2, 0.2)  # right wheels +: yaw to the left (r > 0)
    tau, _, _ = cmd(sysid.Program("steps", amp=0.2, period=2.0, speed=sysid.SpeedLoop(c_max=0.0)), t=1.5)
    assert tau == (0.2, -0.2, 0.2, -0.2)
    pulse = sysid.Program("pulse", amp=0.35, amp_max=0.8, rate=0.4, sign=-1.0, switch_r=2.4, lead=0.12, arm_r=1.8)
    tau, _, z_r = cmd(pulse, t=1.0, r=-1.0, r_prev=-0.99)
    assert tau == pytest.approx((0.75, -0.75, 0.75, -0.75)) and z_r < 0  # a CW entry, its differential grown
    assert cmd(pulse, t=5.0)[0][0] == pytest.approx(0.8)
    seg = ctl.Segment("sysid", 2.0, sysid=pulse)
    st = lambda z_r: ctl.ControllerState(z_r=z_r)
    assert not sysid.finished(seg, st(0.0), ctl.Measurement(2.0, -2.0))
    assert sysid.finished(seg, st(0.0), ctl.Measurement(2.0, -2.45))
    assert sysid.finished(seg, st(-5.0), ctl.Measurement(2.0, -1.9))  # spinning up fast: switch early
    assert not sysid.finished(seg, st(-5.0), ctl.Measurement(2.0, -1.5))  # not armed yet
    tau, _, _ = cmd(sysid.Program("recover", amp=0.45, k_r=0.4, speed=sysid.SpeedLoop(c_max=0.0)), r=3.0)
    assert tau == pytest.approx((0.45, -0.45, 0.45, -0.45))  # the damper opposes the yaw, bounded
    tau, _, _ = cmd(sysid.Program("brake", speed=sysid.SpeedLoop(kp=1.0, ki=0.0, c_max=0.4)), u=1.0, u_ref=0.0)
    assert tau == pytest.approx((-0.4,) * 4)


def test_relay_band_leaves_room_for_the_reversal():
    from vehicle_agent import sysid

    k = 4.0 / (SIM.Rw * SIM.m)
    lo, hi = sysid.relay_band(0.25, 0.7, 3.2, 2.8, k, SIM.T_m)
    over = k * 0.25 * (0.25 / 5.6 + 2 * SIM.T_m)
    assert lo == pytest.approx(0.7 + over) and hi == pytest.approx(3.2 - over)
    assert sysid.relay_band(0.7, 0.7, 3.2, 2.8, k, SIM.T_m) == pytest.approx((1.95, 1.95))  # too big a swing: the middle


@pytest.mark.slow
@pytest.mark.parametrize("car", [dict(mu=0.68, C_alpha=58.0, T_m=0.07, Iz=0.216),
                                 dict(mu=1.02, C_alpha=35.0, T_m=0.0175, Iz=0.144)])
def test_sysid_on_the_corner_cars_saturates_the_tyres_inside_the_envelope(car):
    """The no-CAN lockstep (plant + controller): the worst corners of the hidden-car box, by truth."""
    from hil import lockstep
    from vehicle_agent import model

    cfg = manoeuvres.load_params_file()
    plant = SIM.with_(**car)
    recs = lockstep.run(manoeuvres.plan("sysid", cfg, SIM), manoeuvres.controller_params(cfg, SIM),
                        lockstep.SimConfig(params=SIM, plant_params=plant, seed=1))
    X = np.array([r.x for r in recs])
    speed = np.hypot(X[:, 3], X[:, 4])
    beta = np.degrees(np.abs(np.arctan2(X[:, 4], X[:, 3])))[speed > 0.5]
    assert speed.max() < 3.6 and np.abs(X[:, 5]).max() < 3.5 and beta.max() < 35.0
    assert abs(X[-1, 3]) < 0.02 and abs(X[-1, 5]) < 0.01
    sat = sum(max(model.utilisation(plant, *model.tire_forces(plant, x[3], x[4], x[5], x[6:10]))) > 0.999
              for x in X[::2])
    assert sat * 0.01 > 1.0  # seconds at the friction limit: what identifies mu


def test_the_agent_refuses_what_it_cannot_fly_and_flies_the_rest(tmp_path):
    """A controller file without [sysid] (an older one) and a car without the circle's drift still start."""
    import can
    import tomli_w

    from hil.can_lockstep import LockstepLink
    from vehicle_agent.can_io import CanIO
    from vehicle_agent.clock import SimClock
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.odrive_driver import ODriveDriver

    cfg = manoeuvres.load_params_file()
    del cfg["sysid"]
    f = tmp_path / "old.toml"
    f.write_text(tomli_w.dumps(cfg))
    bus = can.Bus(interface="lockstep", channel=f"refuse-{id(f)}", receive_own_messages=False)
    try:
        low = SIM.with_(mu=0.70, name="low")  # no equilibrium at the circle's -20 deg (findings)
        agent = Agent(AgentConfig(params=low, controller_file=str(f)), CanIO(bus, ODriveDriver()),
                      LockstepLink(lambda m: None), SimClock(0.0))
        # the circle has no drift on this car: it flies the nearest feasible one (#12), announced in its notes
        assert set(agent.plans) == {"circle", "figure-eight"}
        assert any("not feasible" in n for n in agent.plans["circle"].notes)
        assert "no [sysid] table" in agent.plan_errors["sysid"]
    finally:
        bus.shutdown()
