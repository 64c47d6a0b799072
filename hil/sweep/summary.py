"""DIR/summary.json and DIR/sweep.png from the campaign's rows.

The pass rate is reported with a Wilson 95 % score interval (it stays inside
[0, 1] and is honest at 0 or n passes, where the normal approximation says
+-0). Sensitivity is Spearman's rank correlation of each swept field with the
sideslip RMSE: rank-based because the response is far from linear (a car
either captures the drift or does not), and "most influential" below means
largest |rho|. Pure functions of rows, plus one plotting shell.
"""
from __future__ import annotations

import json
import math
import os
from collections import Counter
from typing import Optional

from .table import number

Z95 = 1.959963984540054
WORST_N = 5


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of the proportion k/n (95 % by default); (0, 1) when n == 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def sensitivity(rows: list[dict], names: list[str], metric: str = "beta_rmse_deg") -> dict:
    """{name: {rho, p, n}}: Spearman rank correlation of each swept field with `metric` (None if undefined)."""
    from scipy.stats import spearmanr

    out = {}
    pairs = [(r, number(r.get(metric))) for r in rows]
    pairs = [(r, y) for r, y in pairs if y is not None]
    for name in names:
        xs = [number(r[name]) for r, _ in pairs]
        ys = [y for _, y in pairs]
        rho = p = None
        if len(xs) >= 3 and len(set(xs)) > 1 and len(set(ys)) > 1:
            res = spearmanr(xs, ys)
            rho, p = float(res.statistic), float(res.pvalue)
            rho = rho if math.isfinite(rho) else None
            p = p if p is not None and math.isfinite(p) else None
        out[name] = {"rho": rho, "p": p, "n": len(xs)}
    return out


def influential(sens: dict, k: int = 2) -> list[str]:
    """The k fields of largest |rho| (undefined rho counts as 0; ties keep the fields' order)."""
    return sorted(sens, key=lambda n: -abs(sens[n]["rho"] or 0.0))[:k]


def _worst(rows: list[dict], names: list[str], n: int = WORST_N) -> list[dict]:
    """Failing runs first, then by sideslip RMSE, largest first (errors and unscored runs lead)."""
    def badness(r):
        y = number(r.get("beta_rmse_deg"))
        return (r.get("pass") == "1", -(y if y is not None else math.inf))

    out = []
    for r in sorted(rows, key=badness)[:n]:
        out.append({"key": r["key"], "sample": int(r["sample"]), "seed": int(r["seed"]),
                    "params": {k: number(r[k]) for k in names}, "pass": r.get("pass") == "1",
                    "capture": r.get("capture"), "beta_rmse_deg": number(r.get("beta_rmse_deg")),
                    "yaw_rate_rmse": number(r.get("yaw_rate_rmse")), "error": r.get("error") or None,
                    "log": r.get("log") or None})
    return out


def summarize(rows: list[dict], names: list[str], campaign: dict, expected: int) -> dict:
    """summary.json's object over the campaign's rows (in design order)."""
    n = len(rows)
    k = sum(r.get("pass") == "1" for r in rows)
    lo, hi = wilson(k, n)
    sens = sensitivity(rows, names)
    walls = [w for w in (number(r.get("wall_s")) for r in rows) if w is not None]
    return {
        "campaign": campaign,
        "runs": n, "expected": expected, "missing": expected - n,
        "passed": k, "pass_rate": (k / n) if n else None, "pass_rate_wilson95": [lo, hi],
        "pass_criterion": "hil.metrics.meets_paper: yaw-rate, sideslip and speed RMSE at or below the paper's "
                          "table for the scenario, torque tracking max <= 0.1 N m",
        "capture": dict(Counter(r.get("capture", "") for r in rows)),
        "errors": sum(bool(r.get("error")) for r in rows),
        "sensitivity_metric": "beta_rmse_deg (Spearman rank correlation)",
        "sensitivity": sens,
        "most_influential": influential(sens),
        "worst": _worst(rows, names),
        "nodes": sorted({r["node"] for r in rows if r.get("node")}),
        "wall_s_total": sum(walls), "wall_s_median": sorted(walls)[len(walls) // 2] if walls else None,
    }


def write_summary(path: str, summary: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def plot(path: str, rows: list[dict], names: list[str], summary: dict, title: str = "") -> Optional[str]:
    """sweep.png: pass/fail over the two most influential fields (one field: against the sideslip RMSE)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return None
    axes_names = summary["most_influential"] if len(names) >= 2 else names[:1]
    fig, ax = plt.subplots(figsize=(6.5, 5))
    good = [r for r in rows if r.get("pass") == "1"]
    bad = [r for r in rows if r.get("pass") != "1"]
    x = axes_names[0]
    yname = axes_names[1] if len(axes_names) > 1 else "beta_rmse_deg"
    for sel, style, label in ((good, dict(marker="o", color="tab:green", ls=""), "pass"),
                              (bad, dict(marker="x", color="tab:red", ls=""), "fail")):
        pts = [(number(r[x]), number(r.get(yname))) for r in sel]
        pts = [(a, b) for a, b in pts if a is not None and b is not None]
        if pts:
            ax.plot(*zip(*pts), label=f"{label} ({len(sel)})", **style)
    sens = summary["sensitivity"]

    def lab(n):
        rho = sens.get(n, {}).get("rho")
        return n if rho is None else f"{n}  (Spearman rho vs beta RMSE {rho:+.2f})"

    ax.set_xlabel(lab(x))
    ax.set_ylabel(lab(yname) if yname in sens else "sideslip RMSE [deg]")
    lo, hi = summary["pass_rate_wilson95"]
    rate = summary["pass_rate"] or 0.0
    ax.set_title(f"{title}\npass {summary['passed']}/{summary['runs']} = {rate:.0%} "
                 f"(95 % Wilson {lo:.0%}-{hi:.0%})", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
