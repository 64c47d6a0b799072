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


def test_mirror_property_at_minus_30_deg():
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


# ----------------------------------------------------------------- solver internals and global optimality
def test_analytic_derivatives_match_reference_and_finite_differences():
    rng = np.random.default_rng(3)
    for u, bdeg in ((2.0, -30.0), (1.5, -22.0), (2.4, -35.0)):
        b = math.radians(bdeg)
        pt = eq._Point(SIM, u, b, 2.8)
        for _ in range(6):
            t = rng.uniform(-0.65, 0.65, 4)
            g, G, J, dJ = pt.eval(t)
            np.testing.assert_allclose(g, eq.residual(SIM, u, b, 2.8, t), rtol=0, atol=1e-12)
            assert J == pytest.approx(eq.cost(SIM, u, b, 2.8, t), abs=1e-12)
            h = 1e-7
            for i in range(4):
                d = np.zeros(4)
                d[i] = h
                gn = (eq.residual(SIM, u, b, 2.8, t + d) - eq.residual(SIM, u, b, 2.8, t - d)) / (2 * h)
                jn = (eq.cost(SIM, u, b, 2.8, t + d) - eq.cost(SIM, u, b, 2.8, t - d)) / (2 * h)
                np.testing.assert_allclose(G[:, i], gn, atol=1e-5)
                assert dJ[i] == pytest.approx(jn, abs=1e-6)


def _exhaustive_best(u, b, r):
    """Best converged SLSQP over 5^4 grid starts plus the original 24 common/differential-mode starts."""
    import itertools

    pt = eq._Point(SIM, u, b, r)
    t = SIM.tau_max
    starts = [np.array(s) for s in itertools.product(np.linspace(-0.65, 0.65, 5), repeat=4)]
    for cm in (-0.25, 0.0, 0.25, 0.5):
        for dm in (0.0, 0.25, 0.5):
            for rear in (0.0, 0.3):
                starts.append(np.clip(np.array([cm - dm, cm + dm, cm - dm + rear, cm + dm + rear]) * t, -0.95 * t, 0.95 * t))
    best = None
    for x0 in starts:
        tau, J, g = eq._slsqp(pt, x0)
        if g <= 1e-6 and (best is None or J < best[1]):
            best = (tau, J)
    return best


@pytest.mark.parametrize("u, beta_deg", [(1.5, -30.0), (2.0, -40.0), (2.0, -30.0)])
def test_cold_solve_is_the_best_of_an_exhaustive_start_set(u, beta_deg):
    # (1.5, -30): the former 24-start solver stopped at 2.494 here; the lowest cost is 1.940
    b = math.radians(beta_deg)
    ref_tau, ref_J = _exhaustive_best(u, b, 2.8)
    e = eq.solve(u, b, 2.8)
    assert e.cost == pytest.approx(ref_J, abs=1e-7)
    # the minimiser itself, or its end-for-end twin (FL<->RR, FR<->RL) at the same cost
    twin = (ref_tau[3], ref_tau[2], ref_tau[1], ref_tau[0])
    assert min(np.max(np.abs(np.subtract(e.tau, ref_tau))), np.max(np.abs(np.subtract(e.tau, twin)))) < 1e-4


def test_cost_ties_are_broken_towards_the_rear_axle():
    # at -40 deg all four tyres slide and the optimum comes as an exact end-for-end pair
    e = eq.solve(2.0, math.radians(-40), 2.8)
    twin = (e.tau[3], e.tau[2], e.tau[1], e.tau[0])
    assert eq.cost(SIM, 2.0, math.radians(-40), 2.8, twin) == pytest.approx(e.cost, abs=1e-9)
    assert np.max(np.abs(eq.residual(SIM, 2.0, math.radians(-40), 2.8, twin))) < 1e-6
    assert e.tau[2] + e.tau[3] > twin[2] + twin[3]


def test_cold_solve_finds_minimum_on_the_friction_limit():
    # this minimum sits on a curve piece far shorter than the scan cell (FL at eta*mu*Fz*Rw, RR 5e-4 below it)
    e = eq.solve(1.55, math.radians(-35), 2.8)
    assert e.cost == pytest.approx(2.273800, abs=1e-5)
    assert e.tau[0] == pytest.approx(SIM.eta * SIM.mu * SIM.Fz * SIM.Rw, abs=1e-6)


def test_warm_start_stays_on_the_neighbours_branch():
    a = eq.solve(2.0, math.radians(-30), 2.8)
    w = eq.solve(2.0, math.radians(-31), 2.8, warm=a.tau)
    c = eq.solve(2.0, math.radians(-31), 2.8)
    assert w.residual < 1e-6
    np.testing.assert_allclose(w.tau, c.tau, atol=1e-6)     # here the neighbour's branch is the global one


# ----------------------------------------------------------------- properties over the operating range
SAMPLE = [(u, bd) for u in (1.5, 1.8, 2.1, 2.4) for bd in (-38.0, -32.0, -26.0, -21.0)]


def test_residual_and_torque_bounds_over_a_grid_sample():
    feasible = 0
    for u, bd in SAMPLE:
        try:
            e = eq.solve(u, math.radians(bd), 2.8)
        except eq.InfeasibleEquilibrium:
            continue
        feasible += 1
        assert e.residual < 1e-6
        assert np.max(np.abs(eq.residual(SIM, u, math.radians(bd), 2.8, e.tau))) < 1e-6
        assert max(abs(t) for t in e.tau) <= SIM.tau_max
        assert e.cost == pytest.approx(eq.cost(SIM, u, math.radians(bd), 2.8, e.tau))
    assert feasible >= 13            # the band -40..-19 deg is feasible for these speeds but (2.4, -38)


@pytest.mark.parametrize("u, beta_deg, r", [(2.0, -20.0, 2.8), (1.5, -36.0, 2.8), (2.3, -28.0, 2.8),
                                            (1.7, -25.0, 2.8), (1.2, -30.0, 2.5)])
def test_mirror_property(u, beta_deg, r):
    a = eq.solve(u, math.radians(beta_deg), r)
    b = eq.solve(u, math.radians(-beta_deg), -r)
    assert b.tau == eq.mirror_tau(a.tau)
    assert b.cost == pytest.approx(a.cost, rel=1e-12)
    assert np.max(np.abs(eq.residual(SIM, u, math.radians(-beta_deg), -r, b.tau))) < 1e-6
    w = eq.solve(u, math.radians(-beta_deg), -r, warm=b.tau)        # warm path mirrors too
    np.testing.assert_allclose(w.tau, b.tau, atol=1e-6)


@pytest.mark.parametrize("u, beta_deg, r, why", [
    (4.0, -30.0, 5.0, "lateral force"),        # u r = 20 m/s^2, mu g = 8.3
    (1.0, -30.0, 10.0, "lateral force"),       # u r = 10 m/s^2
    (3.0, -60.0, 4.0, ""),                     # far beyond friction at a huge slip
    (2.0, 0.0, 2.8, "lateral force"),          # no sideslip: the tyres cannot carry m u r
    (2.5, -10.0, 2.8, ""),
])
def test_infeasible_cases_raise(u, beta_deg, r, why):
    with pytest.raises(eq.InfeasibleEquilibrium, match="no equilibrium") as ei:
        eq.solve(u, math.radians(beta_deg), r)
    assert why in str(ei.value)
    with pytest.raises(eq.InfeasibleEquilibrium):
        eq.solve(u, math.radians(-beta_deg), -r)


def test_sideslip_of_90_deg_is_infeasible():
    with pytest.raises(eq.InfeasibleEquilibrium, match="90 deg"):
        eq.solve(2.0, math.radians(95), 2.8)


@pytest.mark.parametrize("args", [(math.nan, -0.5, 2.8), (2.0, math.inf, 2.8), (2.0, -0.5, -math.inf),
                                  (2.0, -0.5, math.nan)])
def test_non_finite_inputs_raise_value_error(args):
    with pytest.raises(ValueError, match="finite") as ei:
        eq.solve(*args)
    assert not isinstance(ei.value, eq.InfeasibleEquilibrium)


def test_bad_warm_start_raises_value_error():
    with pytest.raises(ValueError, match="finite"):
        eq.solve(2.0, -0.5, 2.8, warm=[0.1, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="4 torques"):
        eq.solve(2.0, -0.5, 2.8, warm=[0.1, 0.2])


@pytest.mark.parametrize("argv,code", [
    (["--u", "4", "--beta-deg", "-30", "--r", "5"], 1),  # no such drift: an answer, exit 1
    (["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--param", "mu=0.72"], 1),  # the circle on a slippery car
    (["--u", "nan", "--beta-deg", "-30", "--r", "2.8"], 2),  # usage errors: exit 2
    (["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--profile", "nope"], 2),
    (["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--param", "grip=0.9"], 2),
    (["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--param", "mu=-1"], 2),
    (["--u", "2", "--beta-deg", "-20", "--r", "2.8", "--param", "mu=abc"], 2),
])
def test_cli_errors_are_one_line_and_non_zero(argv, code):
    out = subprocess.run([sys.executable, "-m", "vehicle_agent.equilibrium", *argv], capture_output=True, text=True)
    assert out.returncode == code
    assert out.stdout == ""
    assert "error: " in out.stderr and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    if "grip=0.9" in argv:
        assert "valid: m, Iz" in out.stderr


def test_cli_param_changes_the_answer():
    """--param reaches the solver: the circle exists on a grippy car and its torques differ from nominal."""
    def tau(*extra):
        out = subprocess.run([sys.executable, "-m", "vehicle_agent.equilibrium", "--u", "2", "--beta-deg", "-20",
                              "--r", "2.8", "--json", *extra], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)["tau"]

    nominal, grippy = tau(), tau("--param", "mu=0.95", "--param", "C_alpha=50")
    assert max(abs(a - b) for a, b in zip(nominal, grippy)) > 0.02
