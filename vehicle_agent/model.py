"""The paper's double-track model of the steering-free 4WID car.

Equations follow the paper (kinematics .. motor_limit) term by term. The
per-wheel arithmetic is written on plain floats because for a single state
four wheels are far too few for numpy to pay for its call overhead (see
bench/bench_model.py); `derivatives_batch` is the numpy form for many states
at once (UKF sigma points, Jacobians).

State x = [X, Y, psi, u, v, r, tau_FL, tau_FR, tau_RL, tau_RR].
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .params import VehicleParams

N_STATE = 10


def _sat(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


def tire_forces(p: VehicleParams, u: float, v: float, r: float, tau: Sequence[float]):
    """Body-frame tyre forces (Fx[4], Fy[4]) from the friction-circle model."""
    Fz = p.Fz
    fmax = p.mu * Fz
    fxmax = p.eta * fmax
    fx = [0.0] * 4
    fy = [0.0] * 4
    for i, (xi, yi) in enumerate(p.wheel_xy):
        ui = u - r * yi
        vi = v + r * xi
        alpha = math.atan2(vi, max(abs(ui), p.v_eps))
        Fx = _sat(tau[i] / p.Rw, fxmax)
        cap = math.sqrt(max(fmax * fmax - Fx * Fx, 0.0))
        fx[i] = Fx
        fy[i] = _sat(-p.C_alpha * alpha, cap)
    return fx, fy


def utilisation(p: VehicleParams, fx: Sequence[float], fy: Sequence[float]) -> list[float]:
    """Tyre utilisation rho_i = |F_i| / (mu Fz)."""
    fmax = p.mu * p.Fz
    return [math.hypot(fx[i], fy[i]) / fmax for i in range(4)]


def body_accel(p: VehicleParams, u: float, v: float, r: float, tau: Sequence[float]):
    """(du, dv, dr) of the rigid body, plus the summed forces for the IMU.

    Returns (du, dv, dr, ax, ay) where ax, ay = sum F / m is the specific
    force an accelerometer at the CoM measures.
    """
    fx, fy = tire_forces(p, u, v, r, tau)
    sfx = fx[0] + fx[1] + fx[2] + fx[3]
    sfy = fy[0] + fy[1] + fy[2] + fy[3]
    mz = 0.0
    for i, (xi, yi) in enumerate(p.wheel_xy):
        mz += xi * fy[i] - yi * fx[i]
    ax = sfx / p.m
    ay = sfy / p.m
    return ax + v * r, ay - u * r, mz / p.Iz, ax, ay


def motor_rate(p: VehicleParams, tau: float, tau_cmd: float) -> float:
    """First-order motor lag with rate limit; the command is clipped to tau_max."""
    tc = _sat(tau_cmd, p.tau_max)
    return _sat((tc - tau) / p.T_m, p.taudot_max)


def derivatives(p: VehicleParams, x: Sequence[float], tau_cmd: Sequence[float]) -> list[float]:
    """dx/dt of the full 10-state model."""
    return _kernel(p)[0](x, tau_cmd)


def rk4_step(p: VehicleParams, x: Sequence[float], tau_cmd: Sequence[float], dt: float) -> list[float]:
    """One fixed RK4 step; torques are clipped to |tau| <= tau_max afterwards (motor_limit)."""
    return _kernel(p)[1](x, tau_cmd, dt)


_KERNELS: dict = {}
_KERNELS_BY_ID: dict = {}  # id(p) -> (p, kernels): hashing the 17-field dataclass costs more than a step


def _kernel(p: VehicleParams):
    hit = _KERNELS_BY_ID.get(id(p))
    if hit is not None and hit[0] is p:
        return hit[1]
    k = _kernel_of(p)
    if len(_KERNELS_BY_ID) > 64:
        _KERNELS_BY_ID.clear()
    _KERNELS_BY_ID[id(p)] = (p, k)  # (the entry keeps p alive, so its id is not reused)
    return k


# One RK4 stage of the flat kernel, the derivative of `deriv` below written
# out on locals: the same operations in the same order (so the same bits),
# without deriv's four wheel() and mrate() calls and its list. X and Y are
# not inputs of the derivative, so their stage states are never formed.
_WHEEL_SRC = """
    ui = {u} - {r} * y{i}
    vi = {v} + {r} * x{i}
    a = ui if ui >= 0.0 else -ui
    alpha = atan2(vi, a if a > veps else veps)
    fx{i} = {t} * inv_rw
    if fx{i} > fxmax:
        fx{i} = fxmax
    elif fx{i} < -fxmax:
        fx{i} = -fxmax
    cap2 = fmax2 - fx{i} * fx{i}
    cap = sqrt(cap2) if cap2 > 0.0 else 0.0
    fy{i} = -ca * alpha
    if fy{i} > cap:
        fy{i} = cap
    elif fy{i} < -cap:
        fy{i} = -cap"""

_STAGE_SRC = """{wheels}
    c = cos({p})
    s = sin({p})
    kX{k} = {u} * c - {v} * s
    kY{k} = {u} * s + {v} * c
    kp{k} = {r}
    ku{k} = (fx1 + fx2 + fx3 + fx4) * inv_m + {v} * {r}
    kv{k} = (fy1 + fy2 + fy3 + fy4) * inv_m - {u} * {r}
    kr{k} = (x1 * fy1 - y1 * fx1 + x2 * fy2 - y2 * fx2 + x3 * fy3 - y3 * fx3 + x4 * fy4 - y4 * fx4) * inv_iz
{rates}"""

_RATE_SRC = """
    d = (cmd{i} - {t}) * inv_tm
    kt{i}{k} = rmax if d > rmax else (-rmax if d < -rmax else d)"""


def _flat_rk4(**consts):
    """rk4(x, tc, dt) of _kernel, generated once from the stage template above."""
    names = ("p", "u", "v", "r", "t1", "t2", "t3", "t4")
    keys = ("kp", "ku", "kv", "kr", "kt1", "kt2", "kt3", "kt4")
    lines = ["def rk4(x, tc, dt):",
             "    X, Y, p, u, v, r, t1, t2, t3, t4 = x",
             "    h2 = 0.5 * dt"]
    for i in range(1, 5):  # the command clip of mrate: the same every stage
        lines += [f"    cmd{i} = tc[{i - 1}]", f"    if cmd{i} > tmax:", f"        cmd{i} = tmax",
                  f"    elif cmd{i} < -tmax:", f"        cmd{i} = -tmax"]
    for k, (h, src) in enumerate(((None, None), ("h2", 1), ("h2", 2), ("dt", 3)), start=1):
        if h is None:
            st = dict(zip(names, names))
        else:  # stage state x + h * k_prev (only the components the derivative reads)
            st = {}
            for nm, key in zip(names, keys):
                st[nm] = f"s{nm}{k}"
                lines.append(f"    s{nm}{k} = {nm} + {h} * {key}{src}")
        wheels = "".join(_WHEEL_SRC.format(i=i, u=st["u"], v=st["v"], r=st["r"], t=st[f"t{i}"]) for i in range(1, 5))
        rates = "".join(_RATE_SRC.format(i=i, t=st[f"t{i}"], k=k) for i in range(1, 5))
        lines.append(_STAGE_SRC.format(wheels=wheels, rates=rates, k=k, p=st["p"], u=st["u"], v=st["v"], r=st["r"]))
    lines.append("    h6 = dt / 6.0")
    outs = []
    for nm, key in zip(("X", "Y") + names, ("kX", "kY") + keys):
        lines.append(f"    n_{nm} = {nm} + h6 * ({key}1 + 2.0 * {key}2 + 2.0 * {key}3 + {key}4)")
        outs.append(f"n_{nm}")
    for i in range(1, 5):
        lines += [f"    if n_t{i} > tmax:", f"        n_t{i} = tmax", f"    elif n_t{i} < -tmax:", f"        n_t{i} = -tmax"]
    lines.append(f"    return [{', '.join(outs)}]")
    ns = dict(consts, atan2=math.atan2, sqrt=math.sqrt, cos=math.cos, sin=math.sin)
    exec("\n".join(lines), ns)
    return ns["rk4"]


def _kernel_of(p: VehicleParams):
    """Derivative and RK4 closures with every parameter bound to a local.

    The lockstep target (>= 20x real time with a 1 kHz plant) leaves ~50 us
    per plant step for everything; attribute lookups and helper calls in the
    four-wheel loop cost more than the arithmetic, so the hot path is written
    out flat here. Its result is identical to tire_forces/body_accel/
    motor_rate (tests/test_model.py checks it). The RK4 step is generated
    from one stage template (_flat_rk4): no call, list or zip per stage.
    """
    k = _KERNELS.get(p)
    if k is not None:
        return k
    fmax = p.mu * p.Fz
    fxmax = p.eta * fmax
    fmax2 = fmax * fmax
    inv_rw = 1.0 / p.Rw
    ca = p.C_alpha
    veps = p.v_eps
    inv_m = 1.0 / p.m
    inv_iz = 1.0 / p.Iz
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = p.wheel_xy
    tmax = p.tau_max
    inv_tm = 1.0 / p.T_m
    rmax = p.taudot_max
    atan2 = math.atan2
    sqrt = math.sqrt
    cos = math.cos
    sin = math.sin

    def wheel(ui, vi, tau):
        a = ui if ui >= 0.0 else -ui
        alpha = atan2(vi, a if a > veps else veps)
        fx = tau * inv_rw
        if fx > fxmax:
            fx = fxmax
        elif fx < -fxmax:
            fx = -fxmax
        c2 = fmax2 - fx * fx
        cap = sqrt(c2) if c2 > 0.0 else 0.0
        fy = -ca * alpha
        if fy > cap:
            fy = cap
        elif fy < -cap:
            fy = -cap
        return fx, fy

    def mrate(tau, tc):
        if tc > tmax:
            tc = tmax
        elif tc < -tmax:
            tc = -tmax
        d = (tc - tau) * inv_tm
        return rmax if d > rmax else (-rmax if d < -rmax else d)

    def deriv(x, tc):
        psi, u, v, r = x[2], x[3], x[4], x[5]
        t1, t2, t3, t4 = x[6], x[7], x[8], x[9]
        fx1, fy1 = wheel(u - r * y1, v + r * x1, t1)
        fx2, fy2 = wheel(u - r * y2, v + r * x2, t2)
        fx3, fy3 = wheel(u - r * y3, v + r * x3, t3)
        fx4, fy4 = wheel(u - r * y4, v + r * x4, t4)
        mz = x1 * fy1 - y1 * fx1 + x2 * fy2 - y2 * fx2 + x3 * fy3 - y3 * fx3 + x4 * fy4 - y4 * fx4
        c, s = cos(psi), sin(psi)
        return [
            u * c - v * s,
            u * s + v * c,
            r,
            (fx1 + fx2 + fx3 + fx4) * inv_m + v * r,
            (fy1 + fy2 + fy3 + fy4) * inv_m - u * r,
            mz * inv_iz,
            mrate(t1, tc[0]),
            mrate(t2, tc[1]),
            mrate(t3, tc[2]),
            mrate(t4, tc[3]),
        ]

    rk4 = _flat_rk4(fmax2=fmax2, fxmax=fxmax, inv_rw=inv_rw, ca=ca, veps=veps, inv_m=inv_m, inv_iz=inv_iz,
                    x1=x1, y1=y1, x2=x2, y2=y2, x3=x3, y3=y3, x4=x4, y4=y4, tmax=tmax, inv_tm=inv_tm, rmax=rmax)

    _KERNELS[p] = (deriv, rk4)
    return deriv, rk4


def sideslip(u: float, v: float) -> float:
    """beta = atan2(v, u) (paper eq. sideslip)."""
    return math.atan2(v, u)


# ---------------------------------------------------------------- numpy form
def _wheel_arrays(p: VehicleParams):
    xy = np.array(p.wheel_xy)
    return xy[:, 0], xy[:, 1]


def tire_forces_batch(p: VehicleParams, u, v, r, tau):
    """Vectorised tire_forces: u, v, r shape (N,), tau shape (N, 4)."""
    xi, yi = _wheel_arrays(p)
    u = np.asarray(u, float)[:, None]
    v = np.asarray(v, float)[:, None]
    r = np.asarray(r, float)[:, None]
    ui = u - r * yi
    vi = v + r * xi
    alpha = np.arctan2(vi, np.maximum(np.abs(ui), p.v_eps))
    fmax = p.mu * p.Fz
    Fx = np.clip(np.asarray(tau, float) / p.Rw, -p.eta * fmax, p.eta * fmax)
    cap = np.sqrt(np.maximum(fmax * fmax - Fx * Fx, 0.0))
    Fy = np.clip(-p.C_alpha * alpha, -cap, cap)
    return Fx, Fy


def body_accel_batch(p: VehicleParams, u, v, r, tau):
    """Vectorised body_accel: returns du, dv, dr, ax, ay each shape (N,)."""
    xi, yi = _wheel_arrays(p)
    Fx, Fy = tire_forces_batch(p, u, v, r, tau)
    ax = Fx.sum(axis=1) / p.m
    ay = Fy.sum(axis=1) / p.m
    mz = (Fy * xi - Fx * yi).sum(axis=1)
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    r = np.asarray(r, float)
    return ax + v * r, ay - u * r, mz / p.Iz, ax, ay


def derivatives_batch(p: VehicleParams, x: np.ndarray, tau_cmd: np.ndarray) -> np.ndarray:
    """dx/dt for N states at once: x shape (N, 10), tau_cmd shape (N, 4) or (4,)."""
    x = np.atleast_2d(np.asarray(x, float))
    psi, u, v, r = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
    tau = x[:, 6:10]
    du, dv, dr, _, _ = body_accel_batch(p, u, v, r, tau)
    tc = np.clip(np.broadcast_to(tau_cmd, tau.shape), -p.tau_max, p.tau_max)
    dtau = np.clip((tc - tau) / p.T_m, -p.taudot_max, p.taudot_max)
    c, s = np.cos(psi), np.sin(psi)
    out = np.empty_like(x)
    out[:, 0] = u * c - v * s
    out[:, 1] = u * s + v * c
    out[:, 2] = r
    out[:, 3] = du
    out[:, 4] = dv
    out[:, 5] = dr
    out[:, 6:10] = dtau
    return out


def rk4_step_batch(p: VehicleParams, x: np.ndarray, tau_cmd: np.ndarray, dt: float) -> np.ndarray:
    """RK4 for N states at once (same result as rk4_step row by row)."""
    x = np.atleast_2d(np.asarray(x, float))
    k1 = derivatives_batch(p, x, tau_cmd)
    k2 = derivatives_batch(p, x + 0.5 * dt * k1, tau_cmd)
    k3 = derivatives_batch(p, x + 0.5 * dt * k2, tau_cmd)
    k4 = derivatives_batch(p, x + dt * k3, tau_cmd)
    out = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[:, 6:10] = np.clip(out[:, 6:10], -p.tau_max, p.tau_max)
    return out
