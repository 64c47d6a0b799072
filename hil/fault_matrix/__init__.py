"""`hil faults`: every fault kind injected into a short circle, judged from the plant's truth.

Each row is one lockstep run (the agent's real loop, the emulated ODrives and
IMU on a CAN bus, :mod:`hil.faults` injecting) with the fault ~0.7 s into the
circle's hold. What is judged comes from the truth side only: the actual motor
torques on the log's truth channel ``hil/<vid>/truth`` (sampled at the plant
rate around the fault, so times are real to 1 ms) and the emulators' own axis
states; the agent's telemetry is used only for its supervisor state and its
replies to the operator commands of the row's script.

Time to zero is measured from the *cause* of the fault as the spec defines it,
computed from what went on the bus (not from what the agent noticed):

========================  =================================================  ===========================
fault                     cause                                              limit (from the cause)
========================  =================================================  ===========================
link-loss                 last heartbeat + link_timeout (0.5 s)              controlled_stop_s +
                                                                             stop_ramp_s + 1 plant step
imu-stale                 last valid IMU sample + imu_timeout (50 ms)        stop_ramp_s + 1 plant step
imu-garbage               the checksum burst (3rd bad sample in 0.1 s), or   stop_ramp_s + 1 plant step
                          stale, whichever comes first
motor-error:W             the first heartbeat of W reporting the error       1 control period + 1 plant step
motor-heartbeat-loss:W    W's last heartbeat + motor_hb_timeout (0.1 s)      1 control period + 1 plant step
estop-zenoh / estop-can   the first e-stop command / frame                   1 control period + 1 plant step
agent-stall               the last frame to the axes + watchdog (0.2 s)      2 plant steps (the emulator
                                                                             checks its watchdog once a
                                                                             plant step, the plant applies
                                                                             an idle axis at its next one)
========================  =================================================  ===========================

The timeouts are read from the agent's own SafetyLimits (in parentheses: the
shipped safety_limits.toml) and the emulators' watchdog_s, so the table
follows the spec if that is retuned. "1 control period" is the agent noticing:
it stamps a frame's receipt at the period that reads it, and a frame put on
the bus just after a period waits for the next one (the ``estop-can`` rows),
as does a timeout that expires between two periods (heartbeat loss). "1 plant
step" is the HIL's actuation latency: the plant samples the axes' state once
per step. Rows whose cause lands just after an agent period therefore use the
whole allowance (zero margin); that is the worst case the limit describes.

Link loss is the one *controlled* stop (notes/stopping.md): the agent still
trusts its sensors, so its controller leaves the drift and brakes the car to
rest before the axes idle. Its row is judged on the car's motion as well, from
the truth: when the torque is zero for good the car is at rest (speed below
REST_SPEED), from the supervisor's stop on the car turns less than
MAX_TURN_DEG, and |r| has decayed below R_SETTLED within R_SETTLE_S of it.

Every row also checks the latch: from the limit on until the script's first
accepted reset/arm, torque is zero, every emulated axis is idle and the agent
(when it runs) holds its latched state; then the script's resets and re-arms
get the expected answers (e.g. reset refused while an e-stop is still being
repeated, arm refused while a motor error persists) and the car ends re-armed
at zero torque. The can-fuzz row instead flies 5 s of the hold under 2000
frames/s of garbage: the loop publishes every period and keeps no backlog, the
agent counts every fuzz frame as a receive error (can_stats rx_errors), nothing
trips, and the paper's metrics hold (hil.metrics.meets_paper).

The agent runs with its UKF, as on the car (``--estimator none`` saves ~20 %
of the CPU time; no row's outcome depends on it, since the controller is
open-beta and the supervisor's envelope is far from a healthy circle). The
whole matrix is ~35-45 s of CPU here (11 lockstep runs, ~100 s simulated).
"""
from __future__ import annotations

from hil.fault_matrix.cases import Case, default_cases
from hil.fault_matrix.cli import add_faults_parser, cmd_faults, format_table, main
from hil.fault_matrix.judging import CONTROLLED, MAX_TURN_DEG, REST_SPEED, ZERO_EPS, Row, judge
from hil.fault_matrix.matrix import run_case, run_matrix
from hil.fault_matrix.running import MatrixInjector, MatrixRun, Tick

__all__ = ["Case", "default_cases", "add_faults_parser", "cmd_faults", "format_table", "main", "CONTROLLED",
           "MAX_TURN_DEG", "REST_SPEED", "ZERO_EPS", "Row", "judge", "run_case", "run_matrix", "MatrixInjector",
           "MatrixRun", "Tick"]
