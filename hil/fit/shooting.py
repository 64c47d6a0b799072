"""The residuals `hil fit` minimises: multiple shooting over short windows of the car's own log.

Each window (default 0.5 s) starts from a state whose u, v, r are free (the lateral speed v is never
measured) and whose wheel torques are the measured ones; from there the agent's own model
(vehicle_agent.model_kernel.rk4: the plant's compiled RK4, bit for bit model.rk4_step) integrates
under the logged torque commands, each held for one control period, as the motor controllers hold
them. Short windows keep an open-loop-unstable drift from running away from the data, so the cost
stays smooth in the parameters.

Residuals, each divided by its channel's noise level (`Sigmas`), at every sample of every window:

    omega_i - (u - r y_i) / R_w        4 wheel speeds (the model has no longitudinal slip)
    gyro_z - (r + b_g)                 the IMU's yaw rate and its bias (one per log)
    a_x - (a_x,model + b_ax)           specific force at the CoM, when the log has the IMU's frames
    a_y - (a_y,model + b_ay)
    tau_meas_i - tau_i                 4 wheel torques: the motor lag T_m from the command

plus a weak prior on every window's start state (it makes a window with nothing to say about v, the
car at rest, well posed without moving anything else). Which parameters move is `free`; the others
stay at the base profile's values.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from vehicle_agent import model_kernel
from vehicle_agent.jit import njit
from vehicle_agent.params import FIELDS, VehicleParams

from .logread import CarLog

# weak prior on each window's start state: sigma of u0, v0, r0 around their initial guesses
PRIOR_SIGMA = (5.0, 5.0, 5.0)
# relative bounds of a free physical parameter around the base value (inside FIELDS' own bounds)
REL_BOUNDS = (0.1, 10.0)
MAX_STEP = 0.0051  # s, longest RK4 step of the shooting integration (one nominal 200 Hz period, with slack)
MAX_GAP = 0.05  # s, a window never spans a longer gap between samples (the car's state is unknown across it)


@njit
def _residuals(k, x0, cmd, starts, lens, dt, max_step, bias, omega, gyro, ax, ay, tau, use_accel, inv_rw, yw, isig,
               out):
    """Scaled residuals (measured - model) / sigma, 11 per sample, in row order, integrating every window.

    dt[i]: time from sample i to the next, over which command i is held (integrated in RK4 steps of at
    most max_step: a late control period on a loaded host is longer, not skipped);
    bias: (W, 3) the window's log's (b_g, b_ax, b_ay); isig: 1/sigma of (omega, gyro, accel, tau);
    a NaN measurement gives a zero residual.
    """
    row = 0
    for w in range(x0.shape[0]):
        u, v, r = x0[w, 0], x0[w, 1], x0[w, 2]
        t1, t2, t3, t4 = x0[w, 3], x0[w, 4], x0[w, 5], x0[w, 6]
        s = starts[w]
        acc = use_accel[w]
        for j in range(lens[w]):
            i = s + j
            o = out[row]
            for q in range(4):
                e = (omega[i, q] - (u - r * yw[q]) * inv_rw) * isig[0]
                o[q] = e if e == e else 0.0
            e = (gyro[i] - (r + bias[w, 0])) * isig[1]
            o[4] = e if e == e else 0.0
            if acc:
                fx, fy = model_kernel.specific_force(u, v, r, t1, t2, t3, t4, k)
                e = (ax[i] - (fx + bias[w, 1])) * isig[2]
                o[5] = e if e == e else 0.0
                e = (ay[i] - (fy + bias[w, 2])) * isig[2]
                o[6] = e if e == e else 0.0
            else:
                o[5] = 0.0
                o[6] = 0.0
            e = (tau[i, 0] - t1) * isig[3]
            o[7] = e if e == e else 0.0
            e = (tau[i, 1] - t2) * isig[3]
            o[8] = e if e == e else 0.0
            e = (tau[i, 2] - t3) * isig[3]
            o[9] = e if e == e else 0.0
            e = (tau[i, 3] - t4) * isig[3]
            o[10] = e if e == e else 0.0
            row += 1
            if j + 1 < lens[w]:
                c = cmd[i]
                m = int(math.ceil(dt[i] / max_step - 1e-9))
                h = dt[i] / m
                for _ in range(m):
                    n = model_kernel.rk4(0.0, 0.0, 0.0, u, v, r, t1, t2, t3, t4, c[0], c[1], c[2], c[3], h, k)
                    u, v, r, t1, t2, t3, t4 = n[3], n[4], n[5], n[6], n[7], n[8], n[9]


@dataclass(frozen=True)
class Sigmas:
    """Noise level of each residual channel (SI units); the fit re-estimates them from its residuals."""

    omega: float = 0.2   # rad/s per wheel (0.01 m/s at the contact point)
    gyro: float = 0.0015  # rad/s
    accel: float = 0.02  # m/s^2
    tau: float = 0.005   # N m

    def as_dict(self) -> dict:
        return {"omega": self.omega, "gyro": self.gyro, "accel": self.accel, "tau": self.tau}


@dataclass
class Windows:
    """Where the shooting windows lie in the concatenated sample arrays."""

    start: np.ndarray  # (W,) int64, first sample
    length: np.ndarray  # (W,) int64
    log: np.ndarray  # (W,) which log

    @property
    def n(self) -> int:
        return len(self.start)


def make_windows(logs: Sequence[CarLog], offsets: Sequence[int], window_s: float, rw: float, min_speed: float = 0.3,
                 dt: float = 0.005) -> Windows:
    """Cut each log's live stretches (axes in closed loop, supervisor running, no gap > MAX_GAP) into windows.

    A stretch's tail shorter than half a window joins the window before it; windows in which the car
    never exceeds min_speed (standing, nothing to learn) are left out, as are samples whose wheel or
    torque feedback is missing.
    """
    L = max(4, int(round(window_s / dt)))
    st, ln, lg = [], [], []
    for li, (log, off) in enumerate(zip(logs, offsets)):
        ok = log.live & np.all(np.isfinite(log.omega), axis=1) & np.all(np.isfinite(log.tau_meas), axis=1) \
            & np.all(np.isfinite(log.tau_cmd), axis=1) & np.isfinite(log.gyro_z)
        ok[:-1] &= np.diff(log.t) <= MAX_GAP  # a sample followed by a gap ends its stretch
        speed = np.abs(log.omega.mean(axis=1))
        i, n = 0, log.n
        while i < n:
            if not ok[i]:
                i += 1
                continue
            j = i
            while j < n and ok[j]:
                j += 1
            # stretch [i, j): windows of L, the last one taking a short tail
            a = i
            while a < j:
                b = min(a + L, j)
                if j - b < L // 2:
                    b = j
                if b - a >= 4 and np.max(speed[a:b]) * rw > min_speed:
                    st.append(off + a)
                    ln.append(b - a)
                    lg.append(li)
                a = b
            i = j
    return Windows(np.array(st, np.int64), np.array(ln, np.int64), np.array(lg, np.int64))


@dataclass
class Layout:
    """Parameter vector z = [free physical (relative to base) | per-log biases | per-window (u0, v0, r0)]."""

    free: tuple[str, ...]
    n_logs: int
    has_accel: tuple[bool, ...]
    n_windows: int
    bias_index: dict = field(default_factory=dict)  # (log, "g"|"ax"|"ay") -> column

    def __post_init__(self):
        c = len(self.free)
        for li in range(self.n_logs):
            for b in (("g", "ax", "ay") if self.has_accel[li] else ("g",)):
                self.bias_index[(li, b)] = c
                c += 1
        self.n_global = c

    @property
    def n(self) -> int:
        return self.n_global + 3 * self.n_windows

    def window_cols(self, w: int) -> tuple[int, int, int]:
        c = self.n_global + 3 * w
        return c, c + 1, c + 2


class Problem:
    """The least-squares problem of one or more logs: residuals(z), its sparsity, start and bounds."""

    def __init__(self, logs: Sequence[CarLog], base: VehicleParams, free: Sequence[str], window_s: float = 0.5,
                 sigmas: Sigmas = Sigmas()):
        unknown = [f for f in free if f not in FIELDS]
        if unknown:
            raise ValueError(f"cannot fit {', '.join(unknown)}: not a physical field ({', '.join(FIELDS)})")
        self.logs = list(logs)
        self.base = base
        self.free = tuple(free)
        self.sigmas = sigmas
        offs = np.cumsum([0] + [lg.n for lg in self.logs])[:-1]
        self.offsets = offs
        cat = lambda name: np.concatenate([getattr(lg, name) for lg in self.logs])
        self.cmd = np.ascontiguousarray(cat("tau_cmd"), float)
        self.tau_meas = cat("tau_meas")
        self.omega = cat("omega")
        self.gyro = cat("gyro_z")
        self.ax = cat("ax")
        self.ay = cat("ay")
        self.dt = float(np.median(np.diff(self.logs[0].t)))  # nominal period (window length in samples)
        # each sample's time to the next (the last sample of a log is never integrated from)
        self.dts = np.concatenate([np.append(np.diff(lg.t), self.dt) for lg in self.logs])
        self.win = make_windows(self.logs, offs, window_s, base.Rw, dt=self.dt)
        if self.win.n == 0:
            raise ValueError("no stretch of the logs has the car moving under closed-loop torque control")
        self.layout = Layout(self.free, len(self.logs), tuple(lg.has_accel for lg in self.logs), self.win.n)
        w = self.win
        self.rows = np.concatenate([np.arange(s, s + n) for s, n in zip(w.start, w.length)])  # sample per row
        self.row_window = np.repeat(np.arange(w.n), w.length)
        self.row_log = w.log[self.row_window]
        self.n_rows = len(self.rows)
        self._res = np.empty((self.n_rows, 11))
        self._use_accel = np.array([self.layout.has_accel[li] for li in self.win.log])
        self.yw = np.array([y for (_, y) in base.wheel_xy])
        self.accel_rows = np.array([self.layout.has_accel[li] for li in self.row_log])
        self._x0_guess()

    # ------------------------------------------------------------------ parameters
    def params(self, z: np.ndarray) -> VehicleParams:
        kw = {f: float(z[i]) * float(getattr(self.base, f)) for i, f in enumerate(self.free)}
        return self.base.with_(**kw) if kw else self.base

    def _x0_guess(self) -> None:
        """Each window's start: u and r from the wheel speeds (no gyro bias in them), v = 0 (never measured)."""
        s = self.win.start
        p = self.base
        om = self.omega[s]
        u0 = p.Rw * om.mean(axis=1)
        r0 = p.Rw * ((om[:, 1] + om[:, 3]) - (om[:, 0] + om[:, 2])) / (2.0 * p.b)
        self.x0_guess = np.column_stack([u0, np.zeros(self.win.n), r0])

    def z0(self) -> np.ndarray:
        """Start: the base profile, zero biases, each window from its measured u, r and guessed v."""
        L = self.layout
        z = np.zeros(L.n)
        z[:len(self.free)] = 1.0
        z[L.n_global:] = self.x0_guess.ravel()
        return z

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        L = self.layout
        lo = np.full(L.n, -np.inf)
        hi = np.full(L.n, np.inf)
        for i, f in enumerate(self.free):
            b = float(getattr(self.base, f))
            spec = FIELDS[f]
            lo[i] = max(REL_BOUNDS[0], (spec.lo / b) if spec.lo > 0 else 0.0)
            hi[i] = min(REL_BOUNDS[1], spec.hi / b)
        return lo, hi

    def x_scale(self) -> np.ndarray:
        L = self.layout
        xs = np.ones(L.n)
        xs[:len(self.free)] = 0.1
        for (li, b), c in L.bias_index.items():
            xs[c] = self.sigmas.gyro if b == "g" else self.sigmas.accel
        xs[L.n_global:] = 0.1
        return xs

    # ------------------------------------------------------------------ residuals
    def residual_parts(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled residuals (measured - model) per channel at the window samples, NaN where not measured."""
        res = self.residuals(z)[:self.n_rows * 11].reshape(-1, 11)
        sg = self.sigmas
        rows = self.rows
        nan_if = lambda x, missing: np.where(missing, np.nan, x)
        acc = ~self.accel_rows
        return {
            "omega": nan_if(res[:, 0:4] * sg.omega, ~np.isfinite(self.omega[rows])),
            "gyro": nan_if(res[:, 4] * sg.gyro, ~np.isfinite(self.gyro[rows])),
            "ax": nan_if(res[:, 5] * sg.accel, acc | ~np.isfinite(self.ax[rows])),
            "ay": nan_if(res[:, 6] * sg.accel, acc | ~np.isfinite(self.ay[rows])),
            "tau": nan_if(res[:, 7:11] * sg.tau, ~np.isfinite(self.tau_meas[rows])),
        }

    def _x0(self, z: np.ndarray) -> np.ndarray:
        x0 = np.empty((self.win.n, 7))
        x0[:, :3] = z[self.layout.n_global:].reshape(-1, 3)
        x0[:, 3:] = self.tau_meas[self.win.start]
        return x0

    def _window_bias(self, z: np.ndarray) -> np.ndarray:
        b = np.zeros((self.layout.n_logs, 3))
        for (li, name), c in self.layout.bias_index.items():
            b[li, ("g", "ax", "ay").index(name)] = z[c]
        return b[self.win.log]

    def residuals(self, z: np.ndarray) -> np.ndarray:
        """The scaled residual vector: 11 per window sample, then the window-start priors."""
        p = self.params(z)
        sg = self.sigmas
        isig = np.array([1.0 / sg.omega, 1.0 / sg.gyro, 1.0 / sg.accel, 1.0 / sg.tau])
        _residuals(model_kernel.consts(p), self._x0(z), self.cmd, self.win.start, self.win.length, self.dts, MAX_STEP,
                   self._window_bias(z), self.omega, self.gyro, self.ax, self.ay, self.tau_meas, self._use_accel,
                   1.0 / p.Rw, self.yw, isig, self._res)
        prior = (z[self.layout.n_global:].reshape(-1, 3) - self.x0_guess) / np.array(PRIOR_SIGMA)
        return np.concatenate([self._res.ravel(), prior.ravel()])

    def sparsity(self):
        """Which parameter each residual can depend on (scipy groups the finite differences by it)."""
        from scipy.sparse import coo_matrix

        L = self.layout
        nf = len(self.free)
        C = 11
        n_res = self.n_rows * C + 3 * self.win.n
        base = np.arange(self.n_rows) * C
        lag = [i for i, f in enumerate(self.free) if f in ("T_m", "taudot_max", "tau_max")]
        ri, ci = [], []

        def add(rows, cols):
            rows, cols = np.broadcast_arrays(np.asarray(rows), np.asarray(cols))
            ri.append(rows.ravel())
            ci.append(cols.ravel())

        for ch in range(C):
            rr = base + ch
            is_tau = ch >= 7
            for i in range(nf):
                if not is_tau or i in lag:  # the torques depend only on the motor model
                    add(rr, i)
            if not is_tau:
                for k in range(3):
                    add(rr, L.n_global + 3 * self.row_window + k)
        for (li, b), c in L.bias_index.items():
            ch = {"g": 4, "ax": 5, "ay": 6}[b]
            add(base[self.row_log == li] + ch, c)
        add(self.n_rows * C + np.arange(3 * self.win.n), L.n_global + np.arange(3 * self.win.n))
        r = np.concatenate(ri)
        c = np.concatenate(ci)
        return coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n_res, L.n)).tocsr()

    def row_clusters(self) -> np.ndarray:
        """Window index of every residual row (the prior rows belong to their window)."""
        C = 11
        return np.concatenate([np.repeat(self.row_window, C), np.repeat(np.arange(self.win.n), 3)])
