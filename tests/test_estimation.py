"""Sideslip estimators against synthetic runs of the paper's model.

The truth is vehicle_agent.model.rk4_step at 5 ms under a torque sequence
built here (straight acceleration, a differential pulse, then a hold around
the paper's -20 deg / 2.8 rad/s equilibrium torques with a little u and r
feedback, which keeps the drift alive). Sensors add seeded white noise and
constant biases; the torques the filter gets are the plant's motor-torque
states plus noise, as the controllers would report them on CAN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints
from scipy.stats import chi2

from vehicle_agent import equilibrium, model
from vehicle_agent.estimation import (
    BetaIntegrator, SideslipUKF, TuningError, UkfEstimate, UkfMeasurement, UkfTuning,
)
from vehicle_agent.estimation.ukf_filterpy import _VectorMerwePoints
from vehicle_agent.params import SIM

DT = 0.005
MISMATCH = SIM.with_(mu=0.72, C_alpha=37.0)
EQ = equilibrium.solve(2.0, math.radians(-20), 2.8)
DIFF = np.array([-1.0, 1.0, -1.0, 1.0])      # right wheels forward: CCW yaw moment


# ---------------------------------------------------------------- synthetic world
@dataclass
class Noise:
    gyro: float = 0.0035      # rad/s: datasheet white noise plus some vibration
    accel: float = 0.15       # m/s^2
    wheel: float = 0.4        # rad/s
    tau: float = 0.005        # N m on the reported torques
    b_gyro: float = 0.01      # rad/s
    b_ax: float = 0.15        # m/s^2
    b_ay: float = -0.10


def drift_controller(t: float, x, T_acc: float = 2.0, T_pulse: float = 0.2) -> np.ndarray:
    """Straight acceleration to 2 m/s, a CCW pulse, then hold at the -20 deg equilibrium torques."""
    u, r = x[3], x[5]
    if t < T_acc:
        return np.clip(np.full(4, 0.6 * (2.0 - u)), -0.4, 0.4)
    if t < T_acc + T_pulse:
        return np.array([-0.4, 0.6, -0.4, 0.6])
    return np.clip(np.asarray(EQ.tau) + 0.3 * (2.0 - u) + 0.15 * (2.8 - r) * DIFF, -0.8, 0.8)


def straight_controller(t: float, x) -> np.ndarray:
    return np.clip(np.full(4, 0.6 * (2.0 - x[3])), -0.4, 0.4)


def parked_controller(t: float, x) -> np.ndarray:
    return np.zeros(4)


def simulate(p, T: float, ctrl, x0=None, psd=None, rng=None, plants=None) -> np.ndarray:
    """Truth states (n, 10) at t = k DT.

    `psd(x, tau, k)` injects white accelerations into (u, v, r); `plants[k]`,
    if given, replaces p at step k (a plant whose grip varies).
    """
    x = list(x0) if x0 is not None else [0.0] * 10
    n = int(round(T / DT))
    out = np.empty((n, 10))
    for k in range(n):
        out[k] = x
        x = model.rk4_step(p if plants is None else plants[k], x, list(ctrl(k * DT, x)), DT)
        if psd is not None:
            q = psd(x, x[6:10], k)
            for j in range(3):
                x[3 + j] += math.sqrt(q[j] * DT) * rng.standard_normal()
    return out


def sensors(p, X: np.ndarray, noise: Noise, rng, plants=None) -> np.ndarray:
    """Rows [gyro, ax, ay, w_FL..w_RR, tau_FL..tau_RR] of what the car would report."""
    n = len(X)
    S = np.empty((n, 11))
    yi = np.array([xy[1] for xy in p.wheel_xy])
    for k, x in enumerate(X):
        _, _, _, ax, ay = model.body_accel(p if plants is None else plants[k], x[3], x[4], x[5], x[6:10])
        S[k, 0:3] = (x[5], ax, ay)
    S[:, 3:7] = (X[:, 3:4] - X[:, 5:6] * yi) / p.Rw
    S[:, 7:11] = X[:, 6:10]
    S[:, 0] += noise.b_gyro + rng.normal(0.0, noise.gyro, n)
    S[:, 1] += noise.b_ax + rng.normal(0.0, noise.accel, n)
    S[:, 2] += noise.b_ay + rng.normal(0.0, noise.accel, n)
    S[:, 3:7] += rng.normal(0.0, noise.wheel, (n, 4))
    S[:, 7:11] += rng.normal(0.0, noise.tau, (n, 4))
    return S


@dataclass
class Run:
    t: np.ndarray
    truth: np.ndarray
    est: list = field(default_factory=list)
    P: list = field(default_factory=list)
    integ: list = field(default_factory=list)

    @property
    def beta_true(self) -> np.ndarray:
        return np.arctan2(self.truth[:, 4], self.truth[:, 3])

    @property
    def beta_ukf(self) -> np.ndarray:
        return np.array([e.beta for e in self.est])

    def beta_err_deg(self) -> np.ndarray:
        return np.degrees(self.beta_ukf - self.beta_true)

    def uvr_err(self) -> np.ndarray:
        return np.array([[e.u, e.v, e.r] for e in self.est]) - self.truth[:, 3:6]


def run_filter(X, S, ukf: SideslipUKF, drop=None, p_int=SIM) -> Run:
    """The car's loop: update with the newest frame, read the estimate, predict to the next tick.

    `drop(k)` returns the set of channels to blank at step k ('imu', 'wheels').
    The integrator runs on the same (possibly blanked) IMU and the wheel-speed u.
    """
    run = Run(t=np.arange(len(X)) * DT, truth=X)
    integ = BetaIntegrator()
    for k in range(len(X)):
        s = S[k].copy()
        gone = drop(k) if drop else ()
        if "imu" in gone:
            s[0:3] = np.nan
        if "wheels" in gone:
            s[3:7] = np.nan
        ukf.update(UkfMeasurement(gyro_r=s[0], ax=s[1], ay=s[2], wheel_speed=s[3:7], tau=s[7:11]))
        run.est.append(ukf.estimate())
        run.P.append(ukf.P)
        u_odo = float(np.nanmean(s[3:7]) * p_int.Rw) if np.isfinite(s[3:7]).any() else math.nan
        run.integ.append(integ.step(s[1], s[2], s[0], u_odo, DT))
        ukf.predict(s[7:11])
    return run


def rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


@pytest.fixture(scope="module")
def tuning() -> UkfTuning:
    return UkfTuning.default()


# ---------------------------------------------------------------- the paper's integrator
def test_integrator_follows_exact_inputs_but_is_unstable_in_a_drift():
    """With exact kinematics the integrator tracks beta; at a drift equilibrium its error grows by itself."""
    X = simulate(SIM, 6.0, drift_controller)
    integ = BetaIntegrator()
    beta = []
    for x in X:
        _, _, _, ax, ay = model.body_accel(SIM, x[3], x[4], x[5], x[6:10])
        beta.append(integ.step(ax, ay, x[5], x[3], DT))
    err = np.degrees(np.array(beta) - np.arctan2(X[:, 4], X[:, 3]))
    assert np.max(np.abs(err[:800])) < 0.3           # straight, pulse, entry: inputs held over each 5 ms step
    # at the -20 deg equilibrium with u held at the measured value, d(beta_dot)/d(beta) > 0:
    x = X[-1]
    _, _, _, ax, ay = model.body_accel(SIM, x[3], x[4], x[5], x[6:10])
    b0 = math.atan2(x[4], x[3])
    h = 1e-6
    growth = (BetaIntegrator.rate(b0 + h, ax, ay, x[5], x[3]) - BetaIntegrator.rate(b0 - h, ax, ay, x[5], x[3])) / (2 * h)
    off = BetaIntegrator(b0 + math.radians(0.5))
    for _ in range(200):
        off.step(ax, ay, x[5], x[3], DT)
    grown = math.degrees(off.beta - b0)
    print(f"integrator at the drift equilibrium: d(beta_dot)/d(beta) = {growth:+.2f} /s; "
          f"a 0.5 deg error becomes {grown:.2f} deg after 1 s with perfect inputs")
    assert growth > 0.5 and grown > 1.0


def test_integrator_low_speed_nan_and_wrap():
    integ = BetaIntegrator(beta0=0.1)
    assert integ.step(1.0, 1.0, 0.5, 0.1, DT) == 0.1 and integ.held      # below u_min: hold
    assert integ.step(math.nan, 1.0, 0.5, 2.0, DT) == 0.1 and integ.held  # NaN: hold
    b = integ.step(0.0, 0.0, 1.0, 2.0, 0.1)                               # beta_dot = -r
    assert not integ.held and b == pytest.approx(0.1 - 0.1, abs=1e-3)
    integ.reset(math.pi - 0.01)
    b = integ.step(0.0, 0.0, -1.0, 2.0, 0.1)                              # crosses +pi
    assert -math.pi < b < -math.pi + 0.2
    with pytest.raises(ValueError):
        integ.step(0.0, 0.0, 0.0, 2.0, 0.0)


# ---------------------------------------------------------------- UKF behaviour
def test_straight_line_converges_to_zero_beta(tuning):
    X = simulate(SIM, 4.0, straight_controller)
    S = sensors(SIM, X, Noise(), np.random.default_rng(1))
    run = run_filter(X, S, SideslipUKF(SIM, tuning, DT))
    late = run.t >= 2.0
    worst = float(np.max(np.abs(np.degrees(run.beta_ukf[late]))))
    print(f"straight line: max |beta| after 2 s = {worst:.3f} deg")
    assert worst < 0.5
    assert all("low_speed" not in e.flags for e, ok in zip(run.est, late) if ok)


def test_parked_car_estimates_imu_biases(tuning):
    noise = Noise(b_gyro=0.012, b_ax=0.2, b_ay=-0.15)
    X = simulate(SIM, 5.0, parked_controller)
    S = sensors(SIM, X, noise, np.random.default_rng(2))
    run = run_filter(X, S, SideslipUKF(SIM, tuning, DT))
    e = run.est[-1]
    print(f"parked 5 s: b_gyro {e.b_gyro:.5f} (true {noise.b_gyro}), b_ax {e.b_ax:.4f} ({noise.b_ax}), "
          f"b_ay {e.b_ay:.4f} ({noise.b_ay})")
    assert abs(e.b_gyro - noise.b_gyro) < 1e-3      # 0.06 deg/s
    assert abs(e.b_ax - noise.b_ax) < 0.02          # 2 mg
    assert abs(e.b_ay - noise.b_ay) < 0.02
    assert "low_speed" in e.flags                   # beta is not meaningful here
    # and the reported uncertainty agrees with the error (within 3 sigma)
    P = run.P[-1]
    assert abs(e.b_gyro - noise.b_gyro) < 3 * math.sqrt(P[3, 3])


def _drift_run(tuning, p_true=SIM, seed=3, T=8.0, drop=None, noise=None, p_filter=SIM):
    X = simulate(p_true, T, drift_controller)
    S = sensors(p_true, X, noise or Noise(), np.random.default_rng(seed))
    return run_filter(X, S, SideslipUKF(p_filter, tuning, DT), drop=drop, p_int=p_true)


def test_matched_model_drift_beta_rmse(tuning):
    run = _drift_run(tuning)
    moving = run.truth[:, 3] > 0.3
    e = run.beta_err_deg()[moving]
    print(f"matched drift: beta RMSE {rms(e):.3f} deg, max {np.max(np.abs(e)):.2f} deg, "
          f"final beta {math.degrees(run.beta_true[-1]):.1f} deg")
    assert math.degrees(run.beta_true[-1]) == pytest.approx(-20.0, abs=1.0)   # the drift really happened
    assert rms(e) < 1.0


def test_mismatched_plant_drift_beta_rmse(tuning):
    run = _drift_run(tuning, p_true=MISMATCH)
    moving = run.truth[:, 3] > 0.3
    e = run.beta_err_deg()[moving]
    k = run.est[-1].grip
    print(f"mismatch (mu 0.72, C 37) drift: beta RMSE {rms(e):.3f} deg, max {np.max(np.abs(e)):.2f} deg, "
          f"final beta {math.degrees(run.beta_true[-1]):.1f} deg, grip scale {k:.3f}")
    assert abs(math.degrees(run.beta_true[-1])) > 15.0
    assert rms(e) < 2.5
    assert 0.75 < k < 0.95                # learned the lower grip (0.72/0.85 = 0.85, 37/46 = 0.80)


def test_grip_state_is_what_absorbs_the_mismatch(tuning):
    """The 6-state filter (no grip scale) on the same mismatch.

    Without k the filter bends v until its tyre model reproduces the measured
    a_y; process noise cannot help because the error sits in the measurement
    function (a_y = sum Fy(v) / m), not in the dynamics.
    """
    run6 = _drift_run(tuning.with_(grip_enabled=False), p_true=MISMATCH)
    run7 = _drift_run(tuning, p_true=MISMATCH)
    moving = run6.truth[:, 3] > 0.3
    e6 = rms(run6.beta_err_deg()[moving])
    e7 = rms(run7.beta_err_deg()[moving])
    print(f"mismatch: beta RMSE without grip state {e6:.3f} deg, with {e7:.3f} deg")
    assert e6 > 2.5 > e7
    assert math.isnan(run6.est[-1].grip)


@pytest.mark.parametrize("plant", [dict(mu=1.0, C_alpha=37.0), dict(m=6.3)], ids=["stiffness-vs-friction", "mass"])
def test_disturbance_states_absorb_what_one_grip_scale_cannot(tuning, plant):
    """Cars whose error is not a common tyre-force scale: cornering stiffness off against the friction
    (front axle linear, rear saturated: wrong by different factors) and a 10 % lighter car (sum Fx / m
    wrong). The 7-state filter (grip only) holds beta off in the steady drift; d_r and d_u take it up."""
    p_true = SIM.with_(**plant)
    run7 = _drift_run(tuning.with_(dist_enabled=False), p_true=p_true)
    run9 = _drift_run(tuning, p_true=p_true)
    steady = run9.t > run9.t[-1] - 3.0  # the last 3 s: the drift has settled
    assert abs(math.degrees(run9.beta_true[-1])) > 10.0    # it really drifts
    e7 = rms(run7.beta_err_deg()[steady])
    e9 = rms(run9.beta_err_deg()[steady])
    print(f"{plant}: steady beta RMSE grip only {e7:.3f} deg, with the disturbances {e9:.3f} deg")
    # measured: stiffness 0.56 -> 0.32 deg, mass 1.07 -> 0.64 deg (in closed loop, BENCHMARKS.md 10: the
    # three stiffness and three mass cells the 7-state filter missed are all met)
    assert e9 < 0.7 * e7
    assert e9 < 0.7


def test_dropped_imu_frames_do_not_diverge(tuning):
    rng = np.random.default_rng(4)
    lost = rng.random(1600) < 0.2                       # 20 % of IMU frames NaN ...
    gap = (np.arange(1600) >= 1000) & (np.arange(1600) < 1040)   # ... plus a 200 ms gap mid-drift

    def drop(k):
        return ("imu",) if (lost[k] or gap[k]) else ()

    run = _drift_run(tuning, drop=drop, T=8.0)
    moving = run.truth[:, 3] > 0.3
    e = run.beta_err_deg()[moving]
    print(f"IMU drops (20 % + 200 ms gap): beta RMSE {rms(e):.3f} deg, max {np.max(np.abs(e)):.2f} deg")
    assert rms(e) < 1.0 and np.max(np.abs(e)) < 3.0
    err = np.abs(run.uvr_err())
    assert np.max(err[moving], axis=0).tolist() < [0.2, 0.2, 0.5]
    assert "imu_missing" in run.est[1020].flags and "imu_missing" not in run.est[1045].flags
    assert run.est[1039].imu_age == pytest.approx(0.2, abs=1e-9)


def test_partial_measurements_gyro_only_and_wheels_only(tuning):
    """Wheels lost for 1 s mid-drift (gyro and accel still fused), then the IMU for 0.5 s."""
    def drop(k):
        if 1000 <= k < 1200:
            return ("wheels",)
        if 1300 <= k < 1400:
            return ("imu",)
        return ()

    run = _drift_run(tuning, drop=drop)
    assert "wheels_missing" in run.est[1100].flags and "imu_missing" not in run.est[1100].flags
    assert "imu_missing" in run.est[1350].flags and "wheels_missing" not in run.est[1350].flags
    assert run.est[1199].wheel_age == pytest.approx(1.0, abs=1e-9)
    e = np.abs(run.beta_err_deg())
    print(f"wheels out 1 s: max beta err {e[1000:1200].max():.2f} deg; IMU out 0.5 s: {e[1300:1400].max():.2f} deg")
    assert e[1000:1200].max() < 3.0 and e[1300:1400].max() < 3.0
    assert rms(run.uvr_err()[1000:1200, 0]) < 0.2


def test_covariance_stays_symmetric_positive_definite(tuning):
    rng = np.random.default_rng(5)
    lost = rng.random(1600)

    def drop(k):
        return ("imu",) if lost[k] < 0.2 else (("wheels",) if lost[k] > 0.9 else ())

    run = _drift_run(tuning, drop=drop, p_true=MISMATCH)
    min_eig = min(float(np.linalg.eigvalsh(P).min()) for P in run.P)
    asym = max(float(np.max(np.abs(P - P.T))) for P in run.P)
    print(f"covariance over 1600 steps: min eigenvalue {min_eig:.3e}, max asymmetry {asym:.1e}")
    assert min_eig > 0.0 and asym == 0.0
    assert not any("cov_repaired" in e.flags or "reset" in e.flags for e in run.est)


def test_nees_of_uvr_is_in_its_chi_square_band(tuning):
    """Consistency on a truth drawn from the filter's own assumptions.

    The plant's grip (mu and C_alpha scaled together) follows the filter's
    Gauss-Markov prior, white accelerations with the densities of
    process_psd are injected into (u, v, r), and the sensor noise has the
    tuned R. Samples are taken every 0.25 s after the first second, so the
    errors are close to independent; the band is the two-sided 95 % interval
    of chi2(3 N) / N. (Over seeds 100..109 of this construction 9 of 10 land
    in the band; the outlier, a low-grip draw k0 = 0.80, reads 8.3.)
    """
    t = tuning
    ukf = SideslipUKF(SIM, t, DT)
    rng = np.random.default_rng(106)
    n = int(round(12.0 / DT))
    a = math.exp(-DT / t.grip_tau)
    grip = np.empty(n)
    grip[0] = 1.0 + t.p0_grip * rng.standard_normal()
    for k in range(1, n):
        grip[k] = 1.0 + (grip[k - 1] - 1.0) * a + t.grip_std * math.sqrt(1 - a * a) * rng.standard_normal()

    plants = [SIM.with_(mu=SIM.mu * g, C_alpha=SIM.C_alpha * g) for g in grip]

    def psd(x, tau, k):
        return ukf.process_psd([x[3], x[4], x[5], 0.0, 0.0, 0.0, grip[k]], tau)

    X = simulate(SIM, 12.0, drift_controller, psd=psd, rng=rng, plants=plants)
    noise = Noise(gyro=t.r_gyro, accel=t.r_accel_x, wheel=t.r_wheel, tau=0.0)
    S = sensors(SIM, X, noise, rng, plants=plants)
    run = run_filter(X, S, ukf)
    idx = np.arange(200, len(X), 50)
    err = run.uvr_err()
    nees = np.array([err[k] @ np.linalg.solve(run.P[k][:3, :3], err[k]) for k in idx])
    N = len(idx)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * N) / N
    print(f"NEES(u,v,r): mean {nees.mean():.3f} over {N} samples, 95 % band [{lo:.3f}, {hi:.3f}] "
          f"(truth grip {grip[0]:.3f}, estimated {run.est[-1].grip:.3f})")
    assert lo < nees.mean() < hi
    assert abs(run.est[-1].grip - grip[-1]) < 3 * math.sqrt(run.P[-1][6, 6])


def test_accel_bias_integrator_drifts_ukf_does_not(tuning):
    noise = Noise(b_gyro=0.0, b_ax=0.0, b_ay=0.2)
    X = simulate(SIM, 6.0, straight_controller)
    S = sensors(SIM, X, noise, np.random.default_rng(7))
    run = run_filter(X, S, SideslipUKF(SIM, tuning, DT))
    late = run.t >= 1.0
    b_int = math.degrees(abs(run.integ[-1]))
    b_ukf = float(np.max(np.abs(run.beta_err_deg()[late])))
    print(f"a_y bias 0.2 m/s^2, straight 6 s at 2 m/s: integrator |beta| {b_int:.1f} deg, "
          f"UKF max |beta err| after 1 s {b_ukf:.2f} deg, b_ay est {run.est[-1].b_ay:.3f}")
    assert b_int > 20.0           # ~ 0.2 / 2 rad/s over ~5.5 s of motion = 31 deg
    assert b_ukf < 0.5


def test_filter_started_mid_drift_converges(tuning):
    """Start at the -20 deg equilibrium with the solver's torques; the filter starts knowing nothing."""
    beta = math.radians(-20)
    x0 = [0, 0, 0, 2.0, 2.0 * math.tan(beta), 2.8, *EQ.tau]

    def hold(t, x):
        return np.clip(np.asarray(EQ.tau) + 0.3 * (2.0 - x[3]) + 0.15 * (2.8 - x[5]) * DIFF, -0.8, 0.8)

    X = simulate(SIM, 3.0, hold, x0=x0)
    S = sensors(SIM, X, Noise(), np.random.default_rng(8))
    run = run_filter(X, S, SideslipUKF(SIM, tuning, DT))
    e = np.abs(run.beta_err_deg())
    t_conv = run.t[np.argmax(np.convolve(e < 1.0, np.ones(40), "valid") == 40)]
    print(f"cold start mid-drift: |beta err| < 1 deg from t = {t_conv:.2f} s, RMSE after 1 s {rms(e[run.t > 1]):.3f}")
    assert rms(e[run.t > 1.0]) < 1.0


# ---------------------------------------------------------------- numerics and API
def _with_gaps(S):
    """(k, row, UkfMeasurement) per sensor row, some with a missing ax or two missing wheels.

    Partial sets must go through two filter implementations the same way.
    """
    for k, s in enumerate(S):
        s = s.copy()
        if k % 7 == 3:
            s[1] = np.nan
        if k % 11 == 5:
            s[3:5] = np.nan
        yield k, s, UkfMeasurement(s[0], s[1], s[2], s[3:7], tau=s[7:11])


def test_batched_matches_filterpy_per_point(tuning):
    X = simulate(SIM, 2.6, drift_controller)[-120:]
    S = sensors(SIM, X, Noise(), np.random.default_rng(9))
    a = SideslipUKF(SIM, tuning, DT, batched=True, backend="filterpy")
    b = SideslipUKF(SIM, tuning, DT, batched=False, backend="filterpy")
    for f in (a, b):
        f.reset(2.0, 0.0, 0.0)
    for k, s, m in _with_gaps(S):
        for f in (a, b):
            f.update(m)
            f.predict(s[7:11], dt=DT * (1 + (k % 3)))
        # identical up to round-off (math.atan2 vs np.arctan2 through a gain
        # computed from the 9 m^2/s^2 prior of u): ~4e-9 at worst, not growing
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-7)
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-8)
    # relative to the state's size: d_r is ~1.7 rad/s^2 here and carries the same relative round-off
    assert np.max(np.abs(a.x - b.x) / np.maximum(1.0, np.abs(a.x))) < 1e-9


@pytest.mark.parametrize("scheme,grip", [("euler", True), ("rk4", True), ("rk2", False)])
def test_compiled_kernel_matches_filterpy_backend(tuning, scheme, grip):
    """The shipped backend (ukf_kernel, compiled) is filterpy's UKF up to summation order, over a whole drift."""
    tun = tuning.with_(scheme=scheme, grip_enabled=grip)
    X = simulate(SIM, 3.0, drift_controller)
    S = sensors(SIM, X, Noise(), np.random.default_rng(11))
    a = SideslipUKF(SIM, tun, DT, backend="kernel")
    b = SideslipUKF(SIM, tun, DT, backend="filterpy")
    worst_x = worst_nis = 0.0
    for k, s, m in _with_gaps(S):
        for f in (a, b):
            f.update(m)
            f.predict(s[7:11], dt=DT * (1 + (k % 3)))
        worst_x = max(worst_x, float(np.max(np.abs(a.x - b.x))))
        ea, eb = a.estimate(), b.estimate()
        assert ea.flags == eb.flags
        worst_nis = max(worst_nis, abs(ea.nis - eb.nis) / max(1.0, abs(eb.nis)))
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-9)
    print(f"kernel vs filterpy ({scheme}, grip {grip}): max |dx| {worst_x:.2e}, max rel dNIS {worst_nis:.2e}")
    assert worst_x < 1e-8 and worst_nis < 1e-8
    assert a.n == (9 if grip else 6)  # grip scale and the two disturbances, or none


def test_vector_sigma_points_equal_filterpys():
    rng = np.random.default_rng(10)
    A = rng.normal(size=(7, 7))
    P = A @ A.T + 7 * np.eye(7)
    x = rng.normal(size=7)
    ref = MerweScaledSigmaPoints(7, 1.0, 2.0, 0.0).sigma_points(x, P)
    ours = _VectorMerwePoints(7, 1.0, 2.0, 0.0).sigma_points(x, P)
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_non_pd_covariance_is_repaired_and_nan_state_reset(tuning):
    f = SideslipUKF(SIM, tuning, DT)
    f.reset(2.0)
    P = f.P
    P[1, 2] = P[2, 1] = 10.0                      # not positive definite any more
    f.kf.P = P
    f.predict([0.1] * 4)
    e = f.estimate()
    assert "cov_repaired" in e.flags
    assert np.linalg.eigvalsh(f.P).min() > 0
    f.update(UkfMeasurement(0.0, 0.0, 0.0, [41.7] * 4))
    f.predict([0.1] * 4)
    assert "cov_repaired" not in f.estimate().flags
    f.kf.x[1] = np.nan
    f.predict([0.1] * 4)
    e = f.estimate()
    assert "reset" in e.flags and math.isfinite(e.beta)
    assert e.u == pytest.approx(2.0, abs=0.1)     # re-seeded from the last wheel speeds


def test_flags_inputs_and_errors(tuning):
    f = SideslipUKF(SIM, tuning, DT)
    f.update(UkfMeasurement(gyro_r=0.0))
    e = f.estimate()
    assert {"accel_missing", "wheels_missing"} <= e.flags and "imu_missing" not in e.flags
    assert e.nis_dof == 1 and math.isfinite(e.nis)
    f.update(UkfMeasurement())
    assert "no_measurement" in f.estimate().flags
    f.predict([0.1, math.nan, 0.1, 0.1])
    assert "tau_missing" in f.estimate().flags
    f.update(UkfMeasurement(wheel_speed=[1.0, None, 1.0, float("inf")]))
    e = f.estimate()
    assert "wheels_partial" in e.flags and "imu_missing" in e.flags and e.nis_dof == 2
    with pytest.raises(ValueError):
        f.predict([0.1, 0.1, 0.1])
    with pytest.raises(ValueError):
        f.predict([0.1] * 4, dt=-1.0)
    with pytest.raises(ValueError):
        f.update(UkfMeasurement(wheel_speed=[1.0, 2.0]))
    assert isinstance(e, UkfEstimate)


def test_beta_reporting_wraps_and_std_is_linearised(tuning):
    f = SideslipUKF(SIM, tuning, DT)
    f.reset(-2.0, -0.1, 0.0)                      # reversing: beta near -pi, not a jump through 0
    e = f.estimate()
    assert e.beta == pytest.approx(math.atan2(-0.1, -2.0))
    P = f.P[:2, :2]
    J = np.array([0.1, -2.0]) / (4.0 + 0.01)
    assert e.beta_std == pytest.approx(math.sqrt(J @ P @ J))


def test_tuning_file_errors(tmp_path, tuning):
    assert tuning.scheme == "euler" and tuning.grip_enabled
    bad = tmp_path / "t.toml"
    bad.write_text("[sigma_points]\nalpha = 1.0\n")
    with pytest.raises(TuningError, match="missing"):
        UkfTuning.from_toml(bad)
    with pytest.raises(TuningError, match="cannot read"):
        UkfTuning.from_toml(tmp_path / "nope.toml")
    with pytest.raises(TuningError):
        tuning.with_(r_gyro=-1.0)
    with pytest.raises(TuningError):
        tuning.with_(scheme="rk3")


def test_update_vector_is_update_without_the_measurement_object(tuning):
    """The agent's path (update_vector) fuses exactly what update(UkfMeasurement) fuses, gaps and infs included."""
    X = simulate(SIM, 2.6, drift_controller)[-80:]
    S = sensors(SIM, X, Noise(), np.random.default_rng(12))
    a, b = SideslipUKF(SIM, tuning, DT), SideslipUKF(SIM, tuning, DT)
    for k, s in enumerate(S):
        z = s[:7].copy()
        if k % 5 == 1:
            z[1] = np.nan
        if k % 9 == 2:
            z[4] = np.inf
        for f in (a, b):
            f.predict(s[7:11])
        a.update(UkfMeasurement(z[0], z[1], z[2], z[3:7]))
        b.update_vector(z.tolist())
        assert a.x.tolist() == b.x.tolist() and a.P.tolist() == b.P.tolist()
        assert a.estimate() == b.estimate()
    with pytest.raises(ValueError, match="7 entries"):
        b.update_vector([0.0] * 6)
