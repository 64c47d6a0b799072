"""Sideslip UKF: the paper's double-track model driven by the measured wheel torques.

State (n = 9; 7 with the disturbances off, 6 with the grip state off too):

    x = [u, v, r, b_gyro, b_ax, b_ay, k, d_r, d_u]

u, v, r are the body velocities of vehicle_agent.model; b_* are slowly
varying sensor biases (random walks); k is a grip scale on the filter's tyre
model; d_r and d_u are a yaw-moment and a longitudinal disturbance
(dr = Mz/Iz + d_r, du = sum Fx/m + v r + d_u, d_u also in a_x), Gauss-Markov
states that take up what one grip scale cannot: a cornering stiffness off
in the other direction from the friction, a mass or torque constant 10 %
off (see ukf_tuning.toml). The process model integrates the model's
(du, dv, dr) with RK4, holding the torques reported on CAN over the step:
they are known inputs, not states, so the filter needs no motor model.

Measurements, any subset per update (NaN or None means absent):

    gyro_r = r + b_gyro                      (rad/s)
    ax     = sum Fx / m + d_u + b_ax         (specific force, m/s^2)
    ay     = sum Fy / m + b_ay
    w_i    = (u - r y_i) / Rw, i = FL..RR    (wheel angular speed, rad/s)

Why v is observable: the lateral tyre forces in a_y depend on v, and in a
drift du = sum Fx / m + v r ties v to the wheel-speed derivative, the
torques and a_x (a purely kinematic route that does not need the tyre
model). Why the biases are: wheel speeds fix u and, through the left/right
difference, r; the torques fix sum Fx.

Two backends run the same filter (`SideslipUKF(backend=...)`):
"kernel" (ukf_kernel_filter.py on the numba kernels of ukf_kernel.py, the
default) and "filterpy" (ukf_filterpy.py: filterpy's UnscentedKalmanFilter,
batched over the sigma matrix or, with `batched=False`, filterpy's stock
per-point loop; the reference, and the default without numba). They agree
to rounding; the two filterpy paths bit for bit. This module owns what they
share: the process noise, the sub-step rule, the conditioning of the
covariance, the flags, and the I/O types (the tuning file is read and
checked in ukf_tuning.py).

Angles: no state is an angle, so no residual needs wrapping; beta =
atan2(v, u) is reported in (-pi, pi] (a reversing car reads near +-pi).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from numpy.linalg import LinAlgError
from scipy.linalg import eigh

from ..jit import HAVE_NUMBA
from ..params import SIM, VehicleParams
from .linalg import chol_lower
from .ukf_kernel_filter import _KernelFilter
from . import ukf_layout
from .ukf_layout import DIM_Z, IBG, IBX, IBY, IDR, IDU, IK, IR, IU, IV, MEAS_NAMES
from .ukf_tuning import UkfTuning


def __getattr__(name: str):
    """_BatchedUKF and _VectorMerwePoints stay importable from here, as before the split (tests and bench
    import them from ukf); the filterpy backend itself is imported only when used: filterpy pulls in
    scipy.stats, ~0.7 s of every agent process's start-up (the car, hil demo / sim / run, sweep workers)."""
    if name in ("_BatchedUKF", "_VectorMerwePoints"):
        from . import ukf_filterpy

        return getattr(ukf_filterpy, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


STATE_NAMES = ukf_layout.STATE_NAMES

FLAGS = (
    "gyro_missing", "accel_missing", "imu_missing", "wheels_partial", "wheels_missing",
    "no_measurement", "tau_missing", "cov_repaired", "reset", "low_speed",
)
"""Every flag UkfEstimate.flags can carry (see SideslipUKF.estimate)."""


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
        self.dist = self.t.dist_enabled and self.grip
        self.n = 6 + self.grip + 2 * self.dist
        t = self.t
        self._yi = np.array([xy[1] for xy in params.wheel_xy])
        self._yi_list = self._yi.tolist()
        self._Rdiag = np.array([t.r_gyro, t.r_accel_x, t.r_accel_y] + [t.r_wheel] * 4) ** 2
        self._R_of_mask: dict[bytes, np.ndarray] = {}
        qc = [t.q_u, t.q_v, t.q_r, t.q_gyro_bias, t.q_accel_bias, t.q_accel_bias]
        self._qc = np.array(qc)
        p0 = [t.p0_u, t.p0_v, t.p0_r, t.p0_gyro_bias, t.p0_accel_bias, t.p0_accel_bias]
        if self.grip:
            p0.append(t.p0_grip)
        if self.dist:
            p0 += [t.p0_dist_r, t.p0_dist_u]
        self._P0 = np.diag(np.array(p0) ** 2)
        self._bind_model()
        self._wheel_u_of = None
        self._sqrt_repaired = False
        if backend == "kernel":
            self.kf = _KernelFilter(self.n, t, self.pm, params, self._sqrt)
        else:
            # imported for this backend only: filterpy pulls in scipy.stats, ~1 s of every agent's start-up
            from . import ukf_filterpy

            model = ukf_filterpy.SigmaModel(self.pm, params, t, self.grip)
            self.kf = ukf_filterpy.make_filter(self.n, dt, t, model, self._sqrt, batched)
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
        self._m_fxmax = p.eta * fmax
        self._m_negca = -p.C_alpha
        self._m_wheels = tuple(p.wheel_xy)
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
            return chol_lower(M).T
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
        if self.dist:
            a = 1.0 - math.exp(-2.0 * dt / self.t.dist_tau)
            q[IDR] = self.t.dist_std_r ** 2 * a
            q[IDU] = self.t.dist_std_u ** 2 * a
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
            st = kf.condition(t.max_abs_speed, t.max_abs_yaw, check_pd)
            if st == "ok":
                return
            if st == "reset":
                self._reset_keep_io(flags)
                return
        P = 0.5 * (kf.P + kf.P.T)
        x = kf.x
        if (not np.isfinite(x).all() or not np.isfinite(P).all()
                or abs(x[IU]) > t.max_abs_speed or abs(x[IV]) > t.max_abs_speed
                or abs(x[IR]) > t.max_abs_yaw):
            self._reset_keep_io(flags)
            return
        check = self.kf.points_fn.prime if (self.batched or self.backend == "kernel") else chol_lower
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
            return self.kf.substeps(dt)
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
            finite = kf.all_finite()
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
