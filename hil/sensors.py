"""Measurement noise for the lockstep sim (no CAN): odometry u, gyro r, accelerometers."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NoiseParams:
    """Default sigmas realistic for the paper's sensor class (issue 2)."""

    u_sigma: float = 0.005  # m/s, wheel odometry
    r_sigma: float = 0.0015  # rad/s, bias-corrected gyro
    a_sigma: float = 0.02  # m/s^2, accelerometers

    @staticmethod
    def off() -> "NoiseParams":
        return NoiseParams(0.0, 0.0, 0.0)


class SimSensors:
    """Seeded additive noise; one generator so a seed fixes the whole run."""

    def __init__(self, noise: NoiseParams, seed: int):
        self.noise = noise
        self.rng = np.random.default_rng(seed)

    def measure(self, u: float, r: float, ax: float, ay: float) -> tuple[float, float, float, float]:
        n = self.rng.standard_normal(4)
        z = self.noise
        return (u + z.u_sigma * n[0], r + z.r_sigma * n[1], ax + z.a_sigma * n[2], ay + z.a_sigma * n[3])
