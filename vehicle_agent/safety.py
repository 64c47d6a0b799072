"""Safety supervisor: the last stage every wheel-torque command passes through.

A pure state machine with time passed in (DESIGN.md: test it the way PX4
tests its failsafe logic). ``step(sup, inp, limits) -> (sup', out)`` holds no
clock, does no I/O and never raises on bad *values*: a NaN torque, a stale
timestamp or an unknown verb becomes a fault, a stop or a refusal with a
reason. Only malformed *shapes* (a 3-tuple where four wheels are needed)
raise ``SafetyInputError`` at construction, because that is a programming
error in the caller, not a condition of the car.

States and how to leave them::

    disarmed --arm--> armed --start--> running --stop--> stopping --ramp done--> armed
       ^                |                 |                 |  (target depends on the cause)
       |<--disarm-------+                 +--disarm-------->+ --> disarmed
       |<--------------------- link loss (armed: at once; running: controlled stop) ---------
       |<--reset-- faulted <-- e-stop / motor / NaN torque / clock (from any state, at once)
                           <-- IMU / envelope (running: after the stop ramp)

What each condition does, by state (deliberate; tests/test_safety.py::test_condition_state_table
pins every cell):

============================  ==========  ==============  ===================  =====================
condition                     disarmed    armed           running              stopping
============================  ==========  ==============  ===================  =====================
e-stop (CAN, Zenoh, verb)     faulted     faulted         faulted (tau=0 now)  faulted (tau=0 now)
motor error / no heartbeat    arm refused faulted         faulted (tau=0 now)  faulted (tau=0 now)
CAN link down (ENETDOWN)      arm refused faulted         faulted (tau=0 now)  faulted (tau=0 now)
axis not in closed loop       -           faulted after   faulted              faulted
                                          grace, or if it
                                          left it
NaN/inf torque request        ignored     faulted         faulted (tau=0 now)  ramp ends in faulted
ground-station link loss      arm refused disarmed        controlled stop ->   ends >= disarmed
                                                          disarmed
IMU stale/jump/checksum burst -           start refused   ramp -> faulted      ramp ends in faulted
envelope (r, beta, speed)     -           start refused   ramp -> faulted      ramp ends in faulted
shutdown input                latched     disarmed        disarmed (tau=0 now) disarmed (tau=0 now)
time not finite / backwards   faulted     faulted         faulted (tau=0 now)  faulted (tau=0 now)
============================  ==========  ==============  ===================  =====================

In ``faulted`` the output is zero with axes idle whatever arrives; only an
e-stop still counts (it restarts the ``estop_clear_s`` hold-off on reset).
``shutdown`` latches in every state: ``arm`` is refused until the process restarts.

Why these cells:

* Faults that mean the actuators or the operator's kill switch can no longer
  be trusted (e-stop, motor error, lost motor heartbeat, axis out of closed
  loop, the CAN link down, the controller emitting NaN, time going backwards) cut torque in the
  same step and idle the axes: a ramp would need the very actuator or
  controller that just failed. They latch until ``reset``.
* Conditions about the vehicle's own state or sensing (IMU, envelope) stop
  with a ramp (the motors still work; cutting 0.8 N m per wheel instantly in
  a drift is a yaw-moment step) and latch as ``faulted``: the operator must
  look at it and reset.
* Link loss is about the operator, not the car: the agent still trusts its
  sensors and actuators, so the *controller* brings the car to rest (a
  controlled stop, below) and the car then *disarms* (axes idle), no latch;
  once the link is back the operator re-arms. Cutting torque instead would
  leave the car rolling on at drift speed with nobody watching. While merely
  armed (zero torque) the car just disarms. (notes/stopping.md: every kind.)
* Before ``start``, IMU and envelope problems refuse the start rather than
  fault, because nothing is moving yet.
* ``reset`` only ever leads to ``disarmed`` (the safe state) and only
  re-checks the e-stop (refused while one was seen within
  ``estop_clear_s``): every other cause is re-checked by ``arm``/``start``,
  and refusing reset on a motor error would deadlock, since reset is what
  tells the CAN layer to send Clear_Errors (``out.clear_errors``).

Torque shaping (the property tests pin these):

* running: ``|tau| <= tau_max`` per wheel and ``|tau[k]-tau[k-1]| <=
  rate_max * (t[k]-t[k-1])``.
* stopping, controlled (link loss): the controller's request passes with the
  running limits (clamp, rate_max) while it brings the car to rest; it ends
  when the loop reports ``controller_stopped`` (then a ramp from ~0), when a
  cause that needs a ramp arrives (IMU, envelope, NaN torque, operator disarm:
  the ramp below, never back to controlled), or ``controlled_stop_s`` after
  its cause (then the ramp, so the stop deadline is cause + controlled_stop_s
  + stop_ramp_s).
* stopping, ramp: every wheel moves toward zero (never overshooting, never
  growing) at ``rate_max``, *faster only if needed* to reach exactly zero
  by the stop deadline (cause time + ``stop_ramp_s``; for a stale IMU the cause
  time is its last valid frame + ``imu_timeout``, not the step that noticed it).
  With tau_max=1.2 N m (hardware) and rate_max=5 N m/s a full-scale stop
  needs 6 N m/s, so that is the one place a ramp is steeper than rate_max.
* immediate faults, e-stop and shutdown: a step to zero in the same step.
* every other state: exactly zero.

Every transition (and every refusal, and every extra cause that arrives
while already stopping) yields an ``Event`` so the caller can publish it on
the ``event``/``safety`` telemetry streams and answer the ground station.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import Enum
from pathlib import Path
from typing import Any, Mapping, Optional, Union

Vec4 = tuple[float, float, float, float]
ZERO4: Vec4 = (0.0, 0.0, 0.0, 0.0)
WHEELS = ("FL", "FR", "RL", "RR")

# Deadlines and timeouts are compared with this slack, so that a step landing
# on a boundary up to float rounding (1.05 - 1.0 = 0.050000000000000044)
# counts as on the boundary: "older than timeout" means older by > 1 ns.
_T_EPS = 1e-9
# A ramp remainder below this is float dust from summing k/200 step lengths
# (a physically meaningless nano-N m): snap it to exactly zero.
_TAU_EPS = 1e-9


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
_SEVERITY = {State.ARMED: 0, State.DISARMED: 1, State.FAULTED: 2}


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
class SafetyLimits:
    """Limits of the supervisor (SI units). Defaults and why:

    ==================  =======  ==============================================================
    field               default  reasoning
    ==================  =======  ==============================================================
    tau_max             0.8 N m  paper's simulation tau_max (nominal profile); ``for_profile``
                                 takes the active VehicleParams' (1.2 on hardware)
    rate_max            5 N m/s  paper's motor torque-rate bound taudot_max: the actuator cannot
                                 follow faster commands, and it sits above the controller's own
                                 slew (2.8 N m/s) so the supervisor never reshapes a healthy
                                 command, it only catches a broken one
    link_timeout        0.5 s    5 missed ground-station heartbeats at 10 Hz: Wi-Fi drops a few
                                 hundred ms routinely; at 2 m/s the car covers 1 m before the stop
    stop_ramp_s         0.2 s    issue spec; at rate_max a full 0.8 N m ramp takes 0.16 s
    imu_timeout         0.05 s   10 control periods at 200 Hz: the estimator dead-reckons blind
                                 beyond that and r (the one fed-back signal) is gone
    checksum_burst      3        one corrupt frame is noise on a CAN bus; three within
    checksum_window_s   0.1 s    100 ms means a failing node or harness
    motor_hb_timeout    0.1 s    5 heartbeat periods at 50 Hz: a dead node is idled within 0.1 s;
                                 0.06 s (3 periods) tripped the real-time HIL demo on a loaded
                                 host, where a 25 ms scheduling delay on top of the 20 ms period
                                 is normal (the ODrive's own watchdog is 0.2 s)
    closed_loop_grace_s 0.5 s    time an axis may take to report CLOSED_LOOP after arming
                                 (state change + next heartbeat; calibrated ODrive: ~20 ms)
    r_max               5 rad/s  the drift holds |r| = 2.8 rad/s; a late pulse switch overshoots
                                 r to ~6 and spins out (drift-control-findings.md), so trip on
                                 the way up, before the peak, with 2 rad/s above any hold transient
    beta_max            50 deg   drifts hold 20-30 deg and the known wrong attractor sits at
                                 42-44 deg (still a controlled drift); beyond 50 deg it is a spin
    beta_min_speed      0.5 m/s  below this beta = atan2(v, u) is noise (near standstill it can be
                                 anything), so |beta| is only judged above it
    speed_max           4 m/s    geofence: twice the 2 m/s drift speed, still stoppable in the
                                 lab arena (coast-down of a 7 kg car at ~0.85 g: < 1 m)
    estop_clear_s       0.5 s    a held e-stop button repeats at >= 10 Hz; reset is refused until
                                 the e-stop has been quiet this long
    controlled_stop_s   6.0 s    a controlled stop (link loss) may last this long from its cause
                                 before the ramp takes over: the stop phase needs ~2.2 s from a
                                 2 m/s drift and ~3.5 s from the 4 m/s geofence; the controller's
                                 own bound (controller_params.toml stop_s) is 5 s
    ==================  =======  ==============================================================
    """

    tau_max: float = 0.8
    rate_max: float = 5.0
    link_timeout: float = 0.5
    stop_ramp_s: float = 0.2
    imu_timeout: float = 0.05
    checksum_burst: int = 3
    checksum_window_s: float = 0.1
    motor_hb_timeout: float = 0.1
    closed_loop_grace_s: float = 0.5
    r_max: float = 5.0
    beta_max: float = math.radians(50.0)
    beta_min_speed: float = 0.5
    speed_max: float = 4.0
    estop_clear_s: float = 0.5
    controlled_stop_s: float = 6.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "checksum_burst":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise SafetyInputError(f"checksum_burst must be an int >= 1, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SafetyInputError(f"{f.name} must be a finite number, got {v!r}")
            if f.name == "beta_min_speed":
                if v < 0:
                    raise SafetyInputError(f"beta_min_speed must be >= 0, got {v!r}")
            elif v <= 0:
                raise SafetyInputError(f"{f.name} must be > 0, got {v!r}")

    @classmethod
    def for_profile(cls, params: Any, **overrides: Any) -> "SafetyLimits":
        """Limits for a vehicle profile (VehicleParams): tau_max from the profile."""
        kw = {"tau_max": float(params.tau_max)}
        kw.update(overrides)
        return cls(**kw)


DEFAULT_LIMITS_PATH = Path(__file__).with_name("safety_limits.toml")


def load_limits(path: Union[str, Path, None] = None, params: Any = None) -> SafetyLimits:
    """Read ``[safety]`` from a TOML file (default: the shipped safety_limits.toml).

    With ``params`` (a VehicleParams), tau_max is the profile's; a tau_max in
    the file can only lower it (a config file must not raise a torque limit
    above what the vehicle profile allows).
    """
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise SafetyConfigError("reading safety limits needs Python >= 3.11 or the 'tomli' package") from None
    p = Path(path) if path is not None else DEFAULT_LIMITS_PATH
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as e:
        raise SafetyConfigError(f"cannot read safety limits {p}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SafetyConfigError(f"{p}: not valid TOML: {e}") from None
    return limits_from_mapping(doc.get("safety", {}), params=params, source=str(p))


def limits_from_mapping(m: Mapping[str, Any], params: Any = None, source: str = "limits") -> SafetyLimits:
    known = {f.name for f in fields(SafetyLimits)}
    unknown = sorted(set(m) - known - {"beta_max_deg"})
    if unknown:
        raise SafetyConfigError(f"{source}: unknown safety limit(s) {', '.join(unknown)}; known: "
                                f"{', '.join(sorted(known | {'beta_max_deg'}))}")
    kw = dict(m)
    if "beta_max_deg" in kw:
        if "beta_max" in kw:
            raise SafetyConfigError(f"{source}: give beta_max (rad) or beta_max_deg, not both")
        deg = kw.pop("beta_max_deg")
        if isinstance(deg, bool) or not isinstance(deg, (int, float)):
            raise SafetyConfigError(f"{source}: beta_max_deg must be a number, got {deg!r}")
        kw["beta_max"] = math.radians(deg)
    if params is not None:
        kw["tau_max"] = min(float(params.tau_max), float(kw.get("tau_max", params.tau_max)))
    try:
        return SafetyLimits(**kw)
    except SafetyInputError as e:
        raise SafetyConfigError(f"{source}: {e}") from None


def _vec(name: str, v: Any, conv) -> tuple:
    try:
        t = tuple(v)
    except TypeError:
        raise SafetyInputError(f"{name} must be a sequence of 4 (FL, FR, RL, RR), got {v!r}") from None
    if len(t) != 4:
        raise SafetyInputError(f"{name} must have 4 entries (FL, FR, RL, RR), got {len(t)}")
    return tuple(conv(x) for x in t)


def _opt_float(x: Any) -> Optional[float]:
    return None if x is None else float(x)


def _err_code(x: Any) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise SafetyInputError(f"motor_error entries are axis error codes (int >= 0, 0 = ok), got {x!r}")
    return x


def _inputs_exact(i: "SafetyInputs") -> bool:
    """True if SafetyInputs.__post_init__ would leave every field as it is (the control loop's
    case: floats, 4-tuples of exact types, bools), so it can skip converting them one by one."""
    tau, me, hb, cl, cmds, n = (i.tau_request, i.motor_error, i.motor_hb_t, i.axis_closed_loop, i.commands,
                                i.imu_checksum_errors)
    lt, it = i.link_alive_t, i.imu_last_valid_t
    if not (i.t.__class__ is float and i.r.__class__ is float and i.beta_est.__class__ is float
            and i.speed.__class__ is float and (lt is None or lt.__class__ is float)
            and (it is None or it.__class__ is float) and n.__class__ is int and n >= 0
            and i.estop.__class__ is bool and i.shutdown.__class__ is bool and i.imu_counter_jump.__class__ is bool
            and i.controller_stopped.__class__ is bool and i.bus_down.__class__ is bool
            and tau.__class__ is tuple and me.__class__ is tuple and hb.__class__ is tuple and cl.__class__ is tuple
            and cmds.__class__ is tuple and len(tau) == 4 and len(me) == 4 and len(hb) == 4 and len(cl) == 4):
        return False
    for x in tau:
        if x.__class__ is not float:
            return False
    for x in me:
        if x.__class__ is not int or x < 0:
            return False
    for x in hb:
        if x is not None and x.__class__ is not float:
            return False
    for x in cl:
        if x.__class__ is not bool:
            return False
    for x in cmds:
        if x.__class__ is not str:
            return False
    return True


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
        if _inputs_exact(self):
            return  # every field already is what the conversions below would make of it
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


# --- pure helpers ------------------------------------------------------------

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


def accepted(verb: str, state: State) -> tuple[bool, str]:
    """Whether a verb is valid in a state at all (before any precondition on the
    inputs, e.g. a fresh IMU for start), with the reason to show the operator."""
    if verb == "estop":
        return True, "e-stop: zero torque, axes idle, latched until reset"
    key = (verb, State(state))
    if key not in _STATE_TABLE:
        return False, f"unknown verb {verb!r}; known: {', '.join(VERBS)}"
    return _STATE_TABLE[key]


def _age(t: float, ts: Optional[float]) -> float:
    if ts is None or not math.isfinite(ts):
        return math.inf
    return t - ts


def _fmt_age(a: float) -> str:
    return "never received" if math.isinf(a) else f"{a:.3f} s old"


def _motor_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    t, hb, err, limit = inp.t, inp.motor_hb_t, inp.motor_error, lim.motor_hb_timeout + _T_EPS
    isfinite = math.isfinite
    for i in range(4):  # the usual answer, quickly: no error and every heartbeat fresh (as _age below)
        ts = hb[i]
        if err[i] or ts is None or not isfinite(ts) or t - ts > limit:
            break
    else:
        return None
    bad = []
    for i, w in enumerate(WHEELS):
        if inp.motor_error[i]:
            bad.append(f"{w} axis error 0x{inp.motor_error[i]:08X}")
        a = _age(inp.t, inp.motor_hb_t[i])
        if a > lim.motor_hb_timeout + _T_EPS:
            bad.append(f"{w} heartbeat {_fmt_age(a)} (> {lim.motor_hb_timeout:.3f} s)")
    return "; ".join(bad) if bad else None


def _link_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[tuple[str, float]]:
    """(reason, time the link counted as lost) or None."""
    a = _age(inp.t, inp.link_alive_t)
    if a > lim.link_timeout + _T_EPS:
        t_cause = inp.t if math.isinf(a) else inp.link_alive_t + lim.link_timeout
        return f"ground-station heartbeat {_fmt_age(a)} (> {lim.link_timeout:.3f} s)", t_cause
    return None


def _checksum_burst(times: tuple[float, ...], t: float, lim: SafetyLimits) -> int:
    return sum(1 for e in times if t - e <= lim.checksum_window_s + _T_EPS)


def _imu_problem(inp: SafetyInputs, times: tuple[float, ...], lim: SafetyLimits) -> Optional[tuple[str, float]]:
    a = _age(inp.t, inp.imu_last_valid_t)
    if a > lim.imu_timeout + _T_EPS:
        t_cause = inp.t if math.isinf(a) else inp.imu_last_valid_t + lim.imu_timeout
        return f"IMU stale: last valid frame {_fmt_age(a)} (> {lim.imu_timeout:.3f} s)", t_cause
    if inp.imu_counter_jump:
        return "IMU frame counter jumped (frames lost or IMU node reset)", inp.t
    n = _checksum_burst(times, inp.t, lim)
    if n >= lim.checksum_burst:
        return (f"IMU checksum error burst: {n} errors within {lim.checksum_window_s:.3f} s "
                f"(limit {lim.checksum_burst})"), inp.t
    return None


def _envelope_problem(inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    if not (math.isfinite(inp.r) and math.isfinite(inp.beta_est) and math.isfinite(inp.speed)):
        return f"state estimate not finite (r={inp.r}, beta={inp.beta_est}, speed={inp.speed})"
    bad = []
    if abs(inp.r) > lim.r_max:
        bad.append(f"|r| {abs(inp.r):.2f} rad/s > {lim.r_max:.2f}")
    speed = abs(inp.speed)  # a signed u from the estimator works too
    if speed >= lim.beta_min_speed and abs(inp.beta_est) > lim.beta_max:
        bad.append(f"|beta| {math.degrees(abs(inp.beta_est)):.1f} deg > {math.degrees(lim.beta_max):.1f}")
    if speed > lim.speed_max:
        bad.append(f"speed {speed:.2f} m/s > geofence {lim.speed_max:.2f}")
    return "envelope: " + "; ".join(bad) if bad else None


def _closed_loop_problem(w: "_Work", inp: SafetyInputs, lim: SafetyLimits) -> Optional[str]:
    """Engagement tracking: after arming every axis must report closed loop within
    the grace time, and once all have, none may leave it."""
    out_of_loop = [WHEELS[i] for i in range(4) if not inp.axis_closed_loop[i]]
    if not w.engaged:
        if not out_of_loop:
            w.engaged = True
            return None
        since = w.closed_loop_since if w.closed_loop_since is not None else inp.t
        if inp.t - since > lim.closed_loop_grace_s + _T_EPS:
            return (f"axis {', '.join(out_of_loop)} did not enter closed loop within "
                    f"{lim.closed_loop_grace_s:.3f} s of arming")
        return None
    if out_of_loop:
        return f"axis {', '.join(out_of_loop)} left closed loop"
    return None


def _clamp(x: float, m: float) -> float:
    return m if x > m else (-m if x < -m else x)


def _rate_limited(prev: Vec4, req: Vec4, dt: float, lim: SafetyLimits) -> Vec4:
    d = lim.rate_max * dt
    m = lim.tau_max
    out = []
    for p, q in zip(prev, req):  # _clamp(p + _clamp(_clamp(q, m) - p, d), m), written out
        target = m if q > m else (-m if q < -m else q)
        x = target - p
        x = p + (d if x > d else (-d if x < -d else x))
        out.append(m if x > m else (-m if x < -m else x))
    return tuple(out)  # type: ignore[return-value]


def _finite4(v: Vec4) -> bool:
    isfinite = math.isfinite
    return isfinite(v[0]) and isfinite(v[1]) and isfinite(v[2]) and isfinite(v[3])


def _ramp(prev: Vec4, t_prev: Optional[float], t: float, deadline: float, lim: SafetyLimits) -> Vec4:
    """Move each wheel toward zero at rate_max, steeper only if needed to land
    on zero exactly at the deadline; never overshoot, never grow."""
    if t >= deadline - _T_EPS:
        return ZERO4
    dt = 0.0 if t_prev is None else t - t_prev
    remaining = deadline - (t if t_prev is None else t_prev)
    out = []
    for p in prev:
        a = min(abs(p), lim.tau_max)
        dec = max(lim.rate_max * dt, a * dt / remaining)
        m = a - dec
        out.append(math.copysign(m, p) if m > _TAU_EPS else 0.0)
    return tuple(out)  # type: ignore[return-value]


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
        worse = _SEVERITY[target] > _SEVERITY[self.stop_target]
        earlier = deadline < self.stop_deadline - _T_EPS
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
        why = _motor_problem(inp, lim)
        if why is None:
            why = _closed_loop_problem(w, inp, lim)
        if why is not None:
            w.go(State.FAULTED, f"motor controller: {why}", Kind.MOTOR)
    if w.state in (State.ARMED, State.RUNNING) and not _finite4(inp.tau_request):
        w.go(State.FAULTED, f"non-finite torque request {inp.tau_request}", Kind.TORQUE)
    elif w.state is State.STOPPING and not _finite4(inp.tau_request):
        w.begin_stop(State.FAULTED, min(w.stop_deadline, t + lim.stop_ramp_s),
                     f"non-finite torque request {inp.tau_request}", Kind.TORQUE)

    # -- conditions that stop with a ramp (running) or disarm (armed).
    link = _link_problem(inp, lim)
    if w.state is State.ARMED and link is not None:
        w.go(State.DISARMED, f"link lost while armed: {link[0]}", Kind.LINK)
    if w.state in (State.RUNNING, State.STOPPING):
        imu = _imu_problem(inp, w.checksum_err_t, lim)
        if imu is not None:
            w.begin_stop(State.FAULTED, imu[1] + lim.stop_ramp_s, imu[0], Kind.IMU)
        env = _envelope_problem(inp, lim)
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
            pre = _preconditions(verb, w, inp, lim)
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
        elif t >= w.stop_deadline - lim.stop_ramp_s - _T_EPS:
            w.stop_controlled = False
            w.note(f"controlled stop not done within {lim.controlled_stop_s:.3f} s of its cause: ramp to zero "
                   f"by t={w.stop_deadline:.3f}, then {w.stop_target.value}", Kind.CONTROLLED)

    # -- output.
    if w.state is State.RUNNING or (w.state is State.STOPPING and w.stop_controlled):
        dt = 0.0 if sup.t is None else t - sup.t
        tau = _rate_limited(sup.tau, inp.tau_request, dt, lim)
    elif w.state is State.STOPPING:
        tau = _ramp(sup.tau, sup.t, t, w.stop_deadline, lim)
        if tau == ZERO4:
            w.go(w.stop_target, f"stop ramp done, now {w.stop_target.value}: {w.stop_reason}", Kind.STOP_DONE)
    else:
        tau = ZERO4
    new = w.freeze(t, tau)
    out = SafetyOutput(tau, new.state in _LIVE, new.state, tuple(w.events), w.clear_errors)
    return new, out


def _preconditions(verb: str, w: _Work, inp: SafetyInputs, lim: SafetyLimits) -> list[str]:
    """Reasons to refuse a verb the state table allows, judged on this step's inputs."""
    bad: list[str] = []
    if verb == "arm":
        if w.shutdown:
            bad.append("agent is shutting down")
        link = _link_problem(inp, lim)
        if link:
            bad.append(link[0])
        motor = _motor_problem(inp, lim)
        if motor:
            bad.append(f"motor controller: {motor}")
        if inp.bus_down:
            bad.append("CAN link down")
    elif verb == "start":
        if not w.engaged:
            out = [WHEELS[i] for i in range(4) if not inp.axis_closed_loop[i]]
            bad.append(f"axes not yet in closed loop ({', '.join(out) or 'waiting for heartbeat'})")
        imu = _imu_problem(inp, w.checksum_err_t, lim)
        if imu:
            bad.append(imu[0])
        env = _envelope_problem(inp, lim)
        if env:
            bad.append(env)
        link = _link_problem(inp, lim)
        if link:
            bad.append(link[0])
    elif verb == "reset":
        if w.estop_t is not None and inp.t - w.estop_t < lim.estop_clear_s - _T_EPS:
            bad.append(f"e-stop still asserted (seen {inp.t - w.estop_t:.3f} s ago; needs "
                       f"{lim.estop_clear_s:.3f} s quiet)")
    return bad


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
    pre = _preconditions(verb, w, inp, limits)
    return (False, "; ".join(pre)) if pre else (True, why)


__all__ = [
    "State", "Kind", "Event", "VERBS", "SafetyLimits", "SafetyInputs", "SafetyOutput", "SupervisorState",
    "SafetyInputError", "SafetyConfigError", "initial", "step", "accepted", "check_command", "load_limits",
    "limits_from_mapping", "status", "DEFAULT_LIMITS_PATH", "WHEELS",
]
