"""KERNEL LAYER: the plant's RK4 step in its fast form (compiled with numba when available).

The readable form of the model is vehicle_agent/model.py (derivatives,
rk4_step); this module is the one place its arithmetic is written again, for
speed, with one entry point (`rk4_inplace`). The plant (hil/plant.py) always
steps through it, compiled or -- with DRIFT_NO_JIT=1 or without numba --
interpreted, and both give the same bits (no fastmath, same libm calls).
tests/test_model.py guards it against the readable form (to 1e-12; the
kernel multiplies by 1/m where the readable form divides by m) and checks
compiled == interpreted bit for bit. Parameters travel as one float64 array,
`consts(p)`, because numba freezes globals at compile time and the
parameters are a runtime choice.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import njit
from .params import VehicleParams

# consts() layout
_FMAX2, _FXMAX, _INV_RW, _CA, _VEPS, _INV_M, _INV_IZ = range(7)
_X1, _Y1, _X2, _Y2, _X3, _Y3, _X4, _Y4 = range(7, 15)
_TMAX, _INV_TM, _RMAX = range(15, 18)
N_CONSTS = 18


def consts(p: VehicleParams) -> np.ndarray:
    """The parameter array of the kernels (inverses precomputed: the step multiplies)."""
    fmax = p.mu * p.Fz
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = p.wheel_xy
    return np.array([fmax * fmax, p.eta * fmax, 1.0 / p.Rw, p.C_alpha, p.v_eps, 1.0 / p.m, 1.0 / p.Iz,
                     x1, y1, x2, y2, x3, y3, x4, y4, p.tau_max, 1.0 / p.T_m, p.taudot_max], dtype=np.float64)


@njit
def _wheel(ui, vi, t, k):
    veps = k[_VEPS]
    fxmax = k[_FXMAX]
    a = ui if ui >= 0.0 else -ui
    alpha = math.atan2(vi, a if a > veps else veps)
    fx = t * k[_INV_RW]
    if fx > fxmax:
        fx = fxmax
    elif fx < -fxmax:
        fx = -fxmax
    cap2 = k[_FMAX2] - fx * fx
    cap = math.sqrt(cap2) if cap2 > 0.0 else 0.0
    fy = -k[_CA] * alpha
    if fy > cap:
        fy = cap
    elif fy < -cap:
        fy = -cap
    return fx, fy


@njit
def _rate(cmd, t, k):
    rmax = k[_RMAX]
    d = (cmd - t) * k[_INV_TM]
    return rmax if d > rmax else (-rmax if d < -rmax else d)


@njit
def _clip_tau(t, tmax):
    if t > tmax:
        return tmax
    if t < -tmax:
        return -tmax
    return t


@njit
def _stage(p, u, v, r, t1, t2, t3, t4, c1, c2, c3, c4, k):
    x1, y1, x2, y2 = k[_X1], k[_Y1], k[_X2], k[_Y2]
    x3, y3, x4, y4 = k[_X3], k[_Y3], k[_X4], k[_Y4]
    fx1, fy1 = _wheel(u - r * y1, v + r * x1, t1, k)
    fx2, fy2 = _wheel(u - r * y2, v + r * x2, t2, k)
    fx3, fy3 = _wheel(u - r * y3, v + r * x3, t3, k)
    fx4, fy4 = _wheel(u - r * y4, v + r * x4, t4, k)
    c = math.cos(p)
    s = math.sin(p)
    kX = u * c - v * s
    kY = u * s + v * c
    ku = (fx1 + fx2 + fx3 + fx4) * k[_INV_M] + v * r
    kv = (fy1 + fy2 + fy3 + fy4) * k[_INV_M] - u * r
    kr = (x1 * fy1 - y1 * fx1 + x2 * fy2 - y2 * fx2 + x3 * fy3 - y3 * fx3 + x4 * fy4 - y4 * fx4) * k[_INV_IZ]
    return (kX, kY, r, ku, kv, kr,
            _rate(c1, t1, k), _rate(c2, t2, k), _rate(c3, t3, k), _rate(c4, t4, k))


@njit
def specific_force(u, v, r, t1, t2, t3, t4, k):
    """(ax, ay) = sum F / m, what an accelerometer at the CoM reads (model.body_accel's ax, ay)."""
    s = _stage(0.0, u, v, r, t1, t2, t3, t4, 0.0, 0.0, 0.0, 0.0, k)
    return s[3] - v * r, s[4] + u * r


@njit
def rk4(X, Y, p, u, v, r, t1, t2, t3, t4, c1, c2, c3, c4, dt, k):
    """One RK4 step of the 10-state model: model.rk4_step's result as a 10-tuple."""
    tmax = k[_TMAX]
    c1 = _clip_tau(c1, tmax)
    c2 = _clip_tau(c2, tmax)
    c3 = _clip_tau(c3, tmax)
    c4 = _clip_tau(c4, tmax)
    h2 = 0.5 * dt
    a = _stage(p, u, v, r, t1, t2, t3, t4, c1, c2, c3, c4, k)
    b = _stage(p + h2 * a[2], u + h2 * a[3], v + h2 * a[4], r + h2 * a[5],
               t1 + h2 * a[6], t2 + h2 * a[7], t3 + h2 * a[8], t4 + h2 * a[9], c1, c2, c3, c4, k)
    c = _stage(p + h2 * b[2], u + h2 * b[3], v + h2 * b[4], r + h2 * b[5],
               t1 + h2 * b[6], t2 + h2 * b[7], t3 + h2 * b[8], t4 + h2 * b[9], c1, c2, c3, c4, k)
    d = _stage(p + dt * c[2], u + dt * c[3], v + dt * c[4], r + dt * c[5],
               t1 + dt * c[6], t2 + dt * c[7], t3 + dt * c[8], t4 + dt * c[9], c1, c2, c3, c4, k)
    h6 = dt / 6.0
    return (X + h6 * (a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0]),
            Y + h6 * (a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1]),
            p + h6 * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2]),
            u + h6 * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3]),
            v + h6 * (a[4] + 2.0 * b[4] + 2.0 * c[4] + d[4]),
            r + h6 * (a[5] + 2.0 * b[5] + 2.0 * c[5] + d[5]),
            _clip_tau(t1 + h6 * (a[6] + 2.0 * b[6] + 2.0 * c[6] + d[6]), tmax),
            _clip_tau(t2 + h6 * (a[7] + 2.0 * b[7] + 2.0 * c[7] + d[7]), tmax),
            _clip_tau(t3 + h6 * (a[8] + 2.0 * b[8] + 2.0 * c[8] + d[8]), tmax),
            _clip_tau(t4 + h6 * (a[9] + 2.0 * b[9] + 2.0 * c[9] + d[9]), tmax))


@njit
def rk4_inplace(x, c, dt, k, n):
    """n RK4 steps of x (float64[10], updated in place) under the commands c (float64[4])."""
    for _ in range(n):
        o = rk4(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9], c[0], c[1], c[2], c[3], dt, k)
        for i in range(10):
            x[i] = o[i]
