"""What `hil fit` prints and writes: the table, the JSON object, the plot, and the profile (+ its equilibrium map)."""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from pathlib import Path
from typing import Optional

import numpy as np

from vehicle_agent.params import FIELDS, PROFILES

from .solve import FitResult


def _fmt(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.6g}"


def format_table(res: FitResult) -> str:
    lines = [f"hil fit: {len(res.logs)} log(s), {res.duration_s:.1f} s; {res.n_samples * (res.problem.dt if res.problem else 0.005):.1f} s of driving in "
             f"{res.n_windows} shooting windows; IMU accelerometers: {'yes' if res.has_accel else 'NO (no CAN frames)'}; "
             f"{res.nfev} evaluations, {res.seconds:.1f} s CPU"]
    lines.append(f"{'parameter':<10}{'value':>12}{'1-sigma':>12}{'rel':>9}{'base':>12}  unit")
    for e in res.estimates.values():
        b = float(getattr(res.base, e.name))
        unit = FIELDS[e.name].unit
        if e.identified:
            lines.append(f"{e.name:<10}{_fmt(e.value):>12}{_fmt(e.std):>12}{100 * e.std / abs(e.value):>8.3f}%"
                         f"{_fmt(b):>12}  {unit}")
        else:
            lines.append(f"{e.name:<10}{'NOT IDENTIFIED':>24}{'':>9}{_fmt(b):>12}  {unit}  ({e.why})")
    if res.corr_names:
        lines.append("correlation (cluster-robust):")
        lines.append(" " * 10 + "".join(f"{n:>9}" for n in res.corr_names))
        for i, n in enumerate(res.corr_names):
            lines.append(f"{n:<10}" + "".join(f"{res.corr[i, j]:>9.3f}" for j in range(len(res.corr_names))))
    lines.append("noise levels (residual RMS): " + ", ".join(f"{k} {v:.3g}" for k, v in res.rms.items()))
    lines.append("IMU biases: " + ", ".join(f"{k} {v:+.4g}" for k, v in res.biases.items()))
    return "\n".join(lines)


def as_json(res: FitResult) -> dict:
    """{"mu": {"value": x, "std": s}, ...} (value/std null when not identified), plus "_fit" with the rest."""
    out: dict = {name: e.as_dict() for name, e in res.estimates.items()}
    out["_fit"] = {
        "ok": res.ok, "logs": res.logs, "duration_s": res.duration_s, "windows": res.n_windows,
        "samples": res.n_samples, "has_accel": res.has_accel, "cpu_s": round(res.seconds, 3), "nfev": res.nfev,
        "correlation": {"names": res.corr_names, "matrix": np.round(res.corr, 6).tolist()},
        "noise_rms": res.rms, "imu_bias": res.biases,
        "unidentified": {e.name: e.why for e in res.unidentified},
        # the reported std is the larger of the two (solve.py's module docstring)
        "std_jacobian": {e.name: e.std_jacobian for e in res.estimates.values() if e.identified},
        "std_cluster": {e.name: e.std_cluster for e in res.estimates.values() if e.identified},
    }
    return out


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def provenance(res: FitResult, command: str = "") -> dict:
    """The profile's [provenance]: the logs it came from and the fit's figures (TOML has no null: identified only)."""
    ids = [e for e in res.estimates.values() if e.identified]
    return {
        "fitted_by": "hil fit",
        "command": command,
        "date": _dt.datetime.now().isoformat(timespec="seconds"),
        "logs": [str(p) for p in res.logs],
        "logs_sha256": [_sha256(p) for p in res.logs],
        "duration_s": round(res.duration_s, 3),
        "windows": res.n_windows,
        "std": {e.name: e.std for e in ids},
        "correlation_names": res.corr_names,
        "correlation": [[float(x) for x in row] for row in np.round(res.corr, 6)],
        "noise_rms": res.rms,
    }


MAP_GAP_REL = 0.05  # the fitted car's map follows its profile's branch while it costs < 5 % above the minimum


def manoeuvre_grid(cfg: Optional[dict] = None):
    """(u grid, beta grid [rad], r, seed (u, beta)) covering the paper's manoeuvres' set points, each a grid node.

    Every hold's (u, beta) lies on the grid, so the plans read their tau* at a node (no interpolation);
    the grid reaches 0.2 m/s and 4 deg around them for controllers that move the set point a little.
    The seed is the figure-eight's point (the harder drift).
    """
    from vehicle_agent import manoeuvres

    cfg = cfg or manoeuvres.load_params_file()
    pts = [(float(cfg[n]["u"]), float(cfg[n]["beta_deg"]), abs(float(cfg[n]["r"]))) for n in ("figure-eight", "circle")]
    r = pts[0][2]  # the manoeuvres share r = 2.8; a map holds one |r|
    us = [p[0] for p in pts if p[2] == r]
    bs = [p[1] for p in pts if p[2] == r]
    u = np.round(np.arange(round(min(us) - 0.2, 6), max(us) + 0.2 + 1e-9, 0.1), 6)
    b = np.arange(math.floor(min(bs)) - 4.0, math.ceil(max(bs)) + 4.0 + 1e-9, 1.0)
    return u, np.radians(b), r, (pts[0][0], math.radians(pts[0][1]))


def fitted_map(p, base, progress=None, command: str = ""):
    """The equilibrium map of the fitted car p, on the branch its base profile's plans use.

    The seed node (the figure-eight's set point) is warm-started from the base car's tau* carried over
    to p by parameter continuation (equilibrium.follow), and the walk keeps that branch: the paper's
    pulse, tuned on the base car, captures that drift, while the fitted car's lowest-cost torques may sit
    on another branch it does not capture (drift-control-findings.md).
    """
    from vehicle_agent import eqmap, equilibrium, manoeuvres

    u, b, r, (us, bs) = manoeuvre_grid()
    try:
        seed_tau = equilibrium.follow(us, bs, r, base, p, manoeuvres._tau_star(us, bs, r, base)).tau
    except equilibrium.InfeasibleEquilibrium:
        seed_tau = None  # the base car has no such drift: the map starts from the fitted car's own minimum
    return eqmap.build_map(u, b, r, p, seed=(us, bs), seed_tau=seed_tau, gap_rel=MAP_GAP_REL, progress=progress,
                           command=command)


def write_profile_and_map(res: FitResult, out: str | Path, name: Optional[str] = None, command: str = "",
                          build_map: bool = True, progress=None) -> tuple[Path, Optional[Path]]:
    """Write the fitted car as a TOML profile, and its equilibrium map next to it (`<stem>.eqmap.npz`)."""
    from vehicle_agent.profiles import write_profile

    out = Path(out)
    p = res.params.with_(name=name or out.stem)
    base = res.base.name if res.base.name in PROFILES else "sim"
    map_path = None
    if build_map:
        m = fitted_map(p, res.base, progress=progress, command=command)
        map_path = m.save(out.with_name(out.stem + ".eqmap.npz"))
    write_profile(out, p, base=base, provenance=provenance(res, command),
                  eqmap=map_path.name if map_path else None)
    return out, map_path


def plot(res: FitResult, out: str) -> None:
    """Measured against the fitted model's prediction over the shooting windows, and the normalised residuals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pb, z = res.problem, res.z
    parts = pb.residual_parts(z)  # measured - model: the model's prediction is measured - residual
    rows = pb.rows
    t = np.concatenate([lg.t for lg in pb.logs])[rows]
    fig, ax = plt.subplots(2, 2, figsize=(15, 8))
    ax = ax.ravel()
    ax[0].plot(t, pb.gyro[rows], ".", ms=1, label="gyro (measured)")
    ax[0].plot(t, pb.gyro[rows] - parts["gyro"], ".", ms=1, label="model r + gyro bias (fitted)")
    ax[0].set_ylabel("yaw rate [rad/s]")
    if res.has_accel:
        ax[1].plot(t, pb.ay[rows], ".", ms=1, label="a_y (measured)")
        ax[1].plot(t, pb.ay[rows] - parts["ay"], ".", ms=1, label="model a_y + bias")
        ax[1].set_ylabel("lateral specific force [m/s^2]")
    ax[2].plot(t, pb.tau_meas[rows][:, 3], ".", ms=1, label="RR torque (measured)")
    ax[2].plot(t, pb.tau_meas[rows][:, 3] - parts["tau"][:, 3], ".", ms=1, label="model RR torque")
    ax[2].plot(t, pb.cmd[rows][:, 3], ".", ms=1, label="RR command")
    ax[2].set_ylabel("torque [N m]")
    for k, v in parts.items():
        s = res.rms[k]
        a = (v / s).ravel() if s > 0 else np.ravel(v)
        a = a[np.isfinite(a)]
        ax[3].hist(np.clip(a, -5, 5), bins=80, histtype="step", density=True, label=f"{k} / {s:.2g}")
    ax[3].set_xlabel("residual / its RMS")
    for a in ax:
        a.legend(fontsize=7, markerscale=6)
        a.grid(alpha=0.3)
    for a in ax[:3]:
        a.set_xlabel("t [s]")
    txt = ", ".join(f"{e.name} {e.value:.4g}+-{e.std:.2g}" if e.identified else f"{e.name} not identified"
                    for e in res.estimates.values())
    fig.suptitle(f"hil fit: {txt}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def dumps(res: FitResult) -> str:
    return json.dumps(as_json(res))
