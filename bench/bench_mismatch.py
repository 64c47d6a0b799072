"""The mismatch table of issue 12: both controllers on cars that differ from the agent's model.

Each cell is one `hil run <scenario> --seed 11 --controller C --plant NAME=VALUE ...` (the agent's real
loop and UKF over CAN in lockstep, default IMU noise), scored by `hil report` against the reference the
agent published (the commanded drift, or the nearest feasible one it moved to) with
hil.metrics.meets_paper, the paper's table. Whether the commanded drift exists on the cell's car is
decided by `python -m vehicle_agent.equilibrium --u U --beta-deg B --r R --param NAME=VALUE ...`.

Per cell: met (paper's table), sideslip RMSE [deg], and flags: F = an event with "feasible" (the
reference was moved), S = spin or supervisor fault (|beta| > 60 deg in a hold, a fault, or no hold
scored), W = wrong attractor (beta more than 8 deg off the flown reference at the end of a hold).

Usage: nice -n 10 python bench/bench_mismatch.py [--controller robust paper] [--json results.jsonl]
       [--only circle] [--markdown]
Results are appended to the JSON-lines file and cells already there are not run again.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report
from hil.runlog import load_series
from protocol.mcap_log import read_messages
from vehicle_agent import equilibrium, manoeuvres
from vehicle_agent.params import SIM, with_overrides

SEED = 11
GRID = [({"mu": mu, "C_alpha": ca}, 0.0) for mu in (0.72, 0.80, 0.90, 1.0) for ca in (37.0, 46.0, 55.0)]
EXTRA = [({"m": 6.3}, 0.0), ({"m": 7.7}, 0.0), ({"Iz": 0.144}, 0.0), ({"Iz": 0.216}, 0.0),
         ({"T_m": 0.0175}, 0.0), ({"T_m": 0.07}, 0.0), ({}, 5.0)]
CASES = GRID + EXTRA
SPIN_BETA_DEG = 60.0
WRONG_DEG = 8.0
DRIFTS = tuple(metrics.PAPER)  # the manoeuvres the paper scores (not sysid)


def label(over: dict, lat_ms: float) -> str:
    s = " ".join(f"{k}={v:g}" for k, v in over.items())
    if lat_ms:
        s = (s + " " if s else "") + f"imu-latency {lat_ms:g} ms"
    return s or "nominal"


def exists(scenario: str, over: dict) -> bool:
    """The equilibrium CLI's answer (exit 0) for the manoeuvre's first hold on the cell's car."""
    m = manoeuvres.load_params_file()[scenario]
    argv = ["--u", str(m["u"]), "--beta-deg", str(m["beta_deg"]), "--r", str(m["r"])]
    for k, v in over.items():
        argv += ["--param", f"{k}={v}"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return equilibrium.main(argv) == 0


def run_cell(scenario: str, over: dict, lat_ms: float, controller: str) -> dict:
    out = tempfile.mktemp(suffix=".mcap")
    rc = RunConfig(scenario=scenario, seed=SEED, plant_params=with_overrides(SIM, over) if over else None,
                   imu_latency_s=lat_ms * 1e-3, controller=controller, log_frames=False)
    t0 = time.process_time()
    LockstepRun(rc, out=out).run()
    cpu = time.process_time() - t0
    events, faulted = [], False
    for _, schema, _, d in read_messages(out):
        if schema == "drift.Event":
            events.append(d["text"])
        elif schema == "drift.State" and d["safety_state"] == "faulted":
            faulted = True
    row = {"scenario": scenario, "plant": over, "imu_latency_ms": lat_ms, "controller": controller,
           "exists": exists(scenario, over), "cpu_s": round(cpu, 1), "faulted": faulted,
           "feasible_event": any("feasible" in e for e in events)}
    try:
        _, tab = report(out)
        row.update(met=not metrics.meets_paper(tab, scenario), beta_rmse_deg=tab["beta_rmse_deg"],
                   yaw_rate_rmse=tab["yaw_rate_rmse"], u_rmse=tab["u_rmse"], torque_max=max(tab["torque_max"]),
                   ukf_hold_rmse_deg=tab.get("beta_est_hold_rmse_deg", math.nan),
                   why=metrics.meets_paper(tab, scenario))
    except ValueError as e:
        row.update(met=False, beta_rmse_deg=math.nan, why=[str(e)])
    s = load_series(out)
    hold = np.array([p == "hold" for p in s.phase])
    e_b = np.degrees(np.abs((s.beta - s.ref_beta + np.pi) % (2 * np.pi) - np.pi))
    row["spin"] = bool(faulted or not hold.any() or np.any(np.abs(np.degrees(s.beta[hold])) > SPIN_BETA_DEG))
    ends = [i for i in range(1, len(hold)) if hold[i - 1] and not hold[i]] + ([len(hold) - 1] if hold[-1] else [])
    row["wrong_attractor"] = bool(any(e_b[i - 1] > WRONG_DEG for i in ends))
    row["flown_r"] = [float(s.ref_r[i - 1]) for i in ends]
    os.unlink(out)
    return row


def key(r: dict) -> tuple:
    return (r["scenario"], json.dumps(r["plant"], sort_keys=True), r["imu_latency_ms"], r["controller"])


def markdown(rows: list[dict], controllers: list[str]) -> str:
    by = {key(r): r for r in rows}
    out = []
    for scen in DRIFTS:
        ref = metrics.PAPER[scen]["beta_rmse_deg"]
        out.append(f"\n**{scen}** (paper's sideslip RMSE {ref} deg)\n")
        out.append("| car | drift exists | " + " | ".join(f"{c}: met / beta RMSE [deg]" for c in controllers) + " |")
        out.append("|---|---|" + "---|" * len(controllers))
        for over, lat in CASES:
            cells = []
            ex = None
            for c in controllers:
                r = by.get((scen, json.dumps(over, sort_keys=True), lat, c))
                if r is None:
                    cells.append("-")
                    continue
                ex = r["exists"]
                flags = "".join(f for f, on in (("F", r["feasible_event"]), ("S", r["spin"]),
                                                ("W", r["wrong_attractor"])) if on)
                cells.append(f"{'yes' if r['met'] else 'no'} / {r['beta_rmse_deg']:.2f}" + (f" {flags}" if flags else ""))
            out.append(f"| {label(over, lat)} | {'-' if ex is None else ('yes' if ex else 'no')} | "
                       + " | ".join(cells) + " |")
        for c in controllers:
            rs = [by.get((scen, json.dumps(o, sort_keys=True), lat, c)) for o, lat in CASES]
            rs = [r for r in rs if r]
            ok = [r for r in rs if r["exists"]]
            out.append(f"\n{c}: table met on {sum(r['met'] for r in ok)} of {len(ok)} cells where the drift exists; "
                       f"spin/fault {sum(r['spin'] for r in rs)}, wrong attractor {sum(r['wrong_attractor'] for r in rs)}"
                       f" of {len(rs)} runs")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", nargs="+", default=["paper", "robust"], choices=["paper", "robust"])
    ap.add_argument("--json", default="bench/mismatch_results.jsonl", help="results file (appended, resumed)")
    ap.add_argument("--only", choices=list(DRIFTS), default=None)
    ap.add_argument("--markdown", action="store_true", help="only print the table from the results file")
    a = ap.parse_args(argv)
    path = Path(a.json)
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
    done = {key(r) for r in rows}
    if not a.markdown:
        print(f"command: python bench/bench_mismatch.py --controller {' '.join(a.controller)}", file=sys.stderr)
        for c in a.controller:
            for scen in ([a.only] if a.only else DRIFTS):
                for over, lat in CASES:
                    k = (scen, json.dumps(over, sort_keys=True), lat, c)
                    if k in done:
                        continue
                    r = run_cell(scen, over, lat, c)
                    rows.append(r)
                    with open(path, "a") as f:
                        f.write(json.dumps(r) + "\n")
                    print(f"{c:7s} {scen:12s} {label(over, lat):28s} exists={r['exists']!s:5s} met={r['met']!s:5s} "
                          f"beta_rmse={r['beta_rmse_deg']:.2f} spin={r['spin']} wrong={r['wrong_attractor']} "
                          f"feasible_event={r['feasible_event']} cpu={r['cpu_s']} s", file=sys.stderr, flush=True)
    print(markdown(rows, a.controller))
    return 0


if __name__ == "__main__":
    sys.exit(main())
