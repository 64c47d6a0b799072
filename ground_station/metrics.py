"""The paper's error table (Table "experimental_error_metrics") from a run's records.

Errors are truth minus reference over the hold phases, excluding a settling
window after each hold starts (default 1.0 s). Pure: arrays in, dict out.

Log analysis belongs to the laptop side (DESIGN.md), so this lives in
ground_station/ and imports nothing but numpy; hil/ scores its runs with
the same functions (hil.metrics re-exports them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from protocol.timebase import to_ns

from .hold_window import DEFAULT_WINDOW_S

PAPER = {
    "circle": dict(yaw_rate_max=0.0564, yaw_rate_rmse=0.0254, beta_max_deg=0.8141, beta_rmse_deg=0.5407,
                   u_max=0.0371, u_rmse=0.0156, torque_max=[0.0974, 0.1000, 0.0999, 0.0988],
                   torque_rmse=[0.0255, 0.0301, 0.0212, 0.0175]),
    "figure-eight": dict(yaw_rate_max=0.1522, yaw_rate_rmse=0.0579, beta_max_deg=5.2698, beta_rmse_deg=1.1929,
                         u_max=0.3500, u_rmse=0.0627, torque_max=[0.0946, 0.0962, 0.0995, 0.0999],
                         torque_rmse=[0.0277, 0.0281, 0.0194, 0.0204]),
}


@dataclass
class RunSeries:
    """Time series of a run at the logging rate, all in SI units."""

    t: np.ndarray  # s
    phase: list[str]
    ref_u: np.ndarray
    ref_beta: np.ndarray
    ref_r: np.ndarray
    u: np.ndarray
    beta: np.ndarray
    r: np.ndarray
    tau: np.ndarray  # (N, 4) actual
    tau_cmd: np.ndarray  # (N, 4)
    X: np.ndarray | None = None
    Y: np.ndarray | None = None
    beta_est: np.ndarray | None = None  # the agent's UKF estimate, NaN where missing
    beta_std: np.ndarray | None = None
    beta_int: np.ndarray | None = None  # the paper's integrator
    v: np.ndarray | None = None  # truth lateral speed (for the speed mask of estimator errors)


def hold_mask(t: np.ndarray, phase: list[str], window_s: float) -> np.ndarray:
    """True at samples inside a hold phase and at least window_s after that hold began."""
    mask = np.zeros(len(t), bool)
    start = None
    for i, ph in enumerate(phase):
        if ph == "hold":
            if start is None:
                start = t[i]
            mask[i] = t[i] - start >= window_s - 1e-9
        else:
            start = None
    return mask


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def table(s: RunSeries, window_s: float = DEFAULT_WINDOW_S) -> dict:
    m = hold_mask(s.t, s.phase, window_s)
    if not m.any():
        raise ValueError("the run has no hold phase longer than the settling window")
    e_r = (s.r - s.ref_r)[m]
    e_b = np.degrees(_wrap(s.beta - s.ref_beta))[m]
    e_u = (s.u - s.ref_u)[m]
    e_t = (s.tau_cmd - s.tau)[m]

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x), axis=0))) if x.ndim == 1 else np.sqrt(np.mean(np.square(x), axis=0)).tolist()

    return {
        "yaw_rate_max": float(np.max(np.abs(e_r))),
        "yaw_rate_rmse": rms(e_r),
        "beta_max_deg": float(np.max(np.abs(e_b))),
        "beta_rmse_deg": rms(e_b),
        "u_max": float(np.max(np.abs(e_u))),
        "u_rmse": rms(e_u),
        "torque_max": np.max(np.abs(e_t), axis=0).tolist(),
        "torque_rmse": rms(e_t),
        "window_s": window_s,
        "hold_samples": int(m.sum()),
    }


BETA_MIN_SPEED = 0.5  # m/s: below this beta = atan2(v, u) is undefined noise (a car at rest has any beta)


def moving_mask(s: RunSeries) -> np.ndarray:
    """True where the car moves faster than BETA_MIN_SPEED: where a sideslip means something."""
    speed = np.hypot(s.u, s.v) if s.v is not None else np.abs(s.u)
    return speed > BETA_MIN_SPEED


def estimator_errors(s: RunSeries, window_s: float = DEFAULT_WINDOW_S) -> dict:
    """beta estimate vs truth, over the whole run (where the estimate exists and the car moves faster
    than BETA_MIN_SPEED) and over the holds."""
    out = {}
    m_hold = hold_mask(s.t, s.phase, window_s)
    moving = moving_mask(s)
    for name, est in (("beta_est", s.beta_est), ("beta_int", s.beta_int)):
        if est is None:
            continue
        e = np.degrees(_wrap(est - s.beta))
        ok = np.isfinite(e) & moving
        if ok.any():
            out[f"{name}_rmse_deg"] = float(np.sqrt(np.mean(e[ok] ** 2)))
        oh = ok & m_hold
        if oh.any():
            out[f"{name}_hold_rmse_deg"] = float(np.sqrt(np.mean(e[oh] ** 2)))
    return out


def meets_paper(tab: dict, scenario: str) -> list[str]:
    """The criteria of issue 2: RMSEs at or below the paper's, torque max <= 0.1 N m. Returns failures."""
    ref = PAPER[scenario]
    bad = []
    for k in ("yaw_rate_rmse", "beta_rmse_deg", "u_rmse"):
        if not tab[k] <= ref[k]:
            bad.append(f"{k} {tab[k]:.4f} > paper {ref[k]:.4f}")
    if not max(tab["torque_max"]) <= 0.1:
        bad.append(f"torque_max {max(tab['torque_max']):.4f} > 0.1")
    return bad


REST_SPEED = 0.05  # m/s: a car slower than this is at rest (issue 19)


def stop_summary(truth, t_from_ns: int, t_to_ns: Optional[int] = None, settle_s: float = 1.0,
                 rest_speed: float = REST_SPEED) -> dict:
    """How a stop went, from truth records (dicts with t_ns, psi, r, u, v: hil/<vid>/truth) in
    [t_from, t_to]: when the car came to rest, whether it stayed there, how far it turned, whether it
    reversed, and the largest |r| from settle_s after t_from on."""
    seg = [d for d in truth if d["t_ns"] >= t_from_ns and (t_to_ns is None or d["t_ns"] <= t_to_ns)]
    if not seg:
        raise ValueError("no truth samples in the stop's window")
    speed = [math.hypot(d["u"], d["v"]) for d in seg]
    i_rest = next((i for i, v in enumerate(speed) if v < rest_speed), None)
    t_settle = t_from_ns + to_ns(settle_s)
    return {
        "t_rest_s": None if i_rest is None else (seg[i_rest]["t_ns"] - t_from_ns) / 1e9,
        "at_rest_for_good": i_rest is not None and max(speed[i_rest:]) < rest_speed,
        "turn_deg": math.degrees(max(abs(d["psi"] - seg[0]["psi"]) for d in seg)),
        "r_start": seg[0]["r"],
        "r_max_after_settle": max((abs(d["r"]) for d in seg if d["t_ns"] >= t_settle), default=0.0),
        "u_min": min(d["u"] for d in seg),
        "speed_end": speed[-1],
    }

