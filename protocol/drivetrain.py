"""Wheel <-> motor units through the drive train: torque, speed and angle, for floats or numpy arrays.

Pure arithmetic on (gear_ratio, direction); protocol.odrive re-exports it
because the frames carry motor-side values and the agent and the emulators
think in wheel-side ones.
"""
from __future__ import annotations

import math

import numpy as np

# Convention: the motor turns gear_ratio times faster than the wheel, so
# wheel torque = gear_ratio * motor torque (losses neglected), and
# direction = +1 if positive motor rotation drives the wheel forward, -1 if
# the motor is mounted mirrored (typically the right-hand side).


def _check_drive(gear_ratio, direction) -> None:
    # Scalars are the per-frame hot path (several calls per wheel per control
    # period): check them without numpy, which costs ~20 us a call.
    gc, dc = gear_ratio.__class__, direction.__class__
    if (gc is float or gc is int) and (dc is float or dc is int):
        if not (math.isfinite(gear_ratio) and gear_ratio > 0):
            raise ValueError(f"gear_ratio must be finite and > 0, got {gear_ratio!r}")
        if direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {direction!r}")
        return
    g = np.asarray(gear_ratio, dtype=float)
    d = np.asarray(direction, dtype=float)
    if not (np.all(np.isfinite(g)) and np.all(g > 0)):
        raise ValueError(f"gear_ratio must be finite and > 0, got {gear_ratio!r}")
    if not np.all(np.abs(d) == 1.0):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")


def wheel_to_motor_torque(tau_wheel, gear_ratio, direction):
    """Motor torque on the bus [N m] = wheel torque / gear_ratio * direction."""
    _check_drive(gear_ratio, direction)
    return tau_wheel / gear_ratio * direction


def motor_to_wheel_torque(tau_motor, gear_ratio, direction):
    """Inverse of :func:`wheel_to_motor_torque` (direction is its own inverse)."""
    _check_drive(gear_ratio, direction)
    return tau_motor * gear_ratio * direction


def wheel_to_motor_velocity(omega_wheel, gear_ratio, direction):
    """Wheel speed [rad/s] -> motor speed on the bus [rev/s]."""
    _check_drive(gear_ratio, direction)
    return omega_wheel * gear_ratio * direction / (2.0 * math.pi)


def motor_to_wheel_velocity(vel_motor_rev_s, gear_ratio, direction):
    """Motor speed on the bus [rev/s] -> wheel speed [rad/s]."""
    _check_drive(gear_ratio, direction)
    return vel_motor_rev_s * (2.0 * math.pi) / gear_ratio * direction


def motor_to_wheel_angle(pos_motor_rev, gear_ratio, direction):
    """Motor position on the bus [rev] -> wheel angle [rad]."""
    return motor_to_wheel_velocity(pos_motor_rev, gear_ratio, direction)
