"""Sideslip UKF: the paper's double-track model driven by the measured wheel torques.

State (n = 7, or 6 with the grip state off):

    x = [u, v, r, b_gyro, b_ax, b_ay, k]

u, v, r are the body velocities of vehicle_agent.model; b_* are slowly
varying sensor biases (random walks); k is a grip scale on the filter's tyre
model (see ukf_tuning.toml). The process model integrates the model's
(du, dv, dr) with RK4, holding the torques reported on CAN over the step:
they are known inputs, not states, so the filter needs no motor model.

Measurements, any subset per update (NaN or None means absent):

    gyro_r = r + b_gyro                      (rad/s)
    ax     = sum Fx / m + b_ax               (specific force, m/s^2)
    ay     = sum Fy / m + b_ay
    w_i    = (u - r y_i) / Rw, i = FL..RR    (wheel angular speed, rad/s)

Why v is observable: the lateral tyre forces in a_y depend on v, and in a
drift du = sum Fx / m + v r ties v to the wheel-speed derivative, the
torques and a_x (a purely kinematic route that does not need the tyre
model). Why the biases are: wheel speeds fix u and, through the left/right
difference, r; the torques fix sum Fx.

The filter is filterpy's UnscentedKalmanFilter with MerweScaledSigmaPoints.
`_BatchedUKF` only changes *where* fx and hx are evaluated: on the whole
(2n+1, n) sigma matrix in one numpy call instead of once per point
(filterpy 2.0.0 calls fx and hx in a Python loop, one sigma point at a time).
`batched=False` keeps filterpy's stock per-point path for comparison.

Angles: no state is an angle, so no residual needs wrapping; beta =
atan2(v, u) is reported in (-pi, pi] (a reversing car reads near +-pi).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import unscented_transform
from numpy.linalg import LinAlgError
from scipy.linalg import eigh

from .. import model
from ..params import SIM, VehicleParams

IU, IV, IR, IBG, IBX, IBY, IK = range(7)
STATE_NAMES = ("u", "v", "r", "b_gyro", "b_ax", "b_ay", "grip")
MEAS_NAMES = ("gyro_r", "ax", "ay", "w_fl", "w_fr", "w_rl", "w_rr")
DIM_Z = 7

FLAGS = (
    "gyro_missing", "accel_missing", "imu_missing", "wheels_partial", "wheels_missing",
    "no_measurement", "tau_missing", "cov_repaired", "reset", "low_speed",
)
"""Every flag UkfEstimate.flags can carry (see SideslipUKF.estimate)."""


class TuningError(ValueError):
    """The tuning file is missing a key or has a value out of range."""


# ---------------------------------------------------------------- tuning
@dataclass(frozen=True)
class UkfTuning:
    """Q, R, priors and numerics; see ukf_tuning.toml for the reasoning behind each number."""

    alpha: float
    beta: float
    kappa: float
    q_u: float
    q_v: float
    q_r: float
    force_error: float
    torque_error: float
    force_error_time: float
    q_gyro_bias: float
    q_accel_bias: float
    grip_enabled: bool
    grip_tau: float
    grip_std: float
    grip_min: float
    grip_max: float
    r_gyro: float
    r_accel_x: float
    r_accel_y: float
    r_wheel: float
    p0_u: float
    p0_v: float
    p0_r: float
    p0_gyro_bias: float
    p0_accel_bias: float
    p0_grip: float
    scheme: str
    max_substep: float
    max_substeps: int
    stiff_z: float
    model_v_eps: float
    min_speed_beta: float
    eig_floor: float
    max_abs_speed: float
    max_abs_yaw: float

    _TOML_MAP = {
        "sigma_points": {"alpha": "alpha", "beta": "beta", "kappa": "kappa"},
        "process": {"u": "q_u", "v": "q_v", "r": "q_r", "force_error": "force_error",
                    "torque_error": "torque_error",
                    "force_error_time": "force_error_time", "gyro_bias": "q_gyro_bias",
                    "accel_bias": "q_accel_bias"},
        "grip": {"enabled": "grip_enabled", "tau": "grip_tau", "std": "grip_std",
                 "min": "grip_min", "max": "grip_max"},
        "measurement": {"gyro": "r_gyro", "accel_x": "r_accel_x", "accel_y": "r_accel_y",
                        "wheel": "r_wheel"},
        "initial": {"u": "p0_u", "v": "p0_v", "r": "p0_r", "gyro_bias": "p0_gyro_bias",
                    "accel_bias": "p0_accel_bias", "grip": "p0_grip"},
        "numerics": {"scheme": "scheme", "max_substeps": "max_substeps", "stiff_z": "stiff_z",
                     "model_v_eps": "model_v_eps", "max_substep": "max_substep", "min_speed_beta": "min_speed_beta",
                     "eig_floor": "eig_floor", "max_abs_speed": "max_abs_speed",
                     "max_abs_yaw": "max_abs_yaw"},
    }

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name.startswith("_"):
                continue
            val = getattr(self, name)
            if name == "grip_enabled":
                if not isinstance(val, bool):
                    raise TuningError("grip.enabled must be true or false")
                continue
            if name == "scheme":
                if val not in ("euler", "rk2", "rk4"):
                    raise TuningError(f"numerics.scheme must be euler, rk2 or rk4, got {val!r}")
                continue
            if not isinstance(val, (int, float)) or not math.isfinite(val):
                raise TuningError(f"tuning value {name} must be a finite number, got {val!r}")
            if name not in ("beta", "kappa") and val < 0:
                raise TuningError(f"tuning value {name} must be >= 0, got {val!r}")
        for name in ("alpha", "force_error_time", "grip_tau", "grip_std", "r_gyro", "r_accel_x", "r_accel_y", "r_wheel",
                     "p0_u", "p0_v", "p0_r", "p0_gyro_bias", "p0_accel_bias", "p0_grip", "max_substep", "stiff_z", "max_substeps"):
            if getattr(self, name) <= 0:
                raise TuningError(f"tuning value {name} must be > 0")
        if not self.grip_min < 1.0 < self.grip_max:
            raise TuningError("grip.min < 1 < grip.max is required")

    @classmethod
    def from_dict(cls, d: dict) -> "UkfTuning":
        kw = {}
        unknown = set(d) - set(cls._TOML_MAP)
        if unknown:
            raise TuningError(f"tuning: unknown section(s) {', '.join(sorted(unknown))}")
        for section, keys in cls._TOML_MAP.items():
            sec = d.get(section)
            if not isinstance(sec, dict):
                raise TuningError(f"tuning: missing section [{section}]")
            unknown = set(sec) - set(keys)
            if unknown:
                raise TuningError(f"tuning: unknown key(s) in [{section}]: {', '.join(sorted(unknown))}")
            for key, attr in keys.items():
                if key not in sec:
                    raise TuningError(f"tuning: missing key {section}.{key}")
                kw[attr] = sec[key]
        return cls(**kw)

    @classmethod
    def from_toml(cls, path: str | Path) -> "UkfTuning":
        try:
            with open(path, "rb") as fh:
                return cls.from_dict(tomllib.load(fh))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise TuningError(f"cannot read tuning file {path}: {exc}") from exc

    @classmethod
    def default(cls) -> "UkfTuning":
        """The tuning shipped in vehicle_agent/estimation/ukf_tuning.toml."""
        try:
            text = resources.files(__package__).joinpath("ukf_tuning.toml").read_text()
        except OSError as exc:
            raise TuningError(
                f"the packaged ukf_tuning.toml is missing ({exc}); is 'estimation/*.toml' in the "
                "vehicle_agent package-data?") from exc
        return cls.from_dict(tomllib.loads(text))

    def with_(self, **kw) -> "UkfTuning":
        from dataclasses import replace
        return replace(self, **kw)


# ---------------------------------------------------------------- I/O types
@dataclass(frozen=True)
class UkfMeasurement:
    """One sensor frame; None or NaN marks a missing channel.

    `tau` (wheel torques from CAN feedback, N m) is what the predicted a_x,
    a_y are computed with; if None, the torques of the last predict() are used.
    """

    gyro_r: Optional[float] = None
    ax: Optional[float] = None
    ay: Optional[float] = None
    wheel_speed: Optional[Sequence[Optional[float]]] = None
    tau: Optional[Sequence[float]] = None

    def vector(self) -> np.ndarray:
        """[gyro_r, ax, ay, w_FL, w_FR, w_RL, w_RR] with NaN for missing channels."""
        def f(x):
            return math.nan if x is None else float(x)
        w = self.wheel_speed
        if w is None:
            ws = [math.nan] * 4
        else:
            if len(w) != 4:
                raise ValueError(f"wheel_speed needs 4 entries (FL, FR, RL, RR), got {len(w)}")
            ws = [f(x) for x in w]
        z = np.array([f(self.gyro_r), f(self.ax), f(self.ay), *ws])
        z[~np.isfinite(z)] = math.nan
        return z


@dataclass(frozen=True)
class UkfEstimate:
    u: float
    v: float
    r: float
    beta: float
    beta_std: float
    b_gyro: float
    b_ax: float
    b_ay: float
    grip: float
    """Grip scale k (NaN when the grip state is disabled)."""
    flags: frozenset = field(default_factory=frozenset)
    nis: float = math.nan
    """Normalised innovation squared of the last update (chi-square with nis_dof dof if consistent)."""
    nis_dof: int = 0
    imu_age: float = math.inf
    """Seconds of prediction since the last gyro or accelerometer sample was fused."""
    wheel_age: float = math.inf


# ---------------------------------------------------------------- filterpy subclasses
class _VectorMerwePoints(MerweScaledSigmaPoints):
    """filterpy's Merwe points with the per-row Python loop replaced by one vstack.

    Same points in the same order (X_0 = x, X_k = x + U_k, X_n+k = x - U_k).
    """

    def sigma_points(self, x, P):
        n = self.n
        x = np.asarray(x, dtype=float).reshape(n)
        lambda_ = self.alpha ** 2 * (n + self.kappa) - n
        U = self.sqrt((lambda_ + n) * np.atleast_2d(P))
        return np.vstack((x, x + U, x - U))


class _BatchedUKF(UnscentedKalmanFilter):
    """filterpy's UKF with fx(sigmas, dt) and hx(sigmas) taking the whole (2n+1, n) sigma matrix.

    Only the two Python loops over sigma points (compute_process_sigmas and
    the hx loop in update) and the cross-variance loop are replaced; the
    sigma points, weights, unscented transform and gain are filterpy's.
    """

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        if fx is None:
            fx = self.fx
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = fx(sigmas, dt, **fx_args)

    def cross_variance(self, x, z, sigmas_f, sigmas_h):
        return ((sigmas_f - x) * self.Wc[:, None]).T @ (sigmas_h - z)

    def update(self, z, R=None, UT=None, hx=None, **hx_args):
        # filterpy 2.0.0's update, with hx applied to all sigma points at once.
        if z is None:
            self.z = np.array([[None] * self._dim_z]).T
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return
        if hx is None:
            hx = self.hx
        if UT is None:
            UT = unscented_transform
        if R is None:
            R = self.R
        elif np.isscalar(R):
            R = np.eye(self._dim_z) * R
        self.sigmas_h = np.atleast_2d(hx(self.sigmas_f, **hx_args))
        zp, self.S = UT(self.sigmas_h, self.Wm, self.Wc, R, self.z_mean, self.residual_z)
        self.SI = self.inv(self.S)
        Pxz = self.cross_variance(self.x, zp, self.sigmas_f, self.sigmas_h)
        self.K = Pxz @ self.SI
        self.y = self.residual_z(z, zp)
        self.x = self.state_add(self.x, self.K @ self.y)
        self.P = self.P - self.K @ self.S @ self.K.T
        self.z = np.array(z, copy=True)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None


# ---------------------------------------------------------------- the estimator
class SideslipUKF:
    """UKF sideslip estimator; see the module docstring for the model.

    Call order per control period on the car: update(meas) with the newest
    sensor frame, estimate(), then predict(tau_meas) to the next period.
    """

    def __init__(self, params: VehicleParams = SIM, tuning: UkfTuning | None = None,
                 dt: float = 0.005, batched: bool = True):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        self.p = params
        self.t = tuning if tuning is not None else UkfTuning.default()
        # The filter's copy of the model: the paper's, with the slip-angle
        # regularisation v_eps raised to model_v_eps (see ukf_tuning.toml).
        self.pm = params.with_(v_eps=max(params.v_eps, self.t.model_v_eps))
        self.dt = float(dt)
        self.batched = batched
        self.grip = self.t.grip_enabled
        self.n = 7 if self.grip else 6
        t = self.t
        self._xi = np.array([xy[0] for xy in params.wheel_xy])
        self._yi = np.array([xy[1] for xy in params.wheel_xy])
        self._Rdiag = np.array([t.r_gyro, t.r_accel_x, t.r_accel_y] + [t.r_wheel] * 4) ** 2
        qc = [t.q_u, t.q_v, t.q_r, t.q_gyro_bias, t.q_accel_bias, t.q_accel_bias]
        self._qc = np.array(qc)
        p0 = [t.p0_u, t.p0_v, t.p0_r, t.p0_gyro_bias, t.p0_accel_bias, t.p0_accel_bias]
        if self.grip:
            p0.append(t.p0_grip)
        self._P0 = np.diag(np.array(p0) ** 2)
        self._sqrt_repaired = False
        points = (_VectorMerwePoints if batched else MerweScaledSigmaPoints)(
            self.n, alpha=t.alpha, beta=t.beta, kappa=t.kappa, sqrt_method=self._sqrt)
        if batched:
            self.kf = _BatchedUKF(dim_x=self.n, dim_z=DIM_Z, dt=dt, hx=self._hx_batch,
                                  fx=self._fx_batch, points=points)
        else:
            self.kf = UnscentedKalmanFilter(dim_x=self.n, dim_z=DIM_Z, dt=dt, hx=self._hx_point,
                                            fx=self._fx_point, points=points)
        self._spread = math.sqrt(self.n + t.alpha ** 2 * (self.n + t.kappa) - self.n)
        self._nsub = 1
        self.reset()

    # ------------------------------------------------------------ state handling
    def reset(self, u0: float = 0.0, v0: float = 0.0, r0: float = 0.0) -> None:
        """Back to the prior (biases 0, grip 1) around the given body velocities."""
        x = np.zeros(self.n)
        x[IU], x[IV], x[IR] = u0, v0, r0
        if self.grip:
            x[IK] = 1.0
        self.kf.x = x
        self.kf.P = self._P0.copy()
        self._tau = np.zeros(4)
        self._fresh_sigmas = False
        self._pred_flags: set[str] = set()
        self._upd_flags: set[str] = set()
        self._nis = math.nan
        self._nis_dof = 0
        self._imu_age = math.inf
        self._wheel_age = math.inf

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    def _sqrt(self, M: np.ndarray) -> np.ndarray:
        """Upper square root U (U.T @ U = M) for the sigma points, never raising.

        Cholesky when M is positive definite (the normal case: P is conditioned
        after every predict and update); otherwise the symmetric eigen root with
        eigenvalues clipped at eig_floor, and cov_repaired is flagged.
        """
        try:
            return np.linalg.cholesky(M).T
        except LinAlgError:
            self._sqrt_repaired = True
            w, V = eigh(0.5 * (M + M.T), check_finite=False)
            return np.sqrt(np.maximum(w, self.t.eig_floor))[:, None] * V.T

    def process_psd(self, x: Sequence[float], tau: Sequence[float]) -> np.ndarray:
        """Continuous-time process-noise densities of (u, v, r) at state x under torques tau.

        Model mismatch is a relative error on the forces, so its size scales
        with the forces themselves: a coloured error of std e |F| and
        correlation time T_c is a white density of 2 (e |F|)^2 T_c. Lateral
        forces come from the tyre model (mu, C_alpha uncertain: e =
        force_error); longitudinal ones are the measured torques over Rw (e =
        torque_error, the controllers' torque-estimate error), so they are
        trusted far more, which keeps the kinematic route to v
        (du = sum Fx / m + v r with u from the wheels) sharp. Summing |F_i|
        over the wheels (not F_i) treats each tyre's error as independent.
        The floors (process.u, .v, .r) are the unmodelled disturbances left at
        a standstill; keeping the noise small when the forces are small is what
        makes the biases observable in straight running and at rest, where
        the model is exact.
        """
        t, p = self.t, self.pm
        k = min(max(float(x[IK]), t.grip_min), t.grip_max) if self.grip else 1.0
        fx, fy = model.tire_forces(p, float(x[IU]), float(x[IV]), float(x[IR]), [ti / k for ti in tau])
        sfx = sfy = mzx = mzy = 0.0
        for i, (xi, yi) in enumerate(p.wheel_xy):
            sfx += abs(fx[i])
            sfy += abs(fy[i])
            mzx += abs(yi * fx[i])
            mzy += abs(xi * fy[i])
        c = 2.0 * t.force_error_time * k * k
        ey, ex = t.force_error, t.torque_error
        return np.array([
            t.q_u + c * (ex * sfx / p.m) ** 2,
            t.q_v + c * (ey * sfy / p.m) ** 2,
            t.q_r + c * ((ey * mzy) ** 2 + (ex * mzx) ** 2) / p.Iz ** 2,
        ])

    def _Q(self, dt: float, tau: np.ndarray) -> np.ndarray:
        q = np.empty(self.n)
        q[:3] = self.process_psd(self.kf.x, tau) * dt
        q[3:6] = self._qc[3:6] * dt
        if self.grip:
            q[IK] = self.t.grip_std ** 2 * (1.0 - math.exp(-2.0 * dt / self.t.grip_tau))
        return np.diag(q)

    def _condition(self, flags: set[str], check_pd: bool = True) -> None:
        """Keep P symmetric positive definite and the state sane.

        Fallback chain: symmetrise; if Cholesky fails, clip the eigenvalues to
        eig_floor and rebuild (flag cov_repaired); if the state or covariance is
        non-finite or the state is physically absurd, reset to the prior around
        the last wheel-speed u (flag reset).
        """
        kf = self.kf
        P = 0.5 * (kf.P + kf.P.T)
        x = kf.x
        t = self.t
        if (not np.all(np.isfinite(x)) or not np.all(np.isfinite(P))
                or abs(x[IU]) > t.max_abs_speed or abs(x[IV]) > t.max_abs_speed
                or abs(x[IR]) > t.max_abs_yaw):
            self._reset_keep_io(flags)
            return
        try:
            if check_pd:
                np.linalg.cholesky(P)
        except LinAlgError:
            w, V = eigh(P, check_finite=False)
            P = (V * np.maximum(w, t.eig_floor)) @ V.T
            P = 0.5 * (P + P.T)
            flags.add("cov_repaired")
            try:
                np.linalg.cholesky(P)
            except LinAlgError:
                P = self._P0.copy()
                flags.add("reset")
        kf.P = P

    def _reset_keep_io(self, flags: set[str]) -> None:
        tau = self._tau
        u0 = getattr(self, "_last_wheel_u", 0.0)
        ages = (self._imu_age, self._wheel_age)
        self.reset(u0=u0)
        self._tau = tau
        self._imu_age, self._wheel_age = ages
        flags.add("reset")

    # ------------------------------------------------------------ model (batched)
    def _uvr_dot_batch(self, u, v, r, k, tau):
        """(du, dv, dr, ax, ay) for N states; k is the grip scale (array) or None."""
        N = u.shape[0]
        if k is None:
            return model.body_accel_batch(self.pm, u, v, r, np.broadcast_to(tau, (N, 4)))
        du, dv, dr, ax, ay = model.body_accel_batch(self.pm, u, v, r, tau[None, :] / k[:, None])
        ax = k * ax
        ay = k * ay
        return ax + v * r, ay - u * r, k * dr, ax, ay

    def _integrate(self, f, u, v, r, k, tau, dt: float, nsub: int):
        """Integrate (u, v, r) over dt in nsub equal steps of the tuned scheme.

        Works on floats and on arrays alike (only +, * on the stage values).
        """
        h = dt / nsub
        scheme = self.t.scheme
        for _ in range(nsub):
            a1 = f(u, v, r, k, tau)
            if scheme == "euler":
                u, v, r = u + h * a1[0], v + h * a1[1], r + h * a1[2]
            elif scheme == "rk2":   # Heun
                a2 = f(u + h * a1[0], v + h * a1[1], r + h * a1[2], k, tau)
                u = u + 0.5 * h * (a1[0] + a2[0])
                v = v + 0.5 * h * (a1[1] + a2[1])
                r = r + 0.5 * h * (a1[2] + a2[2])
            else:                   # rk4
                a2 = f(u + 0.5 * h * a1[0], v + 0.5 * h * a1[1], r + 0.5 * h * a1[2], k, tau)
                a3 = f(u + 0.5 * h * a2[0], v + 0.5 * h * a2[1], r + 0.5 * h * a2[2], k, tau)
                a4 = f(u + h * a3[0], v + h * a3[1], r + h * a3[2], k, tau)
                u = u + h / 6.0 * (a1[0] + 2 * a2[0] + 2 * a3[0] + a4[0])
                v = v + h / 6.0 * (a1[1] + 2 * a2[1] + 2 * a3[1] + a4[1])
                r = r + h / 6.0 * (a1[2] + 2 * a2[2] + 2 * a3[2] + a4[2])
        return u, v, r

    def _substeps(self, dt: float) -> int:
        """Number of integration steps over dt that keeps the scheme stable for every sigma point.

        The tyre model's slip-angle stiffness peaks at the slowest contact
        point: |d alpha / d v| <= 1 / max(|u - r y_i|, v_eps). A Gershgorin
        bound on the (v, r) Jacobian is then

            lambda <= 4 k C_alpha (1/m + l_max^2 / Iz) / s_min,

        with s_min and k taken at their extremes over the sigma points (a
        sigma point differs from the mean by at most sqrt(n + lambda) sigma in
        each coordinate). Steps are chosen so h * lambda <= stiff_z. At speed
        this is one step per 5 ms; at a standstill a few.
        """
        t, p, x, P = self.t, self.pm, self.kf.x, self.kf.P
        c = self._spread
        su = c * math.sqrt(max(P[IU, IU], 0.0))
        sr = c * math.sqrt(max(P[IR, IR], 0.0))
        s_min = min(abs(x[IU] - x[IR] * y) - su - sr * abs(y) for y in self._yi)
        if not math.isfinite(s_min):
            return t.max_substeps
        s_min = max(s_min, p.v_eps)
        k = 1.0
        if self.grip:
            k = min(x[IK] + c * math.sqrt(max(P[IK, IK], 0.0)), t.grip_max)
        lam = 4.0 * k * p.C_alpha * (1.0 / p.m + max(p.lf, p.lr) ** 2 / p.Iz) / s_min
        n = max(math.ceil(dt / t.max_substep - 1e-9), math.ceil(dt * lam / t.stiff_z - 1e-9), 1)
        return min(n, t.max_substeps)

    def _fx_batch(self, X: np.ndarray, dt: float, tau: np.ndarray, nsub: int) -> np.ndarray:
        X = np.array(X, dtype=float, copy=True)
        k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
        X[:, IU], X[:, IV], X[:, IR] = self._integrate(
            self._uvr_dot_batch, X[:, IU], X[:, IV], X[:, IR], k, tau, dt, nsub)
        if self.grip:
            X[:, IK] = 1.0 + (X[:, IK] - 1.0) * math.exp(-dt / self.t.grip_tau)
        return X

    def _hx_batch(self, X: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
        u, v, r = X[:, IU], X[:, IV], X[:, IR]
        Z = np.empty((X.shape[0], DIM_Z))
        Z[:, 0] = r + X[:, IBG]
        if mask[1] or mask[2]:
            k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
            _, _, _, ax, ay = self._uvr_dot_batch(u, v, r, k, tau)
            Z[:, 1] = ax + X[:, IBX]
            Z[:, 2] = ay + X[:, IBY]
        Z[:, 3:] = (u[:, None] - r[:, None] * self._yi[None, :]) / self.p.Rw
        return Z[:, mask]

    # ------------------------------------------------------------ model (per point, filterpy stock path)
    def _uvr_dot_point(self, u, v, r, k, tau):
        if k is None:
            return model.body_accel(self.pm, u, v, r, tau)
        du, dv, dr, ax, ay = model.body_accel(self.pm, u, v, r, [t / k for t in tau])
        ax *= k
        ay *= k
        return ax + v * r, ay - u * r, k * dr, ax, ay

    def _fx_point(self, x: np.ndarray, dt: float, tau: np.ndarray, nsub: int) -> np.ndarray:
        x = np.array(x, dtype=float, copy=True)
        k = min(max(float(x[IK]), self.t.grip_min), self.t.grip_max) if self.grip else None
        x[IU], x[IV], x[IR] = self._integrate(
            self._uvr_dot_point, float(x[IU]), float(x[IV]), float(x[IR]), k,
            [float(t) for t in tau], dt, nsub)
        if self.grip:
            x[IK] = 1.0 + (x[IK] - 1.0) * math.exp(-dt / self.t.grip_tau)
        return x

    def _hx_point(self, x: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
        u, v, r = float(x[IU]), float(x[IV]), float(x[IR])
        z = np.empty(DIM_Z)
        z[0] = r + x[IBG]
        if mask[1] or mask[2]:
            k = min(max(float(x[IK]), self.t.grip_min), self.t.grip_max) if self.grip else None
            _, _, _, ax, ay = self._uvr_dot_point(u, v, r, k, [float(t) for t in tau])
            z[1] = ax + x[IBX]
            z[2] = ay + x[IBY]
        z[3:] = (u - r * self._yi) / self.p.Rw
        return z[mask]

    # ------------------------------------------------------------ public API
    def predict(self, tau_meas: Sequence[float], dt: float | None = None) -> None:
        """Propagate by dt (default: the construction dt) with the measured wheel torques held.

        A non-finite torque is replaced by the previous one for that wheel
        (flag tau_missing); intervals longer than max_substep are sub-stepped.
        """
        dt = self.dt if dt is None else float(dt)
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        tau = np.asarray(tau_meas, dtype=float).reshape(-1)
        if tau.shape != (4,):
            raise ValueError(f"tau_meas needs 4 torques (FL, FR, RL, RR), got shape {tau.shape}")
        flags: set[str] = set()
        bad = ~np.isfinite(tau)
        if bad.any():
            tau = np.where(bad, self._tau, tau)
            flags.add("tau_missing")
        self._tau = tau
        if not (np.all(np.isfinite(self.kf.x)) and np.all(np.isfinite(self.kf.P))):
            self._condition(flags)          # someone left a NaN in the state: reset first
        self.kf.Q = self._Q(dt, tau)
        self._sqrt_repaired = False
        self._nsub = self._substeps(dt)
        self.kf.predict(dt=dt, tau=tau, nsub=self._nsub)
        # filterpy has just drawn sigma points from the prior, i.e. Cholesky-
        # factored it: P is positive definite unless _sqrt had to repair.
        self._condition(flags, check_pd=self._sqrt_repaired)
        if self._sqrt_repaired:
            flags.add("cov_repaired")
        if flags & {"cov_repaired", "reset"}:
            self.kf.sigmas_f = self.kf.points_fn.sigma_points(self.kf.x, self.kf.P)
        self._fresh_sigmas = True
        self._pred_flags = flags
        self._imu_age += dt
        self._wheel_age += dt

    def update(self, meas: UkfMeasurement) -> None:
        """Fuse whichever channels of `meas` are present; absent ones are skipped and flagged."""
        z = meas.vector()
        mask = np.isfinite(z)
        flags: set[str] = set()
        tau = self._tau
        if meas.tau is not None:
            tm = np.asarray(meas.tau, dtype=float).reshape(-1)
            if tm.shape != (4,):
                raise ValueError(f"meas.tau needs 4 torques, got shape {tm.shape}")
            tau = np.where(np.isfinite(tm), tm, self._tau)
            if not np.all(np.isfinite(tm)):
                flags.add("tau_missing")
        if not mask[0]:
            flags.add("gyro_missing")
        if not (mask[1] and mask[2]):
            flags.add("accel_missing")
        if not mask[:3].any():
            flags.add("imu_missing")
        nw = int(mask[3:].sum())
        if nw == 0:
            flags.add("wheels_missing")
        elif nw < 4:
            flags.add("wheels_partial")
        if not mask.any():
            flags.add("no_measurement")
            self._upd_flags = flags
            self._nis, self._nis_dof = math.nan, 0
            return
        self._sqrt_repaired = False
        if not self._fresh_sigmas:
            # a second update since the last predict: redraw sigma points from the posterior
            self.kf.sigmas_f = self.kf.points_fn.sigma_points(self.kf.x, self.kf.P)
            if self._sqrt_repaired:
                flags.add("cov_repaired")
        R = np.diag(self._Rdiag[mask])
        self.kf.update(z[mask], R=R, mask=mask, tau=tau)
        y = self.kf.y
        self._nis = float(y @ self.kf.SI @ y)
        self._nis_dof = int(mask.sum())
        self._fresh_sigmas = False
        self._condition(flags)
        if mask[:3].any():
            self._imu_age = 0.0
        if nw:
            self._wheel_age = 0.0
            w = z[3:][mask[3:]]
            yi = self._yi[mask[3:]]
            self._last_wheel_u = float(np.mean(w * self.p.Rw + float(self.kf.x[IR]) * yi))
        self._upd_flags = flags

    def estimate(self) -> UkfEstimate:
        """Current estimate; flags are those of the last predict() and the last update()."""
        x, P = self.kf.x, self.kf.P
        u, v = float(x[IU]), float(x[IV])
        flags = set(self._pred_flags) | set(self._upd_flags)
        s2 = u * u + v * v
        if math.sqrt(s2) < self.t.min_speed_beta:
            flags.add("low_speed")
        s2 = max(s2, self.t.min_speed_beta ** 2)
        J = np.array([-v / s2, u / s2])
        var = float(J @ P[:2, :2] @ J)
        return UkfEstimate(
            u=u, v=v, r=float(x[IR]), beta=math.atan2(v, u), beta_std=math.sqrt(max(var, 0.0)),
            b_gyro=float(x[IBG]), b_ax=float(x[IBX]), b_ay=float(x[IBY]),
            grip=float(x[IK]) if self.grip else math.nan,
            flags=frozenset(flags), nis=self._nis, nis_dof=self._nis_dof,
            imu_age=self._imu_age, wheel_age=self._wheel_age,
        )
