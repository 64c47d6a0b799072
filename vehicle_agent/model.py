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
from .sat import sat

N_STATE = 10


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
        Fx = sat(tau[i] / p.Rw, fxmax)
        cap = math.sqrt(max(fmax * fmax - Fx * Fx, 0.0))
        fx[i] = Fx
        fy[i] = sat(-p.C_alpha * alpha, cap)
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
    tc = sat(tau_cmd, p.tau_max)
    return sat((tc - tau) / p.T_m, p.taudot_max)


def derivatives(p: VehicleParams, x: Sequence[float], tau_cmd: Sequence[float]) -> list[float]:
    """dx/dt of the full 10-state model (paper eqs. kinematics .. motor_lag), term by term."""
    psi, u, v, r = x[2], x[3], x[4], x[5]
    du, dv, dr, _, _ = body_accel(p, u, v, r, x[6:10])
    c, s = math.cos(psi), math.sin(psi)
    return [u * c - v * s, u * s + v * c, r, du, dv, dr] + [motor_rate(p, x[6 + i], tau_cmd[i]) for i in range(4)]


def rk4_step(p: VehicleParams, x: Sequence[float], tau_cmd: Sequence[float], dt: float) -> list[float]:
    """One fixed RK4 step; torques are clipped to |tau| <= tau_max afterwards (motor_limit).

    This is the readable reference. The plant integrates with the compiled
    kernel (vehicle_agent/model_kernel.py, the one fast form of this step);
    tests/test_model.py holds the two together.
    """
    x = list(x)
    k1 = derivatives(p, x, tau_cmd)
    k2 = derivatives(p, [xi + 0.5 * dt * ki for xi, ki in zip(x, k1)], tau_cmd)
    k3 = derivatives(p, [xi + 0.5 * dt * ki for xi, ki in zip(x, k2)], tau_cmd)
    k4 = derivatives(p, [xi + dt * ki for xi, ki in zip(x, k3)], tau_cmd)
    out = [xi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
    for i in range(6, 10):
        out[i] = sat(out[i], p.tau_max)
    return out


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
