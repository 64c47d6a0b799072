"""Hand-derived cases of the paper's double-track model."""
import math

import numpy as np
import pytest

from vehicle_agent import model
from vehicle_agent.params import HARDWARE, SIM

P = SIM


def test_profiles():
    assert SIM.tau_max == 0.8 and HARDWARE.tau_max == 1.2
    assert SIM.Fz == pytest.approx(7.0 * 9.81 / 4)
    assert SIM.wheel_xy[1] == (0.175, -0.155)


def test_straight_line_coasting_has_no_forces():
    du, dv, dr, ax, ay = model.body_accel(P, 2.0, 0.0, 0.0, [0, 0, 0, 0])
    assert (du, dv, dr, ax, ay) == (0.0, 0.0, 0.0, 0.0, 0.0)


def test_straight_line_equal_torque_accelerates_without_yaw():
    tau = 0.2
    du, dv, dr, _, _ = model.body_accel(P, 1.0, 0.0, 0.0, [tau] * 4)
    assert du == pytest.approx(4 * tau / P.Rw / P.m)
    assert dv == 0.0 and dr == 0.0


def test_pure_spin_lateral_forces_and_differential_yaw():
    # u = v = 0, r > 0: contact points move at u_i = -r y_i, v_i = r x_i.
    r = 1.0
    fx, fy = model.tire_forces(P, 0.0, 0.0, r, [0, 0, 0, 0])
    # front wheels slide left (+y), rear right: lateral forces oppose.
    fmax = P.mu * P.Fz
    for i, (xi, yi) in enumerate(P.wheel_xy):
        ui, vi = -r * yi, r * xi
        alpha = math.atan2(vi, max(abs(ui), P.v_eps))
        assert fy[i] == pytest.approx(max(-fmax, min(fmax, -P.C_alpha * alpha)))
    # differential torque (right forward, left back) gives a CCW yaw moment b/(2Rw)*sum
    tau = [-0.1, 0.1, -0.1, 0.1]
    _, _, dr0, _, _ = model.body_accel(P, 0.0, 0.0, 0.0, [0] * 4)
    _, _, dr1, _, _ = model.body_accel(P, 0.0, 0.0, 0.0, tau)
    mzx = P.b / (2 * P.Rw) * ((0.1 + 0.1) - (-0.1 - 0.1))
    assert dr0 == 0.0
    assert dr1 == pytest.approx(mzx / P.Iz)


def test_friction_circle_saturation():
    fmax = P.mu * P.Fz
    # torque far beyond the friction limit saturates Fx at eta mu Fz and leaves little lateral force
    fx, fy = model.tire_forces(P, 2.0, 1.0, 0.0, [10.0, -10.0, 0, 0])
    assert fx[0] == pytest.approx(P.eta * fmax)
    assert fx[1] == pytest.approx(-P.eta * fmax)
    cap = math.sqrt(fmax**2 - (P.eta * fmax) ** 2)
    assert abs(fy[0]) == pytest.approx(cap)
    rho = model.utilisation(P, fx, fy)
    assert rho[0] == pytest.approx(1.0)
    # large slip angle with zero torque: lateral force capped at mu Fz
    fx, fy = model.tire_forces(P, 0.5, -2.0, 0.0, [0] * 4)
    assert all(f == pytest.approx(fmax) for f in fy)


def test_slip_angle_uses_v_eps_at_standstill():
    fx, fy = model.tire_forces(P, 0.0, 0.01, 0.0, [0] * 4)
    assert fy[0] == pytest.approx(-P.C_alpha * math.atan2(0.01, P.v_eps))


def test_motor_rate_limit_and_lag():
    assert model.motor_rate(P, 0.0, 0.8) == P.taudot_max  # (0.8/0.035 = 22.9) clipped to 5
    assert model.motor_rate(P, 0.0, 0.1) == pytest.approx(0.1 / P.T_m)  # 2.86 N m/s: inside the rate limit
    assert model.motor_rate(P, 0.0, 0.01) == pytest.approx(0.01 / P.T_m)
    assert model.motor_rate(P, 0.0, 5.0) == P.taudot_max  # command clipped to tau_max first
    # integrate a step command: slope limited to 5 N m/s, then exponential
    x = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    for _ in range(100):  # 0.1 s
        x = model.rk4_step(P, x, [0.8, 0, 0, 0], 1e-3)
    assert x[6] == pytest.approx(0.5, abs=1e-6)
    for _ in range(2000):
        x = model.rk4_step(P, x, [0.8, -3.0, 0, 0], 1e-3)
    assert x[6] == pytest.approx(0.8, abs=1e-6)
    assert x[7] == pytest.approx(-0.8, abs=1e-6)  # |tau| <= tau_max


def test_kinematics_heading():
    d = model.derivatives(P, [0, 0, math.pi / 2, 2.0, 0.5, 0.0, 0, 0, 0, 0], [0] * 4)
    assert d[0] == pytest.approx(-0.5)
    assert d[1] == pytest.approx(2.0)


def test_batch_matches_scalar():
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(20, 10)) * [1, 1, 3, 2, 1, 3, 0.5, 0.5, 0.5, 0.5]
    tc = rng.normal(size=(20, 4))
    b = model.rk4_step_batch(P, xs, tc, 1e-3)
    for i in range(20):
        np.testing.assert_allclose(b[i], model.rk4_step(P, xs[i], tc[i], 1e-3), atol=1e-12)


def test_derivatives_are_the_term_by_term_functions():
    """derivatives() is kinematics + body_accel + motor_rate, nothing else."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = list(rng.normal(size=10) * [1, 1, 3, 2, 1, 3, 0.6, 0.6, 0.6, 0.6])
        tc = list(rng.normal(size=4))
        d = model.derivatives(P, x, tc)
        du, dv, dr, _, _ = model.body_accel(P, x[3], x[4], x[5], x[6:10])
        ref = [x[3] * math.cos(x[2]) - x[4] * math.sin(x[2]), x[3] * math.sin(x[2]) + x[4] * math.cos(x[2]),
               x[5], du, dv, dr] + [model.motor_rate(P, x[6 + i], tc[i]) for i in range(4)]
        assert d == ref


def _random_cases(rng, n):
    for _ in range(n):
        x = np.concatenate([rng.uniform(-5, 5, 6), rng.uniform(-1.5, 1.5, 4)])
        if rng.random() < 0.2:
            x[3] = rng.uniform(-0.1, 0.1)   # below v_eps: the slip-angle floor
        c = rng.uniform(-2.0, 2.0, 4)       # beyond tau_max: the command clip
        yield x, c, float(rng.choice([1e-3, 5e-3, 0.05]))


def test_kernel_layer_matches_the_readable_step():
    """The plant's fast step (model_kernel) is model.rk4_step, saturations included, to rounding."""
    from vehicle_agent import model_kernel as mk

    rng = np.random.default_rng(7)
    for p in (SIM, HARDWARE, SIM.with_(mu=0.72, C_alpha=37.0)):
        k = mk.consts(p)
        for x, c, dt in _random_cases(rng, 1000):
            ref = model.rk4_step(p, x.tolist(), c.tolist(), dt)
            xa = x.copy()
            mk.rk4_inplace(xa, c, dt, k, 1)
            np.testing.assert_allclose(xa, ref, rtol=1e-12, atol=1e-12)


def test_compiled_kernel_is_bit_for_bit_the_interpreted_kernel():
    """With numba, the compiled step gives exactly the floats of the same code run interpreted
    (what DRIFT_NO_JIT=1 runs), so logs do not depend on whether numba is installed."""
    from vehicle_agent import model_kernel as mk

    if not hasattr(mk.rk4_inplace, "py_func"):
        pytest.skip("numba is off: the kernel runs interpreted, there is no second form to compare")
    rng = np.random.default_rng(8)
    k = mk.consts(SIM.with_(mu=0.9))
    for x, c, dt in _random_cases(rng, 2000):
        xa = x.copy()
        mk.rk4_inplace(xa, c, dt, k, 1)
        # the interpreted kernel: rk4's Python body with its callees' Python bodies
        g = mk.rk4.py_func.__globals__
        saved = {n: g[n] for n in ("_stage", "_clip_tau", "_wheel", "_rate")}
        try:
            for n in saved:
                g[n] = saved[n].py_func
            ref = mk.rk4.py_func(*x.tolist(), *c.tolist(), dt, k)
        finally:
            g.update(saved)
        assert xa.tolist() == list(ref)


def test_plant_matches_reference_with_disabled_axes():
    from hil.plant import Plant

    pl = Plant(SIM)
    pl.x = [0.0, 0.0, 0.0, 2.0, -0.5, 2.0, 0.3, 0.4, 0.5, 0.6]
    ref = list(pl.x)
    pl.enabled = [True, False, True, True]
    for _ in range(50):
        pl.step((0.7, 0.7, -0.2, 0.9), 1e-3)
        r = list(ref)
        r[7] = 0.0
        r = model.rk4_step(SIM, r, [0.7, 0.0, -0.2, 0.9], 1e-3)
        r[7] = 0.0
        np.testing.assert_allclose(pl.x, r, rtol=1e-12, atol=1e-12)
        ref = pl.x
        assert all(type(v) is float for v in pl.x)
    with pytest.raises(ValueError):
        pl.x = [0.0] * 9
