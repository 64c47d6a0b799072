"""``step``: one control step of the supervisor, a pure function of its memory, the inputs
and the limits; plus ``check_command`` and the ``status`` snapshot for telemetry."""
from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Optional

from vehicle_agent.safety.checks import envelope_problem, imu_problem, link_problem, motor_problem
from vehicle_agent.safety.inputs import SafetyInputs
from vehicle_agent.safety.limits import SafetyLimits
from vehicle_agent.safety.states import (SEVERITY, T_EPS, WHEELS, ZERO4, Event, Kind, SafetyOutput, State,
                                         SupervisorState, Vec4)
from vehicle_agent.safety.torque import finite4, ramp, rate_limited
from vehicle_agent.safety.verbs import accepted, preconditions


_SUP_FIELDS = tuple(f.name for f in fields(SupervisorState))


class _Work:
    """Mutable scratch copy of SupervisorState for one step."""

    def __init__(self, sup: SupervisorState, t: float):
        self.__dict__.update(sup.__dict__)  # a frozen dataclass's fields live in its __dict__
        self.now = t
        self.events: list[Event] = []
        self.clear_errors = False

    def freeze(self, t: Optional[float], tau: Vec4) -> SupervisorState:
        d = self.__dict__
        kw = {n: d[n] for n in _SUP_FIELDS}
        kw["t"], kw["tau"] = t, tau
        # SupervisorState(**kw), filled the way copy and pickle rebuild an instance: it has no
        # __post_init__, so its frozen __init__ would only set these same fields one by one
        new = object.__new__(SupervisorState)
        new.__dict__.update(kw)
        return new

    def go(self, to: State, reason: str, kind: str, verb: Optional[str] = None) -> None:
        self.events.append(Event(self.now, self.state, to, reason, kind, verb))
        frm, self.state = self.state, to
        if to is State.ARMED and frm is State.DISARMED:
            self.closed_loop_since, self.engaged = self.now, False
        if to in (State.DISARMED, State.FAULTED):
            self.closed_loop_since, self.engaged = None, False
        if to is not State.STOPPING:
            self.stop_deadline, self.stop_target, self.stop_kinds = None, None, frozenset()
            self.stop_reason, self.stop_controlled = None, False
        if to is State.FAULTED:
            self.fault_reason = reason
        elif to is State.DISARMED:
            self.fault_reason = None

    def note(self, reason: str, kind: str, verb: Optional[str] = None) -> None:
        self.events.append(Event(self.now, self.state, self.state, reason, kind, verb))

    def begin_stop(self, target: State, deadline: float, reason: str, kind: str,
                   verb: Optional[str] = None, controlled: bool = False) -> None:
        """running -> stopping, or tighten an existing stop (worse target, earlier deadline).

        controlled: the cause allows a controlled stop (the controller brings the car to rest;
        deadline = cause + controlled_stop_s + stop_ramp_s). Only from running: a stop that
        ramps stays a ramp, and a cause that needs a ramp ends a controlled stop."""
        if self.state is State.RUNNING:
            how = "controlled stop (the controller brings the car to rest), zero" if controlled else "ramp to zero"
            self.go(State.STOPPING, f"{reason}; {how} by t={deadline:.3f}, then {target.value}", kind, verb)
            self.stop_target, self.stop_deadline, self.stop_kinds = target, deadline, frozenset({kind})
            self.stop_reason, self.stop_controlled = reason, controlled
            return
        assert self.state is State.STOPPING
        worse = SEVERITY[target] > SEVERITY[self.stop_target]
        earlier = deadline < self.stop_deadline - T_EPS
        ends_control = self.stop_controlled and not controlled
        if worse:
            self.stop_target, self.stop_reason = target, reason
        if earlier:
            self.stop_deadline = deadline
        if ends_control:
            self.stop_controlled = False
        if worse or earlier or ends_control or kind not in self.stop_kinds or verb is not None:
            self.stop_kinds = self.stop_kinds | {kind}
            self.note(f"{reason} while stopping; ends in {self.stop_target.value} "
                      f"by t={self.stop_deadline:.3f}", kind, verb)


def _closed_loop_problem(w: "_Work", inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    """Engagement tracking: after arming every axis must report closed loop within
    the grace time, and once all have, none may leave it."""
    out_of_loop = [WHEELS[i] for i in range(4) if not inp.axis_closed_loop[i]]
    if not w.engaged:
        if not out_of_loop:
            w.engaged = True
            return None
        since = w.closed_loop_since if w.closed_loop_since is not None else inp.t
        if inp.t - since > lim.closed_loop_grace_s + T_EPS:
            return (f"axis {', '.join(out_of_loop)} did not enter closed loop within "
                    f"{lim.closed_loop_grace_s:.3f} s of arming")
        return None
    if out_of_loop:
        return f"axis {', '.join(out_of_loop)} left closed loop"
    return None



_LIVE = (State.ARMED, State.RUNNING, State.STOPPING)


def step(sup: SupervisorState, inp: SafetyInputs, limits: SafetyLimits) -> tuple[SupervisorState, SafetyOutput]:
    """Advance the supervisor by one control step. Pure: same arguments, same result."""
    lim = limits
    t = inp.t
    # -- clock: a step with bad time cannot be rate limited or timed out; cut torque.
    if not math.isfinite(t) or (sup.t is not None and t < sup.t):
        w = _Work(sup, t if math.isfinite(t) else (sup.t if sup.t is not None else 0.0))
        why = f"time not finite ({t})" if not math.isfinite(t) else f"time went backwards ({t} < {sup.t})"
        if w.state is not State.FAULTED:
            w.go(State.FAULTED, f"clock fault: {why}", Kind.CLOCK)
        # latches still latch on a step with bad time (stamped with the last good time)
        w.shutdown = w.shutdown or inp.shutdown
        if (inp.estop or "estop" in inp.commands) and sup.t is not None:
            w.estop_t = sup.t
        new = w.freeze(sup.t, ZERO4)  # keep the last good time
        return new, SafetyOutput(ZERO4, False, new.state, tuple(w.events))

    w = _Work(sup, t)
    cmds = inp.commands
    estop_now = inp.estop or "estop" in cmds
    if estop_now:
        w.estop_t = t
    if inp.imu_checksum_errors:
        k = min(inp.imu_checksum_errors, lim.checksum_burst)
        w.checksum_err_t = (w.checksum_err_t + (t,) * k)[-lim.checksum_burst:]

    # -- shutdown: idle now; a process that is exiting cannot be trusted to finish a ramp.
    if inp.shutdown and not w.shutdown:
        w.shutdown = True
        if w.state in _LIVE:
            w.go(State.DISARMED, "agent shutdown: zero torque, axes idle before exit", Kind.SHUTDOWN)
        else:
            w.note("agent shutdown: arming disabled until restart", Kind.SHUTDOWN)

    # -- e-stop: zero torque in this very step, latched.
    if estop_now and w.state is not State.FAULTED:
        src = inp.estop_source or ("command" if "estop" in cmds else "input")
        w.go(State.FAULTED, f"e-stop ({src}): zero torque, axes idle, latched until reset", Kind.ESTOP,
             "estop" if "estop" in cmds else None)

    # -- immediate faults while the axes are live.
    if w.state in _LIVE and inp.bus_down:  # first: the heartbeats below only go stale later
        w.go(State.FAULTED, "CAN link down: no frame reaches the axes; zero torque, latched until reset", Kind.BUS)
    if w.state in _LIVE:
        why = motor_problem(inp, lim)
        if why is None:
            why = _closed_loop_problem(w, inp, lim)
        if why is not None:
            w.go(State.FAULTED, f"motor controller: {why}", Kind.MOTOR)
    if w.state in (State.ARMED, State.RUNNING) and not finite4(inp.tau_request):
        w.go(State.FAULTED, f"non-finite torque request {inp.tau_request}", Kind.TORQUE)
    elif w.state is State.STOPPING and not finite4(inp.tau_request):
        w.begin_stop(State.FAULTED, min(w.stop_deadline, t + lim.stop_ramp_s),
                     f"non-finite torque request {inp.tau_request}", Kind.TORQUE)

    # -- conditions that stop with a ramp (running) or disarm (armed).
    link = link_problem(inp, lim)
    if w.state is State.ARMED and link is not None:
        w.go(State.DISARMED, f"link lost while armed: {link[0]}", Kind.LINK)
    if w.state in (State.RUNNING, State.STOPPING):
        imu = imu_problem(inp, w.checksum_err_t, lim)
        if imu is not None:
            w.begin_stop(State.FAULTED, imu[1] + lim.stop_ramp_s, imu[0], Kind.IMU)
        env = envelope_problem(inp, lim)
        if env is not None:
            w.begin_stop(State.FAULTED, t + lim.stop_ramp_s, env, Kind.ENVELOPE)
        if link is not None:
            w.begin_stop(State.DISARMED, link[1] + lim.controlled_stop_s + lim.stop_ramp_s,
                         f"link lost: {link[0]}", Kind.LINK, controlled=True)

    # -- operator commands, in arrival order.
    for verb in cmds:
        if verb == "estop":
            continue  # handled above, in the same step
        ok, why = accepted(verb, w.state)
        if ok:
            pre = preconditions(verb, w, inp, lim)
            if pre:
                ok, why = False, "; ".join(pre)
        if not ok:
            w.note(f"{verb} refused: {why}", Kind.REFUSED, verb)
            continue
        if verb == "arm":
            w.go(State.ARMED, why, Kind.COMMAND, verb)
        elif verb == "start":
            w.go(State.RUNNING, why, Kind.COMMAND, verb)
        elif verb == "stop":
            w.begin_stop(State.ARMED, t + lim.stop_ramp_s, "operator stop", Kind.COMMAND, verb)
        elif verb == "disarm":
            if w.state is State.ARMED:
                w.go(State.DISARMED, why, Kind.COMMAND, verb)
            else:
                w.begin_stop(State.DISARMED, t + lim.stop_ramp_s, "operator disarm", Kind.COMMAND, verb)
        elif verb == "reset":
            w.clear_errors = True
            if w.state is State.FAULTED:
                w.go(State.DISARMED, f"{why} (was: {w.fault_reason})", Kind.COMMAND, verb)
            else:
                w.note(why, Kind.COMMAND, verb)

    # -- a controlled stop hands over to the ramp: the car is at rest, or it took too long.
    if w.state is State.STOPPING and w.stop_controlled:
        if inp.controller_stopped:
            w.stop_controlled = False
            w.stop_deadline = min(w.stop_deadline, t + lim.stop_ramp_s)
            w.note(f"controlled stop done (car at rest): zero by t={w.stop_deadline:.3f}, then "
                   f"{w.stop_target.value}", Kind.CONTROLLED)
        elif t >= w.stop_deadline - lim.stop_ramp_s - T_EPS:
            w.stop_controlled = False
            w.note(f"controlled stop not done within {lim.controlled_stop_s:.3f} s of its cause: ramp to zero "
                   f"by t={w.stop_deadline:.3f}, then {w.stop_target.value}", Kind.CONTROLLED)

    # -- output.
    if w.state is State.RUNNING or (w.state is State.STOPPING and w.stop_controlled):
        dt = 0.0 if sup.t is None else t - sup.t
        tau = rate_limited(sup.tau, inp.tau_request, dt, lim)
    elif w.state is State.STOPPING:
        tau = ramp(sup.tau, sup.t, t, w.stop_deadline, lim)
        if tau == ZERO4:
            w.go(w.stop_target, f"stop ramp done, now {w.stop_target.value}: {w.stop_reason}", Kind.STOP_DONE)
    else:
        tau = ZERO4
    new = w.freeze(t, tau)
    out = SafetyOutput(tau, new.state in _LIVE, new.state, tuple(w.events), w.clear_errors)
    return new, out


def status(sup: SupervisorState, out: SafetyOutput) -> dict[str, Any]:
    """A JSON-ready snapshot for the ``safety`` telemetry stream."""
    return {
        "state": out.state.value, "tau": list(out.tau), "axes_closed_loop": out.axes_closed_loop,
        "fault_reason": sup.fault_reason, "stop_target": sup.stop_target.value if sup.stop_target else None,
        "stop_deadline": sup.stop_deadline, "stop_controlled": sup.stop_controlled, "engaged": sup.engaged, "shutdown": sup.shutdown,
        "clear_errors": out.clear_errors, "events": [e.to_dict() for e in out.events],
    }


def check_command(verb: str, sup: SupervisorState, inp: SafetyInputs, limits: SafetyLimits) -> tuple[bool, str]:
    """Would ``verb`` be accepted in this state with these inputs? Pure; for a
    caller that wants to answer before stepping (step itself reports refusals
    as Kind.REFUSED events)."""
    ok, why = accepted(verb, sup.state)
    if not ok or verb == "estop":
        return ok, why
    w = _Work(sup, inp.t)
    if w.state is State.ARMED and all(inp.axis_closed_loop):
        w.engaged = True  # as step() would conclude from these inputs
    pre = preconditions(verb, w, inp, limits)
    return (False, "; ".join(pre)) if pre else (True, why)
