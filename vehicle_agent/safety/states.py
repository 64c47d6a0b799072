"""The supervisor's vocabulary: states, event kinds, verbs, its memory between steps
and its output -- the types every other module of the package speaks."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, Optional

Vec4 = tuple[float, float, float, float]
ZERO4: Vec4 = (0.0, 0.0, 0.0, 0.0)
WHEELS = ("FL", "FR", "RL", "RR")

# Deadlines and timeouts are compared with this slack, so that a step landing
# on a boundary up to float rounding (1.05 - 1.0 = 0.050000000000000044)
# counts as on the boundary: "older than timeout" means older by > 1 ns.
T_EPS = 1e-9
# A ramp remainder below this is float dust from summing k/200 step lengths
# (a physically meaningless nano-N m): snap it to exactly zero.
TAU_EPS = 1e-9


class SafetyInputError(ValueError):
    """A SafetyInputs/SafetyLimits was built with the wrong shape or a nonsensical limit."""


class SafetyConfigError(ValueError):
    """The safety limits file is unreadable, has unknown keys or bad values."""


class State(str, Enum):
    """Supervisor states (str-valued so telemetry JSON carries the plain name)."""

    DISARMED = "disarmed"
    ARMED = "armed"
    RUNNING = "running"
    STOPPING = "stopping"
    FAULTED = "faulted"


# Severity of the state a stop ramp ends in: a second cause can only make it worse.
SEVERITY = {State.ARMED: 0, State.DISARMED: 1, State.FAULTED: 2}


class Kind:
    """Event kinds (plain strings for telemetry). ``reason`` is the human text."""

    COMMAND = "command"      # an operator verb was accepted
    REFUSED = "refused"      # an operator verb was refused (from_state == to_state)
    ESTOP = "estop"
    MOTOR = "motor"          # controller error, heartbeat missing, axis out of closed loop
    BUS = "bus"              # the CAN link is down (ENETDOWN): no frame reaches the axes
    TORQUE = "torque"        # non-finite torque request
    CLOCK = "clock"          # time not finite or went backwards
    LINK = "link"            # ground-station heartbeat lost
    IMU = "imu"              # stale, counter jump, checksum burst
    ENVELOPE = "envelope"    # |r|, |beta|, speed, or non-finite estimate
    SHUTDOWN = "shutdown"
    STOP_DONE = "stop_done"  # stop ramp reached zero
    CONTROLLED = "controlled_stop"  # a controlled stop handed over to the ramp (car at rest, or out of time)


VERBS: tuple[str, ...] = ("arm", "disarm", "start", "stop", "reset", "estop")


@dataclass(frozen=True)
class Event:
    """One supervisor event. from_state == to_state for refusals and for extra
    causes noticed while already stopping; verb is set for operator commands."""

    t: float
    from_state: State
    to_state: State
    reason: str
    kind: str
    verb: Optional[str] = None

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "from_state": self.from_state.value, "to_state": self.to_state.value,
                "reason": self.reason, "kind": self.kind, "verb": self.verb}


@dataclass(frozen=True)
class SupervisorState:
    """The supervisor's memory between steps. Start from ``initial()``."""

    state: State = State.DISARMED
    t: Optional[float] = None            # time of the last step
    tau: Vec4 = ZERO4                    # last output torques
    closed_loop_since: Optional[float] = None  # when arming asked the axes for closed loop
    engaged: bool = False                # every axis has reported closed loop since arming
    stop_deadline: Optional[float] = None
    stop_target: Optional[State] = None
    stop_kinds: frozenset = frozenset()  # causes already reported for this stop
    stop_reason: Optional[str] = None    # the cause that decided stop_target
    stop_controlled: bool = False        # the controller's request passes (controlled stop), else the ramp
    checksum_err_t: tuple[float, ...] = ()  # times of the most recent checksum errors
    estop_t: Optional[float] = None      # last time an e-stop was seen
    shutdown: bool = False
    fault_reason: Optional[str] = None   # why we are faulted (for status telemetry)


def initial() -> SupervisorState:
    return SupervisorState()


@dataclass(frozen=True)
class SafetyOutput:
    """What the CAN layer applies this step.

    tau               torques to send (Set_Input_Torque), already clamped and rate limited
    axes_closed_loop  True: keep/put axes in CLOSED_LOOP_CONTROL; False: set them IDLE now
    clear_errors      a reset was accepted: send Clear_Errors to every axis
    """

    tau: Vec4
    axes_closed_loop: bool
    state: State
    events: tuple[Event, ...]
    clear_errors: bool = False


