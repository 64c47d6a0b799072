"""The small interface between the agent and a family of motor controllers.

ODrive's CANSimple is the only implementation today (vehicle_agent.odrive_driver);
a VESC driver would implement the same methods. The agent's loop only asks
for frames to send and hands received frames back, so it never needs to know
the protocol, and nothing but the loop ever sends to an axis (DESIGN.md:
every frame to an ODrive axis feeds its watchdog).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Optional, Sequence

Frame = tuple[int, bytes]


@dataclass
class AxisStatus:
    """What the agent knows about one wheel's controller, all in wheel terms (SI)."""

    hb_t: Optional[float] = None  # time of the last heartbeat
    axis_state: int = 0
    axis_error: int = 0
    closed_loop: bool = False
    fb_t: Optional[float] = None  # time of the last encoder estimate
    omega: float = math.nan  # wheel speed rad/s
    tau_t: Optional[float] = None
    tau_meas: float = math.nan  # wheel torque estimate, N m
    tau_target: float = math.nan


class MotorDriver(ABC):
    n_axes: int = 4

    @abstractmethod
    def arm_frames(self) -> list[Frame]:
        """Frames that bring every axis to closed-loop torque control."""

    @abstractmethod
    def disarm_frames(self) -> list[Frame]:
        """Frames that idle every axis (no torque, inverter off)."""

    @abstractmethod
    def torque_frames(self, wheel_tau: Sequence[float]) -> list[Frame]:
        """One period's torque set-points (wheel torques, N m)."""

    @abstractmethod
    def estop_frames(self) -> list[Frame]:
        """The controllers' own emergency stop."""

    @abstractmethod
    def clear_errors_frames(self) -> list[Frame]:
        ...

    @abstractmethod
    def owns(self, arbitration_id: int) -> bool:
        """True if this frame id belongs to one of the driver's axes (a function of the id alone:
        CanIO caches the answer per id)."""

    @abstractmethod
    def handle(self, arbitration_id: int, data: bytes, t: float) -> Optional[str]:
        """Update axis status from a received frame; raises protocol FrameError on bad frames.
        Returns "estop" if the frame was an e-stop seen on the bus, else None."""

    @abstractmethod
    def can_filters(self) -> list[dict]:
        """python-can receive filters covering every id this driver reads."""

    status: list[AxisStatus]
