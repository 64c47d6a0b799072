"""`ground-station report` and `hil report`: the paper's table for a logged run, and the paper-style plot.

One implementation for both commands: the ground station owns log analysis
(DESIGN.md), and hil.report re-exports these functions for the virtual car's
side.
"""
from __future__ import annotations

import json
from typing import Optional

import numpy as np

from . import metrics
from .series import load_series

WHEELS = ("FL", "FR", "RL", "RR")


def format_table(tab: dict, scenario: Optional[str] = None) -> str:
    lines = [f"hold phases, excluding the first {tab['window_s']:.2f} s after each hold starts "
             f"({tab['hold_samples']} samples)"]
    ref = metrics.PAPER.get(scenario or "")
    hdr = f"{'metric':<22}{'max':>10}{'rmse':>10}"
    if ref:
        hdr += f"{'paper max':>12}{'paper rmse':>12}"
    lines.append(hdr)

    def row(name, mx, rm, pmx=None, prm=None):
        s = f"{name:<22}{mx:>10.4f}{rm:>10.4f}"
        if ref:
            s += f"{pmx:>12.4f}{prm:>12.4f}"
        lines.append(s)

    g = (lambda k: ref[k]) if ref else (lambda k: None)
    row("yaw rate [rad/s]", tab["yaw_rate_max"], tab["yaw_rate_rmse"], g("yaw_rate_max"), g("yaw_rate_rmse"))
    row("sideslip [deg]", tab["beta_max_deg"], tab["beta_rmse_deg"], g("beta_max_deg"), g("beta_rmse_deg"))
    row("velocity [m/s]", tab["u_max"], tab["u_rmse"], g("u_max"), g("u_rmse"))
    for i, w in enumerate(WHEELS):
        row(f"torque {w} [N m]", tab["torque_max"][i], tab["torque_rmse"][i],
            ref["torque_max"][i] if ref else None, ref["torque_rmse"][i] if ref else None)
    for k in ("beta_est_rmse_deg", "beta_int_rmse_deg"):
        if k in tab:
            lines.append(f"{k:<22}{tab[k]:>10.4f}")
    return "\n".join(lines)


def guess_scenario(series) -> Optional[str]:
    """figure-eight if the reference yaw rate changes sign, circle otherwise."""
    r = series.ref_r[np.array(series.phase) == "hold"]
    if r.size == 0:
        return None
    return "figure-eight" if (r.min() < 0 < r.max()) else "circle"


def sideslip_traces(s) -> dict[str, np.ndarray]:
    """The sideslip panel's lines in degrees. Truth and estimates are NaN (a gap in the line) where the
    car is slower than metrics.BETA_MIN_SPEED: beta = atan2(v, u) is undefined near standstill, so the
    scoring ignores it there and a plot of it would fill -180..180 deg."""
    moving = metrics.moving_mask(s)
    deg = lambda x: np.where(moving, np.degrees(x), np.nan)  # noqa: E731
    out = {"beta truth": deg(s.beta), "beta ref": np.degrees(s.ref_beta)}
    if getattr(s, "beta_est", None) is not None:
        out["UKF"] = deg(s.beta_est)
        if getattr(s, "beta_std", None) is not None:
            out["UKF lo"], out["UKF hi"] = deg(s.beta_est - 2 * s.beta_std), deg(s.beta_est + 2 * s.beta_std)
    if getattr(s, "beta_int", None) is not None:
        out["integrator"] = deg(s.beta_int)
    return out


def plot(series, out: str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = series
    fig, ax = plt.subplots(2, 3, figsize=(15, 8))
    ax = ax.ravel()
    # trajectory needs X, Y: recompute from truth log is not in RunSeries; plot r/beta/u/torques
    ax[0].plot(s.t, s.r, label="r")
    ax[0].plot(s.t, s.ref_r, "--", label="r ref")
    ax[0].set_ylabel("yaw rate [rad/s]")
    tr = sideslip_traces(s)
    for label, y in tr.items():
        if label == "beta ref":
            ax[1].plot(s.t, y, "--", label=label)
        elif label not in ("UKF lo", "UKF hi"):
            ax[1].plot(s.t, y, label=label)
    if "UKF lo" in tr:
        ax[1].fill_between(s.t, tr["UKF lo"], tr["UKF hi"], where=np.isfinite(tr["UKF lo"]), alpha=0.3,
                           label="UKF 2 sigma")
    ax[1].set_ylabel(f"sideslip [deg] (speed > {metrics.BETA_MIN_SPEED:g} m/s)")
    ax[2].plot(s.t, s.u, label="u")
    ax[2].plot(s.t, s.ref_u, "--", label="u ref")
    ax[2].set_ylabel("u [m/s]")
    for i, w in enumerate(WHEELS):
        ax[3].plot(s.t, s.tau_cmd[:, i], label=f"{w} cmd")
        ax[4].plot(s.t, s.tau[:, i], label=f"{w} actual")
    ax[3].set_ylabel("commanded torque [N m]")
    ax[4].set_ylabel("motor torque [N m]")
    if getattr(s, "X", None) is not None:
        ax[5].plot(s.X, s.Y)
        ax[5].set_aspect("equal")
        ax[5].set_xlabel("X [m]")
        ax[5].set_ylabel("Y [m]")
        ax[5].set_title("trajectory")
    for a in ax[:5]:
        a.set_xlabel("t [s]")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def run_table(s, window_s: float = metrics.DEFAULT_WINDOW_S) -> dict:
    """The object `hil report --json` prints, from a loaded RunSeries (hil sweep scores a run it has loaded)."""
    tab = metrics.table(s, window_s)
    tab.update(metrics.estimator_errors(s, window_s))
    return tab


def report(path: str, window_s: float = metrics.DEFAULT_WINDOW_S, as_json: bool = False,
           plot_out: Optional[str] = None, vehicle_id: Optional[str] = None) -> tuple[str, dict]:
    s = load_series(path, vehicle_id)
    tab = run_table(s, window_s)
    scen = guess_scenario(s)
    if plot_out:
        plot(s, plot_out, title=f"{path} ({scen or 'unknown'})")
    if as_json:
        return json.dumps(tab), tab
    return format_table(tab, scen), tab
