"""Clocks the control loop runs on: real monotonic (optionally slowed) and simulated.

The loop only ever asks `now()` and `sleep_until(t)`, so lockstep HIL swaps in
SimClock and runs faster than real time and deterministically, while
`--time-scale 0.1` slows a real-time run for emulated machines (the VM tier)
without changing any timing logic.
"""
from __future__ import annotations

import time


class MonotonicClock:
    """The host's monotonic clock, scaled. No per-process offset: two processes
    on one machine (agent and `hil plant`) share a time base, so their logs
    join by timestamp."""

    def __init__(self, time_scale: float = 1.0):
        if not time_scale > 0:
            raise ValueError("time_scale must be > 0")
        self.scale = time_scale

    def now(self) -> float:
        return time.monotonic() * self.scale

    def sleep_until(self, t: float) -> None:
        dt = (t - self.now()) / self.scale
        if dt > 0:
            time.sleep(dt)


class SimClock:
    def __init__(self, t0: float = 0.0):
        self.t = t0

    def now(self) -> float:
        return self.t

    def advance_to(self, t: float) -> None:
        if t < self.t:
            raise ValueError("a simulated clock never goes backwards")
        self.t = t

    def sleep_until(self, t: float) -> None:
        self.advance_to(max(t, self.t))
