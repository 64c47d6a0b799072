"""The sideslip UKF's compiled backend: filterpy's UKF interface on the numba kernels of ukf_kernel.py.

`SideslipUKF(backend="kernel")`, the default when numba is available. The
filter (ukf.py) keeps the orchestration: flags, the eigen repair of a
covariance that lost definiteness, resets. This adapter holds the state and
the work arrays and hands them to one compiled call per predict, update and
condition check. Its results agree with the filterpy backend to rounding,
not bit for bit (see ukf_kernel.py).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
from numpy.linalg import LinAlgError

from ..params import VehicleParams
from . import ukf_kernel


class _KernelFilter:
    """The part of filterpy's UKF interface SideslipUKF uses, on the compiled kernel (ukf_kernel).

    x, P, Q, y, SI and sigmas_f mean what they mean on filterpy's
    UnscentedKalmanFilter; `points_fn` is the object itself (prime and
    sigma_points, as on _VectorMerwePoints). The square root of the last
    covariance given to prime() is remembered, as _VectorMerwePoints does, so
    that the next predict draws its sigma points without factoring again.
    """

    def __init__(self, n: int, tuning, pm: VehicleParams, p: VehicleParams, sqrt):
        mc, tc = ukf_kernel.model_consts(pm, p), ukf_kernel.tuning_consts(tuning, n)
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


    # ------------------------------------------------------------ the filter's checks, compiled
    def all_finite(self) -> bool:
        return ukf_kernel.all_finite(self.x, self.P)

    def substeps(self, dt: float) -> int:
        """SideslipUKF._substeps, compiled."""
        return ukf_kernel.substeps(self.x, self.P, dt, self._mc, self._tc)

    def condition(self, max_abs_speed: float, max_abs_yaw: float, check_pd: bool) -> str:
        """SideslipUKF._condition's common case, compiled: "ok", "reset", or "repair" (left to the filter).

        Symmetrises P in place; with check_pd the factor of (n + lambda) P is
        kept for the next predict, as prime() keeps it.
        """
        st = ukf_kernel.condition(self.x, self.P, self._U, self._scale, max_abs_speed, max_abs_yaw, check_pd)
        if st == ukf_kernel.COND_OK:
            self._key = self.P.tobytes() if check_pd else self._key
            return "ok"
        return "reset" if st == ukf_kernel.COND_RESET else "repair"
