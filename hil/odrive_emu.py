"""An ODrive (firmware 0.6.x) axis as the agent sees it on CAN: the CANSimple state machine.

What is modelled, because the agent's safety depends on it:
- axis states IDLE / CLOSED_LOOP_CONTROL, controller mode (torque control
  only produces torque in TORQUE_CONTROL), errors latched until Clear_Errors;
- the axis watchdog: *every* frame addressed to the axis feeds it (as the
  real firmware does: polls/RTR and frames it rejects as malformed included),
  and when it expires in closed loop the axis disarms with
  WATCHDOG_TIMER_EXPIRED;
- ODrive's Estop frame: disarm with ESTOP_REQUESTED;
- cyclic messages: heartbeat at its rate, encoder estimates and torques at
  the feedback rate, bus voltage/current slowly.
An axis that is not in closed loop produces no torque at once (the inverter
stops switching); the paper's motor lag applies only in closed loop, which
hil.plant.Plant implements through `enabled`.

Encoder model: the wheel turns at its contact point's longitudinal speed over
R_w (no longitudinal slip, consistent with the paper's tyre model), seen
through the gear ratio and the wheel's direction sign.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from protocol import odrive as od
from protocol.wire import FrameError

_CLOSED_LOOP = od.AxisState.CLOSED_LOOP_CONTROL
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ODriveEmuConfig:
    node_id: int
    heartbeat_hz: float = 50.0
    feedback_hz: float = 200.0  # encoder estimates + torques
    bus_hz: float = 10.0  # bus voltage/current
    watchdog_s: float = 0.2  # 0 disables; ODrive's axis.config.watchdog_timeout
    gear_ratio: float = 1.0
    direction: float = 1.0
    bus_voltage: float = 16.8


class ODriveEmulator:
    def __init__(self, cfg: ODriveEmuConfig, t0: float = 0.0):
        self.cfg = cfg
        self.axis_state = od.AxisState.IDLE
        self.control_mode = od.ControlMode.VOLTAGE_CONTROL
        self.input_mode = od.InputMode.PASSTHROUGH
        self.axis_error = 0
        self.disarm_reason = 0
        self.input_torque = 0.0  # motor side, N m
        self.last_rx_t = t0
        self.heartbeat_on = True  # fault injection: motor-heartbeat-loss
        self.rx_frames = 0
        self.rx_rejected = 0
        self.rx_remote = 0
        # what the last heartbeat said, for the fault matrix's truth-side timing (hil.fault_matrix)
        self.n_hb = 0
        self.last_hb_error = 0
        self.last_hb_state = int(od.AxisState.IDLE)
        # Slow cyclic messages start at a node-dependent phase, as independent
        # controllers powered up at different instants would: four heartbeats
        # in the same 5 ms period would be a load spike no real bus sees.
        ph = (cfg.node_id % 4) / 4.0
        self._next_hb = t0 + ph / cfg.heartbeat_hz
        self._next_fb = t0
        self._next_bus = t0 + ph / cfg.bus_hz
        self._due = t0
        self.pos_rev = 0.0
        self._pos_t = t0
        self._tau_cmd = 0.0  # cached wheel torque command (recomputed on every state change)
        # The drive train is fixed per axis: check it once here (as every conversion would), then the
        # per-frame conversions below are the same expressions as protocol.odrive's, unchecked.
        od.wheel_to_motor_velocity(0.0, cfg.gear_ratio, cfg.direction)
        self._g, self._d = cfg.gear_ratio, cfg.direction
        self._torque_id = cfg.node_id << 5 | od.Cmd.SET_INPUT_TORQUE if 0 <= cfg.node_id <= od.NODE_ID_MAX else -1
        self._fb_dt, self._hb_dt, self._bus_dt = 1.0 / cfg.feedback_hz, 1.0 / cfg.heartbeat_hz, 1.0 / cfg.bus_hz

    # ---------------------------------------------------------------- state
    @property
    def enabled(self) -> bool:
        # (VirtualCar.step evaluates this expression, and reads _tau_cmd, inline for every axis at 1 kHz)
        return self.axis_state == od.AxisState.CLOSED_LOOP_CONTROL and self.axis_error == 0

    def wheel_torque_cmd(self) -> float:
        """The torque this axis asks its motor for, in wheel terms."""
        return self._tau_cmd

    def _update_cmd(self) -> None:
        if (self.axis_state != _CLOSED_LOOP or self.axis_error != 0
                or self.control_mode != od.ControlMode.TORQUE_CONTROL):
            self._tau_cmd = 0.0
        else:
            self._tau_cmd = float(self.input_torque * self._g * self._d)  # od.motor_to_wheel_torque

    def _disarm(self, error: int) -> None:
        self.axis_error |= error
        self.disarm_reason = error
        self.axis_state = od.AxisState.IDLE
        self.input_torque = 0.0
        self._tau_cmd = 0.0

    def inject_error(self, error: int = od.ODriveError.DRV_FAULT) -> None:
        self._disarm(int(error))

    # -------------------------------------------------------------- receive
    def receive(self, arbitration_id: int, data: bytes, t: float) -> None:
        """Handle one frame from the bus; frames for other nodes are ignored."""
        if arbitration_id == self._torque_id and data.__class__ is bytes and len(data) == 8:
            # the frame of every control period: od's codec, without building the message (a refused
            # frame goes through decode_odrive below and is counted there)
            try:
                tq = od.unpack_torque(data, od.DEFAULT_LIMITS)
            except FrameError:
                pass
            else:
                self.last_rx_t = t
                self.rx_frames += 1
                self.input_torque = tq
                self._update_cmd()
                return
        node, _ = od.split_id(arbitration_id) if arbitration_id <= 0x7FF else (-1, -1)
        if node != self.cfg.node_id:
            return
        self.last_rx_t = t  # the watchdog is fed by any frame addressed to the axis
        self.rx_frames += 1
        try:
            m = od.decode_odrive(arbitration_id, data, (self.cfg.node_id,))
        except FrameError:
            self.rx_rejected += 1
            return
        if isinstance(m, od.SetAxisState):
            if m.requested_state == od.AxisState.CLOSED_LOOP_CONTROL:
                if self.axis_error == 0:
                    self.axis_state = od.AxisState.CLOSED_LOOP_CONTROL
            elif m.requested_state == od.AxisState.IDLE:
                self.axis_state = od.AxisState.IDLE
                self.input_torque = 0.0
        elif isinstance(m, od.SetControllerMode):
            self.control_mode = od.ControlMode(m.control_mode)
            self.input_mode = od.InputMode(m.input_mode)
        elif isinstance(m, od.SetInputTorque):
            self.input_torque = m.torque_nm
        elif isinstance(m, od.Estop):
            self._disarm(od.ODriveError.ESTOP_REQUESTED)
        elif isinstance(m, od.ClearErrors):
            self.axis_error = 0
            self.disarm_reason = 0
        self._update_cmd()

    def receive_remote(self, arbitration_id: int, t: float) -> None:
        """A remote (RTR) frame: a poll addressed to the axis feeds the watchdog like any
        other frame (DESIGN.md: "polls included"); the answer itself is not modelled."""
        if arbitration_id >> 5 != self.cfg.node_id or arbitration_id > 0x7FF:
            return
        self.last_rx_t = t
        self.rx_frames += 1
        self.rx_remote += 1

    # ---------------------------------------------------------------- cyclic
    def watchdog(self, t: float) -> None:
        """Disarm with WATCHDOG_TIMER_EXPIRED if nothing addressed the axis for watchdog_s in closed loop."""
        w = self.cfg.watchdog_s
        if w > 0 and self.axis_state == _CLOSED_LOOP and t - self.last_rx_t > w:
            self._disarm(od.ODriveError.WATCHDOG_TIMER_EXPIRED)

    def tick(self, t: float, wheel_tau: float, wheel_omega: float) -> list[tuple[int, bytes]]:
        """Advance to time t (watchdog) and return the cyclic frames due now."""
        self.watchdog(t)
        c = self.cfg
        te = t + 1e-9
        if te < self._due:
            return []
        out: list[tuple[int, bytes]] = []
        n = c.node_id
        g, d = self._g, self._d
        vel = float(wheel_omega * g * d / _TWO_PI)  # od.wheel_to_motor_velocity
        self.pos_rev += vel * (t - self._pos_t)  # encoder position: integrated at the feedback rate
        self._pos_t = t
        if te >= self._next_fb:
            self._next_fb += self._fb_dt
            tgt = self.input_torque if (self.axis_state == _CLOSED_LOOP and self.axis_error == 0) else 0.0  # enabled
            est = float(wheel_tau / g * d)  # od.wheel_to_motor_torque
            out += od.feedback_frames(n, self.pos_rev, vel, tgt, est)  # encoder estimates, torques
        if te >= self._next_hb:
            self._next_hb += self._hb_dt
            if self.heartbeat_on:
                out.append(od.heartbeat_frame(n, self.axis_error, int(self.axis_state), 0, 1))
                self.n_hb += 1
                self.last_hb_error, self.last_hb_state = self.axis_error, int(self.axis_state)
        if te >= self._next_bus:
            self._next_bus += self._bus_dt
            out.append(od.bus_voltage_current_frame(n, c.bus_voltage, abs(self.input_torque) * 2.0))
        self._due = min(self._next_hb, self._next_fb, self._next_bus)
        return out
