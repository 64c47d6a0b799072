"""The precomputed equilibrium map: the shipped file, interpolation, mirror, errors, build and CLI."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from vehicle_agent import eqmap
from vehicle_agent import equilibrium as eq
from vehicle_agent.params import HARDWARE, SIM

M = eqmap.load_default()
TOL = M.meta["seam_tol"]


def _nodes(kind: str, n: int, seed: int):
    """A deterministic sample of feasible grid nodes (i, j): kind 'cold' (the cold solve's torques) or 'continued'."""
    pick = np.argwhere(M.source == (0 if kind == "cold" else 1))
    rng = np.random.default_rng(seed)
    return [tuple(int(x) for x in pick[k]) for k in rng.choice(len(pick), size=min(n, len(pick)), replace=False)]


def _usable(kind: str, n: int, seed: int):
    err = M.checks[kind + "_err"]
    pick = np.argwhere(np.isfinite(M.checks[kind + "_res"]) & (err <= TOL))
    rng = np.random.default_rng(seed)
    return [tuple(int(x) for x in pick[k]) for k in rng.choice(len(pick), size=min(n, len(pick)), replace=False)]


def test_shipped_map_is_current_small_and_covers_the_band():
    assert eqmap.DEFAULT_MAP.stat().st_size < 100_000
    assert M.profile == "sim" and M.r == 2.8
    assert M.meta["physics_hash"] == eqmap.physics_hash(SIM)     # fails if SIM changed without a rebuild
    assert M.u[0] == pytest.approx(1.5) and M.u[-1] == pytest.approx(2.5)
    assert math.degrees(M.beta[0]) == pytest.approx(-40) and math.degrees(M.beta[-1]) == pytest.approx(0)
    f = M.feasible()
    assert f.sum() > 0.4 * f.size
    assert np.nanmax(M.residual) < 1e-6
    assert np.nanmax(np.abs(M.torques)) <= SIM.tau_max
    assert np.all(np.isnan(M.torques[~f]))                        # infeasible nodes are NaN, not faked
    assert not f[:, -1].any()                                     # beta = 0: no tyre can carry m u r
    gap = (M.cost - M.cost_global) / M.cost_global
    assert np.nanmax(gap) <= M.meta["gap_rel"] + 1e-9 and np.nanmin(gap) >= -1e-8
    assert np.array_equal(M.source >= 0, f) and (M.source == 0).sum() > 0.75 * f.sum()
    # the paper's hold points sit on nodes at the global minimum
    for bdeg in (-20.0, -30.0):
        np.testing.assert_allclose(M.tau(2.0, math.radians(bdeg)), eq.solve(2.0, math.radians(bdeg), 2.8).tau, atol=1e-6)


@pytest.mark.parametrize("i, j", _nodes("cold", 8, 1))
def test_cold_nodes_equal_the_cold_solver(i, j):
    u, b = float(M.u[i]), float(M.beta[j])
    t = M.tau(u, b)
    assert t == tuple(M.torques[i, j])
    np.testing.assert_allclose(t, eq.solve(u, b, M.r).tau, atol=1e-6)


@pytest.mark.parametrize("i, j", _nodes("continued", 6, 2))
def test_continued_nodes_are_solver_fixed_points_within_the_cost_gap(i, j):
    u, b = float(M.u[i]), float(M.beta[j])
    t = M.tau(u, b)
    w = eq.solve(u, b, M.r, warm=t)
    np.testing.assert_allclose(w.tau, t, atol=1e-6)
    assert w.cost <= eq.solve(u, b, M.r).cost * (1 + M.meta["gap_rel"]) + 1e-9


def test_between_nodes_residual_is_small_and_warm_solve_converges_nearby():
    worst_g = worst_d = 0.0
    for kind, di, dj in (("cell", 1, 1), ("edge_b", 0, 1), ("edge_u", 1, 0)):
        for i, j in _usable(kind, 6, 3):
            u = 0.5 * (M.u[i] + M.u[i + di])
            b = 0.5 * (M.beta[j] + M.beta[j + dj])
            t = M.tau(u, b)
            g = float(np.max(np.abs(eq.residual(SIM, u, b, M.r, t))))
            assert g == pytest.approx(float(M.checks[kind + "_res"][i, j]), rel=1e-4, abs=1e-7)
            e = eq.solve(u, b, M.r, warm=t)
            d = float(np.max(np.abs(np.subtract(e.tau, t))))
            assert e.residual < 1e-6 and d <= TOL + 1e-6
            worst_g, worst_d = max(worst_g, g), max(worst_d, d)
    print(f"\nbetween nodes: max residual {worst_g:.3g}, max move of the warm-started solver {worst_d:.3g} N m")
    assert worst_g < 0.5          # m/s^2 and rad/s^2; 0.02 N m on one wheel is ~0.36 rad/s^2 of yaw


def test_random_points_in_usable_cells():
    rng = np.random.default_rng(4)
    worst = 0.0
    for i, j in _usable("cell", 8, 5):
        fu, fb = rng.uniform(0.05, 0.95, 2)
        u = M.u[i] + fu * (M.u[i + 1] - M.u[i])
        b = M.beta[j] + fb * (M.beta[j + 1] - M.beta[j])
        t = M.tau(u, b)
        worst = max(worst, float(np.max(np.abs(eq.residual(SIM, u, b, M.r, t)))))
        assert max(abs(x) for x in t) <= SIM.tau_max
    assert worst < 0.5


def test_mirror_gives_the_opposite_turn():
    for i, j in _nodes("cold", 4, 6):
        u, b = float(M.u[i]), float(M.beta[j])
        t = M.tau(u, b)
        m = M.tau(u, -b, r_sign=-1)
        assert m == eq.mirror_tau(t)
        np.testing.assert_allclose(m, eq.solve(u, -b, -M.r).tau, atol=1e-6)
    i, j = _usable("cell", 1, 7)[0]
    u, b = 0.5 * (M.u[i] + M.u[i + 1]), 0.5 * (M.beta[j] + M.beta[j + 1])
    assert M.tau(u, -b, -1) == eq.mirror_tau(M.tau(u, b))
    assert np.max(np.abs(eq.residual(SIM, u, -b, -M.r, M.tau(u, -b, -1)))) == pytest.approx(
        np.max(np.abs(eq.residual(SIM, u, b, M.r, M.tau(u, b)))), rel=1e-9, abs=1e-12)


def test_queries_that_cannot_be_answered_raise():
    d = math.radians
    for u, b, s in ((1.4, d(-30), 1), (2.6, d(-30), 1), (2.0, d(-41), 1), (2.0, d(1), 1), (2.0, d(-1), -1)):
        with pytest.raises(eqmap.OutsideMap, match="outside the map"):
            M.tau(u, b, s)
    with pytest.raises(eqmap.InfeasibleCell, match="no equilibrium") as ei:
        M.tau(2.0, d(-10))
    assert isinstance(ei.value, eq.InfeasibleEquilibrium)
    with pytest.raises(eqmap.InfeasibleCell):
        M.tau(2.0, d(10), -1)
    seam = np.argwhere(np.isfinite(M.checks["cell_res"]) & ~(M.checks["cell_err"] <= TOL))
    assert len(seam) > 0
    i, j = seam[0]
    with pytest.raises(eqmap.MapSeam, match="different equilibrium branches"):
        M.tau(0.5 * (M.u[i] + M.u[i + 1]), 0.5 * (M.beta[j] + M.beta[j + 1]))
    # ... while its corner nodes themselves are fine
    M.tau(float(M.u[i]), float(M.beta[j]))
    for bad in ((math.nan, -0.5, 1), (2.0, math.inf, 1), (2.0, -0.5, 0), (2.0, -0.5, 2)):
        with pytest.raises(eqmap.MapError):
            M.tau(*bad)


def test_stale_or_broken_files_are_refused(tmp_path):
    with pytest.raises(eqmap.StaleMap, match="mu: map 0.85 vs now 0.9"):
        eqmap.EquilibriumMap.load(eqmap.DEFAULT_MAP, SIM.with_(mu=0.9))
    with pytest.raises(eqmap.StaleMap, match="tau_max"):
        eqmap.EquilibriumMap.load(eqmap.DEFAULT_MAP, HARDWARE)
    # the CAN mapping is not physics: a map stays valid when only it changes
    eqmap.EquilibriumMap.load(eqmap.DEFAULT_MAP, SIM.with_(gear_ratio=4.0, wheel_dir=(1.0, -1.0, 1.0, -1.0)))
    with pytest.raises(eqmap.MapError, match="no equilibrium map"):
        eqmap.EquilibriumMap.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a map")
    with pytest.raises(eqmap.MapError, match="not an equilibrium map"):
        eqmap.EquilibriumMap.load(junk)
    meta = dict(M.meta, format=99)
    old = eqmap.EquilibriumMap(M.r, M.u, M.beta, M.torques, M.cost, M.cost_global, M.residual, M.source, meta,
                               M.checks)
    with pytest.raises(eqmap.StaleMap, match="format"):
        eqmap.EquilibriumMap.load(old.save(tmp_path / "old.npz"))


def test_build_save_load_roundtrip(tmp_path):
    lines = []
    ug = [1.9, 2.0, 2.1]
    bg = np.radians([-32.0, -31.0, -30.0, -29.0])
    m = eqmap.build_map(ug, bg, 2.8, progress=lines.append)
    assert any("global" in s for s in lines) and any("walk" in s for s in lines) and lines[-1].startswith("done")
    back = eqmap.EquilibriumMap.load(m.save(tmp_path / "m.npz"))
    for k in ("u", "beta", "torques", "cost", "cost_global", "residual"):
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    assert back.meta == json.loads(json.dumps(m.meta))
    assert back.feasible().all()
    assert np.array_equal(back.source, m.source) and back.source.dtype == np.int8
    # the lowest-cost node seeds the walk; (2.1, -31..-32 deg) continue its branch instead of the cold
    # solve's (a different branch, 0.2-0.4 % cheaper), so this little grid has a seam as well
    assert back.meta["seed"] == pytest.approx([2.1, math.radians(-29)])
    for i, u in enumerate(ug):
        for j, b in enumerate(bg):
            e = eq.solve(u, float(b), 2.8, warm=None if back.source[i, j] == 0 else back.torques[i, j])
            np.testing.assert_allclose(back.tau(u, float(b)), e.tau, atol=1e-6)
    assert back.source[2, 0] == 1 and back.source[1, 2] == 0
    with pytest.raises(eqmap.MapSeam):
        back.tau(2.05, math.radians(-30.5))
    assert back.tau(1.95, math.radians(-30.5))     # inside the cold solve's branch
    with pytest.raises(ValueError, match="r > 0"):
        eqmap.build_map(ug, bg, -2.8)
    with pytest.raises(ValueError, match="ascending"):
        eqmap.build_map([2.0, 1.9], bg, 2.8)


def test_cli_build_info_query(tmp_path, capsys):
    out = tmp_path / "m.npz"
    cmd = [sys.executable, "-m", "vehicle_agent.eqmap"]
    b = subprocess.run(cmd + ["build", "--r", "2.8", "--out", str(out), "--u-min", "1.95", "--u-max", "2.05",
                              "--u-step", "0.05", "--beta-min-deg", "-31", "--beta-max-deg", "-29",
                              "--beta-step-deg", "1"], capture_output=True, text=True)
    assert b.returncode == 0, b.stderr
    assert "[1/3 global" in b.stderr and "wrote" in b.stdout and out.exists()
    i = subprocess.run(cmd + ["info", str(out)], capture_output=True, text=True, check=True)
    assert "feasible nodes 9 of 9" in i.stdout and "python -m vehicle_agent.eqmap build --r 2.8" in i.stdout
    q = subprocess.run(cmd + ["query", str(out), "--u", "2.0", "--beta-deg", "-30"], capture_output=True, text=True, check=True)
    np.testing.assert_allclose(json.loads(q.stdout)["tau"], eq.solve(2.0, math.radians(-30), 2.8).tau, atol=1e-6)
    capsys.readouterr()
    for argv in (["query", str(out), "--u", "3", "--beta-deg", "-30"],
                 ["query", str(tmp_path / "none.npz"), "--u", "2", "--beta-deg", "-30"]):
        assert eqmap.main(argv) == 1
        e = capsys.readouterr()
        assert e.out == "" and e.err.startswith("error: ") and e.err.count("\n") == 1, (argv, e)
    for argv in (["build", "--r", "2.8", "--out", str(out), "--u-step", "0.3"],  # bad flags: usage, exit 2
                 ["build", "--r", "-2.8", "--out", str(out)],
                 ["build", "--r", "2.8", "--out", str(out), "--seed-u", "2.0"],
                 ["build", "--r", "2.8", "--out", str(out), "--u-step", "1e-9"]):  # 1e9 nodes: refused, not built
        with pytest.raises(SystemExit) as ex:
            eqmap.main(argv)
        e = capsys.readouterr()
        assert ex.value.code == 2 and e.out == "" and e.err.count("\n") == 1 and "error: " in e.err, (argv, e)


def test_every_cli_flag_has_help():
    import argparse

    ap = eqmap._parser()
    subs = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)][0]
    assert set(subs.choices) == {"build", "info", "query"}
    for name, sp in subs.choices.items():
        for act in sp._actions:
            if not isinstance(act, argparse._HelpAction):
                assert act.help and len(act.help) > 8, (name, act.dest)
