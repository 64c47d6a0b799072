"""The sideslip UKF's numerics compiled with numba: one call per predict, one per update.

SideslipUKF (ukf.py, through the adapter in ukf_kernel_filter.py) keeps the
orchestration (flags, the eigen repair of a covariance that lost
definiteness, resets); this module is its arithmetic on plain float64 arrays: Merwe sigma points, the process model on every sigma
point (the filter's copy of the paper's model with the grip scale), the
unscented transform, the measurement model and the Kalman update. It is the
algorithm of filterpy's UnscentedKalmanFilter (which ukf_filterpy.py runs as the
reference backend, `backend="filterpy"`), written as loops over n <= 9 states
and 2n + 1 <= 19 sigma points; at this size numpy's per-call overhead is
most of the cost, and the agent runs the filter every 5 ms.

Results agree with the filterpy backend to rounding (summation order of the
dot products differs), not bit for bit; tests/test_estimation.py compares the
two over whole manoeuvres.

Model constants travel in one array (`model_consts`), the filter's tuning in
another (`tuning_consts`), so that numba compiles each function once.
"""
from __future__ import annotations

import math

import numpy as np

from ..jit import njit
from .ukf_layout import DIM_Z, IBG, IBX, IBY, IDR, IDU, IK, IR, IU, IV

# model_consts layout
M_FMAX2, M_FXMAX, M_NEGCA, M_VEPS, M_RW, M_M, M_IZ = range(7)
M_X0 = 7      # 4 wheel x positions, then 4 wheel y positions
M_Y0 = 11
M_RW_MEAS = 15  # Rw of the true car, for the wheel-speed measurement
M_LAM_GEOM = 16  # 1/m + l_max^2/Iz, the parameter factor of the substep bound
N_MODEL = 17

# tuning_consts layout
T_GRIP, T_GRIP_MIN, T_GRIP_MAX, T_GRIP_TAU, T_GRIP_STD = range(5)
T_FORCE_ERR, T_TORQUE_ERR, T_FORCE_TIME = 5, 6, 7
T_QU, T_QV, T_QR, T_QBG, T_QBA = 8, 9, 10, 11, 12
T_SCHEME = 13   # 0 euler, 1 rk2 (Heun), 2 rk4
T_SCALE = 14    # n + lambda of the Merwe points
T_MAX_SUBSTEP, T_STIFF_Z, T_MAX_SUBSTEPS = 15, 16, 17
T_DIST, T_DIST_TAU, T_DIST_STD_R, T_DIST_STD_U = 18, 19, 20, 21  # disturbances d_r, d_u (with grip only)
N_TUNING = 22

COND_OK, COND_RESET, COND_NOT_PD = 0, 1, 2

SCHEMES = {"euler": 0, "rk2": 1, "rk4": 2}


def model_consts(pm, p) -> np.ndarray:
    """Constants of the filter's model pm (v_eps raised) and of the true car p (its Rw for wheel speeds)."""
    fmax = pm.mu * pm.Fz
    xs = [xy[0] for xy in pm.wheel_xy]
    ys = [xy[1] for xy in pm.wheel_xy]
    return np.array([fmax * fmax, pm.eta * fmax, -pm.C_alpha, pm.v_eps, pm.Rw, pm.m, pm.Iz]
                    + xs + ys + [p.Rw, 1.0 / pm.m + max(pm.lf, pm.lr) ** 2 / pm.Iz], dtype=np.float64)


def tuning_consts(t, n: int) -> np.ndarray:
    lam = t.alpha ** 2 * (n + t.kappa) - n
    return np.array([1.0 if t.grip_enabled else 0.0, t.grip_min, t.grip_max, t.grip_tau, t.grip_std,
                     t.force_error, t.torque_error, t.force_error_time,
                     t.q_u, t.q_v, t.q_r, t.q_gyro_bias, t.q_accel_bias,
                     float(SCHEMES[t.scheme]), lam + n,
                     t.max_substep, t.stiff_z, float(t.max_substeps),
                     1.0 if (t.dist_enabled and t.grip_enabled) else 0.0, t.dist_tau, t.dist_std_r,
                     t.dist_std_u], dtype=np.float64)


def merwe_weights(n: int, alpha: float, beta: float, kappa: float):
    """(Wm, Wc) of filterpy's MerweScaledSigmaPoints."""
    lam = alpha ** 2 * (n + kappa) - n
    c = 0.5 / (n + lam)
    Wc = np.full(2 * n + 1, c)
    Wm = np.full(2 * n + 1, c)
    Wc[0] = lam / (n + lam) + (1.0 - alpha ** 2 + beta)
    Wm[0] = lam / (n + lam)
    return Wm, Wc


# ------------------------------------------------------------------ model
@njit
def _grip(k, tc):
    if tc[T_GRIP] == 0.0:
        return 1.0
    lo, hi = tc[T_GRIP_MIN], tc[T_GRIP_MAX]
    return lo if k < lo else (hi if k > hi else k)


@njit
def _tyre(u, v, r, i, k, tau, mc):
    """(Fx, Fy) of tyre i at torque tau[i] / k: the friction-circle model of model.tire_forces."""
    fmax2, fxmax, veps = mc[M_FMAX2], mc[M_FXMAX], mc[M_VEPS]
    ui = u - r * mc[M_Y0 + i]
    vi = v + r * mc[M_X0 + i]
    a = abs(ui)
    alpha = math.atan2(vi, a if a > veps else veps)
    fx = tau[i] / k / mc[M_RW]
    fx = fxmax if fx > fxmax else (-fxmax if fx < -fxmax else fx)
    c2 = fmax2 - fx * fx
    cap = math.sqrt(c2) if c2 > 0.0 else 0.0
    fy = mc[M_NEGCA] * alpha
    fy = cap if fy > cap else (-cap if fy < -cap else fy)
    return fx, fy


@njit
def _forces(u, v, r, k, tau, mc, out):
    """Summed (Fx, Fy, Mz) of the four tyres at torques tau / k, into out[0:3]."""
    sfx = 0.0
    sfy = 0.0
    mz = 0.0
    for i in range(4):
        fx, fy = _tyre(u, v, r, i, k, tau, mc)
        sfx += fx
        sfy += fy
        mz += fy * mc[M_X0 + i] - fx * mc[M_Y0 + i]
    out[0] = sfx
    out[1] = sfy
    out[2] = mz


@njit
def _uvr_dot(u, v, r, k, tau, mc, f, d):
    """(du, dv, dr) of the filter's model with grip scale k, into d[0:3] (f is scratch)."""
    _forces(u, v, r, k, tau, mc, f)
    d[0] = k * (f[0] / mc[M_M]) + v * r
    d[1] = k * (f[1] / mc[M_M]) - u * r
    d[2] = k * (f[2] / mc[M_IZ])


@njit
def _integrate_point(s, k, tau, dt, nsub, scheme, mc, f, a1, a2, a3, a4):
    u, v, r = s[IU], s[IV], s[IR]
    h = dt / nsub
    for _ in range(nsub):
        _uvr_dot(u, v, r, k, tau, mc, f, a1)
        if scheme == 0:
            u, v, r = u + h * a1[0], v + h * a1[1], r + h * a1[2]
        elif scheme == 1:
            _uvr_dot(u + h * a1[0], v + h * a1[1], r + h * a1[2], k, tau, mc, f, a2)
            u = u + 0.5 * h * (a1[0] + a2[0])
            v = v + 0.5 * h * (a1[1] + a2[1])
            r = r + 0.5 * h * (a1[2] + a2[2])
        else:
            _uvr_dot(u + 0.5 * h * a1[0], v + 0.5 * h * a1[1], r + 0.5 * h * a1[2], k, tau, mc, f, a2)
            _uvr_dot(u + 0.5 * h * a2[0], v + 0.5 * h * a2[1], r + 0.5 * h * a2[2], k, tau, mc, f, a3)
            _uvr_dot(u + h * a3[0], v + h * a3[1], r + h * a3[2], k, tau, mc, f, a4)
            u = u + h / 6.0 * (a1[0] + 2 * a2[0] + 2 * a3[0] + a4[0])
            v = v + h / 6.0 * (a1[1] + 2 * a2[1] + 2 * a3[1] + a4[1])
            r = r + h / 6.0 * (a1[2] + 2 * a2[2] + 2 * a3[2] + a4[2])
    s[IU], s[IV], s[IR] = u, v, r


@njit
def process_psd(x, tau, mc, tc, out):
    """SideslipUKF.process_psd: the (u, v, r) noise densities at x, into out[0:3]."""
    u, v, r = x[IU], x[IV], x[IR]
    k = _grip(x[IK], tc) if tc[T_GRIP] != 0.0 else 1.0
    sfx = sfy = mzx = mzy = 0.0
    for i in range(4):
        fx, fy = _tyre(u, v, r, i, k, tau, mc)
        sfx += abs(fx)
        sfy += abs(fy)
        mzx += abs(mc[M_Y0 + i] * fx)
        mzy += abs(mc[M_X0 + i] * fy)
    c = 2.0 * tc[T_FORCE_TIME] * k * k
    ey, ex = tc[T_FORCE_ERR], tc[T_TORQUE_ERR]
    m, iz = mc[M_M], mc[M_IZ]
    out[0] = tc[T_QU] + c * (ex * sfx / m) ** 2
    out[1] = tc[T_QV] + c * (ey * sfy / m) ** 2
    out[2] = tc[T_QR] + c * ((ey * mzy) ** 2 + (ex * mzx) ** 2) / iz ** 2


# ------------------------------------------------------------------ linear algebra (n <= 9)
@njit
def chol_upper(M, scale, U):
    """U (upper, U.T @ U = scale * M) by Cholesky; False (U undefined) if not positive definite or not finite."""
    n = M.shape[0]
    for j in range(n):
        s = scale * M[j, j]
        for k in range(j):
            s -= U[k, j] * U[k, j]
        if not s > 0.0:  # also catches NaN
            return False
        d = math.sqrt(s)
        U[j, j] = d
        for i in range(j + 1, n):
            s = scale * M[j, i]
            for k in range(j):
                s -= U[k, j] * U[k, i]
            U[j, i] = s / d
        for i in range(j):
            U[j, i] = 0.0
    return True


@njit
def spd_inverse(S, W, out):
    """out = S^-1 for a symmetric positive definite S (W is scratch); False if S is not SPD."""
    m = S.shape[0]
    if not chol_upper(S, 1.0, W):
        return False
    # out = U^-1 U^-T; invert the upper factor in place column by column
    for j in range(m):
        for i in range(m):
            out[i, j] = 0.0
    for c in range(m):          # solve U.T y = e_c, then U x = y
        y = np.zeros(m)
        for i in range(m):
            s = 1.0 if i == c else 0.0
            for k in range(i):
                s -= W[k, i] * y[k]
            y[i] = s / W[i, i]
        for i in range(m - 1, -1, -1):
            s = y[i]
            for k in range(i + 1, m):
                s -= W[i, k] * out[k, c]
            out[i, c] = s / W[i, i]
    return True


@njit
def sigma_points(x, U, sig):
    n = x.shape[0]
    for j in range(n):
        sig[0, j] = x[j]
    for i in range(n):
        for j in range(n):
            sig[1 + i, j] = x[j] + U[i, j]
            sig[1 + n + i, j] = x[j] - U[i, j]


@njit
def _ut(sig, Wm, Wc, noise, mean, cov, res):
    """Unscented transform of the rows of sig (weights Wm, Wc) plus noise; residuals into res."""
    N, d = sig.shape
    for j in range(d):
        s = 0.0
        for i in range(N):
            s += Wm[i] * sig[i, j]
        mean[j] = s
    for i in range(N):
        for j in range(d):
            res[i, j] = sig[i, j] - mean[j]
    for a in range(d):
        for b in range(a, d):
            s = 0.0
            for i in range(N):
                s += Wc[i] * res[i, a] * res[i, b]
            cov[a, b] = s + noise[a, b]
            cov[b, a] = s + noise[b, a]


# ------------------------------------------------------------------ predict / update
@njit
def predict(x, P, U, tau, dt, nsub, mc, tc, Wm, Wc, sig, Q, Ux):
    """One predict step; x, P are overwritten with the prior.

    U is the upper square root of scale * P (from the last chol_upper on P);
    sig receives the sigma points redrawn from the prior (filterpy 2's
    predict does the same), Ux the prior's factor and Q the process noise.
    Returns False when the prior is not positive definite: sig and Ux are
    then not drawn and the caller repairs P.
    """
    n = x.shape[0]
    N = 2 * n + 1
    # process noise at the current mean
    psd = np.empty(3)
    process_psd(x, tau, mc, tc, psd)
    for i in range(n):
        for j in range(n):
            Q[i, j] = 0.0
    Q[IU, IU] = psd[0] * dt
    Q[IV, IV] = psd[1] * dt
    Q[IR, IR] = psd[2] * dt
    Q[IBG, IBG] = tc[T_QBG] * dt
    Q[IBX, IBX] = tc[T_QBA] * dt
    Q[IBY, IBY] = tc[T_QBA] * dt
    grip = tc[T_GRIP] != 0.0
    if grip:
        Q[IK, IK] = tc[T_GRIP_STD] ** 2 * (1.0 - math.exp(-2.0 * dt / tc[T_GRIP_TAU]))
    dist = tc[T_DIST] != 0.0
    if dist:
        a = 1.0 - math.exp(-2.0 * dt / tc[T_DIST_TAU])
        Q[IDR, IDR] = tc[T_DIST_STD_R] ** 2 * a
        Q[IDU, IDU] = tc[T_DIST_STD_U] ** 2 * a
    sigma_points(x, U, sig)
    scheme = int(tc[T_SCHEME])
    f = np.empty(3)
    a1 = np.empty(3)
    a2 = np.empty(3)
    a3 = np.empty(3)
    a4 = np.empty(3)
    decay = math.exp(-dt / tc[T_GRIP_TAU]) if grip else 1.0
    decay_d = math.exp(-dt / tc[T_DIST_TAU]) if dist else 1.0
    for i in range(N):
        s = sig[i]
        k = _grip(s[IK], tc) if grip else 1.0
        _integrate_point(s, k, tau, dt, nsub, scheme, mc, f, a1, a2, a3, a4)
        if grip:
            s[IK] = 1.0 + (s[IK] - 1.0) * decay
        if dist:  # d_r, d_u held over the step: exact for the additive terms of dr, du
            s[IR] += dt * s[IDR]
            s[IU] += dt * s[IDU]
            s[IDR] *= decay_d
            s[IDU] *= decay_d
    res = np.empty((N, n))
    _ut(sig, Wm, Wc, Q, x, P, res)
    if not chol_upper(P, tc[T_SCALE], Ux):
        return False
    sigma_points(x, Ux, sig)
    return True


@njit
def measure(sig, mask, tau, mc, tc, Z):
    """The measurement model on every sigma point, the channels in mask only, into Z (N, m)."""
    N = sig.shape[0]
    grip = tc[T_GRIP] != 0.0
    dist = tc[T_DIST] != 0.0
    need_acc = mask[1] or mask[2]
    f = np.empty(3)
    w = np.empty(DIM_Z)
    rw = mc[M_RW_MEAS]
    for i in range(N):
        s = sig[i]
        u, v, r = s[IU], s[IV], s[IR]
        w[0] = r + s[IBG]
        if need_acc:
            k = _grip(s[IK], tc) if grip else 1.0
            _forces(u, v, r, k, tau, mc, f)
            w[1] = k * (f[0] / mc[M_M]) + s[IBX]
            if dist:
                w[1] += s[IDU]
            w[2] = k * (f[1] / mc[M_M]) + s[IBY]
        for j in range(4):
            w[3 + j] = (u - r * mc[M_Y0 + j]) / rw
        c = 0
        for j in range(DIM_Z):
            if mask[j]:
                Z[i, c] = w[j]
                c += 1


@njit
def update(x, P, sig, z, mask, R, tau, mc, tc, Wm, Wc, y, SI):
    """Kalman update of x, P (in place) with the measurement z (the channels in mask).

    Writes the innovation y and the inverse innovation covariance SI, and
    returns the NIS y' SI y; NaN if the innovation covariance is not positive
    definite (x and P are then left as they were).
    """
    N, n = sig.shape
    m = z.shape[0]
    Z = np.empty((N, m))
    measure(sig, mask, tau, mc, tc, Z)
    zp = np.empty(m)
    S = np.empty((m, m))
    dz = np.empty((N, m))
    _ut(Z, Wm, Wc, R, zp, S, dz)
    W = np.empty((m, m))
    if not spd_inverse(S, W, SI):
        return math.nan
    Pxz = np.zeros((n, m))
    for i in range(N):
        w = Wc[i]
        for a in range(n):
            dxa = w * (sig[i, a] - x[a])
            for b in range(m):
                Pxz[a, b] += dxa * dz[i, b]
    K = np.zeros((n, m))
    for a in range(n):
        for b in range(m):
            s = 0.0
            for c in range(m):
                s += Pxz[a, c] * SI[c, b]
            K[a, b] = s
    for b in range(m):
        y[b] = z[b] - zp[b]
    for a in range(n):
        s = 0.0
        for b in range(m):
            s += K[a, b] * y[b]
        x[a] += s
    # P - K S K' = P - Pxz K' (S K' = Pxz'); symmetrised
    for a in range(n):
        for b in range(a, n):
            s = 0.0
            for c in range(m):
                s += Pxz[a, c] * K[b, c]
            pa = P[a, b] - s
            pb = P[b, a] - s
            v = 0.5 * (pa + pb)
            P[a, b] = v
            P[b, a] = v
    nis = 0.0
    for a in range(m):
        s = 0.0
        for b in range(m):
            s += SI[a, b] * y[b]
        nis += y[a] * s
    return nis


@njit
def condition(x, P, U, scale, max_speed, max_yaw, check_pd):
    """SideslipUKF._condition's checks: symmetrise P in place, then COND_OK, COND_RESET or COND_NOT_PD.

    COND_RESET: x or P not finite, or |u|, |v| > max_speed or |r| > max_yaw.
    With check_pd, U receives the upper factor of scale * P (COND_NOT_PD if
    Cholesky fails).
    """
    n = x.shape[0]
    for i in range(n):
        if not math.isfinite(x[i]):
            return COND_RESET
        for j in range(i, n):
            v = 0.5 * (P[i, j] + P[j, i])
            if not math.isfinite(v):
                return COND_RESET
            P[i, j] = v
            P[j, i] = v
    if abs(x[IU]) > max_speed or abs(x[IV]) > max_speed or abs(x[IR]) > max_yaw:
        return COND_RESET
    if check_pd and not chol_upper(P, scale, U):
        return COND_NOT_PD
    return COND_OK


@njit
def substeps(x, P, dt, mc, tc):
    """SideslipUKF._substeps: Euler steps over dt that keep every sigma point stable (see its docstring)."""
    nmax = int(tc[T_MAX_SUBSTEPS])
    c = math.sqrt(tc[T_SCALE])
    su = c * math.sqrt(max(P[IU, IU], 0.0))
    sr = c * math.sqrt(max(P[IR, IR], 0.0))
    xu, xr = x[IU], x[IR]
    s_min = math.inf
    for i in range(4):
        y = mc[M_Y0 + i]
        s_min = min(s_min, abs(xu - xr * y) - su - sr * abs(y))
    if not math.isfinite(s_min):
        return nmax
    s_min = max(s_min, mc[M_VEPS])
    k = 1.0
    if tc[T_GRIP] != 0.0:
        k = min(x[IK] + c * math.sqrt(max(P[IK, IK], 0.0)), tc[T_GRIP_MAX])
    lam = 4.0 * k * (-mc[M_NEGCA]) * mc[M_LAM_GEOM] / s_min
    if not math.isfinite(lam):
        return nmax
    n = max(math.ceil(dt / tc[T_MAX_SUBSTEP] - 1e-9), math.ceil(dt * lam / tc[T_STIFF_Z] - 1e-9), 1)
    return min(n, nmax)


@njit
def all_finite(x, P):
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    for i in range(P.shape[0]):
        for j in range(P.shape[1]):
            if not math.isfinite(P[i, j]):
                return False
    return True
