"""The truth plant: the paper's model integrated at a fixed step.

An axis that is not in closed-loop control (idle, e-stopped, in error)
produces zero torque at once, as a real ODrive does when it stops
switching; the first-order lag and rate limit apply only to an enabled axis.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from vehicle_agent import model
from vehicle_agent.params import SIM, VehicleParams


@dataclass
class Plant:
    params: VehicleParams = SIM
    x: list[float] = field(default_factory=lambda: [0.0] * model.N_STATE)
    t: float = 0.0
    enabled: list[bool] = field(default_factory=lambda: [True] * 4)

    def step(self, tau_cmd, dt: float) -> None:
        x = self.x
        for i in range(4):
            if not self.enabled[i]:
                x[6 + i] = 0.0
        cmd = [tau_cmd[i] if self.enabled[i] else 0.0 for i in range(4)]
        x = model.rk4_step(self.params, x, cmd, dt)
        for i in range(4):
            if not self.enabled[i]:
                x[6 + i] = 0.0
        self.x = x
        self.t += dt

    @property
    def tau(self) -> list[float]:
        return self.x[6:10]

    def accel(self) -> tuple[float, float]:
        """Specific force (ax, ay) an accelerometer at the CoM would read now."""
        _, _, _, ax, ay = model.body_accel(self.params, self.x[3], self.x[4], self.x[5], self.x[6:10])
        return ax, ay

    def wheel_speeds(self) -> list[float]:
        """Wheel angular speeds [rad/s], modelled as contact-point longitudinal speed / R_w.

        The paper's tyre model has no longitudinal slip, so a free-rolling
        wheel is the only consistent assumption: omega_i = (u - r y_i) / R_w.
        """
        u, r = self.x[3], self.x[5]
        return [(u - r * yi) / self.params.Rw for (_, yi) in self.params.wheel_xy]
