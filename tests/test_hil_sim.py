"""Issue 2's acceptance: the lockstep sim meets the paper's table on several seeds, deterministically."""
import json
import subprocess
import sys

import pytest

from hil import metrics
from hil.report import report
from hil.sim_run import run_sim

SEEDS = [0, 1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["circle", "figure-eight"])
@pytest.mark.parametrize("seed", SEEDS)
def test_sim_meets_paper_table(tmp_path, scenario, seed):
    out = tmp_path / "run.mcap"
    run_sim(scenario, str(out), seed=seed)
    _, tab = report(str(out))
    assert metrics.meets_paper(tab, scenario) == []
    # the sideslip must be the right drift, not a wrong attractor with small yaw error
    assert tab["beta_max_deg"] < 3.0


def test_same_seed_byte_identical_log(tmp_path):
    a, b, c = (tmp_path / f"{n}.mcap" for n in "abc")
    for p, seed in ((a, 5), (b, 5), (c, 6)):
        run_sim("circle", str(p), seed=seed, hold_s=3.0)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_cli_sim_and_report_json(tmp_path):
    out = tmp_path / "f8.mcap"
    subprocess.run([sys.executable, "-m", "hil.cli", "sim", "figure-eight", "--seed", "4", "--out", str(out),
                    "--quiet"], check=True, capture_output=True)
    r = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out), "--json", "--plot",
                        str(tmp_path / "p.png")], check=True, capture_output=True, text=True)
    d = json.loads(r.stdout)
    for k in ("yaw_rate_max", "yaw_rate_rmse", "beta_max_deg", "beta_rmse_deg", "u_max", "u_rmse",
              "torque_max", "torque_rmse", "window_s"):
        assert k in d
    assert len(d["torque_max"]) == 4 and d["window_s"] == 1.0
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_report_rejects_non_hil_log(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr and r.stderr.strip()


def test_hold_mask_excludes_settling_window():
    import numpy as np
    t = np.arange(0, 3, 0.5)
    m = metrics.hold_mask(t, ["pulse", "hold", "hold", "hold", "pulse", "hold"], 1.0)
    assert m.tolist() == [False, False, False, True, False, False]
