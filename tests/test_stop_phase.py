"""Issue 19: a manoeuvre ends with the car at rest (vehicle_agent/stop_phase.py).

The pure law is checked on its own; the closed loop from the virtual car's
truth channel (hil/<vid>/truth in the MCAP), never from the agent's belief.
"""
from __future__ import annotations

import math

import pytest

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report, sideslip_traces
from hil.runlog import load_series
from protocol import keys
from protocol.mcap_log import read_messages
from vehicle_agent import controller as ctl
from vehicle_agent import manoeuvres
from vehicle_agent import stop_phase as sp
from vehicle_agent.params import SIM

SP = manoeuvres.controller_params().stop
DT = 0.005
REST = 0.05  # m/s
STOP_WITHIN_S = 2.5  # truth speed below REST this soon after the last hold ends (measured 1.56-1.65 s)


# ------------------------------------------------------------------ the pure law

def _fly(u0: float, r0: float, beta=math.nan, n: int = 2000, sp_=SP):
    """The law against a crude plant (u' = sum tau / (m R_w), r decays by the rear pair's moment)."""
    s, u, r = None, u0, r0
    trace = []
    for _ in range(n):
        s, tau = sp.step(sp_, s, u, r, beta, DT)
        trace.append((s.sub, u, r, tau))
        if s.sub == "idle":
            break
        u += sum(tau) / sp_.mass_rw * DT
        r += (-4.0 * r + 20.0 * (tau[3] - tau[2])) * DT
    return trace


def test_sub_phases_recover_brake_rest_idle_in_order_and_in_time():
    trace = _fly(2.0, 2.8)
    subs = [x[0] for x in trace]
    order = [k for i, k in enumerate(subs) if i == 0 or subs[i - 1] != k]
    assert order == ["recover", "brake", "rest", "idle"]
    t_brake = subs.index("brake") * DT
    assert t_brake < SP.recover_max_s
    # the brake ramp: about u / decel, then rest_s at rest
    assert len(trace) * DT == pytest.approx(t_brake + 2.0 / SP.decel + SP.rest_s, abs=0.45)
    assert trace[-1][3] == (0.0, 0.0, 0.0, 0.0)
    # while recovering the rear pair opposes r (RR - RL < 0 for r > 0), the speed is held
    sub, u, r, tau = trace[1]
    assert tau[3] - tau[2] < -0.3 and abs(sum(tau)) < 0.05


def test_braking_never_drives_the_car_backwards():
    """At every speed of brake/rest the torque opposes the motion and vanishes with it."""
    for sub in ("brake", "rest"):
        s = sp.StopState(sub, u_ref0=0.0)
        for k in range(-60, 61):
            u = k / 100
            _, tau = sp.step(SP, s, u, 0.0, math.nan, DT)
            total = sum(tau)
            assert total * u <= 1e-12, (sub, u, tau)
            assert abs(total) <= (SP.mass_rw * SP.decel + SP.tau_u_bar) * min(abs(u) / SP.fade_u, 1.0) + 1e-12
        _, tau = sp.step(SP, s, 0.0, 0.3, math.nan, DT)  # a gyro reading at rest moves no wheel
        assert tau == (0.0, 0.0, 0.0, 0.0)
    trace = _fly(0.8, 0.0)
    assert min(x[1] for x in trace) > -1e-3  # the crude plant stops, it does not reverse


def test_recovery_waits_for_beta_only_at_speed():
    s = sp.start(2.0)
    for _ in range(100):  # r fine, beta 20 deg: keep recovering (until recover_max_s)
        s, _ = sp.step(SP, s, 2.0, 0.0, math.radians(20), DT)
    assert s.sub == "recover"
    s = sp.start(0.3)
    for _ in range(int(SP.settle_s / DT) + 2):  # below beta_min_u beta is noise: not judged
        s, _ = sp.step(SP, s, 0.3, 0.0, math.radians(120), DT)
    assert s.sub == "brake"
    s = sp.start(2.0)
    for _ in range(int(SP.recover_max_s / DT) + 2):  # never inside the tolerances: brake anyway
        s, _ = sp.step(SP, s, 2.0, 1.0, math.nan, DT)
    assert s.sub == "brake"


def test_parameters_are_checked_against_the_friction_circle(tmp_path):
    cfg = manoeuvres.load_params_file()
    with pytest.raises(manoeuvres.ParamsError, match="half the friction circle"):
        manoeuvres.controller_params({**cfg, "stop": {**cfg["stop"], "decel": 5.0}})
    with pytest.raises(manoeuvres.ParamsError, match="half the friction circle"):  # fine on dry, not on ice
        manoeuvres.controller_params(cfg, SIM.with_(mu=0.3))
    with pytest.raises(manoeuvres.ParamsError, match="unknown keys in \\[stop\\]"):
        manoeuvres.controller_params({**cfg, "stop": {"decell": 2.0}})
    with pytest.raises(manoeuvres.ParamsError, match="from the vehicle profile"):
        manoeuvres.controller_params({**cfg, "stop": {"mass_rw": 1.0}})
    with pytest.raises(manoeuvres.ParamsError, match="must be > 0"):
        manoeuvres.controller_params({**cfg, "stop": {"fade_u": 0.0}})
    assert SP.mass_rw == pytest.approx(SIM.m * SIM.Rw) and SP.decel == 2.0


def test_the_stop_segment_ends_itself_and_reports_its_reference():
    plan = manoeuvres.plan("circle", hold_s=0.5)
    cp = manoeuvres.controller_params()
    k_stop = len(plan.segments) - 1
    s = ctl.ControllerState(seg=k_stop)
    u = 2.0
    for k in range(int(plan.segments[-1].duration / DT)):
        s, tau = ctl.step(cp, plan, s, ctl.Measurement(u, 0.0), DT)
        if s.done:
            break
        if k == 40:
            assert ctl.phase(plan, s) == "stop" and 0 < ctl.reference(plan, s)[0] <= 2.0
        u = max(u + sum(tau) / cp.stop.mass_rw * DT, 0.0)
    assert s.done and ctl.phase(plan, s) == "idle" and k * DT < 3.5 < plan.segments[-1].duration


# ------------------------------------------------------------- closed loop, truth

def _truth(path):
    return [d for _, _, _, d in read_messages(str(path), topics=[keys.hil_truth_key("car0")])]


def _states(path):
    return [d for _, _, _, d in read_messages(str(path), topics=[keys.telemetry_key("car0", "state")])]


def check_ends_at_rest(path, t_from: float, within_s: float = STOP_WITHIN_S) -> dict:
    """From the truth: at rest within within_s of t_from and for good, no reversing, no spin,
    zero torque on every axis at the end."""
    truth = _truth(path)
    m = metrics.stop_summary(truth, round(t_from * 1e9), rest_speed=REST)
    assert m["t_rest_s"] is not None and m["t_rest_s"] <= within_s, m
    assert m["at_rest_for_good"], m
    assert m["u_min"] > -0.01, m  # never reverses
    assert m["turn_deg"] < 90.0, m
    assert truth[-1]["tau_cmd"] == [0.0] * 4 and max(abs(x) for x in truth[-1]["tau"]) < 1e-6
    return {"t_rest": m["t_rest_s"], "turn_deg": m["turn_deg"]}


def _hold_end(states) -> float:
    holds = [s["t_ns"] / 1e9 for s in states if s["phase"] == "hold"]
    return holds[-1] + 0.005


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both manoeuvres in lockstep (hil run), with short holds, and an operator stop in a hold."""
    d = tmp_path_factory.mktemp("stop")
    out = {}
    for scen, hold in (("circle", 2.5), ("figure-eight", 2.0)):
        p = d / f"{scen}.mcap"
        replies = LockstepRun(RunConfig(scenario=scen, seed=4, plan_overrides={"hold_s": hold}), out=str(p)).run()
        assert all(ok for _, ok, _ in replies), replies
        out[scen] = p
    p = d / "cmd-stop.mcap"
    run = LockstepRun(RunConfig(scenario="circle", seed=5, plan_overrides={"hold_s": 10.0}), out=str(p))
    hook = run.injector.on_control

    def on_control(t):  # `ground-station cmd stop` 1.5 s into the hold
        if abs(t - 5.6) < 1e-9:
            run.link.submit("stop", t)
        hook(t)

    run.injector.on_control = on_control
    out["cmd-stop"] = (p, run.run())
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scen", ["circle", "figure-eight"])
def test_manoeuvre_ends_at_rest_from_the_truth(runs, scen):
    path = runs[scen]
    states = _states(path)
    res = check_ends_at_rest(path, _hold_end(states))
    # the agent: the stop phase, then idle with the supervisor armed at zero torque
    phases = [s["phase"] for s in states]
    assert phases[phases.index("stop"):][-1] == "idle" and states[-2]["safety_state"] == "armed"
    assert 1.0 < res["t_rest"] < STOP_WITHIN_S


@pytest.mark.slow
def test_operator_stop_in_a_drift_brings_the_car_to_rest(runs):
    path, replies = runs["cmd-stop"]
    stop = [r for r in replies if r[0] == "stop"]
    assert stop and stop[0][1] and "controlled stop" in stop[0][2]
    states = _states(path)
    at = {round(s["t_ns"] / 1e6): s["phase"] for s in states}
    assert at[5595] == "hold" and at[5600] == "stop"  # it was drifting; the stop began in that very period
    res = check_ends_at_rest(path, 5.6)
    assert res["turn_deg"] < 45.0
    # the stop ran under running's limits, then the supervisor's ramp from ~0 to armed
    during = {s["safety_state"] for s in states if 5.6 <= s["t_ns"] / 1e9 < 5.6 + res["t_rest"]}
    assert during == {"running"} and states[-2]["safety_state"] == "armed" and states[-2]["phase"] == "idle"
    # the run ended tail_s after the manoeuvre, not after the 10 s hold it was planned with
    assert states[-1]["t_ns"] / 1e9 < 5.6 + 3.5


@pytest.mark.slow
def test_report_plot_masks_sideslip_near_standstill(runs, tmp_path):
    s = load_series(str(runs["circle"]))
    tr = sideslip_traces(s)
    slow = metrics.moving_mask(s) == 0
    assert slow.sum() > 200  # the start and the end at rest
    for label in ("beta truth", "UKF", "UKF lo", "integrator"):
        assert all(math.isnan(x) for x in tr[label][slow]), label
        assert all(math.isfinite(x) for x in tr[label][~slow & (s.t > 2.0)]), label
    out = tmp_path / "p.png"
    report(str(runs["circle"]), plot_out=str(out))
    assert out.stat().st_size > 10_000
