"""UKF vs the paper's integrator on the virtual car, over a grid of plant/model mismatches.

Each cell: `hil run figure-eight --imu realistic --plant-mu MU --plant-calpha CA` (lockstep over CAN,
seed 1); beta error of the agent's UKF and of the integrator vs truth, over the whole run (car
moving faster than 0.5 m/s) and over the hold phases. The agent's model keeps mu 0.85, C_alpha 46.
Usage: python bench/bench_estimator_mismatch.py [--seed 1]
"""
from __future__ import annotations

import argparse
import sys
import tempfile

from hil.can_lockstep import LockstepRun, RunConfig
from hil.report import report
from vehicle_agent.params import SIM

GRID_MU = (0.85, 0.78, 0.72)
GRID_CA = (46.0, 41.0, 37.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    print(f"command: python bench/bench_estimator_mismatch.py --seed {a.seed}")
    print(f"{'plant mu':>9}{'plant C_a':>10}{'UKF all':>9}{'UKF hold':>9}{'int all':>9}{'int hold':>9}"
          f"{'ctl beta rmse':>14}")
    for mu in GRID_MU:
        for ca in GRID_CA:
            out = tempfile.mktemp(suffix=".mcap")
            LockstepRun(RunConfig(scenario="figure-eight", seed=a.seed, imu="realistic",
                                  plant_params=SIM.with_(mu=mu, C_alpha=ca)), out=out).run()
            _, t = report(out)
            print(f"{mu:>9.2f}{ca:>10.1f}{t['beta_est_rmse_deg']:>9.2f}{t['beta_est_hold_rmse_deg']:>9.2f}"
                  f"{t['beta_int_rmse_deg']:>9.1f}{t['beta_int_hold_rmse_deg']:>9.1f}{t['beta_rmse_deg']:>14.2f}",
                  flush=True)
    print("(deg; 'ctl beta rmse' = the drift's own sideslip error vs the reference: the open-beta controller "
          "with nominal tau* under a mismatched plant)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
