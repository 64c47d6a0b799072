"""Issue 12: the robust drift hold -- its law (pure, fast), the feasibility rule, and closed loops on cars
that are not the model (UKF in the loop, over CAN)."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report
from hil.runlog import load_series
from protocol.mcap_log import read_messages
from vehicle_agent import controller as ctl
from vehicle_agent import equilibrium as eq
from vehicle_agent import manoeuvres
from vehicle_agent import robust_hold as rh
from vehicle_agent.feasible import R_MARGIN, R_TOL, edge_at, grip_table, nearest_drift
from vehicle_agent.params import SIM, with_overrides

DT = 0.005
RP = rh.robust_params(manoeuvres.load_params_file())
CP = manoeuvres.controller_params()


def _plan(name="figure-eight", p=SIM, **over):
    return manoeuvres.plan(name, p=p, **over)


def _at_hold(plan, k=None):
    """A robust state at the start of the plan's first hold (or segment k), the command at tau*."""
    k = k if k is not None else next(i for i, s in enumerate(plan.segments) if s.kind == "hold")
    seg = plan.segments[k]
    return rh.RobustState(inner=ctl.ControllerState(seg=k, tau_c=seg.tau_star), plan=plan), seg


def _meas(seg, db_deg=0.0, dr=0.0, du=0.0, std_deg=2.0):
    return ctl.Measurement(seg.u + du, seg.r + dr, seg.beta + math.radians(db_deg), math.radians(std_deg))


# ----------------------------------------------------------------- design
@pytest.mark.parametrize("name", ["circle", "figure-eight"])
def test_design_is_stable_and_the_mirror_is_the_mirrored_design(name):
    plan = _plan(name)
    ds = rh.design_plan(plan, SIM, RP, DT)
    holds = [d for d in ds if d is not None]
    assert len(holds) == (2 if name == "figure-eight" else 1)
    d = holds[0]
    assert np.array(d.K).shape == (4, 10)
    assert 0.8 < d.decay < 10.0  # the slowest mode decays at ~1 /s (s_beta_deg 0.3, s_zbeta_deg 0.3)
    # the ladder: the same drift at smaller |r|, each rung an equilibrium of the nominal model with its own gain
    assert [round(abs(r), 2) for r, _, _ in d.ladder] == [2.7, 2.6, 2.5, 2.4, 2.3, 2.2]
    for r, tau, K in d.ladder:
        assert np.max(np.abs(rh._f(SIM, np.array([d.u, d.beta, r]), np.array(tau)))) < 1e-5
        assert np.array(K).shape == (4, 10)
    tau_mid, K_mid = d.at(math.copysign(2.65, d.r))
    (r0, t0, k0), (_, t1, _) = d.ladder[0], d.ladder[1]
    assert np.allclose(tau_mid, 0.5 * (np.array(t0) + np.array(t1)))
    assert d.gain(d.r) == d.K and d.gain(r0) == k0
    A, B = rh.linearise(SIM, d.u, d.beta, d.r, d.tau_star)
    assert np.max(np.abs(rh._f(SIM, np.array([d.u, d.beta, d.r]), np.array(d.tau_star)))) < 1e-5  # an equilibrium
    assert np.max(np.real(np.linalg.eigvals(A))) > 1.0  # open loop unstable, as the findings say
    if name == "figure-eight":
        direct = rh.design(SIM, d.u, -d.beta, -d.r, eq.mirror_tau(d.tau_star), RP, DT)
        assert np.allclose(holds[1].K, direct.K, atol=1e-6 * np.max(np.abs(direct.K)))
        assert holds[1].tau_star == eq.mirror_tau(d.tau_star) and holds[1].r == -d.r
        assert [r for r, _, _ in holds[1].ladder] == [-r for r, _, _ in d.ladder]


# ----------------------------------------------------------------- the law, step by step
def test_lq_law_at_its_equilibrium_keeps_the_feedforward():
    plan = _plan()
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, mode="lq", beta_ref=seg.beta)
    for _ in range(20):
        s, tau = rh.step(RP, CP, ds, s, _meas(seg), DT)
    assert s.mode == "lq" and s.events == ()
    assert max(abs(a - b) for a, b in zip(tau, seg.tau_star)) < 1e-9


def test_handover_near_the_reference_is_bumpless_and_announced():
    plan = _plan()
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, inner=replace(s.inner, t_seg=0.3), grip_checked=True)
    tau_prev = s.inner.tau_c
    s, tau = rh.step(RP, CP, ds, s, _meas(seg, db_deg=1.5, dr=0.05), DT)
    assert s.mode == "lq" and any("engaged" in t for _, t in s.events)
    s, tau = rh.step(RP, CP, ds, s, _meas(seg, db_deg=1.5, dr=0.05), DT)
    assert max(abs(a - b) for a, b in zip(tau, tau_prev)) <= 2 * CP.slew * DT + 1e-12
    # a beta error makes the law move the torques (the paper's hold would not: it is open in beta)
    for _ in range(40):
        s, tau = rh.step(RP, CP, ds, s, _meas(seg, db_deg=1.5), DT)
    assert max(abs(a - b) for a, b in zip(tau, seg.tau_star)) > 0.02


def test_no_handover_far_from_the_reference_while_beta_still_moves():
    plan = _plan()
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, grip_checked=True)
    far = s
    for _ in range(int(2.0 / DT)):  # settled, but 12 deg off: another drift, not a capture to hand over
        far, _ = rh.step(RP, CP, ds, far, _meas(seg, db_deg=12.0), DT)
        assert far.mode == "paper"
    n = int(1.5 / DT)
    for k in range(n):  # beta moving at 12 deg/s: never "near" (> 3 deg off), never "settled"
        s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=22.0 - 12.0 * k * DT), DT)
        assert s.mode == "paper"
    for k in range(int(0.3 / DT)):  # settled 4 deg off after settle_s: hand over, with a ramp
        s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=4.0), DT)
        if s.mode == "lq":
            break
    assert s.mode == "lq"
    b0 = s.beta_ref
    s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=4.0), DT)
    assert abs(abs(s.beta_ref - b0) - math.radians(RP.ramp_deg_s) * DT) < 1e-12  # ramping towards beta*


def test_a_capture_that_does_not_slide_gets_one_more_pulse_once():
    """More grip than the profile: the pulse ends at switch_r with beta a third of beta*, the paper's hold
    sits in a grip turn. At kick_after_s the pulse's differential torque comes back (slew-limited, no
    handover meanwhile) for at most kick_max_s, once per hold; a capture that slides never gets it."""
    plan = _plan("circle")
    ds = rh.design_plan(plan, SIM, RP, DT)
    s0, seg = _at_hold(plan)
    s0 = replace(s0, grip_checked=True)
    stuck = _meas(seg, db_deg=-0.7 * math.degrees(seg.beta), dr=-1.0)   # beta = 0.3 beta*, r 1.8
    s, kicked_at, taus = s0, None, []
    for k in range(int(2.0 / DT)):
        s, tau = rh.step(RP, CP, ds, s, stuck, DT)
        taus.append(tau)
        if any("pulsing again" in t for _, t in s.events):
            assert kicked_at is None, "a second kick in the same hold"
            kicked_at = k * DT
        assert s.mode == "paper"
    assert kicked_at == pytest.approx(RP.kick_after_s, abs=2 * DT)
    d = math.copysign(CP.pulse.diff, seg.r)
    i_end = int(round((RP.kick_after_s + RP.kick_max_s) / DT)) - 2  # the kick's last period
    pulse = (-d, d, -d, d)
    before = taus[int(round(RP.kick_after_s / DT)) - 3]
    assert max(abs(a - b) for a, b in zip(before, pulse)) > 0.05          # the paper's hold command
    assert max(abs(a - b) for a, b in zip(taus[i_end], pulse)) < 1e-9      # the pulse's, reached at the slew limit
    assert max(abs(a - b) for a, b in zip(taus[i_end + 40], pulse)) > 0.02  # and the hold's again after it
    assert s.kick_t == math.inf
    # a healthy capture (beta at 80 % of beta* and moving in) is never kicked
    s = s0
    for k in range(int(1.0 / DT)):
        s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=-0.2 * math.degrees(seg.beta)), DT)
        assert not any("pulsing again" in t for _, t in s.events)


@pytest.mark.parametrize("how", ["estimator-off", "huge-std"])
def test_fallback_to_the_paper_law_on_a_bad_estimate(how):
    plan = _plan()
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, inner=replace(s.inner, t_seg=0.3), grip_checked=True)
    s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=1.0), DT)
    assert s.mode == "lq"
    bad = (ctl.Measurement(seg.u, seg.r + 0.1) if how == "estimator-off"
           else ctl.Measurement(seg.u, seg.r + 0.1, seg.beta, math.radians(30.0)))
    s, tau = rh.step(RP, CP, ds, s, bad, DT)
    assert s.mode == "fallback"
    assert [lv for lv, t in s.events if "falls back to the paper's open-beta law" in t] == ["warn"]
    # from then on it is the paper's law, bit for bit, and it does not announce itself again
    inner = s.inner
    for _ in range(50):
        s, tau = rh.step(RP, CP, ds, s, bad, DT)
        inner, tau_p = ctl.step(CP, plan, inner, bad, DT)
        assert tau == tau_p and s.events == ()


def test_estimator_off_from_the_start_flies_exactly_the_paper_law():
    plan = _plan()
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, cs = rh.start(plan), ctl.ControllerState()
    rng = np.random.default_rng(3)
    warned = 0
    for k in range(int(sum(g.duration for g in plan.segments) / DT)):
        m = ctl.Measurement(2.0 + 0.01 * rng.standard_normal(), 2.8 * math.sin(0.3 * k * DT))
        s, tau = rh.step(RP, CP, ds, s, m, DT)
        cs, tau_p = ctl.step(CP, plan, cs, m, DT)
        assert tau == tau_p
        warned += len(s.events)
    assert warned == 2  # one fallback event per hold


def test_saturation_with_the_error_there_moves_the_reference_and_says_feasible():
    plan = _plan("circle")
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, inner=replace(s.inner, t_seg=0.3), grip_checked=True)
    s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=1.0), DT)
    assert s.mode == "lq"
    texts = []
    for _ in range(int(3.0 / DT)):  # a car that never follows: the law saturates, the error stays
        s, _ = rh.step(RP, CP, ds, s, _meas(s.plan.segments[seg_index(s)], db_deg=-3.0, dr=-0.2), DT)
        texts += [t for _, t in s.events]
    r_flown = rh.reference(s)[2]
    assert sum("not feasible" in t for t in texts) == 1
    # same sign, smaller |r|: one governor_step per sat_s of saturation with the error there
    steps = round((seg.r - r_flown) / RP.governor_step)
    assert steps >= 3 and abs(seg.r - steps * RP.governor_step - r_flown) < 1e-9
    for _ in range(int(6.0 / DT)):  # and never more than governor_max_drop
        s, _ = rh.step(RP, CP, ds, s, _meas(s.plan.segments[seg_index(s)], db_deg=-3.0, dr=-0.2), DT)
    assert rh.reference(s)[2] == pytest.approx(seg.r - RP.governor_max_drop)
    assert rh.reference(s)[:2] == (seg.u, seg.beta)  # same u and beta


def seg_index(s):
    return s.inner.seg


@pytest.mark.parametrize("grip, moved", [(0.85, True), (1.0, False), (0.97, False)])
def test_grip_check_moves_r_only_where_even_a_generous_grip_cannot_hold_it(grip, moved):
    plan = _plan("circle")
    ds = rh.design_plan(plan, SIM, RP, DT)
    s, seg = _at_hold(plan)
    s = replace(s, inner=replace(s.inner, t_seg=RP.grip_check_s))
    s, _ = rh.step(RP, CP, ds, s, _meas(seg, db_deg=-12.0, dr=0.5), DT, grip=grip)
    r = rh.reference(s)[2]
    if moved:
        assert any("feasible" in t and "grip" in t for _, t in s.events)
        assert abs(r - (edge_at(ds[seg_index(s)].grip, grip) - R_MARGIN)) < 1e-9 and r < 2.7
    else:
        assert r == seg.r and not s.events


# ----------------------------------------------------------------- feasibility rule
def test_nearest_drift_keeps_u_and_beta_and_changes_r_least():
    p = SIM.with_(mu=0.72)
    u, b, r = 2.0, math.radians(-20.0), 2.8
    with pytest.raises(eq.InfeasibleEquilibrium):
        eq.solve(u, b, r, p)
    e = nearest_drift(u, b, r, p)
    assert (e.u, e.beta) == (u, b) and 2.5 < e.r < 2.75 and e.residual < 1e-6
    with pytest.raises(eq.InfeasibleEquilibrium):  # R_MARGIN (+ the bisection tolerance) closer is not feasible
        eq.solve(u, b, e.r + R_MARGIN + R_TOL, p)
    assert nearest_drift(u, b, r, SIM).r == r  # where it exists, the commanded one
    assert nearest_drift(u, -b, -r, p).r == pytest.approx(-e.r, abs=1e-9)  # the mirror
    t = grip_table(u, b, r, SIM)
    assert t[-1] == (1.0, 2.8) and all(r0 <= r1 for (_, r0), (_, r1) in zip(t, t[1:]))


def test_plan_on_a_profile_without_the_drift_flies_the_nearest_one():
    p = SIM.with_(mu=0.8, name="low-grip")
    plan = _plan("circle", p=p)  # used to raise InfeasibleEquilibrium at start-up
    hold = next(s for s in plan.segments if s.kind == "hold")
    assert 2.6 < hold.r < 2.8 and hold.beta == math.radians(-20.0)
    assert len(plan.notes) == 1 and "not feasible" in plan.notes[0] and "low-grip" in plan.notes[0]
    assert _plan("figure-eight", p=p).notes == ()  # -30 deg exists at mu 0.8


# ----------------------------------------------------------------- closed loop, UKF over CAN
def _run(tmp, scenario, plant=None, controller="robust", **kw):
    out = tmp / f"{scenario}-{controller}-{json.dumps(plant or {}, sort_keys=True)}.mcap"
    pp = with_overrides(SIM, plant) if plant else None
    replies = LockstepRun(RunConfig(scenario=scenario, seed=11, plant_params=pp, controller=controller,
                                    log_frames=False, **kw), out=str(out)).run()
    assert all(ok for _, ok, _ in replies), replies
    _, tab = report(str(out))
    events = [d for _, sch, _, d in read_messages(str(out)) if sch == "drift.Event"]
    states = [d for _, sch, _, d in read_messages(str(out)) if sch == "drift.State"]
    return tab, load_series(str(out)), events, states


def _end_error_deg(s):
    """|beta - beta_ref| at the end of every hold (truth against the reference the agent published)."""
    hold = np.array([p == "hold" for p in s.phase])
    ends = [i - 1 for i in range(1, len(hold)) if hold[i - 1] and not hold[i]]
    return [abs(math.degrees(s.beta[i] - s.ref_beta[i])) for i in ends]


MISMATCHED = [("figure-eight", {"mu": 0.8}), ("figure-eight", {"mu": 0.9, "C_alpha": 55.0}),
              ("figure-eight", {"C_alpha": 37.0}), ("circle", {"mu": 0.9, "C_alpha": 55.0})]


@pytest.fixture(scope="module")
def mismatched_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("robust")
    return {(sc, json.dumps(pl)): _run(d, sc, pl, plan_overrides={"hold_s": 5.0}) for sc, pl in MISMATCHED}


@pytest.mark.slow
@pytest.mark.parametrize("scenario, plant", MISMATCHED)
def test_robust_holds_the_commanded_drift_on_a_mismatched_car(mismatched_runs, scenario, plant):
    tab, s, events, _ = mismatched_runs[(scenario, json.dumps(plant))]
    assert metrics.meets_paper(tab, scenario) == []
    assert max(_end_error_deg(s)) < 1.0  # at the commanded beta, not a neighbour drift
    assert float(np.max(np.abs(s.ref_r[np.array(s.phase) == "hold"]))) == 2.8  # reference not moved
    assert not any("feasible" in e["text"] for e in events)
    assert sum("robust hold engaged" in e["text"] for e in events) == (2 if scenario == "figure-eight" else 1)


@pytest.mark.slow
def test_paper_law_misses_the_same_mismatched_car(tmp_path):
    """The before of the previous test: the open-beta law holds u and r but beta settles 5-10 deg off."""
    tab, s, _, _ = _run(tmp_path, "figure-eight", {"mu": 0.8}, controller="paper", plan_overrides={"hold_s": 5.0})
    assert tab["beta_rmse_deg"] > 5.0 and min(_end_error_deg(s)) > 3.0


@pytest.mark.slow
def test_infeasible_drift_moves_the_reference_without_a_fault(tmp_path):
    """circle (2 m/s, -20 deg, 2.8 rad/s) does not exist at mu 0.8 (equilibrium CLI exit 1)."""
    assert eq.main(["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--param", "mu=0.8"]) == 1
    tab, s, events, states = _run(tmp_path, "circle", {"mu": 0.8})  # the full 20 s hold: the governor takes time
    feas = [e for e in events if "feasible" in e["text"] and e["source"] == "controller"]
    assert len(feas) == 1
    hold_r = [st["ref"]["r"] for st in states if st["phase"] == "hold"]
    # moved, same direction; the nearest feasible drift is r 2.72 (feasible.nearest_drift), the saturation
    # governor is conservative and may step further, never more than governor_max_drop
    assert hold_r[0] == 2.8 and 2.8 - rh.RobustParams().governor_max_drop - 1e-9 <= hold_r[-1] <= 2.75
    assert all(st["ref"]["beta"] == pytest.approx(math.radians(-20.0)) for st in states if st["phase"] == "hold")
    assert not any(st["safety_state"] == "faulted" for st in states)
    assert max(_end_error_deg(s)) < 1.0, _end_error_deg(s)  # holding the drift it flies
    assert tab["beta_rmse_deg"] < 2.0  # scored against the reference flown (hil report uses the logged ref)


@pytest.mark.slow
def test_agent_starts_on_a_profile_without_the_circle_drift_and_says_so(tmp_path):
    p = SIM.with_(mu=0.8, name="mu08")
    out = tmp_path / "p.mcap"
    LockstepRun(RunConfig(scenario="circle", seed=2, params=p, plan_overrides={"hold_s": 2.0}, log_frames=False),
                out=str(out)).run()
    events = [d["text"] for _, sch, _, d in read_messages(str(out)) if sch == "drift.Event"]
    assert any("not feasible on profile 'mu08'" in t for t in events)
    refs = [d["ref"]["r"] for _, sch, _, d in read_messages(str(out)) if sch == "drift.State" and d["phase"] == "hold"]
    assert refs and all(2.5 < r < 2.8 for r in refs), (min(refs), max(refs))


def test_set_params_switches_the_controller_and_refuses_bad_values():
    run = LockstepRun(RunConfig(scenario="circle", estimator="none"))
    try:
        ag = run.agent
        assert ag.cfg.controller == "robust"
        assert ag._set_params({"controller": "paper"}) == (True, "set-params: {'controller': 'paper'}")
        assert ag.cfg.controller == "paper"
        ok, why = ag._set_params({"controller": "pid"})
        assert not ok and "robust" in why
    finally:
        run.agent_bus.shutdown()
        run.car_bus.shutdown()


def test_replay_takes_the_controller_from_the_metadata_and_old_logs_are_paper():
    from pathlib import Path

    from hil import replay as R

    log = R.open_log(str(Path(__file__).parent / "data" / "circle.mcap"))
    assert log.meta["controller"] == "robust"  # the golden logs fly the default
    assert R.agent_config(log, R.ReplayOptions())[0]["controller"] == "robust"
    log.meta = {k: v for k, v in log.meta.items() if k != "controller"}  # a log from before issue 12
    cfg, notes = R.agent_config(log, R.ReplayOptions())
    assert cfg["controller"] == "paper" and any("'controller'" in n for n in notes)
    assert R.agent_config(log, R.ReplayOptions(controller="robust"))[0]["controller"] == "robust"
