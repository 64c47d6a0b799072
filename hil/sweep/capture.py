"""Did the run capture the drift it was asked for, another one, none, or spin out? (runs.csv `capture`)

The paper's table says how well a run tracked; it does not say *which*
steady state the car ended in. With beta not fed back the pulse-hold loop
has other steady states with the same u and r, e.g. the wrong attractor near
|beta| 42-44 deg when -30 deg was asked for (drift-control-findings.md,
"Traps"), and a tight yaw error there looks like success. So each hold is
judged on truth at its end:

- ``spin``:  |beta| > SPIN_DEG at any hold sample while the car moves faster
  than metrics.BETA_MIN_SPEED (it turned past sideways);
- ``none``:  the mean |beta| over the hold's final window is below
  DRIFT_MIN_DEG (gripping, or stopped: no drift at all);
- ``right``: the final-window mean beta is within CAPTURE_TOL_DEG of the
  reference beta (same sign and attractor);
- ``wrong``: a drift, but elsewhere (another attractor, or the mirror one).

The final window is the last min(FINAL_WINDOW_S, hold / 2) seconds of each
hold. A figure-eight has two holds; the run's capture is the worse of them
in the order right < wrong < none < spin. A run that never reached a hold is
``none``. Pure: a RunSeries in, a word out.
"""
from __future__ import annotations

import math

import numpy as np

from ..metrics import BETA_MIN_SPEED, RunSeries

CAPTURE_TOL_DEG = 6.0  # half-way from the -30 deg reference to the wrong attractor at ~-42 deg
DRIFT_MIN_DEG = 5.0
SPIN_DEG = 90.0
FINAL_WINDOW_S = 1.0
ORDER = ("right", "wrong", "none", "spin")


def hold_spans(phase: list[str]) -> list[tuple[int, int]]:
    """[start, stop) index spans of the contiguous hold phases."""
    spans, start = [], None
    for i, ph in enumerate(list(phase) + ["end"]):
        if ph == "hold" and start is None:
            start = i
        elif ph != "hold" and start is not None:
            spans.append((start, i))
            start = None
    return spans


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def classify_hold(t, beta, ref_beta, speed) -> str:
    """The capture of one hold from its samples (arrays of equal length, SI units)."""
    moving = speed > BETA_MIN_SPEED
    if np.any(moving & (np.abs(beta) > math.radians(SPIN_DEG))):
        return "spin"
    win = min(FINAL_WINDOW_S, (t[-1] - t[0]) / 2)
    last = t >= t[-1] - win - 1e-9
    b = math.degrees(float(np.mean(beta[last])))
    ref = math.degrees(float(np.mean(ref_beta[last])))
    if abs(b) < DRIFT_MIN_DEG:
        return "none"
    return "right" if abs(b - ref) <= CAPTURE_TOL_DEG else "wrong"


def classify(s: RunSeries) -> str:
    spans = hold_spans(s.phase)
    if not spans:
        return "none"
    beta = _wrap(s.beta)
    speed = np.hypot(s.u, s.v) if s.v is not None else np.abs(s.u)
    judged = [classify_hold(s.t[a:b], beta[a:b], s.ref_beta[a:b], speed[a:b]) for a, b in spans if b - a >= 2]
    return max(judged, key=ORDER.index) if judged else "none"
