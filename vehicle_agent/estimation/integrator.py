"""The paper's sideslip integrator (eq. beta_estimation), kept as the baseline.

    V = u / cos(beta),   beta_dot = (a_y cos(beta) - a_x sin(beta)) / V - r

integrated numerically from the IMU specific force (a_x, a_y), the gyro yaw
rate r and the odometry speed u. It is open loop: nothing pulls beta back,
so any accelerometer bias or scale error integrates into a drift (the paper
notes its estimate degrades in the second half of the figure eight). It is
here so the UKF has something honest to be compared against.

Substituting V, the rate is written as (a_y cos b - a_x sin b) cos b / u - r,
which is the same expression without the 1/cos singularity at |beta| = 90 deg.
"""
from __future__ import annotations

import math

DEFAULT_U_MIN = 0.3
"""Below this forward speed [m/s] the integrator holds beta.

The rate has u in the denominator: at a standstill a 0.01 m/s^2 bias would
spin beta through a full turn in seconds, and beta itself is meaningless when
the car barely moves. Reversing (u < 0) is held too, since the paper's
derivation assumes forward motion.
"""


def _wrap(a: float) -> float:
    """Wrap to (-pi, pi] (angles already in range are returned bit-exact)."""
    if -math.pi < a <= math.pi:
        return a
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


class BetaIntegrator:
    """Integrates the paper's beta_dot with RK4 over each step (inputs held over the step).

    RK4 rather than the obvious Euler so that what the baseline shows is the
    method's drift, not the integration scheme's.
    """

    def __init__(self, beta0: float = 0.0, u_min: float = DEFAULT_U_MIN):
        if not math.isfinite(beta0):
            raise ValueError("beta0 must be finite")
        if not (u_min > 0.0):
            raise ValueError("u_min must be positive")
        self.beta = _wrap(float(beta0))
        self.u_min = float(u_min)
        self.held = False
        """True when the last step held beta (low speed or a non-finite input)."""

    def reset(self, beta0: float = 0.0) -> None:
        self.beta = _wrap(float(beta0))
        self.held = False

    @staticmethod
    def rate(beta: float, ax: float, ay: float, r: float, u: float) -> float:
        """beta_dot of the paper for one set of inputs (u must be non-zero)."""
        c, s = math.cos(beta), math.sin(beta)
        return (ay * c - ax * s) * c / u - r

    def step(self, ax: float, ay: float, r: float, u: float, dt: float) -> float:
        """Advance by dt [s] and return beta [rad] in (-pi, pi].

        Holds beta (and sets `held`) when u < u_min or any input is NaN/inf.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        if not all(math.isfinite(x) for x in (ax, ay, r, u)) or u < self.u_min:
            self.held = True
            return self.beta
        self.held = False
        f = self.rate
        b = self.beta
        k1 = f(b, ax, ay, r, u)
        k2 = f(b + 0.5 * dt * k1, ax, ay, r, u)
        k3 = f(b + 0.5 * dt * k2, ax, ay, r, u)
        k4 = f(b + dt * k3, ax, ay, r, u)
        self.beta = _wrap(b + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4))
        return self.beta
