import json
import math
import subprocess
import sys

import numpy as np
import pytest

from vehicle_agent import equilibrium as eq
from vehicle_agent.params import SIM


@pytest.mark.parametrize("beta_deg", [-20.0, -30.0])
def test_equilibrium_residual_and_bounds(beta_deg):
    e = eq.solve(2.0, math.radians(beta_deg), 2.8)
    assert e.residual < 1e-6
    assert max(abs(t) for t in e.tau) <= SIM.tau_max + 1e-12
    g = eq.residual(SIM, 2.0, math.radians(beta_deg), 2.8, e.tau)
    assert np.max(np.abs(g)) < 1e-6


def test_known_circle_equilibrium():
    e = eq.solve(2.0, math.radians(-20), 2.8)
    np.testing.assert_allclose(e.tau, [-0.080, 0.487, -0.021, 0.299], atol=2e-3)


def test_mirror_property():
    a = eq.solve(2.0, math.radians(-30), 2.8)
    b = eq.solve(2.0, math.radians(30), -2.8)
    np.testing.assert_allclose(b.tau, eq.mirror_tau(a.tau), atol=1e-12)
    assert b.cost == pytest.approx(a.cost)
    assert b.residual < 1e-6


def test_infeasible_raises():
    with pytest.raises(eq.InfeasibleEquilibrium):
        eq.solve(4.0, math.radians(-30), 5.0)


def test_cli_json_and_infeasible():
    out = subprocess.run([sys.executable, "-m", "vehicle_agent.equilibrium", "--u", "2", "--beta-deg", "-30",
                          "--r", "2.8", "--json"], capture_output=True, text=True, check=True)
    d = json.loads(out.stdout)
    assert d["converged"] is True and d["residual"] < 1e-6 and len(d["tau"]) == 4
    bad = subprocess.run([sys.executable, "-m", "vehicle_agent.equilibrium", "--u", "4", "--beta-deg", "-30",
                          "--r", "5"], capture_output=True, text=True)
    assert bad.returncode != 0 and "no equilibrium" in bad.stderr and bad.stdout == ""
