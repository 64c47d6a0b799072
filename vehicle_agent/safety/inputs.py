"""What the supervisor looks at in one step, converted once to exact types so the
checks never meet a string where a float belongs."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from vehicle_agent.safety.states import ZERO4, SafetyInputError, Vec4


def _vec(name: str, v: Any, conv) -> tuple:
    try:
        t = tuple(v)
    except TypeError:
        raise SafetyInputError(f"{name} must be a sequence of 4 (FL, FR, RL, RR), got {v!r}") from None
    if len(t) != 4:
        raise SafetyInputError(f"{name} must have 4 entries (FL, FR, RL, RR), got {len(t)}")
    return tuple(map(conv, t))


def _opt_float(x: Any) -> Optional[float]:
    return None if x is None else float(x)


def _err_code(x: Any) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise SafetyInputError(f"motor_error entries are axis error codes (int >= 0, 0 = ok), got {x!r}")
    return x


@dataclass(frozen=True)
class SafetyInputs:
    """Everything the supervisor looks at in one control step.

    All times are the *agent's* monotonic clock in seconds, stamped when the
    message was received (never a sender's t_ns: other clocks drift). None
    means "never received", which counts as stale.

    t                   this step's time
    tau_request         the controller's wheel torques FL, FR, RL, RR (N m), any float
    link_alive_t        receipt time of the last ground-station heartbeat
    imu_last_valid_t    receipt time of the last IMU frame set with good checksum and counter
    imu_counter_jump    the IMU counter did not advance by exactly one (mod wrap) this step
    imu_checksum_errors IMU frames with a bad checksum since the last step
    motor_error         ODrive axis_error per axis from its heartbeat (0 = none)
    motor_hb_t          receipt time of each axis' last heartbeat
    axis_closed_loop    each axis' last heartbeat reported CLOSED_LOOP_CONTROL (axis_state 8)
    r, beta_est, speed  estimator outputs: yaw rate (rad/s), sideslip (rad), |velocity| (m/s)
    estop               an e-stop was seen this step from any source (CAN ODrive Estop 0x02
                        or the project e-stop frame, Zenoh cmd/estop)
    estop_source        free text for the event reason ("can", "zenoh", ...)
    commands            operator verbs received this step, in arrival order
    shutdown            the agent got SIGINT/SIGTERM: idle the axes now
    controller_stopped  the controller finished its stop phase (car at rest): a controlled
                        stop ends now
    bus_down            the CAN link is down (a send or receive failed with ENETDOWN this
                        step or before, and no frame has passed since): nothing reaches the axes
    """

    t: float
    tau_request: Vec4 = ZERO4
    link_alive_t: Optional[float] = None
    imu_last_valid_t: Optional[float] = None
    imu_counter_jump: bool = False
    imu_checksum_errors: int = 0
    motor_error: tuple[int, int, int, int] = (0, 0, 0, 0)
    motor_hb_t: tuple[Optional[float], ...] = (None, None, None, None)
    axis_closed_loop: tuple[bool, bool, bool, bool] = (False, False, False, False)
    r: float = 0.0
    beta_est: float = 0.0
    speed: float = 0.0
    estop: bool = False
    estop_source: str = ""
    commands: tuple[str, ...] = ()
    shutdown: bool = False
    controller_stopped: bool = False
    bus_down: bool = False

    def __post_init__(self) -> None:
        s = object.__setattr__
        try:
            s(self, "t", float(self.t))
            s(self, "r", float(self.r))
            s(self, "beta_est", float(self.beta_est))
            s(self, "speed", float(self.speed))
            s(self, "link_alive_t", _opt_float(self.link_alive_t))
            s(self, "imu_last_valid_t", _opt_float(self.imu_last_valid_t))
        except (TypeError, ValueError) as e:
            raise SafetyInputError(f"SafetyInputs: a time or estimate is not a number: {e}") from None
        s(self, "tau_request", _vec("tau_request", self.tau_request, float))
        s(self, "motor_error", _vec("motor_error", self.motor_error, _err_code))
        s(self, "motor_hb_t", _vec("motor_hb_t", self.motor_hb_t, _opt_float))
        s(self, "axis_closed_loop", _vec("axis_closed_loop", self.axis_closed_loop, bool))
        n = self.imu_checksum_errors
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise SafetyInputError(f"imu_checksum_errors must be an int >= 0, got {n!r}")
        if isinstance(self.commands, str):
            raise SafetyInputError("commands must be a sequence of verbs, not a single string")
        s(self, "commands", tuple(str(c) for c in self.commands))
        s(self, "estop", bool(self.estop))
        s(self, "shutdown", bool(self.shutdown))
        s(self, "imu_counter_jump", bool(self.imu_counter_jump))
        s(self, "controller_stopped", bool(self.controller_stopped))
        s(self, "bus_down", bool(self.bus_down))
