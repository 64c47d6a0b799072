"""Property tests for the safety supervisor (hypothesis, bounded).

For any sequence of inputs (torques including NaN/inf/huge, random verbs,
random faults, random and occasionally backwards time steps):

* the output is finite and |tau| <= tau_max, always;
* torque is non-zero only in running or stopping;
* in running the rate limit |d tau| <= rate_max * dt holds exactly;
* the only steps that break the rate limit move every wheel toward zero
  without overshoot: the stop ramp (bounded by the slope that lands on zero
  at its deadline) or a step to zero together with a fault, e-stop, shutdown
  or stop-done event;
* once faulted the output is zero with axes idle until an accepted reset;
* the event log chains the states exactly (every change is explained);
* an e-stop input gives zero torque in that very step.
"""
from __future__ import annotations

import dataclasses
import math
import random

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vehicle_agent import safety as S
from vehicle_agent.safety import Kind, SafetyInputs, State

EPS = 1e-9
NAN, INF = float("nan"), float("inf")
SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# The sequences come from a random.Random seeded by hypothesis rather than from
# per-field strategies (or st.randoms()): hypothesis biases every choice toward
# its boundary options, which made nearly every sequence hit a latching fault
# in its first steps and never reach running. A seeded Random gives controlled
# frequencies (a failure reports its seed, so it replays exactly); the
# per-sequence "storminess" spans calm runs (reach running, one fault) to
# stormy ones (faults, resets and re-arms interleaved).
VERBS = ["arm", "start", "arm", "start", "start", "stop", "disarm", "reset", "reset", "bogus"]
TROUBLES = ["nan_tau", "link", "link", "imu", "imu", "jump", "cks", "cks", "merr", "hb", "loop",
            "env", "env", "estop", "estop_verb", "stall"]
SPECIAL_TORQUES = [0.0, 0.8, -0.8, 1.2, 5.0, -1e300, 1e300]


def torque(rnd) -> float:
    return rnd.choice(SPECIAL_TORQUES) if rnd.random() < 0.15 else rnd.uniform(-1.5, 1.5)


def step_spec(rnd, storm: float) -> dict:
    trouble = rnd.choice(TROUBLES) if rnd.random() < storm else "none"
    tau = [torque(rnd) for _ in range(4)]
    if trouble == "nan_tau":
        tau[rnd.randrange(4)] = rnd.choice([NAN, INF, -INF])
    if trouble == "estop_verb":
        commands: tuple = ("estop",)
    elif rnd.random() < 0.25:
        commands = tuple(rnd.choice(VERBS) for _ in range(rnd.choice([1, 1, 2])))
    else:
        commands = ()
    env = trouble == "env"
    return {
        "dt": rnd.choice([0.07, 0.3, 0.7]) if trouble == "stall"
        else rnd.choice([0.0, 0.001, 0.005, 0.005, 0.005, 0.005, 0.01, 0.02]),
        "tau": tuple(tau),
        "commands": commands,
        "link_age": rnd.choice([0.49, 0.51, 0.6, 2.0, None]) if trouble == "link" else 0.0,
        "imu_age": rnd.choice([0.051, 0.2, None]) if trouble == "imu" else 0.0,
        "jump": trouble == "jump",
        "cks": rnd.choice([1, 3]) if trouble == "cks" else 0,
        "merr": (0, 0, 4, 0) if trouble == "merr" else (0, 0, 0, 0),
        "hb_age": rnd.choice([(0.0, 0.0, 0.07, 0.0), (None,) * 4]) if trouble == "hb" else (0.0,) * 4,
        "loop": rnd.choice(["one_off", "all_off", "all_on"]) if trouble == "loop" else "follow",
        "r": rnd.choice([5.5, -7.0, NAN]) if env else rnd.choice([0.0, 2.8, -4.9]),
        "beta": rnd.choice([-1.2, INF, 0.0]) if env else rnd.choice([0.0, -0.35, 0.5]),
        "speed": rnd.choice([4.5, 2.0]) if env else rnd.choice([0.0, 0.3, 2.0, 3.9]),
        "estop": trouble == "estop",
        "shutdown": False,
    }


@st.composite
def sequences(draw, min_size: int, max_size: int) -> list[dict]:
    rnd = random.Random(draw(st.integers(0, 2**32 - 1)))
    storm = draw(st.sampled_from([0.005, 0.02, 0.08, 0.3]))
    n = rnd.randint(min_size, max_size)
    specs = [step_spec(rnd, storm) for _ in range(n)]
    # shutdown and a backwards clock latch for good: at most once each, in some sequences
    for what in ("shutdown", "clock"):
        if rnd.random() < 0.2:
            at = rnd.randrange(n)
            specs[at] = dict(specs[at], shutdown=True) if what == "shutdown" else dict(specs[at], dt=-0.01)
    return specs


limits = st.sampled_from([
    S.SafetyLimits(),
    S.SafetyLimits(tau_max=1.2),                      # hardware: stop ramp steeper than rate_max
    S.SafetyLimits(tau_max=1.2, rate_max=1.0, stop_ramp_s=0.05),
    S.SafetyLimits(rate_max=50.0, link_timeout=0.1, motor_hb_timeout=0.5),
])


def build(spec: dict, t: float, axes_req: bool) -> SafetyInputs:
    age = lambda a: None if a is None else t - a  # noqa: E731
    loop = {"follow": (axes_req,) * 4, "one_off": (axes_req, axes_req, False, axes_req),
            "all_off": (False,) * 4, "all_on": (True,) * 4}[spec["loop"]]
    return SafetyInputs(
        t=t, tau_request=spec["tau"], link_alive_t=age(spec["link_age"]), imu_last_valid_t=age(spec["imu_age"]),
        imu_counter_jump=spec["jump"], imu_checksum_errors=spec["cks"], motor_error=spec["merr"],
        motor_hb_t=tuple(age(a) for a in spec["hb_age"]), axis_closed_loop=loop, r=spec["r"],
        beta_est=spec["beta"], speed=spec["speed"], estop=spec["estop"], commands=spec["commands"],
        shutdown=spec["shutdown"],
    )


ZERO_JUMP_KINDS = {Kind.ESTOP, Kind.MOTOR, Kind.TORQUE, Kind.CLOCK, Kind.SHUTDOWN, Kind.STOP_DONE}


def check_step(sup0: S.SupervisorState, inp: SafetyInputs, sup1: S.SupervisorState, out: S.SafetyOutput,
               lim: S.SafetyLimits) -> None:
    tau0, tau1 = sup0.tau, out.tau
    assert sup1.tau == tau1 and sup1.state is out.state
    # clamp and finiteness
    assert all(math.isfinite(x) and abs(x) <= lim.tau_max for x in tau1), tau1
    # torque only while running/stopping; idle axes carry zero
    if out.state not in (State.RUNNING, State.STOPPING):
        assert tau1 == (0.0, 0.0, 0.0, 0.0)
    assert out.axes_closed_loop == (out.state in (State.ARMED, State.RUNNING, State.STOPPING))
    # event chain: every event starts where the previous ended, and ends at the output state
    cur = sup0.state
    for e in out.events:
        assert e.from_state is cur, (e, cur)
        if e.from_state is not e.to_state:
            assert e.reason and e.kind
        cur = e.to_state
    assert cur is out.state
    # faulted is left only through an accepted reset
    for e in out.events:
        if e.from_state is State.FAULTED and e.to_state is not State.FAULTED:
            assert e.verb == "reset" and e.kind == Kind.COMMAND and e.to_state is State.DISARMED
        if e.to_state is State.RUNNING and e.from_state is not State.RUNNING:
            assert e.verb == "start"
    if inp.estop:
        assert tau1 == (0.0, 0.0, 0.0, 0.0) and out.state is State.FAULTED
    # rate limit
    accepted_time = sup1.t == inp.t
    dt = (inp.t - sup0.t) if (accepted_time and sup0.t is not None) else 0.0
    assert dt >= 0.0
    d = lim.rate_max * dt
    kinds = {e.kind for e in out.events}
    for a, b in zip(tau0, tau1):
        if abs(b - a) <= d + EPS:
            continue
        # a larger change must move toward zero without crossing it, and never while running
        assert out.state is not State.RUNNING, (a, b, d)
        assert abs(b) <= abs(a) + EPS and (b == 0.0 or math.copysign(1, a) == math.copysign(1, b))
        if out.state is State.STOPPING:
            # the ramp: at most the slope that lands on zero at the deadline
            slope_dt = abs(a) * dt / (sup1.stop_deadline - sup0.t)
            assert abs(b - a) <= max(d, slope_dt) + EPS, (a, b, d, slope_dt)
        else:
            assert b == 0.0 and kinds & ZERO_JUMP_KINDS, (a, b, kinds)
            if kinds <= {Kind.STOP_DONE, Kind.REFUSED} and sup0.state is State.STOPPING:
                # a ramp that simply ran out: its last step obeys the ramp bound too
                slope_dt = abs(a) * dt / max(sup0.stop_deadline - sup0.t, EPS)
                assert abs(b - a) <= max(d, slope_dt) + EPS, (a, b, d, slope_dt)
    # a stop never outlives its deadline
    if out.state is State.STOPPING:
        assert inp.t < sup1.stop_deadline


@SETTINGS
@given(lim=limits, specs=sequences(30, 150))
def test_invariants_hold_for_any_input_sequence(lim, specs):
    sup = S.initial()
    t = 0.0
    axes_req = False
    latched = False
    shut = False
    for spec in specs:
        t += spec["dt"]
        inp = build(spec, t, axes_req)
        sup1, out = S.step(sup, inp, lim)
        check_step(sup, inp, sup1, out, lim)
        reset_ok = any(e.verb == "reset" and e.from_state is State.FAULTED and e.to_state is State.DISARMED
                       for e in out.events)
        if latched and not reset_ok:
            assert out.state is State.FAULTED and out.tau == (0.0,) * 4 and not out.axes_closed_loop
        latched = out.state is State.FAULTED
        shut = shut or inp.shutdown
        if shut:
            assert out.state in (State.DISARMED, State.FAULTED)
        axes_req = out.axes_closed_loop
        sup = sup1


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lim=limits, specs=sequences(1, 40))
def test_step_is_pure(lim, specs):
    sup = S.initial()
    t = 0.0
    for spec in specs:
        t += spec["dt"]
        inp = build(spec, t, sup.state in (State.ARMED, State.RUNNING, State.STOPPING))
        a = S.step(sup, inp, lim)
        b = S.step(sup, inp, lim)
        assert a[0] == b[0] and a[1].tau == b[1].tau and a[1].events == b[1].events
        sup = a[0]


@SETTINGS
@given(
    lim=limits,
    pattern=st.lists(st.sampled_from([0.002, 0.005, 0.005, 0.01, 0.02]), min_size=1, max_size=8),
    tau=st.tuples(*[st.floats(-2.0, 2.0)] * 4),
    n_before=st.integers(5, 60),
    cause=st.sampled_from(["imu", "envelope", "stop", "disarm"]),
)
def test_any_stop_reaches_zero_by_its_deadline_then_settles(lim, pattern, tau, n_before, cause):
    """Running with arbitrary torques and step lengths, a ramp-stop cause at a random
    time: zero torque by cause time + stop_ramp_s (IMU: from its timeout),
    monotone toward zero meanwhile, and the end state the cause dictates.
    (Link loss is a controlled stop: the next test.)"""
    sup = S.initial()
    t = 0.0
    axes = False
    healthy = lambda t, **kw: SafetyInputs(  # noqa: E731
        t=t, link_alive_t=t, imu_last_valid_t=t, motor_hb_t=(t,) * 4, axis_closed_loop=(axes,) * 4,
        speed=2.0, tau_request=tau, **kw)
    for cmd in (("arm",), (), ("start",)):
        sup, out = S.step(sup, healthy(t, commands=cmd), lim)
        axes = out.axes_closed_loop
        t += 0.005
    assert sup.state is State.RUNNING
    t_freeze = None  # last moment the cause was absent
    deadline = None
    prev = sup.tau
    reached = False
    for i in range(3000):  # bound: 0.75 s after the cause at >= 2 ms steps is < 400 steps
        dt = pattern[i % len(pattern)]  # step lengths cycle through the drawn pattern
        if deadline is not None and t > deadline + 0.02:
            break
        t += dt
        if i < n_before:
            inp = healthy(t)
        else:
            if t_freeze is None:
                t_freeze = t - dt  # the last healthy moment was the step before
            if cause == "imu":
                inp = SafetyInputs(t=t, link_alive_t=t, imu_last_valid_t=t_freeze, motor_hb_t=(t,) * 4,
                                   axis_closed_loop=(axes,) * 4, speed=2.0, tau_request=tau)
                deadline = t_freeze + lim.imu_timeout + lim.stop_ramp_s
            elif cause == "envelope":
                inp = healthy(t, r=9.0)
                deadline = deadline if deadline is not None else t + lim.stop_ramp_s
            else:
                inp = healthy(t, commands=(cause,) if i == n_before else ())
                deadline = deadline if deadline is not None else t + lim.stop_ramp_s
        sup, out = S.step(sup, inp, lim)
        axes = out.axes_closed_loop
        if deadline is not None:
            assert out.state is not State.RUNNING or t <= deadline - lim.stop_ramp_s + EPS
            for a, b in zip(prev, out.tau):
                assert abs(b) <= abs(a) + EPS or out.state is State.RUNNING
            if t >= deadline - EPS:
                assert out.tau == (0.0,) * 4
                want = {"imu": State.FAULTED, "envelope": State.FAULTED,
                        "stop": State.ARMED, "disarm": State.DISARMED}[cause]
                assert out.state is want
                assert out.axes_closed_loop == (want is State.ARMED)
                reached = True
        prev = out.tau
    assert reached


@SETTINGS
@given(
    lim=limits,
    pattern=st.lists(st.sampled_from([0.002, 0.005, 0.005, 0.01, 0.02]), min_size=1, max_size=8),
    tau=st.tuples(*[st.floats(-2.0, 2.0)] * 4),
    brake=st.tuples(*[st.floats(-2.0, 2.0)] * 4),
    n_before=st.integers(5, 60),
    rest_after=st.sampled_from([0.0, 0.3, 1.0, None]),
)
def test_link_loss_controlled_stop_passes_the_controller_then_reaches_zero_by_its_bound(
        lim, pattern, tau, brake, n_before, rest_after):
    """Link loss while running, any torques and step lengths: the controller's requests (its stop law,
    here arbitrary) pass with running's clamp and rate limit until it reports the car at rest (or, if it
    never does, until controlled_stop_s after the cause); from that hand-over every wheel moves toward
    zero, zero by hand-over + stop_ramp_s at the latest, and the car ends disarmed with axes idle."""
    if rest_after is None:
        lim = dataclasses.replace(lim, controlled_stop_s=1.0)  # the bound decides; 1 s keeps the test short
    sup = S.initial()
    t = 0.0
    axes = False
    inputs = lambda t, link_t, **kw: SafetyInputs(  # noqa: E731
        t=t, link_alive_t=link_t, imu_last_valid_t=t, motor_hb_t=(t,) * 4, axis_closed_loop=(axes,) * 4,
        speed=2.0, **kw)
    for cmd in (("arm",), (), ("start",)):
        sup, out = S.step(sup, inputs(t, t, commands=cmd, tau_request=tau), lim)
        axes = out.axes_closed_loop
        t += 0.005
    assert sup.state is State.RUNNING
    t_freeze = cause = hand_over = None
    reached = False
    for i in range(5000):  # bound: at most 1.5 s + 1.2 s after the freeze at >= 2 ms steps is < 1400 steps
        if hand_over is not None and t > hand_over + lim.stop_ramp_s + 0.02:
            break
        dt = pattern[i % len(pattern)]
        t0, sup0 = t, sup
        t += dt
        if i < n_before:
            sup, out = S.step(sup, inputs(t, t, tau_request=tau), lim)
            axes = out.axes_closed_loop
            continue
        if t_freeze is None:
            t_freeze = t0
            cause = t_freeze + lim.link_timeout
        stopped = rest_after is not None and t >= cause + rest_after and sup0.state is State.STOPPING
        req = (0.0,) * 4 if stopped else brake
        sup, out = S.step(sup, inputs(t, t_freeze, tau_request=req, controller_stopped=stopped), lim)
        axes = out.axes_closed_loop
        a, b = sup0.tau, out.tau
        if out.state is State.RUNNING:
            assert t <= cause + EPS
        elif out.state is State.STOPPING and sup.stop_controlled:
            assert hand_over is None and t < cause + lim.controlled_stop_s + EPS
            assert all(abs(y - x) <= lim.rate_max * dt + EPS and abs(y) <= lim.tau_max for x, y in zip(a, b))
        else:
            if hand_over is None:
                hand_over = t
                assert stopped or t >= cause + lim.controlled_stop_s - EPS
            assert all(abs(y) <= abs(x) + EPS for x, y in zip(a, b))  # toward zero from the hand-over
        if hand_over is not None and t >= hand_over + lim.stop_ramp_s - EPS:
            assert out.tau == (0.0,) * 4 and out.state is State.DISARMED and not out.axes_closed_loop
            reached = True
    assert reached
