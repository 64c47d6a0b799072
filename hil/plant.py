"""The truth plant: the paper's model integrated at a fixed step.

An axis that is not in closed-loop control (idle, e-stopped, in error)
produces zero torque at once, as a real ODrive does when it stops
switching; the first-order lag and rate limit apply only to an enabled axis.

The RK4 step runs compiled (vehicle_agent.model_kernel, bit-for-bit
model.rk4_step) on a float64 state array; `x` hands out the state as a list
of Python floats, because everything downstream (logs, emulators) formats
floats and a numpy scalar would print differently.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from vehicle_agent import model, model_kernel
from vehicle_agent.params import SIM, VehicleParams


class Plant:
    def __init__(self, params: VehicleParams = SIM, x: Optional[Sequence[float]] = None, t: float = 0.0,
                 enabled: Optional[list[bool]] = None):
        self.params = params
        self._k = model_kernel.consts(params)
        self._xa = np.zeros(model.N_STATE)
        self._ca = np.zeros(4)
        self.x = [0.0] * model.N_STATE if x is None else x
        self.t = t
        self.enabled: list[bool] = [True] * 4 if enabled is None else enabled
        # compile (or load numba's cache) now, not in the first step of a real-time run
        model_kernel.rk4_inplace(self._xa.copy(), self._ca, 1e-3, self._k, 1)

    @property
    def x(self) -> list[float]:
        """State [X, Y, psi, u, v, r, tau_FL..tau_RR] (a fresh list after each step; assign to set it)."""
        return self._xl

    @x.setter
    def x(self, value: Sequence[float]) -> None:
        xl = [float(v) for v in value]
        if len(xl) != model.N_STATE:
            raise ValueError(f"the plant state has {model.N_STATE} entries, got {len(xl)}")
        self._xa[:] = xl
        self._xl = xl

    def step(self, tau_cmd, dt: float) -> None:
        xa, ca = self._xa, self._ca
        ca[0], ca[1], ca[2], ca[3] = tau_cmd[0], tau_cmd[1], tau_cmd[2], tau_cmd[3]
        en = self.enabled
        off = False in en
        if off:
            for i in range(4):
                if not en[i]:
                    xa[6 + i] = 0.0
                    ca[i] = 0.0
        model_kernel.rk4_inplace(xa, ca, dt, self._k, 1)
        if off:
            for i in range(4):
                if not en[i]:
                    xa[6 + i] = 0.0
        self._xl = xa.tolist()
        self.t += dt

    @property
    def tau(self) -> list[float]:
        return self._xl[6:10]

    def accel(self) -> tuple[float, float]:
        """Specific force (ax, ay) an accelerometer at the CoM would read now."""
        x = self._xl
        _, _, _, ax, ay = model.body_accel(self.params, x[3], x[4], x[5], x[6:10])
        return ax, ay

    def wheel_speeds(self) -> list[float]:
        """Wheel angular speeds [rad/s], modelled as contact-point longitudinal speed / R_w.

        The paper's tyre model has no longitudinal slip, so a free-rolling
        wheel is the only consistent assumption: omega_i = (u - r y_i) / R_w.
        """
        u, r = self._xl[3], self._xl[5]
        return [(u - r * yi) / self.params.Rw for (_, yi) in self.params.wheel_xy]
