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

Speed without new numbers: the batched path evaluates the model and the
filter algebra with exactly the numpy operations of the straightforward
code (model.body_accel_batch, filterpy's predict/update/unscented
transform), only with fewer calls: the tyre forces of all wheels and sigma
points stacked into one array, the Euler step on the stacked (u, v, r)
rows, the posterior's Cholesky factor reused by the next predict, numpy's
LAPACK gufuncs called without np.linalg's wrappers. The results are
bit-for-bit those of the plain form (a lockstep log does not change by a
byte). Mind the memory order of the sigma matrices when touching this code:
it selects the BLAS kernel of the transform's dot products, and with it the
last bit of the result.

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
from . import ukf_kernel
from ..jit import HAVE_NUMBA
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
        nan = math.nan

        def f(x):
            if x is None:
                return nan
            x = float(x)
            return x if x - x == 0.0 else nan  # x - x is 0.0 exactly when x is finite
        w = self.wheel_speed
        if w is None:
            ws = [nan] * 4
        else:
            if len(w) != 4:
                raise ValueError(f"wheel_speed needs 4 entries (FL, FR, RL, RR), got {len(w)}")
            ws = [f(x) for x in w]
        return np.array([f(self.gyro_r), f(self.ax), f(self.ay), *ws])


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


# ---------------------------------------------------------------- numpy kernels without their wrappers
# np.linalg.cholesky / inv spend most of a 7x7 call in Python checks and
# wrapping around one LAPACK gufunc. These call the same gufunc (so the
# results are bit for bit the same); a failed call comes back NaN-filled and
# is redone through numpy's public function, which raises its LinAlgError.
try:
    from numpy.linalg import _umath_linalg as _ula

    _cholesky_lo, _inv_gufunc = _ula.cholesky_lo, _ula.inv
except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts
    _cholesky_lo = _inv_gufunc = None
try:
    from numpy._core.umath import clip as _uclip  # what np.clip calls for float arrays
except ImportError:  # pragma: no cover - numpy < 2
    _uclip = np.clip

_add_reduce = np.add.reduce  # what ndarray.sum calls


def _chol_lower(M: np.ndarray) -> np.ndarray:
    """np.linalg.cholesky(M) for a float64 (n, n) matrix."""
    if _cholesky_lo is None:  # pragma: no cover
        return np.linalg.cholesky(M)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        L = _cholesky_lo(M, signature="d->d")
    if L[-1, -1] != L[-1, -1]:  # failed (numpy fills the factor with NaN) or NaN input:
        return np.linalg.cholesky(M)  # numpy's own LinAlgError / result
    return L


def _inv(M: np.ndarray) -> np.ndarray:
    """np.linalg.inv(M) for a float64 (n, n) matrix."""
    if _inv_gufunc is None:  # pragma: no cover
        return np.linalg.inv(M)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        A = _inv_gufunc(M, signature="d->d")
    if A[0, 0] != A[0, 0]:  # singular (NaN-filled) or NaN input:
        return np.linalg.inv(M)  # numpy's own LinAlgError / result
    return A


# ---------------------------------------------------------------- filterpy subclasses
class _VectorMerwePoints(MerweScaledSigmaPoints):
    """filterpy's Merwe points with the per-row Python loop replaced by one vstack.

    Same points in the same order (X_0 = x, X_k = x + U_k, X_n+k = x - U_k).
    The square root of the last covariance factored through `prime` is kept:
    SideslipUKF checks the posterior's definiteness by factoring exactly the
    matrix the next predict draws its sigma points from, so that predict
    reuses the factor instead of computing it again.
    """

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        n = self.n
        lambda_ = self.alpha ** 2 * (n + self.kappa) - n
        self._scale = lambda_ + n       # the same float filterpy multiplies P by
        self._key: Optional[bytes] = None
        self._U: Optional[np.ndarray] = None

    def prime(self, P: np.ndarray) -> np.ndarray:
        """Strict square root of scale * P (LinAlgError if not positive definite), remembered for P."""
        U = _chol_lower(self._scale * P).T
        self._key, self._U = P.tobytes(), U
        return U

    def sigma_points(self, x, P):
        n = self.n
        x = np.asarray(x, dtype=float).reshape(n)
        P = np.atleast_2d(P)
        if self._key is not None and P.dtype == np.float64 and P.tobytes() == self._key:
            U = self._U
        else:
            U = self.sqrt(self._scale * P)
        # = np.vstack((x, x + U, x - U)) without vstack's Python layer. Keep concatenate: it also
        # picks the result's memory order (Fortran here, U being a transposed factor), and that
        # order decides the BLAS path of the unscented transform's dot products, i.e. their bits.
        return np.concatenate((x[np.newaxis, :], x + U, x - U), axis=0)


class _BatchedUKF(UnscentedKalmanFilter):
    """filterpy's UKF with fx(sigmas, dt) and hx(sigmas) taking the whole (2n+1, n) sigma matrix.

    The two Python loops over sigma points (compute_process_sigmas and the hx
    loop in update) and the cross-variance loop are replaced; the sigma
    points and weights are filterpy's, and predict, update and the unscented
    transform are filterpy 2.0.0's, operation for operation (same numpy
    calls on the same operands, so the same bits), with the per-call
    overhead taken out: diag(Wc) built once, inv on the gufunc, the
    measurement residual of the transform reused for the cross variance.
    """

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._diag_wc = np.diag(self.Wc)
        self._wc_col = self.Wc[:, None]

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        if fx is None:
            fx = self.fx
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = fx(sigmas, dt, **fx_args)

    def cross_variance(self, x, z, sigmas_f, sigmas_h):
        return ((sigmas_f - x) * self._wc_col).T @ (sigmas_h - z)

    def _ut(self, sigmas, noise_cov):
        """filterpy's unscented_transform (mean_fn None, residual np.subtract); also returns the residuals."""
        x = np.dot(self.Wm, sigmas)
        y = sigmas - x[np.newaxis, :]
        P = np.dot(y.T, np.dot(self._diag_wc, y))
        P += noise_cov
        return x, P, y

    def predict(self, dt=None, UT=None, fx=None, **fx_args):
        if UT is not None or self.x_mean is not None or self.residual_x is not np.subtract:
            return super().predict(dt, UT, fx, **fx_args)
        if dt is None:
            dt = self._dt
        self.compute_process_sigmas(dt, fx, **fx_args)
        self.x, self.P, _ = self._ut(self.sigmas_f, self.Q)
        self.sigmas_f = self.points_fn.sigma_points(self.x, self.P)
        self.x_prior = np.copy(self.x)
        self.P_prior = np.copy(self.P)

    def update(self, z, R=None, UT=None, hx=None, **hx_args):
        # filterpy 2.0.0's update, with hx applied to all sigma points at once.
        if z is None:
            self.z = np.array([[None] * self._dim_z]).T
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return
        if hx is None:
            hx = self.hx
        if R is None:
            R = self.R
        elif np.isscalar(R):
            R = np.eye(self._dim_z) * R
        self.sigmas_h = np.atleast_2d(hx(self.sigmas_f, **hx_args))
        if UT is None and self.z_mean is None and self.residual_z is np.subtract:
            zp, self.S, dz = self._ut(self.sigmas_h, R)
            # cross_variance(x, zp, sigmas_f, sigmas_h) with its sigmas_h - zp already at hand
            Pxz = ((self.sigmas_f - self.x) * self._wc_col).T @ dz
        else:
            zp, self.S = (UT or unscented_transform)(self.sigmas_h, self.Wm, self.Wc, R, self.z_mean,
                                                     self.residual_z)
            Pxz = self.cross_variance(self.x, zp, self.sigmas_f, self.sigmas_h)
        self.SI = _inv(self.S) if self.inv is np.linalg.inv else self.inv(self.S)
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


class _KernelFilter:
    """The part of filterpy's UKF interface SideslipUKF uses, on the compiled kernel (ukf_kernel).

    x, P, Q, y, SI and sigmas_f mean what they mean on filterpy's
    UnscentedKalmanFilter; `points_fn` is the object itself (prime and
    sigma_points, as on _VectorMerwePoints). The square root of the last
    covariance given to prime() is remembered, as _VectorMerwePoints does, so
    that the next predict draws its sigma points without factoring again.
    """

    def __init__(self, n: int, tuning: "UkfTuning", mc: np.ndarray, tc: np.ndarray, sqrt):
        self.n = n
        self.x = np.zeros(n)
        self.P = np.eye(n)
        self.Q = np.zeros((n, n))
        self.y = np.zeros(0)
        self.SI = np.zeros((0, 0))
        self.sigmas_f = np.zeros((2 * n + 1, n))
        self.Wm, self.Wc = ukf_kernel.merwe_weights(n, tuning.alpha, tuning.beta, tuning.kappa)
        self._mc, self._tc = mc, tc
        self._scale = float(tc[ukf_kernel.T_SCALE])
        self._sqrt = sqrt               # SideslipUKF._sqrt: Cholesky, or the eigen repair (flags it)
        self._U = np.zeros((n, n))
        self._U_next = np.zeros((n, n))
        self._key: Optional[bytes] = None
        self.points_fn = self

    def prime(self, P: np.ndarray) -> np.ndarray:
        """Strict upper square root of scale * P (LinAlgError if not positive definite), remembered for P."""
        P = np.ascontiguousarray(P, dtype=float)
        if not ukf_kernel.chol_upper(P, self._scale, self._U):
            self._key = None
            raise LinAlgError("covariance is not positive definite")
        self._key = P.tobytes()
        return self._U

    def _factor(self, P: np.ndarray) -> np.ndarray:
        if self._key is not None and P.tobytes() == self._key:
            return self._U
        return np.ascontiguousarray(self._sqrt(self._scale * P))

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        sig = np.empty((2 * self.n + 1, self.n))
        ukf_kernel.sigma_points(np.ascontiguousarray(x, dtype=float), self._factor(P), sig)
        return sig

    def predict(self, dt: float, tau: np.ndarray, nsub: int) -> None:
        """Process noise, sigma points, process model, unscented transform, sigma points of the prior."""
        U = self._factor(self.P)
        x, P = self.x.copy(), self.P.copy()
        ok = ukf_kernel.predict(x, P, U, tau, dt, nsub, self._mc, self._tc, self.Wm, self.Wc,
                                self.sigmas_f, self.Q, self._U_next)
        self.x, self.P = x, P
        if ok:
            self._U, self._U_next = self._U_next, self._U
            self._key = P.tobytes()
        else:  # the prior lost definiteness: draw through _sqrt, which repairs and flags it
            self._key = None
            self.sigmas_f = self.sigma_points(x, P)

    def update(self, z: np.ndarray, R: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> float:
        """Kalman update; returns the NIS. A non-positive-definite innovation covariance leaves x NaN (reset)."""
        m = z.shape[0]
        x, P = self.x.copy(), self.P.copy()
        self.y = np.empty(m)
        self.SI = np.empty((m, m))
        nis = ukf_kernel.update(x, P, self.sigmas_f, np.ascontiguousarray(z, dtype=float), mask, R, tau,
                                self._mc, self._tc, self.Wm, self.Wc, self.y, self.SI)
        if nis != nis:
            x[:] = math.nan  # _condition resets the filter and flags it
        self.x, self.P = x, P
        self._key = None
        return nis


# ---------------------------------------------------------------- the estimator
_KERNEL_WARM = False  # set once per process by the first kernel-backed SideslipUKF


class SideslipUKF:
    """UKF sideslip estimator; see the module docstring for the model.

    Call order per control period on the car: update(meas) with the newest
    sensor frame, estimate(), then predict(tau_meas) to the next period.
    """

    def __init__(self, params: VehicleParams = SIM, tuning: UkfTuning | None = None,
                 dt: float = 0.005, batched: bool = True, backend: Optional[str] = None):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive and finite, got {dt!r}")
        if backend is None:  # the compiled kernel, unless numba is missing or switched off (DRIFT_NO_JIT=1)
            backend = "kernel" if HAVE_NUMBA else "filterpy"
        if backend not in ("kernel", "filterpy"):
            raise ValueError(f"backend must be 'kernel' or 'filterpy', got {backend!r}")
        self.backend = backend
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
        self._yi_list = self._yi.tolist()
        self._Rdiag = np.array([t.r_gyro, t.r_accel_x, t.r_accel_y] + [t.r_wheel] * 4) ** 2
        self._R_of_mask: dict[bytes, np.ndarray] = {}
        qc = [t.q_u, t.q_v, t.q_r, t.q_gyro_bias, t.q_accel_bias, t.q_accel_bias]
        self._qc = np.array(qc)
        p0 = [t.p0_u, t.p0_v, t.p0_r, t.p0_gyro_bias, t.p0_accel_bias, t.p0_accel_bias]
        if self.grip:
            p0.append(t.p0_grip)
        self._P0 = np.diag(np.array(p0) ** 2)
        self._bind_model()
        self._wheel_u_of = None
        self._sqrt_repaired = False
        points = (_VectorMerwePoints if batched else MerweScaledSigmaPoints)(
            self.n, alpha=t.alpha, beta=t.beta, kappa=t.kappa, sqrt_method=self._sqrt)
        if backend == "kernel":
            self.kf = _KernelFilter(self.n, t, ukf_kernel.model_consts(self.pm, params),
                                    ukf_kernel.tuning_consts(t, self.n), self._sqrt)
        elif batched:
            self.kf = _BatchedUKF(dim_x=self.n, dim_z=DIM_Z, dt=dt, hx=self._hx_batch,
                                  fx=self._fx_batch, points=points)
        else:
            self.kf = UnscentedKalmanFilter(dim_x=self.n, dim_z=DIM_Z, dt=dt, hx=self._hx_point,
                                            fx=self._fx_point, points=points)
        self._spread = math.sqrt(self.n + t.alpha ** 2 * (self.n + t.kappa) - self.n)
        self._nsub = 1
        self.reset()
        if backend == "kernel":
            self._warm_up()

    def _warm_up(self) -> None:
        """Run one predict and update, then reset: numba compiles (or loads its cache) on the first call,
        which takes 0.1-1 s, and that must happen before the control loop starts, not in its first period."""
        global _KERNEL_WARM
        if _KERNEL_WARM:
            return
        self.predict([0.1, 0.1, 0.1, 0.1])
        self.update(UkfMeasurement(0.0, 0.0, 0.0, [0.0] * 4, tau=[0.1] * 4))
        self.update(UkfMeasurement(0.0, None, None, None))
        self.estimate()
        self.reset()
        _KERNEL_WARM = True

    def _bind_model(self) -> None:
        """Constants of the filter's model, computed once by the expressions model.py evaluates per call."""
        p = self.pm
        fmax = p.mu * p.Fz
        self._m_fmax2 = fmax * fmax
        self._m_fxlo, self._m_fxhi = -p.eta * fmax, p.eta * fmax
        self._m_fxmax = p.eta * fmax
        self._m_negca = -p.C_alpha
        self._m_wheels = tuple(p.wheel_xy)
        self._m_div = np.array([[p.m], [p.m], [p.Iz]])  # divisors of the summed Fx, Fy, Mz rows
        # _substeps: the parameter-only factor of its Gershgorin bound
        self._lam_geom = 1.0 / p.m + max(p.lf, p.lr) ** 2 / p.Iz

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
            return _chol_lower(M).T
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
        return np.array(self._psd(float(x[IU]), float(x[IV]), float(x[IR]),
                                  float(x[IK]) if self.grip else 1.0, [float(ti) for ti in tau]))

    def _psd(self, u: float, v: float, r: float, k: float, tau: list) -> tuple[float, float, float]:
        """process_psd on floats: model.tire_forces written out, the same operations in the same order."""
        t, p = self.t, self.pm
        if self.grip:
            k = min(max(k, t.grip_min), t.grip_max)
        else:
            k = 1.0
        fmax2, fxmax, negca, veps, rw = self._m_fmax2, self._m_fxmax, self._m_negca, p.v_eps, p.Rw
        atan2, sqrt = math.atan2, math.sqrt
        sfx = sfy = mzx = mzy = 0.0
        for i, (xi, yi) in enumerate(self._m_wheels):
            ui = u - r * yi
            vi = v + r * xi
            alpha = atan2(vi, max(abs(ui), veps))
            fx = tau[i] / k / rw
            fx = fxmax if fx > fxmax else (-fxmax if fx < -fxmax else fx)
            cap = sqrt(max(fmax2 - fx * fx, 0.0))
            fy = negca * alpha
            fy = cap if fy > cap else (-cap if fy < -cap else fy)
            sfx += abs(fx)
            sfy += abs(fy)
            mzx += abs(yi * fx)
            mzy += abs(xi * fy)
        c = 2.0 * t.force_error_time * k * k
        ey, ex = t.force_error, t.torque_error
        return (
            t.q_u + c * (ex * sfx / p.m) ** 2,
            t.q_v + c * (ey * sfy / p.m) ** 2,
            t.q_r + c * ((ey * mzy) ** 2 + (ex * mzx) ** 2) / p.Iz ** 2,
        )

    def _Q(self, dt: float, tau: np.ndarray) -> np.ndarray:
        x = self.kf.x.tolist()
        psd = self._psd(x[IU], x[IV], x[IR], x[IK] if self.grip else 1.0, tau.tolist())
        q = np.empty(self.n)
        q[:3] = psd
        q[:3] *= dt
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

        The definiteness check factors the matrix the next predict draws its
        sigma points from, (n + lambda) P, and leaves the factor with the
        sigma-point generator (see _VectorMerwePoints.prime).
        """
        kf = self.kf
        t = self.t
        if self.backend == "kernel":  # the same checks, compiled; only the rare repair stays here
            st = ukf_kernel.condition(kf.x, kf.P, kf._U, kf._scale, t.max_abs_speed, t.max_abs_yaw, check_pd)
            if st == ukf_kernel.COND_OK:
                kf._key = kf.P.tobytes() if check_pd else kf._key
                return
            if st == ukf_kernel.COND_RESET:
                self._reset_keep_io(flags)
                return
        P = 0.5 * (kf.P + kf.P.T)
        x = kf.x
        if (not np.isfinite(x).all() or not np.isfinite(P).all()
                or abs(x[IU]) > t.max_abs_speed or abs(x[IV]) > t.max_abs_speed
                or abs(x[IR]) > t.max_abs_yaw):
            self._reset_keep_io(flags)
            return
        check = self.kf.points_fn.prime if (self.batched or self.backend == "kernel") else _chol_lower
        try:
            if check_pd:
                check(P)
        except LinAlgError:
            w, V = eigh(P, check_finite=False)
            P = (V * np.maximum(w, t.eig_floor)) @ V.T
            P = 0.5 * (P + P.T)
            flags.add("cov_repaired")
            try:
                check(P)
            except LinAlgError:
                P = self._P0.copy()
                flags.add("reset")
        kf.P = P

    def _reset_keep_io(self, flags: set[str]) -> None:
        tau = self._tau
        u0 = self._last_wheel_u
        ages = (self._imu_age, self._wheel_age)
        self.reset(u0=u0)
        self._tau = tau
        self._imu_age, self._wheel_age = ages
        flags.add("reset")

    # ------------------------------------------------------------ model (batched)
    def _uvr_dot_batch(self, u, v, r, k, tau):
        """(du, dv, dr, ax, ay) for N states; k is the grip scale (array) or None.

        The reference form on model.body_accel_batch; the filter runs
        _uvr_dot_rows, which gives the same bits with a third of the numpy calls.
        """
        N = u.shape[0]
        if k is None:
            return model.body_accel_batch(self.pm, u, v, r, np.broadcast_to(tau, (N, 4)))
        du, dv, dr, ax, ay = model.body_accel_batch(self.pm, u, v, r, tau[None, :] / k[:, None])
        ax = k * ax
        ay = k * ay
        return ax + v * r, ay - u * r, k * dr, ax, ay

    def _forces_rows(self, u, v, r, tau, rows: int):
        """model.tire_forces_batch into one (rows, N, 4) array [Fx, Fy, (Fy x_i - Fx y_i)], plus u - r y_i (N, 4).

        Stacked so that one add.reduce and one divide give (ax, ay, dr)
        before the grip scale; each element is computed by exactly the
        ufuncs of model.tire_forces_batch / body_accel_batch, in their order.
        """
        p = self.pm
        F = np.empty((rows, u.shape[0], 4))
        u = u[:, None]
        r = r[:, None]
        ui = u - r * self._yi
        vi = v[:, None] + r * self._xi
        alpha = np.arctan2(vi, np.maximum(np.abs(ui), p.v_eps))
        Fx = _uclip(tau / p.Rw, self._m_fxlo, self._m_fxhi, out=F[0])
        cap = np.sqrt(np.maximum(self._m_fmax2 - Fx * Fx, 0.0))
        Fy = _uclip(self._m_negca * alpha, -cap, cap, out=F[1])
        if rows == 3:
            np.subtract(Fy * self._xi, Fx * self._yi, out=F[2])
        return F, ui

    def _uvr_dot_rows(self, u, v, r, k, tau):
        """(3, N) [du, dv, dr] of _uvr_dot_batch: same values, fewer numpy calls."""
        tau_n = np.broadcast_to(tau, (u.shape[0], 4)) if k is None else tau[None, :] / k[:, None]
        F, _ = self._forces_rows(u, v, r, tau_n, 3)
        D = _add_reduce(F, 2)
        D /= self._m_div              # [sum Fx / m, sum Fy / m, Mz / Iz]
        if k is not None:
            D *= k                    # [k ax, k ay, k dr]
        D[0] += v * r                 # du = ax + v r
        D[1] -= u * r                 # dv = ay - u r
        return D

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
        if self.backend == "kernel":
            return ukf_kernel.substeps(self.kf.x, self.kf.P, dt, self.kf._mc, self.kf._tc)
        t, p = self.t, self.pm
        x = self.kf.x.tolist()
        d = self.kf.P.diagonal().tolist()
        c = self._spread
        su = c * math.sqrt(max(d[IU], 0.0))
        sr = c * math.sqrt(max(d[IR], 0.0))
        xu, xr = x[IU], x[IR]
        s_min = min(abs(xu - xr * y) - su - sr * abs(y) for y in self._yi_list)
        if not math.isfinite(s_min):
            return t.max_substeps
        s_min = max(s_min, p.v_eps)
        k = 1.0
        if self.grip:
            k = min(x[IK] + c * math.sqrt(max(d[IK], 0.0)), t.grip_max)
        lam = 4.0 * k * p.C_alpha * self._lam_geom / s_min
        n = max(math.ceil(dt / t.max_substep - 1e-9), math.ceil(dt * lam / t.stiff_z - 1e-9), 1)
        return min(n, t.max_substeps)

    def _fx_batch(self, X: np.ndarray, dt: float, tau: np.ndarray, nsub: int) -> np.ndarray:
        X = np.array(X, dtype=float, copy=True)
        k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
        if self.t.scheme == "euler":
            # _integrate's Euler loop on the stacked (u, v, r) rows: u + h du, v + h dv, r + h dr at once
            h = dt / nsub
            S = X[:, IU:IR + 1].T
            for _ in range(nsub):
                S = S + h * self._uvr_dot_rows(S[0], S[1], S[2], k, tau)
            X[:, IU:IR + 1] = S.T
        else:
            X[:, IU], X[:, IV], X[:, IR] = self._integrate(
                self._uvr_dot_rows, X[:, IU], X[:, IV], X[:, IR], k, tau, dt, nsub)
        if self.grip:
            X[:, IK] = 1.0 + (X[:, IK] - 1.0) * math.exp(-dt / self.t.grip_tau)
        return X

    def _hx_batch(self, X: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
        u, v, r = X[:, IU], X[:, IV], X[:, IR]
        Z = np.empty((X.shape[0], DIM_Z))
        Z[:, 0] = r + X[:, IBG]
        if mask[1] or mask[2]:
            k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
            tau_n = np.broadcast_to(tau, (u.shape[0], 4)) if k is None else tau[None, :] / k[:, None]
            F, ui = self._forces_rows(u, v, r, tau_n, 2)
            A = _add_reduce(F, 2)
            A /= self.pm.m            # [ax, ay] before the grip scale
            if k is not None:
                A *= k
            Z[:, 1:3] = A.T + X[:, IBX:IBY + 1]
            Z[:, 3:] = ui / self.p.Rw  # ui = u - r y_i, the wheel speeds' numerator
        else:
            Z[:, 3:] = (u[:, None] - r[:, None] * self._yi[None, :]) / self.p.Rw
        return Z[:, mask]  # (its memory layout, F order, decides the BLAS path below: keep it)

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
        t0, t1, t2, t3 = tau.tolist()
        if not (t0 - t0 == 0.0 and t1 - t1 == 0.0 and t2 - t2 == 0.0 and t3 - t3 == 0.0):  # a NaN or inf
            tau = np.where(np.isfinite(tau), tau, self._tau)
            flags.add("tau_missing")
        self._tau = tau
        kf = self.kf
        if self.backend == "kernel":
            finite = ukf_kernel.all_finite(kf.x, kf.P)
        else:
            finite = np.isfinite(kf.x).all() and np.isfinite(kf.P).all()
        if not finite:
            self._condition(flags)          # someone left a NaN in the state: reset first
        if self.backend != "kernel":  # (the kernel computes Q itself, by the same expressions)
            kf.Q = self._Q(dt, tau)
        self._sqrt_repaired = False
        self._nsub = self._substeps(dt)
        kf.predict(dt=dt, tau=tau, nsub=self._nsub)
        # filterpy has just drawn sigma points from the prior, i.e. Cholesky-
        # factored it: P is positive definite unless _sqrt had to repair.
        self._condition(flags, check_pd=self._sqrt_repaired)
        if self._sqrt_repaired:
            flags.add("cov_repaired")
        if "cov_repaired" in flags or "reset" in flags:
            kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
        self._fresh_sigmas = True
        self._pred_flags = flags
        self._imu_age += dt
        self._wheel_age += dt

    def update(self, meas: UkfMeasurement) -> None:
        """Fuse whichever channels of `meas` are present; absent ones are skipped and flagged."""
        flags: set[str] = set()
        tau = self._tau
        if meas.tau is not None:
            tm = np.asarray(meas.tau, dtype=float).reshape(-1)
            if tm.shape != (4,):
                raise ValueError(f"meas.tau needs 4 torques, got shape {tm.shape}")
            tau = np.where(np.isfinite(tm), tm, self._tau)
            if not np.isfinite(tm).all():
                flags.add("tau_missing")
        self._update(meas.vector(), tau, flags)

    def update_vector(self, z: Sequence[float]) -> None:
        """update() from the measurement vector [gyro_r, ax, ay, w_FL, w_FR, w_RL, w_RR] (MEAS_NAMES).

        NaN or inf marks an absent channel; the torques are those of the last
        predict(). The agent's path: one array instead of a UkfMeasurement
        per 5 ms period.
        """
        z = np.array(z, dtype=float)
        if z.shape != (DIM_Z,):
            raise ValueError(f"the measurement vector needs {DIM_Z} entries ({', '.join(MEAS_NAMES)}), "
                             f"got shape {z.shape}")
        self._update(z, self._tau, set())

    def _update(self, z: np.ndarray, tau: np.ndarray, flags: set[str]) -> None:
        mask = np.isfinite(z)
        m = mask.tolist()
        if not m[0]:
            flags.add("gyro_missing")
        if not (m[1] and m[2]):
            flags.add("accel_missing")
        imu = m[0] or m[1] or m[2]
        if not imu:
            flags.add("imu_missing")
        nw = m[3] + m[4] + m[5] + m[6]
        if nw == 0:
            flags.add("wheels_missing")
        elif nw < 4:
            flags.add("wheels_partial")
        if not (imu or nw):
            flags.add("no_measurement")
            self._upd_flags = flags
            self._nis, self._nis_dof = math.nan, 0
            return
        kf = self.kf
        self._sqrt_repaired = False
        if not self._fresh_sigmas:
            # a second update since the last predict: redraw sigma points from the posterior
            kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
            if self._sqrt_repaired:
                flags.add("cov_repaired")
        key = mask.tobytes()
        R = self._R_of_mask.get(key)
        if R is None:
            R = self._R_of_mask[key] = np.diag(self._Rdiag[mask])
        full = nw == 4 and m[0] and m[1] and m[2]
        nis = kf.update(z if full else z[mask], R=R, mask=mask, tau=tau)
        if self.backend == "kernel":
            self._nis = float(nis)
        else:
            y = kf.y
            self._nis = float(y @ kf.SI @ y)
        self._nis_dof = int(m.count(True))
        self._fresh_sigmas = False
        self._condition(flags)
        if imu:
            self._imu_age = 0.0
        if nw:
            self._wheel_age = 0.0
            self._wheel_u_of = (z, mask, float(kf.x[IR]))  # _last_wheel_u, evaluated only when a reset needs it
        self._upd_flags = flags

    @property
    def _last_wheel_u(self) -> float:
        """u from the last fused wheel speeds and the yaw rate after that update (0 before any)."""
        if self._wheel_u_of is None:
            return 0.0
        z, mask, r = self._wheel_u_of
        w = z[3:][mask[3:]]
        yi = self._yi[mask[3:]]
        return float(np.mean(w * self.p.Rw + r * yi))

    def estimate(self) -> UkfEstimate:
        """Current estimate; flags are those of the last predict() and the last update()."""
        x, P = self.kf.x, self.kf.P
        xs = x.tolist()
        u, v = xs[IU], xs[IV]
        flags = self._pred_flags | self._upd_flags
        s2 = u * u + v * v
        if math.sqrt(s2) < self.t.min_speed_beta:
            flags.add("low_speed")
        s2 = max(s2, self.t.min_speed_beta ** 2)
        j0, j1 = -v / s2, u / s2            # d beta / d(u, v)
        (puu, puv), (pvu, pvv) = P[:2, :2].tolist()
        var = j0 * (puu * j0 + puv * j1) + j1 * (pvu * j0 + pvv * j1)
        return UkfEstimate(
            u=u, v=v, r=xs[IR], beta=math.atan2(v, u), beta_std=math.sqrt(max(var, 0.0)),
            b_gyro=xs[IBG], b_ax=xs[IBX], b_ay=xs[IBY],
            grip=xs[IK] if self.grip else math.nan,
            flags=frozenset(flags), nis=self._nis, nis_dof=self._nis_dof,
            imu_age=self._imu_age, wheel_age=self._wheel_age,
        )
