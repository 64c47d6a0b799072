"""Which operator verb is valid in which state, and what this step's inputs say against it."""
from __future__ import annotations

from typing import Any, Optional

from protocol import keys
from vehicle_agent.safety.checks import envelope_problem, imu_problem, link_problem, motor_problem
from vehicle_agent.safety.inputs import SafetyInputs
from vehicle_agent.safety.limits import SafetyLimits
from vehicle_agent.safety.states import T_EPS, VERBS, WHEELS, State


_STATE_TABLE: dict[tuple[str, State], tuple[bool, str]] = {
    ("arm", State.DISARMED): (True, "arm: axes to closed loop at zero torque"),
    ("arm", State.ARMED): (False, "already armed"),
    ("arm", State.RUNNING): (False, "already armed and running"),
    ("arm", State.STOPPING): (False, "stopping; wait for the stop to finish"),
    ("arm", State.FAULTED): (False, "faulted (latched): send reset first"),
    ("start", State.DISARMED): (False, "not armed: send arm first"),
    ("start", State.ARMED): (True, "start: torque commands pass through"),
    ("start", State.RUNNING): (False, "already running"),
    ("start", State.STOPPING): (False, "stopping; wait for the stop to finish"),
    ("start", State.FAULTED): (False, "faulted (latched): send reset first"),
    ("stop", State.DISARMED): (False, "not running"),
    ("stop", State.ARMED): (False, "not running (armed, zero torque)"),
    ("stop", State.RUNNING): (True, "stop: ramp torques to zero, stay armed"),
    ("stop", State.STOPPING): (False, "already stopping"),
    ("stop", State.FAULTED): (False, "faulted: torque is already zero and axes idle"),
    ("disarm", State.DISARMED): (False, "already disarmed"),
    ("disarm", State.ARMED): (True, "disarm: axes idle"),
    ("disarm", State.RUNNING): (True, "disarm: ramp torques to zero, then axes idle"),
    ("disarm", State.STOPPING): (True, "disarm: axes idle when the stop ramp ends"),
    ("disarm", State.FAULTED): (False, "faulted (latched): send reset, which disarms"),
    ("reset", State.DISARMED): (True, "reset: clear motor controller errors"),
    ("reset", State.ARMED): (False, "nothing to reset while armed: disarm first"),
    ("reset", State.RUNNING): (False, "nothing to reset while running: stop first"),
    ("reset", State.STOPPING): (False, "stopping; reset after the stop"),
    ("reset", State.FAULTED): (True, "reset: clear the latch and motor errors, disarmed"),
}


def supervisor_verb(command_verb: str) -> Optional[str]:
    """The supervisor's verb for an operator command (protocol.keys.VERBS): a manoeuvre is "start", the
    verbs the supervisor shares keep their name, and set-params / heartbeat are not the supervisor's."""
    if command_verb in keys.MANOEUVRE_VERBS:
        return "start"
    return command_verb if command_verb in VERBS else None


def accepted(verb: str, state: State) -> tuple[bool, str]:
    """Whether a verb is valid in a state at all (before any precondition on the
    inputs, e.g. a fresh IMU for start), with the reason to show the operator."""
    if verb == "estop":
        return True, "e-stop: zero torque, axes idle, latched until reset"
    key = (verb, State(state))
    if key not in _STATE_TABLE:
        return False, f"unknown verb {verb!r}; known: {', '.join(VERBS)}"
    return _STATE_TABLE[key]


def preconditions(verb: str, w: Any, inp: SafetyInputs, lim: SafetyLimits) -> list[str]:
    """Reasons to refuse a verb the state table allows, judged on this step's inputs.

    w is the step's scratch state (supervisor._Work); only its shutdown, engaged,
    checksum_err_t and estop_t are read."""
    bad: list[str] = []
    if verb == "arm":
        if w.shutdown:
            bad.append("agent is shutting down")
        link = link_problem(inp, lim)
        if link:
            bad.append(link[0])
        motor = motor_problem(inp, lim)
        if motor:
            bad.append(f"motor controller: {motor}")
        if inp.bus_down:
            bad.append("CAN link down")
    elif verb == "start":
        if not w.engaged:
            out = [WHEELS[i] for i in range(4) if not inp.axis_closed_loop[i]]
            bad.append(f"axes not yet in closed loop ({', '.join(out) or 'waiting for heartbeat'})")
        imu = imu_problem(inp, w.checksum_err_t, lim)
        if imu:
            bad.append(imu[0])
        env = envelope_problem(inp, lim)
        if env:
            bad.append(env)
        link = link_problem(inp, lim)
        if link:
            bad.append(link[0])
    elif verb == "reset":
        if w.estop_t is not None and inp.t - w.estop_t < lim.estop_clear_s - T_EPS:
            bad.append(f"e-stop still asserted (seen {inp.t - w.estop_t:.3f} s ago; needs "
                       f"{lim.estop_clear_s:.3f} s quiet)")
    return bad
