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

Every transition (and every refusal, and every extra cause that arrives
while already stopping) yields an ``Event`` so the caller can publish it on
the ``event``/``safety`` telemetry streams and answer the ground station.
"""
from __future__ import annotations

from vehicle_agent.safety.inputs import SafetyInputs
from vehicle_agent.safety.limits import DEFAULT_LIMITS_PATH, SafetyLimits, limits_from_mapping, load_limits
from vehicle_agent.safety.states import (VERBS, WHEELS, Event, Kind, SafetyConfigError, SafetyInputError,
                                         SafetyOutput, State, SupervisorState, initial)
from vehicle_agent.safety.supervisor import check_command, status, step
from vehicle_agent.safety.verbs import accepted, supervisor_verb

__all__ = [
    "State", "Kind", "Event", "VERBS", "SafetyLimits", "SafetyInputs", "SafetyOutput", "SupervisorState",
    "SafetyInputError", "SafetyConfigError", "initial", "step", "accepted", "check_command", "load_limits",
    "limits_from_mapping", "status", "DEFAULT_LIMITS_PATH", "WHEELS", "supervisor_verb",
]
