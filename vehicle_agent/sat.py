"""Symmetric saturation: the one clamp the laws of this package share.

The controller, the stop phase, the sysid programs, the model's tyre forces
and the safety supervisor's torque shaping all limit a value to +-lim the
same way; one definition keeps them from drifting apart (a NaN passes
through unchanged in every one of them, and each caller's own finiteness
check is what catches it).
"""
from __future__ import annotations


def sat(x: float, lim: float) -> float:
    """x limited to [-lim, lim] (lim >= 0)."""
    return lim if x > lim else (-lim if x < -lim else x)
