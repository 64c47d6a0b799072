"""The virtual car on a CAN bus: truth plant + four ODrive emulators + the IMU node.

`step(t)` advances one plant step: frames that arrived are handed to the
emulators (which decide each axis' torque command and whether it is live),
the plant integrates, then the emulators put their cyclic frames on the bus.
The car only ever talks CAN, so the agent cannot tell it from the real one.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import can
import numpy as np

from protocol import odrive as od
from vehicle_agent.params import SIM, VehicleParams

from .imu_emu import ImuEmuConfig, ImuEmulator
from .odrive_emu import ODriveEmuConfig, ODriveEmulator
from .plant import Plant

_NONE: list = []
_CLOSED_LOOP = od.AxisState.CLOSED_LOOP_CONTROL


@dataclass(frozen=True)
class CarConfig:
    params: VehicleParams = SIM  # truth plant's parameters (may differ from the agent's)
    node_ids: tuple[int, int, int, int] = (0, 1, 2, 3)
    plant_hz: int = 1000
    heartbeat_hz: float = 50.0
    feedback_hz: float = 200.0
    watchdog_s: float = 0.2
    imu: ImuEmuConfig = field(default_factory=ImuEmuConfig)
    odom_sigma: float = 0.01  # m/s per wheel at the contact point -> 0.005 m/s on the 4-wheel mean
    seed: int = 0


class VirtualCar:
    def __init__(self, cfg: CarConfig, bus: can.BusABC, t0: float = 0.0,
                 tap: Optional[Callable[[float, int, bytes, str], None]] = None):
        self.cfg = cfg
        self.bus = bus
        self.plant = Plant(cfg.params)
        self.rng = np.random.default_rng(cfg.seed)
        p = cfg.params
        self.axes = [ODriveEmulator(ODriveEmuConfig(n, cfg.heartbeat_hz, cfg.feedback_hz, watchdog_s=cfg.watchdog_s,
                                                    gear_ratio=p.gear_ratio, direction=p.wheel_dir[i]), t0)
                     for i, n in enumerate(cfg.node_ids)]
        self.imu = ImuEmulator(cfg.imu, np.random.default_rng(cfg.seed + 7919), t0)
        self.dt = 1.0 / cfg.plant_hz
        self.t = t0
        self.tau_cmd = [0.0] * 4
        self.tap = tap
        self.rx = 0
        self.rx_remote = 0
        self.tx = 0
        self.tx_dropped = 0
        self.rx_errors = 0  # receive calls that raised (link down)
        self.frozen = False  # fault injection hook (unused by default)
        self._by_node: dict[int, list[ODriveEmulator]] = {}
        for ax in self.axes:
            self._by_node.setdefault(ax.cfg.node_id, []).append(ax)
        self._odom_k = cfg.odom_sigma / p.Rw  # (the plant's params are cfg.params)

    def _axes_for(self, arbitration_id: int) -> list[ODriveEmulator]:
        """The axes a frame can concern: only its node's (each emulator ignores other nodes' frames)."""
        if arbitration_id.__class__ is int and 0 <= arbitration_id <= 0x7FF:
            return self._by_node.get(arbitration_id >> 5, _NONE)
        return self.axes  # odd ids: let every emulator decide, as it always did

    def _drain(self, t: float) -> None:
        recv = self.bus.recv
        for _ in range(10000):
            try:
                m = recv(timeout=0.0)
            except (can.CanError, OSError):
                # SocketCAN: a link that went down (`ip link set vcan0 down`, a bus-off can0) flags every
                # bound socket with ENETDOWN, raised once by the next recv. The car's controllers do not
                # crash on that: count it and read again next step (frames simply stop arriving meanwhile).
                self.rx_errors += 1
                return
            if m is None:
                return
            if m.is_error_frame or m.is_extended_id:
                continue
            aid = m.arbitration_id
            if m.is_remote_frame:  # a poll: feeds the addressed axis' watchdog, carries no data
                self.rx_remote += 1
                for ax in self._axes_for(aid):
                    ax.receive_remote(aid, t)
                continue
            self.rx += 1
            data = bytes(m.data)
            for ax in self._axes_for(aid):
                ax.receive(aid, data, t)

    def _send(self, frames, t: float) -> None:
        send, Message = self.bus.send, can.Message
        for aid, data in frames:
            try:
                # Message(arbitration_id=aid, data=data, is_extended_id=False), positionally (cheaper)
                send(Message(0.0, aid, False, False, False, None, len(data), data), timeout=0.0)
                self.tx += 1
            except can.CanError:
                self.tx_dropped += 1

    def step(self) -> None:
        """Advance the car by one plant step (t -> t + dt)."""
        t = self.t
        self._drain(t)
        pl = self.plant
        axes, en, tau_cmd = self.axes, pl.enabled, self.tau_cmd
        for i, ax in enumerate(axes):  # ax.enabled and ax.wheel_torque_cmd(), read directly (1 kHz x 4 axes)
            en[i] = ax.axis_state == _CLOSED_LOOP and ax.axis_error == 0
            tau_cmd[i] = ax._tau_cmd
        pl.step(tau_cmd, self.dt)
        self.t = t = t + self.dt
        te = t + 1e-9
        frames = []
        omega = None
        x = None
        for i, ax in enumerate(axes):
            if te < ax._due:  # nothing due: all tick(t) would do is the watchdog
                ax.watchdog(t)
                continue
            if omega is None:
                omega, x = pl.wheel_speeds(), pl.x
            omega[i] += self._odom_k * self.rng.standard_normal()  # odometry noise only when a frame goes out
            frames += ax.tick(t, x[6 + i], omega[i])
        if self.imu.due(t):
            ax_, ay_ = pl.accel()
            frames += self.imu.tick(t, pl.x[5], ax_, ay_)
        if frames:
            self._send(frames, t)
