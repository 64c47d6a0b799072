"""hil fit on hidden cars: recovery, coverage of the 1-sigma intervals, the fit's CPU time, and the closed loop.

For each of --cars cars drawn at random (numpy seed --seed): mu ~ U(0.68, 1.02), C_alpha ~ U(35, 58),
T_m = 0.035 x 2^U(-1, 1) (x0.5 .. x2), Iz = 0.18 x U(0.8, 1.2); everything else nominal. Per car:
  1. the sysid manoeuvre on it: `hil run sysid --imu realistic --plant ...` (LockstepRun, noise seed = car index);
  2. `hil fit LOG --json --out car.toml` in a subprocess (its CPU time, profile + equilibrium map included);
  3. unless --no-loop: `hil run figure-eight` on the car with the nominal profile and with --profile car.toml,
     judged by the paper's table (hil.metrics.meets_paper). The controller on this branch is the paper's
     open-beta law (what `--controller paper` selects once the robust controller lands).
Prints one row per car, then max / median |error|, the 1-sigma coverage (|error| <= sigma) per parameter and
pooled, and the fit's CPU time. --long also times `hil fit` (with and without --out) on a 3-minute sysid log.
Usage: python bench/bench_fit.py [--cars 12] [--seed 0] [--no-loop] [--long]
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hil import metrics
from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report
from vehicle_agent.params import SIM
from vehicle_agent.profiles import resolve

FITTED = ("mu", "C_alpha", "T_m", "Iz", "m")
# a sysid log stretched to 3 minutes (plan overrides of the [sysid] table): the --long timing case
LONG = {"straight": {"seconds_each": 14.0}, "steps": {"seconds_each": 8.0}, "chirp": {"seconds": 18.0},
        "drift": {"entries": 12}}


def draw_cars(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    cars = []
    for i in range(n):
        cars.append(SIM.with_(mu=float(rng.uniform(0.68, 1.02)), C_alpha=float(rng.uniform(35.0, 58.0)),
                              T_m=float(0.035 * 2.0 ** rng.uniform(-1.0, 1.0)), Iz=float(0.18 * rng.uniform(0.8, 1.2)),
                              name=f"hidden{i}"))
    return cars


def child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def hil_fit(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = child_cpu()
    r = subprocess.run([sys.executable, "-m", "hil.cli", "fit", *args], capture_output=True, text=True)
    return r, child_cpu() - t0


def sysid_run(car, seed: int, out: Path, overrides=None) -> None:
    LockstepRun(RunConfig(scenario="sysid", seed=seed, imu="realistic", plant_params=car,
                          plan_overrides=overrides or {}), out=str(out)).run()


def fly(params, car, out: Path) -> tuple[bool, float]:
    LockstepRun(RunConfig(scenario="figure-eight", seed=0, params=params, plant_params=car), out=str(out)).run()
    try:
        tab = report(str(out))[1]
    except ValueError:  # no hold at all (the supervisor stopped the run)
        return False, float("nan")
    return not metrics.meets_paper(tab, "figure-eight"), tab["beta_rmse_deg"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-loop", action="store_true", help="skip the figure-eight flights")
    ap.add_argument("--long", action="store_true", help="also time hil fit on a 3-minute sysid log")
    a = ap.parse_args(argv)
    print(f"command: python bench/bench_fit.py --cars {a.cars} --seed {a.seed}"
          + (" --no-loop" if a.no_loop else "") + (" --long" if a.long else ""), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_fit-"))
    rows = []
    hdr = (f"{'car':>4}{'mu':>7}{'C_a':>7}{'T_m':>8}{'Iz':>7} |" + "".join(f"{n:>9}" for n in FITTED)
           + " | err/sigma " + " ".join(f"{n:>5}" for n in FITTED) + f" |{'cpu s':>7}"
           + ("" if a.no_loop else " | nominal  fitted (beta rmse deg)"))
    print(hdr, flush=True)
    for i, car in enumerate(draw_cars(a.cars, a.seed)):
        log = tmp / f"sysid{i}.mcap"
        sysid_run(car, i, log)
        prof = tmp / f"car{i}.toml"
        r, cpu = hil_fit(str(log), "--json", "--out", str(prof))
        js = json.loads(r.stdout) if r.stdout.strip() else {}
        row = {"car": car, "rc": r.returncode, "cpu": cpu, "err": {}, "z": {}, "zj": {}, "zc": {}}
        fx = js.get("_fit", {})
        for n in FITTED:
            truth = getattr(car, n)
            e = js.get(n, {})
            if e.get("value") is None:
                row["err"][n] = row["z"][n] = float("nan")
                continue
            row["err"][n] = (e["value"] - truth) / truth
            row["z"][n] = abs(e["value"] - truth) / e["std"]
            row["zj"][n] = abs(e["value"] - truth) / fx["std_jacobian"][n]
            row["zc"][n] = abs(e["value"] - truth) / fx["std_cluster"][n]
        line = (f"{i:>4}{car.mu:>7.3f}{car.C_alpha:>7.2f}{car.T_m:>8.4f}{car.Iz:>7.3f} |"
                + "".join(f"{100 * row['err'][n]:>8.3f}%" for n in FITTED) + " |           "
                + " ".join(f"{row['z'][n]:>5.2f}" for n in FITTED) + f" |{cpu:>7.1f}")
        if fx:
            line += f" ({fx['cpu_s']:.1f} fit)"
        if r.returncode != 0:
            line += f"  (hil fit exit {r.returncode}: {r.stderr.strip().splitlines()[-1] if r.stderr else ''})"
        if not a.no_loop and r.returncode == 0:
            ok_n, b_n = fly(SIM, car, tmp / f"nom{i}.mcap")
            ok_f, b_f = fly(resolve(str(prof)), car, tmp / f"fit{i}.mcap")
            row["loop"] = (ok_n, ok_f)
            line += f" | {'meets' if ok_n else 'misses'} {b_n:5.2f}  {'meets' if ok_f else 'misses'} {b_f:5.2f}"
        print(line, flush=True)
        rows.append(row)
    ok = [r for r in rows if r["rc"] == 0]
    print(f"\n{len(ok)} of {len(rows)} fits identified every parameter")
    print(f"{'':>10}" + "".join(f"{n:>10}" for n in FITTED) + f"{'pooled':>10}")
    for label, fn in (("max |err|", lambda v: f"{100 * max(v):.3f}%"),
                      ("median", lambda v: f"{100 * statistics.median(v):.3f}%")):
        vals = [[abs(r["err"][n]) for r in ok] for n in FITTED]
        print(f"{label:>10}" + "".join(f"{fn(v):>10}" for v in vals))
    cov = [[r["z"][n] <= 1.0 for r in ok] for n in FITTED]
    pooled = [x for c in cov for x in c]
    print(f"{'1-sigma':>10}" + "".join(f"{100 * np.mean(c):>9.0f}%" for c in cov) + f"{100 * np.mean(pooled):>9.0f}%"
          + f"   (coverage, nominal 68 %; {len(pooled)} intervals)")
    cov2 = [x for n in FITTED for r in ok for x in [r["z"][n] <= 2.0]]
    print(f"{'2-sigma':>10}{'':>50}{100 * np.mean(cov2):>9.0f}%   (nominal 95 %)")
    for key, label in (("zj", "Jacobian"), ("zc", "cluster")):
        c = [[r[key][n] <= 1.0 for r in ok] for n in FITTED]
        print(f"{label:>10}" + "".join(f"{100 * np.mean(x):>9.0f}%" for x in c)
              + f"{100 * np.mean([y for x in c for y in x]):>9.0f}%   (1-sigma coverage of that interval alone)")
    cpus = [r["cpu"] for r in rows]
    print(f"hil fit --json --out CPU per ~2-minute log: median {statistics.median(cpus):.1f} s, max {max(cpus):.1f} s")
    if not a.no_loop:
        lp = [r["loop"] for r in ok if "loop" in r]
        print(f"figure-eight meets the paper's table: nominal profile {sum(x for x, _ in lp)} of {len(lp)}, "
              f"fitted profile {sum(y for _, y in lp)} of {len(lp)}")
    if a.long:
        car = draw_cars(1, a.seed + 1000)[0]
        log = tmp / "long.mcap"
        sysid_run(car, 999, log, LONG)
        from hil.fit.logread import read_log

        d = read_log(str(log)).duration_s
        for args in (("--json",), ("--json", "--out", str(tmp / "long.toml"))):
            times = []
            for _ in range(3):
                r, cpu = hil_fit(str(log), *args)
                times.append(cpu)
            print(f"hil fit {' '.join(args[:2])} on a {d:.0f} s log: CPU median {statistics.median(times):.1f} s "
                  f"(runs {', '.join(f'{t:.1f}' for t in times)}), exit {r.returncode}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
