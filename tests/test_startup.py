"""Start-up weight: what short-lived and real-time processes do not import (their start-up is CPU on a 2-core car).

`ground-station cmd` runs three times per `hil demo` and from every operator's shell: it needs no numpy. The
agent's UKF runs on the compiled kernel: filterpy (and scipy.stats behind it, ~0.7 s) only for its backend.
"""
import json
import subprocess
import sys


def _modules_after(stmt: str, names: list[str]) -> dict:
    code = f"import sys, json; {stmt}; print(json.dumps({{n: n in sys.modules for n in {names!r}}}))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_ground_station_cli_imports_no_numpy():
    assert _modules_after("import ground_station.cli", ["numpy", "ground_station.metrics"]) == {
        "numpy": False, "ground_station.metrics": False}


def test_the_ukf_imports_filterpy_only_for_its_backend():
    got = _modules_after("from vehicle_agent.estimation import SideslipUKF", ["filterpy", "scipy.stats"])
    assert got == {"filterpy": False, "scipy.stats": False}
    got = _modules_after("from vehicle_agent.estimation.ukf import _VectorMerwePoints", ["filterpy"])
    assert got == {"filterpy": True}  # the old names still resolve, importing the backend then
