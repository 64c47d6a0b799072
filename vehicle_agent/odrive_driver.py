"""ODrive CANSimple (firmware 0.6.x) implementation of MotorDriver."""
from __future__ import annotations

import math
from typing import Optional, Sequence

from protocol import odrive as od
from protocol.wire import FrameError

from .motor_driver import AxisStatus, Frame, MotorDriver


_HEARTBEAT, _ENCODER, _TORQUES = int(od.Cmd.HEARTBEAT), int(od.Cmd.GET_ENCODER_ESTIMATES), int(od.Cmd.GET_TORQUES)
_CLOSED_LOOP = od.AxisState.CLOSED_LOOP_CONTROL
_TWO_PI = 2.0 * math.pi


class ODriveDriver(MotorDriver):
    """The four axes' CANSimple traffic.

    The node ids, gear ratio, wheel directions and limits are fixed at
    construction: the receive fast path (the cyclic feedback, thousands of
    frames a second) and the torque frames use tables built from them.
    """

    def __init__(self, node_ids: Sequence[int] = od.DEFAULT_NODE_IDS, gear_ratio: float = 1.0,
                 wheel_dir: Sequence[float] = (1.0, 1.0, 1.0, 1.0), wheel_tau_max: float = 0.8):
        self.node_ids = od.validate_node_ids(tuple(node_ids))
        if len(self.node_ids) != 4:
            raise ValueError("need exactly four node ids (FL, FR, RL, RR)")
        self.gear_ratio = float(gear_ratio)
        self.wheel_dir = tuple(float(d) for d in wheel_dir)
        self.limits = od.Limits.for_wheel_torque(wheel_tau_max, gear_ratio, margin=1.05)
        self._wheel_of = {n: i for i, n in enumerate(self.node_ids)}
        self.status = [AxisStatus() for _ in range(4)]
        # arbitration id -> (cmd, wheel, gear ratio, direction) of the frames handle() reads without
        # building a message; a wheel whose drive train fails od's check stays on the checked path
        self._rx: dict[int, tuple[int, int, float, float]] = {}
        for i, n in enumerate(self.node_ids):
            try:
                d = self.wheel_dir[i]
                od.motor_to_wheel_velocity(0.0, self.gear_ratio, d)  # raises ValueError for a bad drive train
            except (ValueError, IndexError):
                continue
            for cmd in (_HEARTBEAT, _ENCODER, _TORQUES):
                self._rx[n << 5 | cmd] = (cmd, i, self.gear_ratio, d)

    def arm_frames(self) -> list[Frame]:
        out = []
        for n in self.node_ids:
            out.append(od.SetControllerMode(n, od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH).encode(self.limits))
            out.append(od.SetInputTorque(n, 0.0).encode(self.limits))
            out.append(od.SetAxisState(n, od.AxisState.CLOSED_LOOP_CONTROL).encode(self.limits))
        return out

    def disarm_frames(self) -> list[Frame]:
        out = []
        for n in self.node_ids:
            out.append(od.SetInputTorque(n, 0.0).encode(self.limits))
            out.append(od.SetAxisState(n, od.AxisState.IDLE).encode(self.limits))
        return out

    def torque_frames(self, wheel_tau: Sequence[float]) -> list[Frame]:
        out = []
        g, lim = self.gear_ratio, self.limits
        for n, d, tau in zip(self.node_ids, self.wheel_dir, wheel_tau):
            out.append(od.input_torque_frame(n, float(od.wheel_to_motor_torque(tau, g, d)), lim))
        return out

    def estop_frames(self) -> list[Frame]:
        return [od.Estop(n).encode(self.limits) for n in self.node_ids]

    def clear_errors_frames(self) -> list[Frame]:
        return [od.ClearErrors(n, 0).encode(self.limits) for n in self.node_ids]

    def owns(self, arbitration_id: int) -> bool:
        return (arbitration_id >> 5) in self._wheel_of and arbitration_id <= 0x7FF

    def handle(self, arbitration_id: int, data: bytes, t: float) -> Optional[str]:
        fast = self._rx.get(arbitration_id)
        if fast is not None and data.__class__ is bytes and len(data) == 8:
            # The cyclic feedback through od's codec functions, without building a message; a frame
            # the codec refuses goes to decode_odrive below, which raises (and so counts) its error.
            cmd, i, g, d = fast
            try:
                if cmd == _ENCODER:
                    _, vel = od.GetEncoderEstimates.unpack(data, self.limits)
                    s = self.status[i]
                    s.fb_t = t
                    s.omega = vel * _TWO_PI / g * d  # od.motor_to_wheel_velocity
                elif cmd == _TORQUES:
                    tgt, est = od.GetTorques.unpack(data, self.limits)
                    s = self.status[i]
                    s.tau_t = t
                    s.tau_meas = est * g * d  # od.motor_to_wheel_torque
                    s.tau_target = tgt * g * d
                else:
                    err, state, _, _ = od.unpack_heartbeat(data)
                    s = self.status[i]
                    s.hb_t = t
                    s.axis_state = state
                    s.axis_error = err
                    s.closed_loop = state == _CLOSED_LOOP
                return None
            except FrameError:
                pass
        m = od.decode_odrive(arbitration_id, data, self.node_ids, self.limits)
        i = self._wheel_of[m.node_id]
        s = self.status[i]
        if isinstance(m, od.Heartbeat):
            s.hb_t = t
            s.axis_state = m.axis_state
            s.axis_error = m.axis_error
            s.closed_loop = m.axis_state == od.AxisState.CLOSED_LOOP_CONTROL
        elif isinstance(m, od.GetEncoderEstimates):
            s.fb_t = t
            s.omega = float(od.motor_to_wheel_velocity(m.vel_rev_s, self.gear_ratio, self.wheel_dir[i]))
        elif isinstance(m, od.GetTorques):
            s.tau_t = t
            s.tau_meas = float(od.motor_to_wheel_torque(m.estimate_nm, self.gear_ratio, self.wheel_dir[i]))
            s.tau_target = float(od.motor_to_wheel_torque(m.target_nm, self.gear_ratio, self.wheel_dir[i]))
        elif isinstance(m, od.Estop):
            return "estop"  # somebody else on the bus e-stopped an axis
        elif isinstance(m, od.GetError):
            s.axis_error = m.active_errors
        return None

    def can_filters(self) -> list[dict]:
        # one filter per node: match the node id bits, any command
        return [{"can_id": n << 5, "can_mask": 0x7E0, "extended": False} for n in self.node_ids]
