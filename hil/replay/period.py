"""The agent's control rate from a log's own timestamps, for logs that do not say it.

A CAN capture has no metadata, and a ground-station recording of a real car
has no `control_hz`; replaying either at an assumed 200 Hz puts the agent's
frames on the wrong steps. The agent sends its frames in one burst per
control period while armed, and publishes one State per period, so the
typical spacing of those times is the period. Bursts are merged first
(frames of one period are microseconds apart); the median spacing, not the
mean, so a stalled period or a gap while disarmed does not move it. The
result is snapped to a rate the replay can run (a divisor of the virtual
car's 1 kHz, protocol.argtypes.control_hz) and refused if no such rate is
within 10 %.
"""
from __future__ import annotations

import statistics
from typing import Optional, Sequence

from protocol.argtypes import CONTROL_HZ_MIN, PLANT_HZ, divisors

BURST_GAP_S = 0.5e-3  # frames closer than this belong to one period's burst (the agent's 1 kHz ceiling / 2)
MAX_REL_ERR = 0.10
MIN_INTERVALS = 5


def rates() -> list[int]:
    return [d for d in divisors(PLANT_HZ) if d >= CONTROL_HZ_MIN]


def infer_control_hz(times_s: Sequence[float]) -> tuple[Optional[int], str]:
    """(rate in Hz, how it was found) from event times in seconds (bursts allowed); (None, why not) else."""
    ts = sorted(times_s)
    starts = [t for i, t in enumerate(ts) if i == 0 or t - ts[i - 1] > BURST_GAP_S]
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    if len(gaps) < MIN_INTERVALS:
        return None, f"only {len(gaps)} intervals between periods (need {MIN_INTERVALS})"
    period = statistics.median(gaps)
    if period <= 0:
        return None, "no spacing between periods"
    hz = 1.0 / period
    best = min(rates(), key=lambda r: abs(r - hz) / r)
    if abs(best - hz) / best > MAX_REL_ERR:
        return None, (f"median period {period * 1e3:.3f} ms ({hz:.1f} Hz) is not within {MAX_REL_ERR:.0%} of a "
                      f"control rate the replay can run ({', '.join(map(str, rates()))} Hz)")
    return best, f"median period {period * 1e3:.3f} ms over {len(gaps)} intervals"
