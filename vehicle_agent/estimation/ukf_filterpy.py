"""The sideslip UKF's reference backend: filterpy's UnscentedKalmanFilter with the filter's model on numpy.

`SideslipUKF(backend="filterpy")` runs the filter through filterpy 2.0.0's
UnscentedKalmanFilter with MerweScaledSigmaPoints; it is the reference the
compiled backend (ukf_kernel.py) is tested against, and the default when
numba is missing or switched off (DRIFT_NO_JIT=1).

`_BatchedUKF` only changes *where* fx and hx are evaluated: on the whole
(2n+1, n) sigma matrix in one numpy call instead of once per point
(filterpy 2.0.0 calls fx and hx in a Python loop, one sigma point at a time).
`batched=False` keeps filterpy's stock per-point path for comparison.
`SigmaModel` holds both forms of the process and measurement models.

Speed without new numbers: the batched path evaluates the model and the
filter algebra with exactly the numpy operations of the straightforward
code (model.body_accel_batch, filterpy's predict/update/unscented
transform), only with fewer calls: the tyre forces of all wheels and sigma
points stacked into one array, the Euler step on the stacked (u, v, r)
rows, the posterior's Cholesky factor reused by the next predict, numpy's
LAPACK gufuncs called without np.linalg's wrappers (linalg.py). The results
are bit-for-bit those of the plain form (a lockstep log does not change by
a byte). Mind the memory order of the sigma matrices when touching this
code: it selects the BLAS kernel of the transform's dot products, and with
it the last bit of the result.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import unscented_transform

from .. import model
from ..params import VehicleParams
from .linalg import add_reduce, chol_lower, inv, uclip
from .ukf_layout import DIM_Z, IBG, IBX, IBY, IDR, IDU, IK, IR, IU, IV


def make_filter(n: int, dt: float, tuning, sigma_model: "SigmaModel", sqrt,
                batched: bool = True) -> UnscentedKalmanFilter:
    """filterpy's UKF on `sigma_model`: batched over the sigma matrix, or filterpy's stock per-point loop.

    `sqrt` is the filter's square root of a covariance (SideslipUKF._sqrt,
    which repairs a covariance that lost definiteness and flags it).
    """
    points = (_VectorMerwePoints if batched else MerweScaledSigmaPoints)(
        n, alpha=tuning.alpha, beta=tuning.beta, kappa=tuning.kappa, sqrt_method=sqrt)
    if batched:
        return _BatchedUKF(dim_x=n, dim_z=DIM_Z, dt=dt, hx=sigma_model.hx_batch,
                           fx=sigma_model.fx_batch, points=points)
    return UnscentedKalmanFilter(dim_x=n, dim_z=DIM_Z, dt=dt, hx=sigma_model.hx_point,
                                 fx=sigma_model.fx_point, points=points)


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
        U = chol_lower(self._scale * P).T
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
        self.SI = inv(self.S) if self.inv is np.linalg.inv else self.inv(self.S)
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


class SigmaModel:
    """The filter's process model fx and measurement model hx, on every sigma point at once and on one.

    pm is the filter's copy of the model (v_eps raised, see SideslipUKF), p
    the car whose wheel radius turns u into wheel speeds; the constants are
    computed once by the expressions model.py evaluates per call.
    """

    def __init__(self, pm: VehicleParams, p: VehicleParams, tuning, grip: bool):
        self.pm, self.p, self.t, self.grip = pm, p, tuning, grip
        self.dist = grip and tuning.dist_enabled
        self._xi = np.array([xy[0] for xy in p.wheel_xy])
        self._yi = np.array([xy[1] for xy in p.wheel_xy])
        fmax = pm.mu * pm.Fz
        self._m_fmax2 = fmax * fmax
        self._m_fxlo, self._m_fxhi = -pm.eta * fmax, pm.eta * fmax
        self._m_negca = -pm.C_alpha
        self._m_div = np.array([[pm.m], [pm.m], [pm.Iz]])  # divisors of the summed Fx, Fy, Mz rows

    # ------------------------------------------------------------ batched (the whole sigma matrix)
    def uvr_dot_batch(self, u, v, r, k, tau):
        """(du, dv, dr, ax, ay) for N states; k is the grip scale (array) or None.

        The reference form on model.body_accel_batch; the filter runs
        uvr_dot_rows, which gives the same bits with a third of the numpy calls.
        """
        N = u.shape[0]
        if k is None:
            return model.body_accel_batch(self.pm, u, v, r, np.broadcast_to(tau, (N, 4)))
        du, dv, dr, ax, ay = model.body_accel_batch(self.pm, u, v, r, tau[None, :] / k[:, None])
        ax = k * ax
        ay = k * ay
        return ax + v * r, ay - u * r, k * dr, ax, ay

    def forces_rows(self, u, v, r, tau, rows: int):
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
        Fx = uclip(tau / p.Rw, self._m_fxlo, self._m_fxhi, out=F[0])
        cap = np.sqrt(np.maximum(self._m_fmax2 - Fx * Fx, 0.0))
        Fy = uclip(self._m_negca * alpha, -cap, cap, out=F[1])
        if rows == 3:
            np.subtract(Fy * self._xi, Fx * self._yi, out=F[2])
        return F, ui

    def uvr_dot_rows(self, u, v, r, k, tau):
        """(3, N) [du, dv, dr] of uvr_dot_batch: same values, fewer numpy calls."""
        tau_n = np.broadcast_to(tau, (u.shape[0], 4)) if k is None else tau[None, :] / k[:, None]
        F, _ = self.forces_rows(u, v, r, tau_n, 3)
        D = add_reduce(F, 2)
        D /= self._m_div              # [sum Fx / m, sum Fy / m, Mz / Iz]
        if k is not None:
            D *= k                    # [k ax, k ay, k dr]
        D[0] += v * r                 # du = ax + v r
        D[1] -= u * r                 # dv = ay - u r
        return D

    def integrate(self, f, u, v, r, k, tau, dt: float, nsub: int):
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

    def fx_batch(self, X: np.ndarray, dt: float, tau: np.ndarray, nsub: int) -> np.ndarray:
        X = np.array(X, dtype=float, copy=True)
        k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
        if self.t.scheme == "euler":
            # integrate's Euler loop on the stacked (u, v, r) rows: u + h du, v + h dv, r + h dr at once
            h = dt / nsub
            S = X[:, IU:IR + 1].T
            for _ in range(nsub):
                S = S + h * self.uvr_dot_rows(S[0], S[1], S[2], k, tau)
            X[:, IU:IR + 1] = S.T
        else:
            X[:, IU], X[:, IV], X[:, IR] = self.integrate(
                self.uvr_dot_rows, X[:, IU], X[:, IV], X[:, IR], k, tau, dt, nsub)
        if self.grip:
            X[:, IK] = 1.0 + (X[:, IK] - 1.0) * math.exp(-dt / self.t.grip_tau)
        if self.dist:  # d_r, d_u held over the step (as the kernel)
            X[:, IR] += dt * X[:, IDR]
            X[:, IU] += dt * X[:, IDU]
            X[:, IDR:IDU + 1] *= math.exp(-dt / self.t.dist_tau)
        return X

    def hx_batch(self, X: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
        u, v, r = X[:, IU], X[:, IV], X[:, IR]
        Z = np.empty((X.shape[0], DIM_Z))
        Z[:, 0] = r + X[:, IBG]
        if mask[1] or mask[2]:
            k = np.minimum(np.maximum(X[:, IK], self.t.grip_min), self.t.grip_max) if self.grip else None
            tau_n = np.broadcast_to(tau, (u.shape[0], 4)) if k is None else tau[None, :] / k[:, None]
            F, ui = self.forces_rows(u, v, r, tau_n, 2)
            A = add_reduce(F, 2)
            A /= self.pm.m            # [ax, ay] before the grip scale
            if k is not None:
                A *= k
            Z[:, 1:3] = A.T + X[:, IBX:IBY + 1]
            if self.dist:
                Z[:, 1] += X[:, IDU]
            Z[:, 3:] = ui / self.p.Rw  # ui = u - r y_i, the wheel speeds' numerator
        else:
            Z[:, 3:] = (u[:, None] - r[:, None] * self._yi[None, :]) / self.p.Rw
        return Z[:, mask]  # (its memory layout, F order, decides the BLAS path below: keep it)

    # ------------------------------------------------------------ per point (filterpy's stock loop)
    def uvr_dot_point(self, u, v, r, k, tau):
        if k is None:
            return model.body_accel(self.pm, u, v, r, tau)
        du, dv, dr, ax, ay = model.body_accel(self.pm, u, v, r, [t / k for t in tau])
        ax *= k
        ay *= k
        return ax + v * r, ay - u * r, k * dr, ax, ay

    def fx_point(self, x: np.ndarray, dt: float, tau: np.ndarray, nsub: int) -> np.ndarray:
        x = np.array(x, dtype=float, copy=True)
        k = min(max(float(x[IK]), self.t.grip_min), self.t.grip_max) if self.grip else None
        x[IU], x[IV], x[IR] = self.integrate(
            self.uvr_dot_point, float(x[IU]), float(x[IV]), float(x[IR]), k,
            [float(t) for t in tau], dt, nsub)
        if self.grip:
            x[IK] = 1.0 + (x[IK] - 1.0) * math.exp(-dt / self.t.grip_tau)
        if self.dist:
            x[IR] += dt * x[IDR]
            x[IU] += dt * x[IDU]
            x[IDR:IDU + 1] *= math.exp(-dt / self.t.dist_tau)
        return x

    def hx_point(self, x: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
        u, v, r = float(x[IU]), float(x[IV]), float(x[IR])
        z = np.empty(DIM_Z)
        z[0] = r + x[IBG]
        if mask[1] or mask[2]:
            k = min(max(float(x[IK]), self.t.grip_min), self.t.grip_max) if self.grip else None
            _, _, _, ax, ay = self.uvr_dot_point(u, v, r, k, [float(t) for t in tau])
            z[1] = ax + x[IBX] + (x[IDU] if self.dist else 0.0)
            z[2] = ay + x[IBY]
        z[3:] = (u - r * self._yi) / self.p.Rw
        return z[mask]
