"""Seconds on a clock -> the integer nanoseconds every message's ``t_ns`` carries.

One rounding rule for the whole project: to the nearest nanosecond, not
truncated, so step k of a 5 ms clock (k * 0.005 in float, e.g.
0.015000000000000001 or 0.9949999999999999) lands exactly on k * 5 000 000 ns,
and a replay that converts back and forth finds the same step.
"""
from __future__ import annotations

NS_PER_S = 1_000_000_000


def to_ns(t: float) -> int:
    """t seconds as integer nanoseconds, rounded to the nearest."""
    return int(round(t * 1e9))
