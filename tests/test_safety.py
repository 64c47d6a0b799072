"""Scenario tests for the safety supervisor: pure stepping at 5 ms, exact times.

Time is k / 200 (k an integer step count) rather than an accumulated sum, so
every step time is the correctly rounded float and deadlines land on steps.
"""
from __future__ import annotations

import json
import math

import pytest

from vehicle_agent import safety as S
from vehicle_agent.params import HARDWARE, SIM
from vehicle_agent.safety import Kind, SafetyInputs, State

LIM = S.SafetyLimits()
HZ = 200  # 5 ms steps
INF = math.inf


def T(k: int) -> float:
    return k / HZ


class Rig:
    """A healthy car around the supervisor. Knobs make one thing go wrong.

    The motor controllers are emulated the way ODrive behaves: an axis reports
    closed loop in its heartbeat if the previous output asked for closed loop.
    """

    def __init__(self, limits: S.SafetyLimits = LIM):
        self.sup = S.initial()
        self.lim = limits
        self.k = 0
        self.link_last = INF   # last gs heartbeat is min(t, link_last)
        self.imu_last = INF
        self.hb_last = [INF] * 4
        self.axes_req = False
        self.outs: list[S.SafetyOutput] = []
        self.ts: list[float] = []

    @property
    def t(self) -> float:
        return T(self.k)

    def inputs(self, **kw) -> SafetyInputs:
        t = self.t
        base = dict(
            t=t,
            link_alive_t=min(t, self.link_last),
            imu_last_valid_t=min(t, self.imu_last),
            motor_hb_t=tuple(min(t, h) for h in self.hb_last),
            axis_closed_loop=(self.axes_req,) * 4,
            speed=2.0, r=0.0, beta_est=0.0,
        )
        base.update(kw)
        return SafetyInputs(**base)

    def step(self, **kw) -> S.SafetyOutput:
        inp = self.inputs(**kw)
        before = self.sup
        self.sup, out = S.step(self.sup, inp, self.lim)
        assert before is not self.sup
        self.axes_req = out.axes_closed_loop
        self.outs.append(out)
        self.ts.append(inp.t)
        self.k += 1
        return out

    def run(self, n: int, **kw) -> list[S.SafetyOutput]:
        return [self.step(**kw) for _ in range(n)]

    def until(self, k_end: int, **kw) -> list[S.SafetyOutput]:
        """Step while self.k < k_end."""
        return [self.step(**kw) for _ in range(k_end - self.k)]

    def to_running(self, tau=(0.8, 0.8, 0.8, 0.8)) -> None:
        assert self.step(commands=("arm",)).state is State.ARMED
        self.step()  # axes report closed loop -> engaged
        out = self.step(commands=("start",), tau_request=tau)
        assert out.state is State.RUNNING, out.events


def kinds(out: S.SafetyOutput) -> list[str]:
    return [e.kind for e in out.events]


# --- limits and config --------------------------------------------------------

def test_shipped_toml_matches_dataclass_defaults():
    assert S.load_limits() == S.SafetyLimits()
    assert S.load_limits(params=SIM).tau_max == 0.8
    assert S.load_limits(params=HARDWARE).tau_max == 1.2
    assert S.SafetyLimits.for_profile(HARDWARE).tau_max == 1.2
    assert S.SafetyLimits().beta_max == pytest.approx(math.radians(50))


def test_config_file_can_only_lower_profile_tau_max(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[safety]\ntau_max = 1.0\nr_max = 4.0\n")
    assert S.load_limits(p, params=HARDWARE).tau_max == 1.0
    assert S.load_limits(p, params=SIM).tau_max == 0.8
    assert S.load_limits(p).r_max == 4.0


@pytest.mark.parametrize("text, match", [
    ("[safety]\nr_maxx = 4.0\n", "unknown safety limit"),
    ("[safety]\nr_max = -1.0\n", "r_max must be > 0"),
    ("[safety]\nchecksum_burst = 0\n", "checksum_burst"),
    ("[safety]\nbeta_max = 1.0\nbeta_max_deg = 50\n", "not both"),
    ("[safety\n", "not valid TOML"),
])
def test_bad_config_is_a_clear_error(tmp_path, text, match):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(S.SafetyConfigError, match=match):
        S.load_limits(p)


def test_missing_config_file(tmp_path):
    with pytest.raises(S.SafetyConfigError, match="cannot read"):
        S.load_limits(tmp_path / "nope.toml")


def test_bad_input_shapes_raise_typed_errors():
    with pytest.raises(S.SafetyInputError, match="4 entries"):
        SafetyInputs(t=0.0, tau_request=(0.0, 0.0, 0.0))
    with pytest.raises(S.SafetyInputError, match="single string"):
        SafetyInputs(t=0.0, commands="arm")
    with pytest.raises(S.SafetyInputError, match="imu_checksum_errors"):
        SafetyInputs(t=0.0, imu_checksum_errors=-1)
    with pytest.raises(S.SafetyInputError, match="motor_error"):
        SafetyInputs(t=0.0, motor_error=(0, 0, -3, 0))
    with pytest.raises(S.SafetyInputError, match="rate_max"):
        S.SafetyLimits(rate_max=float("nan"))


# --- command table --------------------------------------------------------------

def test_accepted_table():
    assert S.accepted("arm", State.DISARMED)[0]
    assert S.accepted("start", State.ARMED)[0]
    assert S.accepted("stop", State.RUNNING)[0]
    assert S.accepted("reset", State.FAULTED)[0]
    assert S.accepted("estop", State.FAULTED)[0]
    ok, why = S.accepted("start", State.DISARMED)
    assert not ok and "arm first" in why
    ok, why = S.accepted("arm", State.FAULTED)
    assert not ok and "reset" in why
    ok, why = S.accepted("disarm", State.FAULTED)
    assert not ok and "reset" in why
    ok, why = S.accepted("fly", State.ARMED)
    assert not ok and "unknown verb" in why
    # every verb has an answer in every state
    for v in S.VERBS:
        for st in State:
            ok, why = S.accepted(v, st)
            assert isinstance(ok, bool) and why


def test_refusals_are_events_with_reason_and_verb():
    rig = Rig()
    out = rig.step(commands=("start", "bogus"))
    assert out.state is State.DISARMED
    assert [(e.kind, e.verb) for e in out.events] == [(Kind.REFUSED, "start"), (Kind.REFUSED, "bogus")]
    assert all(e.from_state is e.to_state is State.DISARMED for e in out.events)
    assert "arm first" in out.events[0].reason and "unknown verb" in out.events[1].reason
    json.dumps([e.to_dict() for e in out.events])  # telemetry-ready


# --- the condition x state table of the module docstring, cell by cell ----------

D, A, R, ST, F = State.DISARMED, State.ARMED, State.RUNNING, State.STOPPING, State.FAULTED
CONDITIONS = {
    "estop": lambda t: dict(estop=True),
    "motor_error": lambda t: dict(motor_error=(0, 8, 0, 0)),
    "motor_hb": lambda t: dict(motor_hb_t=(t, t, None, t)),
    "closed_loop": lambda t: dict(axis_closed_loop=(True, True, False, True)),
    "bus_down": lambda t: dict(bus_down=True),
    "nan_torque": lambda t: dict(tau_request=(0.4, float("nan"), 0.4, 0.4)),
    "link": lambda t: dict(link_alive_t=t - 0.6),
    "imu": lambda t: dict(imu_last_valid_t=t - 0.06),
    "envelope": lambda t: dict(r=6.0),
    "shutdown": lambda t: dict(shutdown=True),
    "clock": lambda t: dict(t=t - 1.0),
}
# (state the car is in) -> condition -> (state after the first step, state once it settled)
TABLE = {
    D: dict(estop=(F, F), motor_error=(D, D), motor_hb=(D, D), closed_loop=(D, D), bus_down=(D, D), nan_torque=(D, D),
            link=(D, D), imu=(D, D), envelope=(D, D), shutdown=(D, D), clock=(F, F)),
    A: dict(estop=(F, F), motor_error=(F, F), motor_hb=(F, F), closed_loop=(F, F), bus_down=(F, F), nan_torque=(F, F),
            link=(D, D), imu=(A, A), envelope=(A, A), shutdown=(D, D), clock=(F, F)),
    R: dict(estop=(F, F), motor_error=(F, F), motor_hb=(F, F), closed_loop=(F, F), bus_down=(F, F), nan_torque=(F, F),
            link=(ST, D), imu=(ST, F), envelope=(ST, F), shutdown=(D, D), clock=(F, F)),
    ST: dict(estop=(F, F), motor_error=(F, F), motor_hb=(F, F), closed_loop=(F, F), bus_down=(F, F),
             nan_torque=(ST, F),
             link=(ST, D), imu=(ST, F), envelope=(ST, F), shutdown=(D, D), clock=(F, F)),
}


def rig_in(state: State) -> Rig:
    rig = Rig()
    rig.run(3)
    if state is D:
        return rig
    rig.step(commands=("arm",))
    rig.step()
    if state is A:
        return rig
    rig.step(commands=("start",), tau_request=(0.4,) * 4)
    rig.run(30, tau_request=(0.4,) * 4)
    if state is ST:
        rig.step(commands=("stop",), tau_request=(0.4,) * 4)
    assert rig.sup.state is state
    return rig


@pytest.mark.parametrize("state, cond", [(s, c) for s in TABLE for c in CONDITIONS])
def test_condition_state_table(state, cond):
    first, settled = TABLE[state][cond]
    rig = rig_in(state)
    tau_before = rig.sup.tau
    out = rig.step(**{"tau_request": (0.4,) * 4, **CONDITIONS[cond](rig.t)})
    assert out.state is first
    controlled = state is R and cond == "link"
    if controlled:
        # a controlled stop: the controller's request passes, as while running, until the car is at rest
        assert out.tau == (0.4,) * 4 and rig.sup.stop_controlled and out.axes_closed_loop
        outs = [rig.step(**{"tau_request": (0.4,) * 4, **CONDITIONS[cond](rig.t)}) for _ in range(60)]
        assert all(o.state is ST and o.tau == (0.4,) * 4 for o in outs)  # 0.3 s on: still the controller's
    elif first is ST:
        # a ramp: every wheel strictly smaller but not yet zero
        assert all(0 < b < a for a, b in zip(tau_before, out.tau)), (tau_before, out.tau)
        assert out.axes_closed_loop
    else:
        assert out.tau == (0, 0, 0, 0)
        assert out.axes_closed_loop == (first is A)
    if state is not first:
        assert rig.outs[-1 - 60 * controlled].events[-1].to_state is first
    for _ in range(60):  # the condition persists for 0.3 s (and a controlled stop's controller is done)
        out = rig.step(**{"tau_request": (0.4,) * 4, **CONDITIONS[cond](rig.t), "controller_stopped": True})
    assert out.state is settled and out.tau == (0, 0, 0, 0)


# --- nominal cycle, clamp and rate limit -----------------------------------------

def test_nominal_arm_start_clamp_rate_stop_disarm():
    rig = Rig()
    out = rig.step()
    assert out.state is State.DISARMED and out.tau == (0, 0, 0, 0) and not out.axes_closed_loop
    out = rig.step(commands=("arm",))
    assert out.state is State.ARMED and out.axes_closed_loop and out.tau == (0, 0, 0, 0)
    assert kinds(out) == [Kind.COMMAND]
    # armed: requests do not pass
    out = rig.step(tau_request=(0.5,) * 4)
    assert out.tau == (0, 0, 0, 0)
    k_start = rig.k
    req = (5.0, -5.0, 0.3, -0.1)  # huge requests are clamped, small ones pass
    out = rig.step(commands=("start",), tau_request=req)
    assert out.state is State.RUNNING
    d = LIM.rate_max / HZ  # 0.025 N m per step
    outs = [out] + rig.run(39, tau_request=req)
    for n, o in enumerate(outs, start=1):
        assert o.tau[0] == pytest.approx(min(n * d, 0.8), abs=1e-12)
        assert o.tau[1] == pytest.approx(-min(n * d, 0.8), abs=1e-12)
        assert o.tau[2] == pytest.approx(min(n * d, 0.3), abs=1e-12)
        assert o.tau[3] == pytest.approx(-min(n * d, 0.1), abs=1e-12)
    assert outs[-1].tau == (0.8, -0.8, 0.3, -0.1)
    assert rig.k - k_start == 40
    # reversal of a full-scale request takes exactly 64 steps (1.6 N m at 5 N m/s)
    outs = rig.run(64, tau_request=(-5.0, 5.0, 0.3, -0.1))
    assert outs[62].tau[0] > -0.8 and outs[63].tau[0] == -0.8 and outs[63].tau[1] == 0.8
    # operator stop: ramp at rate_max, stay armed (axes closed loop), zero after 32 steps
    k_stop = rig.k
    out = rig.step(commands=("stop",), tau_request=(-5.0, 5.0, 0.3, -0.1))
    assert out.state is State.STOPPING and out.tau[0] == pytest.approx(-0.775)
    outs = [out] + rig.run(40, tau_request=(-5.0, 5.0, 0.3, -0.1))
    first_zero = next(i for i, o in enumerate(outs) if o.tau == (0, 0, 0, 0))
    assert first_zero == 31  # 0.8 / 0.025 = 32 steps, the 32nd is index 31
    assert rig.ts[k_stop + first_zero] == pytest.approx(T(k_stop) + 0.155)
    assert outs[first_zero].state is State.ARMED and outs[first_zero].axes_closed_loop
    assert kinds(outs[first_zero]) == [Kind.STOP_DONE]
    assert all(o.state is State.ARMED and o.tau == (0, 0, 0, 0) for o in outs[first_zero:])
    # start again works without re-arming; then disarm while running ramps and idles
    out = rig.step(commands=("start",), tau_request=(0.2,) * 4)
    assert out.state is State.RUNNING
    rig.run(20, tau_request=(0.2,) * 4)
    out = rig.step(commands=("disarm",), tau_request=(0.2,) * 4)
    assert out.state is State.STOPPING and out.axes_closed_loop
    outs = [out] + rig.run(10)
    done = next(i for i, o in enumerate(outs) if o.state is State.DISARMED)
    assert done == 7  # 0.2 / 0.025 = 8 steps
    assert outs[done].tau == (0, 0, 0, 0) and not outs[done].axes_closed_loop


def test_non_finite_request_zeroes_and_faults_in_the_same_step():
    for bad in (float("nan"), float("inf"), -float("inf")):
        rig = Rig()
        rig.to_running(tau=(0.5,) * 4)
        rig.run(30, tau_request=(0.5,) * 4)
        out = rig.step(tau_request=(0.5, bad, 0.5, 0.5))
        assert out.tau == (0, 0, 0, 0) and out.state is State.FAULTED and not out.axes_closed_loop
        assert kinds(out) == [Kind.TORQUE]
        # latched: healthy requests afterwards still give zero
        assert all(o.tau == (0, 0, 0, 0) and o.state is State.FAULTED
                   for o in rig.run(400, tau_request=(0.5,) * 4))


def test_non_finite_request_while_stopping_keeps_ramp_but_ends_faulted():
    rig = Rig()
    rig.to_running(tau=(0.4,) * 4)
    rig.run(30, tau_request=(0.4,) * 4)
    rig.step(commands=("stop",))
    out = rig.step(tau_request=(float("nan"),) * 4)
    assert out.state is State.STOPPING and out.tau[0] == pytest.approx(0.35)
    assert kinds(out) == [Kind.TORQUE]
    outs = rig.run(20)
    assert outs[-1].state is State.FAULTED and outs[-1].tau == (0, 0, 0, 0)


# --- ground-station link loss ----------------------------------------------------

def test_link_loss_while_running_is_a_controlled_stop_then_disarms():
    """The agent still trusts its sensors: the controller's stop law drives (running's limits) until
    it reports the car at rest, then a ramp from there and axes idle (notes/stopping.md)."""
    t0 = 1.0
    rig = Rig()
    rig.link_last = t0
    rig.to_running()
    rig.until(200, tau_request=(0.8,) * 4)
    assert rig.outs[-1].tau == (0.8,) * 4 and rig.sup.state is State.RUNNING
    # t in (1.0, 1.5]: link age <= timeout, still running at full torque
    outs = rig.until(301, tau_request=(0.8,) * 4)
    assert all(o.state is State.RUNNING and o.tau == (0.8,) * 4 for o in outs)
    assert rig.ts[-1] == 1.5
    out = rig.step(tau_request=(0.8,) * 4)  # t = 1.505: link age 0.505 > 0.5
    assert out.state is State.STOPPING and kinds(out) == [Kind.LINK] and rig.sup.stop_controlled
    assert "controlled stop" in out.events[0].reason
    assert "7.700" in out.events[0].reason  # bound = last heartbeat + 0.5 + controlled_stop_s 6 + 0.2
    assert out.tau == (0.8,) * 4  # the request passes
    # the controller's stop law: a braking request, rate limited exactly as while running
    outs = rig.until(500, tau_request=(-0.2, -0.2, -0.3, -0.1))
    assert all(o.state is State.STOPPING and o.axes_closed_loop for o in outs)
    taus = [o.tau[0] for o in [out] + outs]
    assert all(a - b == pytest.approx(0.025) or b == -0.2 for a, b in zip(taus, taus[1:]))
    assert outs[-1].tau == (-0.2, -0.2, -0.3, -0.1)
    # the car at rest: the controller is done (zero request) and says so; a ramp, then disarmed
    out = rig.step(controller_stopped=True)
    assert out.state is State.STOPPING and not rig.sup.stop_controlled and kinds(out) == [Kind.CONTROLLED]
    assert rig.sup.stop_deadline == pytest.approx(2.7)  # t + stop_ramp_s
    outs = [out] + rig.until(560, controller_stopped=True)
    ts = rig.ts[-len(outs):]
    zero_at = next(t for t, o in zip(ts, outs) if o.tau == (0, 0, 0, 0))
    assert zero_at == pytest.approx(2.5 + 0.3 / 5.0 - 0.005)  # the largest wheel: 12 steps at rate_max
    for t, o in zip(ts, outs):
        if t >= zero_at - 1e-9:
            assert o.tau == (0, 0, 0, 0) and not o.axes_closed_loop and o.state is State.DISARMED
        else:
            assert o.axes_closed_loop and o.state is State.STOPPING
    assert kinds(rig.outs[round(zero_at * HZ)]) == [Kind.STOP_DONE]


def test_controlled_stop_that_never_finishes_ramps_at_its_bound():
    rig = Rig()
    rig.link_last = 1.0
    rig.to_running()
    outs = rig.until(round(7.5 * HZ), tau_request=(0.4,) * 4)  # a controller that never reports rest
    assert outs[-1].state is State.STOPPING and outs[-1].tau == (0.4,) * 4
    out = rig.step(tau_request=(0.4,) * 4)  # t = 7.5: 6 s after the cause, 0.2 s before the bound
    assert not rig.sup.stop_controlled and kinds(out) == [Kind.CONTROLLED] and "within 6.000 s" in out.events[0].reason
    outs = [out] + rig.until(round(7.8 * HZ), tau_request=(0.4,) * 4)
    zero = [t for t, o in zip(rig.ts[-len(outs):], outs) if o.tau == (0, 0, 0, 0)]
    assert zero[0] == pytest.approx(7.5 + 0.4 / 5.0 - 0.005) and zero[0] <= 7.7  # 16 rate steps
    assert rig.outs[-1].state is State.DISARMED


def test_a_cause_that_needs_a_ramp_ends_a_controlled_stop():
    rig = Rig()
    rig.link_last = 1.0
    rig.to_running()
    rig.until(round(2.0 * HZ), tau_request=(0.4,) * 4)
    assert rig.sup.state is State.STOPPING and rig.sup.stop_controlled
    out = rig.step(tau_request=(0.4,) * 4, imu_last_valid_t=rig.t - 0.06)  # IMU stale: r can't be trusted
    assert not rig.sup.stop_controlled and rig.sup.stop_target is State.FAULTED
    assert rig.sup.stop_deadline == pytest.approx(rig.ts[-1] - 0.01 + 0.2)  # the IMU's cause + stop_ramp_s
    assert out.tau == pytest.approx((0.375,) * 4)  # ramping, whatever the request
    outs = rig.run(40, tau_request=(0.4,) * 4, imu_last_valid_t=rig.ts[-1] - 0.06, controller_stopped=True)
    assert outs[-1].state is State.FAULTED and outs[-1].tau == (0, 0, 0, 0)
    # and a NaN request during a controlled stop: a ramp (never passed on), ending faulted
    rig = Rig()
    rig.link_last = 1.0
    rig.to_running()
    rig.until(round(2.0 * HZ), tau_request=(0.4,) * 4)
    out = rig.step(tau_request=(0.4, float("nan"), 0.4, 0.4))
    assert out.tau == pytest.approx((0.375,) * 4) and kinds(out) == [Kind.TORQUE]
    assert rig.run(20)[-1].state is State.FAULTED


def test_hardware_profile_ramp_is_steeper_to_meet_deadline():
    lim = S.SafetyLimits.for_profile(HARDWARE)
    rig = Rig(lim)
    rig.imu_last = 1.45  # IMU stale: cause 1.45 + 0.05, deadline 1.7
    rig.to_running(tau=(1.2, -1.2, 0.6, 0.0))
    rig.until(301, tau_request=(1.2, -1.2, 0.6, 0.0))
    assert rig.outs[-1].tau == (1.2, -1.2, 0.6, 0.0)
    outs = rig.until(345)
    ts = rig.ts[-len(outs):]
    for t, o in zip(ts, outs):
        if t < 1.7 - 1e-9:
            # 1.2 N m over 0.2 s = 6 N m/s > rate_max: linear to the deadline
            assert o.tau[0] == pytest.approx(1.2 * (1.7 - t) / 0.2, abs=1e-9)
            assert o.tau[1] == pytest.approx(-1.2 * (1.7 - t) / 0.2, abs=1e-9)
            assert o.tau[0] > 0 and o.state is State.STOPPING
            # the small wheel ramps at rate_max: 0.6 N m in 0.12 s
            assert o.tau[2] == pytest.approx(max(0.0, 0.6 - 5.0 * (t - 1.5)), abs=1e-9)
        else:
            assert o.tau == (0, 0, 0, 0) and o.state is State.FAULTED and not o.axes_closed_loop
    assert ts[339 - 301] == pytest.approx(1.695) and outs[339 - 301].tau[0] > 0
    assert outs[340 - 301].tau == (0, 0, 0, 0)


def test_link_loss_while_armed_disarms_and_blocks_arm_until_back():
    rig = Rig()
    rig.link_last = 0.5
    rig.step(commands=("arm",))
    outs = rig.until(201)
    assert outs[-1].state is State.ARMED  # t = 1.0: age 0.5, not beyond
    out = rig.step()
    assert out.state is State.DISARMED and not out.axes_closed_loop and kinds(out) == [Kind.LINK]
    out = rig.step(commands=("arm",))
    assert out.state is State.DISARMED and kinds(out) == [Kind.REFUSED]
    assert "ground-station heartbeat" in out.events[0].reason
    rig.link_last = INF  # operator back: re-arm works, no reset needed
    assert rig.step(commands=("arm",)).state is State.ARMED


def test_never_heard_ground_station_refuses_arm():
    rig = Rig()
    out = rig.step(link_alive_t=None, commands=("arm",))
    assert out.state is State.DISARMED and "never received" in out.events[0].reason


# --- the CAN link ------------------------------------------------------------------

def test_can_link_down_faults_in_the_same_step_and_refuses_arm_until_it_is_back():
    rig = Rig()
    rig.to_running(tau=(0.4,) * 4)
    out = rig.step(tau_request=(0.4,) * 4, bus_down=True)  # heartbeats and IMU all still fresh
    assert out.state is State.FAULTED and out.tau == (0, 0, 0, 0) and not out.axes_closed_loop
    assert kinds(out) == [Kind.BUS] and "CAN link down" in rig.sup.fault_reason
    assert all(o.state is State.FAULTED for o in rig.run(20, bus_down=False))  # latched: the link back changes nothing
    out = rig.step(commands=("reset",), bus_down=True)
    assert out.state is State.DISARMED
    out = rig.step(commands=("arm",), bus_down=True)
    assert out.state is State.DISARMED and "CAN link down" in out.events[0].reason
    assert all(o.state is State.DISARMED and o.tau == (0, 0, 0, 0) for o in rig.run(20))  # back: no torque by itself
    out = rig.step(commands=("arm",))
    assert out.state is State.ARMED


# --- IMU -----------------------------------------------------------------------

def test_imu_stale_while_running_stops_and_latches():
    rig = Rig()
    rig.imu_last = 1.0
    rig.to_running(tau=(0.4,) * 4)
    outs = rig.until(211, tau_request=(0.4,) * 4)  # up to t = 1.05: age 0.05, not beyond
    assert outs[-1].state is State.RUNNING and outs[-1].tau == (0.4,) * 4
    out = rig.step(tau_request=(0.4,) * 4)  # t = 1.055
    assert out.state is State.STOPPING and kinds(out) == [Kind.IMU] and "IMU stale" in out.events[0].reason
    outs = [out] + rig.until(260)
    ts = rig.ts[-len(outs):]
    zero_at = next(t for t, o in zip(ts, outs) if o.tau == (0, 0, 0, 0))
    assert zero_at == pytest.approx(1.05 + 0.08)  # 0.4 N m at 5 N m/s
    assert zero_at <= 1.0 + LIM.imu_timeout + LIM.stop_ramp_s
    assert rig.sup.state is State.FAULTED and "IMU stale" in rig.sup.fault_reason
    # latched: IMU back, still faulted until reset
    rig.imu_last = INF
    assert all(o.state is State.FAULTED for o in rig.run(100, tau_request=(0.4,) * 4))
    out = rig.step(commands=("reset",))
    assert out.state is State.DISARMED and out.clear_errors


def test_imu_stale_before_start_refuses_start():
    rig = Rig()
    rig.imu_last = 0.0
    rig.step(commands=("arm",))
    rig.run(20)
    out = rig.step(commands=("start",))
    assert out.state is State.ARMED and kinds(out) == [Kind.REFUSED] and "IMU stale" in out.events[0].reason
    ok, why = S.check_command("start", rig.sup, rig.inputs(), LIM)
    assert not ok and "IMU stale" in why
    rig.imu_last = INF
    assert S.check_command("start", rig.sup, rig.inputs(), LIM)[0]
    assert rig.step(commands=("start",)).state is State.RUNNING


def test_imu_counter_jump_stops_in_the_same_step():
    rig = Rig()
    rig.to_running(tau=(0.3,) * 4)
    rig.run(20, tau_request=(0.3,) * 4)
    out = rig.step(imu_counter_jump=True, tau_request=(0.3,) * 4)
    assert out.state is State.STOPPING and "counter" in out.events[0].reason
    assert out.tau == pytest.approx((0.275,) * 4)


def test_imu_checksum_burst_needs_n_errors_within_the_window():
    # 3 errors 30 ms apart (within 100 ms) -> stop on the third
    rig = Rig()
    rig.to_running(tau=(0.3,) * 4)
    rig.run(20, tau_request=(0.3,) * 4)
    seen = []
    for i in range(20):
        o = rig.step(imu_checksum_errors=1 if i % 6 == 0 else 0, tau_request=(0.3,) * 4)
        seen.append(o.state)
    assert seen[:12] == [State.RUNNING] * 12 and seen[12] is State.STOPPING
    # errors 60 ms apart: never 3 within 100 ms -> keeps running (20 s, 333 errors)
    rig = Rig()
    rig.to_running(tau=(0.3,) * 4)
    outs = [rig.step(imu_checksum_errors=1 if i % 12 == 0 else 0, tau_request=(0.3,) * 4)
            for i in range(20 * HZ)]
    assert all(o.state is State.RUNNING for o in outs)
    # three in one step -> stop at once
    out = rig.step(imu_checksum_errors=3, tau_request=(0.3,) * 4)
    assert out.state is State.STOPPING and "3 errors" in out.events[0].reason


# --- motor controllers -------------------------------------------------------

def test_motor_error_idles_all_axes_in_the_same_step():
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    out = rig.step(motor_error=(0, 0, 0x40, 0), tau_request=(0.8,) * 4)
    assert out.tau == (0, 0, 0, 0) and not out.axes_closed_loop and out.state is State.FAULTED
    assert kinds(out) == [Kind.MOTOR] and "RL axis error 0x00000040" in out.events[0].reason
    # reset is accepted (it is what clears ODrive errors) but arm is refused while the error persists
    out = rig.step(motor_error=(0, 0, 0x40, 0), commands=("reset", "arm"))
    assert out.clear_errors and out.state is State.DISARMED
    assert [e.kind for e in out.events] == [Kind.COMMAND, Kind.REFUSED]
    assert "RL axis error" in out.events[1].reason
    assert rig.step(commands=("arm",)).state is State.ARMED


def test_missing_motor_heartbeat_faults_after_timeout():
    rig = Rig()
    rig.hb_last[1] = 1.0
    rig.to_running(tau=(0.5,) * 4)
    assert S.SafetyLimits().motor_hb_timeout == 0.1
    outs = rig.until(221, tau_request=(0.5,) * 4)  # t <= 1.10: age <= 0.1
    assert outs[-1].state is State.RUNNING and rig.ts[-1] == 1.10
    out = rig.step(tau_request=(0.5,) * 4)  # t = 1.105
    assert out.state is State.FAULTED and out.tau == (0, 0, 0, 0) and not out.axes_closed_loop
    assert "FR heartbeat 0.105 s old" in out.events[0].reason


def test_axis_leaving_closed_loop_faults_in_the_same_step():
    rig = Rig()
    rig.to_running(tau=(0.5,) * 4)
    rig.run(30, tau_request=(0.5,) * 4)
    out = rig.step(axis_closed_loop=(True, True, True, False), tau_request=(0.5,) * 4)
    assert out.state is State.FAULTED and out.tau == (0, 0, 0, 0) and "RR left closed loop" in out.events[0].reason


def test_axes_must_reach_closed_loop_within_grace_and_before_start():
    rig = Rig()
    rig.step(commands=("arm",))  # k=0, t=0
    out = rig.step(axis_closed_loop=(True, False, True, True), commands=("start",))
    assert out.state is State.ARMED and "closed loop (FR)" in out.events[0].reason
    outs = rig.until(101, axis_closed_loop=(True, False, True, True))  # t = 0.5: not beyond grace
    assert outs[-1].state is State.ARMED
    out = rig.step(axis_closed_loop=(True, False, True, True))
    assert out.state is State.FAULTED and "FR did not enter closed loop" in out.events[0].reason


def test_motor_checks_do_not_fault_while_disarmed():
    rig = Rig()
    outs = rig.run(100, motor_error=(1, 0, 0, 0), motor_hb_t=(None,) * 4)
    assert all(o.state is State.DISARMED and not o.events for o in outs)


# --- envelope --------------------------------------------------------------------

@pytest.mark.parametrize("kw, text", [
    (dict(r=5.01), "|r| 5.01"),
    (dict(r=-5.5), "|r| 5.50"),
    (dict(beta_est=math.radians(-51), speed=2.0), "|beta| 51.0"),
    (dict(speed=4.2), "speed 4.20"),
    (dict(r=float("nan")), "not finite"),
])
def test_envelope_violation_stops_and_latches(kw, text):
    rig = Rig()
    rig.to_running(tau=(0.2,) * 4)
    rig.run(20, tau_request=(0.2,) * 4)
    out = rig.step(tau_request=(0.2,) * 4, **kw)
    assert out.state is State.STOPPING and kinds(out) == [Kind.ENVELOPE] and text in out.events[0].reason
    outs = [out] + rig.run(10, **kw)
    assert [o.tau[0] for o in outs[:8]] == pytest.approx([0.175, 0.15, 0.125, 0.1, 0.075, 0.05, 0.025, 0.0])
    assert outs[7].state is State.FAULTED and not outs[7].axes_closed_loop


def test_envelope_beta_ignored_at_low_speed_and_limits_not_tripped_inside():
    rig = Rig()
    rig.to_running(tau=(0.2,) * 4)
    outs = rig.run(200, tau_request=(0.2,) * 4, beta_est=math.radians(170), speed=0.3)
    outs += rig.run(200, tau_request=(0.2,) * 4, r=4.99, beta_est=math.radians(-49.9), speed=3.99)
    assert all(o.state is State.RUNNING for o in outs)


def test_envelope_violation_before_start_refuses_start():
    rig = Rig()
    rig.step(commands=("arm",))
    rig.step()
    out = rig.step(commands=("start",), r=6.0)
    assert out.state is State.ARMED and "|r| 6.00" in out.events[0].reason


# --- e-stop ------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["input-can", "input-zenoh", "verb"])
def test_estop_zero_in_same_step_latched_and_reset_refused_while_asserted(how):
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    kw = dict(commands=("estop",)) if how == "verb" else dict(estop=True, estop_source=how[6:])
    out = rig.step(tau_request=(0.8,) * 4, **kw)
    assert out.tau == (0, 0, 0, 0) and not out.axes_closed_loop and out.state is State.FAULTED
    assert kinds(out) == [Kind.ESTOP]
    if how != "verb":
        assert f"e-stop ({how[6:]})" in out.events[0].reason
    k_estop = rig.k - 1
    # the button is held: e-stop repeats at 10 Hz for 2 s; reset attempts are refused
    for i in range(2 * HZ):
        held = dict(estop=True) if i % 20 == 0 else {}
        o = rig.step(tau_request=(0.8,) * 4, commands=("reset",) if i % 50 == 25 else (), **held)
        assert o.state is State.FAULTED and o.tau == (0, 0, 0, 0) and not o.clear_errors
        if i % 50 == 25:
            assert kinds(o) == [Kind.REFUSED] and "e-stop still asserted" in o.events[0].reason
    last_estop_k = k_estop + 1 + 20 * ((2 * HZ - 1) // 20)
    # latched through 20 s of healthy inputs with nobody resetting
    outs = rig.run(20 * HZ, tau_request=(0.8,) * 4)
    assert all(o.state is State.FAULTED and o.tau == (0, 0, 0, 0) and not o.events for o in outs)
    assert rig.k - last_estop_k > 0.5 * HZ
    out = rig.step(commands=("reset", "start"))
    assert out.state is State.DISARMED and out.clear_errors and out.tau == (0, 0, 0, 0)
    assert [e.kind for e in out.events] == [Kind.COMMAND, Kind.REFUSED]
    assert "was: e-stop" in out.events[0].reason
    rig.to_running(tau=(0.1,) * 4)


def test_reset_accepted_exactly_after_estop_clear_time():
    rig = Rig()
    rig.step(estop=True)  # t = 0, faulted from disarmed
    assert rig.sup.state is State.FAULTED
    rig.until(99)
    assert rig.step(commands=("reset",)).state is State.FAULTED  # t = 0.495
    assert rig.step(commands=("reset",)).state is State.DISARMED  # t = 0.5


def test_estop_while_stopping_cuts_the_ramp():
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    rig.step(commands=("stop",))
    out = rig.step(estop=True)
    assert out.tau == (0, 0, 0, 0) and out.state is State.FAULTED


# --- shutdown, clock --------------------------------------------------------------

def test_shutdown_idles_axes_before_exit_and_blocks_arm():
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    out = rig.step(shutdown=True, tau_request=(0.8,) * 4)
    assert out.tau == (0, 0, 0, 0) and not out.axes_closed_loop and out.state is State.DISARMED
    assert kinds(out) == [Kind.SHUTDOWN]
    out = rig.step(commands=("arm",))
    assert out.state is State.DISARMED and "shutting down" in out.events[0].reason
    rig2 = Rig()
    out = rig2.step(shutdown=True)
    assert out.state is State.DISARMED and kinds(out) == [Kind.SHUTDOWN]
    assert not rig2.step(shutdown=True).events  # reported once


def test_clock_going_backwards_or_nan_faults():
    rig = Rig()
    rig.to_running(tau=(0.5,) * 4)
    rig.run(30, tau_request=(0.5,) * 4)
    sup_before = rig.sup
    sup, out = S.step(rig.sup, rig.inputs(t=rig.t - 1.0), LIM)
    assert out.state is State.FAULTED and out.tau == (0, 0, 0, 0) and kinds(out) == [Kind.CLOCK]
    assert sup.t == sup_before.t
    sup, out = S.step(rig.sup, rig.inputs(t=float("nan")), LIM)
    assert out.state is State.FAULTED and "not finite" in out.events[0].reason


def test_latches_still_latch_on_a_bad_clock_step():
    rig = Rig()
    rig.run(10)
    sup, out = S.step(rig.sup, rig.inputs(t=rig.t - 1.0, shutdown=True, estop=True), LIM)
    assert out.state is State.FAULTED and sup.shutdown and sup.estop_t == rig.sup.t
    sup, out = S.step(sup, rig.inputs(t=rig.t + 1.0, commands=("reset", "arm")), LIM)
    assert [e.kind for e in out.events] == [Kind.COMMAND, Kind.REFUSED]
    assert out.state is State.DISARMED and "shutting down" in out.events[1].reason


# --- stops that collect more causes ----------------------------------------------

def test_operator_stop_then_link_loss_ends_disarmed_and_imu_ends_faulted():
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    rig.step(commands=("stop",))
    out = rig.step(link_alive_t=rig.t - 0.6)
    assert out.state is State.STOPPING and kinds(out) == [Kind.LINK]
    assert "ends in disarmed" in out.events[0].reason
    out = rig.step(link_alive_t=rig.t - 0.6, imu_last_valid_t=rig.t - 0.06)
    assert kinds(out) == [Kind.IMU] and "ends in faulted" in out.events[0].reason
    # persisting causes are not re-reported every step
    outs = rig.run(3, link_alive_t=rig.t - 0.6, imu_last_valid_t=rig.t - 0.06)
    assert all(not o.events for o in outs)
    outs = rig.run(40)
    assert rig.sup.state is State.FAULTED


def test_late_detected_cause_tightens_the_deadline():
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    k = rig.k
    rig.step(commands=("stop",))  # deadline t_k + 0.2
    # the last valid IMU frame was already 0.2 s old: deadline = (t - 0.2) + 0.05 + 0.2 = t + 0.05
    out = rig.step(imu_last_valid_t=rig.t - 0.2)
    outs = [out] + rig.run(20, imu_last_valid_t=rig.t - 0.2)
    ts = rig.ts[k + 1:]
    zero_at = next(t for t, o in zip(ts, outs) if o.tau == (0, 0, 0, 0))
    assert zero_at == pytest.approx(T(k + 1) + 0.05)
    # a link loss (a controlled cause) during a ramp stop: the ramp stays, the target becomes disarmed
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    rig.step(commands=("stop",))
    out = rig.step(link_alive_t=rig.t - 0.65)
    assert not rig.sup.stop_controlled and rig.sup.stop_target is State.DISARMED
    assert rig.sup.stop_deadline == pytest.approx(rig.ts[-2] + 0.2) and out.tau[0] == pytest.approx(0.75)


def test_cause_noticed_after_its_deadline_cuts_torque_at_once():
    """A stalled loop that wakes to a 7 s old heartbeat is already past last heartbeat +
    link_timeout + controlled_stop_s + stop_ramp_s: zero now, then disarmed. At 2 s old the
    controlled stop still has 4 s to bring the car to rest."""
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    out = rig.step(link_alive_t=rig.t - 7.0, tau_request=(0.8,) * 4)
    assert out.tau == (0, 0, 0, 0) and out.state is State.DISARMED and not out.axes_closed_loop
    assert kinds(out) == [Kind.LINK, Kind.CONTROLLED, Kind.STOP_DONE]
    rig = Rig()
    rig.to_running()
    rig.run(40, tau_request=(0.8,) * 4)
    out = rig.step(link_alive_t=rig.t - 2.0, tau_request=(0.8,) * 4)
    assert out.state is State.STOPPING and rig.sup.stop_controlled and out.tau == (0.8,) * 4
    assert rig.sup.stop_deadline == pytest.approx(rig.ts[-1] - 2.0 + 0.5 + 6.0 + 0.2)


# --- purity and a long mission -----------------------------------------------------

def test_status_snapshot_is_json():
    rig = Rig()
    rig.to_running(tau=(0.3,) * 4)
    rig.run(10, tau_request=(0.3,) * 4)
    sup, out = S.step(rig.sup, rig.inputs(speed=-4.5), LIM)  # a signed speed works too
    assert "speed 4.50" in out.events[0].reason
    # conditions are judged before this step's verbs: the envelope decides the target
    out = rig.step(commands=("stop",), r=-5.5)
    d = json.loads(json.dumps(S.status(rig.sup, out)))
    assert d["state"] == "stopping" and d["fault_reason"] is None
    assert d["stop_target"] == "faulted" and d["engaged"] and not d["shutdown"]
    assert [e["kind"] for e in d["events"]] == [Kind.ENVELOPE, Kind.REFUSED]
    assert d["events"][1]["reason"] == "stop refused: already stopping"


def test_step_is_pure_and_deterministic():
    rig = Rig()
    rig.to_running(tau=(0.3,) * 4)
    inp = rig.inputs(tau_request=(0.6, 0.1, -0.2, 9.0), commands=("stop",))
    a = S.step(rig.sup, inp, LIM)
    b = S.step(rig.sup, inp, LIM)
    assert a == b


def test_three_minute_mission_event_log():
    """Arm/start/stop cycles, a Wi-Fi dropout, an IMU hiccup, an e-stop and a
    reset, over 3 minutes of car time; asserts the event log, not timing."""
    rig = Rig()
    log: list[S.Event] = []
    script = {
        1.0: dict(commands=("arm",)),
        1.5: dict(commands=("start",)),
        30.0: dict(commands=("stop",)),
        31.0: dict(commands=("start",)),
        60.0: "wifi-drop",            # 1 s dropout
        61.5: dict(controller_stopped=True),  # the controlled stop's controller has the car at rest
        63.0: dict(commands=("arm",)),
        63.5: dict(commands=("start",)),
        90.0: "imu-hiccup",           # 80 ms without IMU
        92.0: dict(commands=("reset",)),
        93.0: dict(commands=("arm",)),
        93.5: dict(commands=("start",)),
        150.0: dict(estop=True, estop_source="zenoh"),
        152.0: dict(commands=("reset",)),
        170.0: dict(commands=("arm",)),
        171.0: dict(commands=("disarm",)),
    }
    by_k = {round(t * HZ): v for t, v in script.items()}
    drop_until = imu_until = -1.0
    for k in range(180 * HZ):
        t = T(k)
        act = by_k.get(k, {})
        if act == "wifi-drop":
            drop_until, act = t + 1.0, {}
        if act == "imu-hiccup":
            imu_until, act = t + 0.08, {}
        kw = dict(act)
        if t < drop_until:
            kw["link_alive_t"] = drop_until - 1.0
        if t < imu_until:
            kw["imu_last_valid_t"] = imu_until - 0.08
        tau = 0.4 * math.sin(2 * math.pi * 0.3 * t)
        out = rig.step(tau_request=(tau, -tau, tau, -tau), **kw)
        log.extend(out.events)
        assert all(abs(x) <= LIM.tau_max for x in out.tau)
    path = [(round(e.t, 3), e.to_state.value, e.kind) for e in log if e.from_state is not e.to_state]
    # the ends of the three stop ramps, from their causes: within stop_ramp_s (0.2 s) of the operator stop
    # at 30 s, of the controller's "at rest" at 61.5 s, and of the IMU cause at 90.055 s (last frame + 50 ms)
    ramp_end = [pytest.approx(c + 0.1, abs=0.1 + 1e-9) for c in (30.0, 61.5, 90.055)]
    assert path == [
        (1.0, "armed", Kind.COMMAND), (1.5, "running", Kind.COMMAND),
        (30.0, "stopping", Kind.COMMAND), (ramp_end[0], "armed", Kind.STOP_DONE),
        (31.0, "running", Kind.COMMAND),
        (60.505, "stopping", Kind.LINK), (ramp_end[1], "disarmed", Kind.STOP_DONE),
        (63.0, "armed", Kind.COMMAND), (63.5, "running", Kind.COMMAND),
        (90.055, "stopping", Kind.IMU), (ramp_end[2], "faulted", Kind.STOP_DONE),
        (92.0, "disarmed", Kind.COMMAND), (93.0, "armed", Kind.COMMAND), (93.5, "running", Kind.COMMAND),
        (150.0, "faulted", Kind.ESTOP), (152.0, "disarmed", Kind.COMMAND),
        (170.0, "armed", Kind.COMMAND), (171.0, "disarmed", Kind.COMMAND),
    ]
    assert path[10][0] > 90.055  # the IMU ramp takes at least one step
