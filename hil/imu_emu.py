"""The project's IMU node on CAN: truth rates and specific forces, plus noise, bias and latency.

Modes:
- "ideal": truth quantised to the frame resolution only;
- "default": white noise at the sigmas of issue 2 (gyro 0.0015 rad/s,
  accelerometers 0.02 m/s^2), no bias -- the "bias-corrected" sensor the
  paper's controller assumes;
- "realistic": the default white noise plus what a MEMS IMU of the paper's
  resolution class (0.004 deg/s, 0.09 mg) really adds: a constant turn-on
  bias and a bias random walk on every axis. This is what makes the
  paper's integrator drift, so the estimator comparison is honest.
Latency delays every sample by a fixed time (a FIFO), as a filtered sensor
and the node's own scheduling would.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol import imu_node

G = 9.81
_GYRO_SAT = int(imu_node.ImuFlags.GYRO_SATURATED)
_ACCEL_SAT = int(imu_node.ImuFlags.ACCEL_SATURATED)


@dataclass(frozen=True)
class ImuEmuConfig:
    rate_hz: float = 200.0
    gyro_sigma: float = 0.0015  # rad/s, white
    accel_sigma: float = 0.02  # m/s^2, white
    gyro_bias0: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s, turn-on bias
    accel_bias0: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s^2
    gyro_bias_rw: float = 0.0  # rad/s/sqrt(s)
    accel_bias_rw: float = 0.0  # m/s^2/sqrt(s)
    latency_s: float = 0.0

    @staticmethod
    def mode(name: str, latency_s: float = 0.0) -> "ImuEmuConfig":
        if name == "ideal":
            return ImuEmuConfig(gyro_sigma=0.0, accel_sigma=0.0, latency_s=latency_s)
        if name == "default":
            return ImuEmuConfig(latency_s=latency_s)
        if name == "realistic":
            # turn-on bias ~0.3 deg/s and ~5 mg, random walks of consumer MEMS parts
            return ImuEmuConfig(gyro_bias0=(0.004, -0.003, 0.006), accel_bias0=(0.05, -0.04, 0.03),
                                gyro_bias_rw=2e-4, accel_bias_rw=2e-3, latency_s=latency_s)
        raise ValueError(f"unknown IMU mode {name!r}; known: ideal, default, realistic")


class ImuEmulator:
    def __init__(self, cfg: ImuEmuConfig, rng: np.random.Generator, t0: float = 0.0):
        self.cfg = cfg
        self.rng = rng
        self.counter = 0
        self.gyro_bias = np.array(cfg.gyro_bias0, float)
        self.accel_bias = np.array(cfg.accel_bias0, float)
        self._next = t0
        self._fifo: deque = deque()
        self.period = 1.0 / cfg.rate_hz
        # fault injection
        self.stale = False  # stop sending (imu-stale)
        self.garbage = False  # corrupt CRCs and jump counters (imu-garbage)
        self.n_good = 0  # samples released intact / corrupted (the fault matrix's truth-side timing)
        self.n_bad = 0

    def due(self, t: float) -> bool:
        """True if tick(t) has work: a sample to take or a delayed one to release."""
        return t + 1e-9 >= self._next or bool(self._fifo and self._fifo[0][0] <= t + 1e-9)

    def tick(self, t: float, r: float, ax: float, ay: float) -> list[tuple[int, bytes]]:
        """Sample truth when due, and return the frames whose latency has elapsed."""
        c = self.cfg
        if t + 1e-9 >= self._next:
            self._next += self.period
            if c.gyro_bias_rw:
                self.gyro_bias += c.gyro_bias_rw * math.sqrt(self.period) * self.rng.standard_normal(3)
            if c.accel_bias_rw:
                self.accel_bias += c.accel_bias_rw * math.sqrt(self.period) * self.rng.standard_normal(3)
            n0, n1, n2, n3, n4, n5 = self.rng.standard_normal(6).tolist()
            # (truth + bias) + sigma * noise per axis: the float64 arithmetic numpy's vector form did
            gb0, gb1, gb2 = self.gyro_bias.tolist()
            ab0, ab1, ab2 = self.accel_bias.tolist()
            gs, as_ = c.gyro_sigma, c.accel_sigma
            gyro = ((0.0 + gb0) + gs * n0, (0.0 + gb1) + gs * n1, (r + gb2) + gs * n2)
            acc = ((ax + ab0) + as_ * n3, (ay + ab1) + as_ * n4, (G + ab2) + as_ * n5)
            gyro, fg = imu_node.clamp_axes(gyro, imu_node.GYRO_LSB)
            acc, fa = imu_node.clamp_axes(acc, imu_node.ACCEL_LSB)
            flags = (_GYRO_SAT if fg else 0) | (_ACCEL_SAT if fa else 0)
            k = self.counter
            self.counter = (k + 1) & 0xFF
            frames = imu_node.sample_payloads(k, gyro, acc, flags, int(t * 1e6) & 0xFFFF)
            good = not self.garbage
            if not good:
                frames = self._corrupt(frames)
            if not self.stale:
                self._fifo.append((t + c.latency_s, frames, good))
        out: list[tuple[int, bytes]] = []
        while self._fifo and self._fifo[0][0] <= t + 1e-9:
            _, frames, good = self._fifo.popleft()
            out.extend(frames)
            if good:
                self.n_good += 1
            else:
                self.n_bad += 1
        return out

    def _corrupt(self, frames):
        """Flip a payload bit (CRC mismatch) and skip counters, as a failing node would."""
        self.counter = (self.counter + 3) & 0xFF
        (i0, d0), rest = frames[0], frames[1:]
        d0 = bytes([d0[0] ^ 0x01]) + d0[1:]
        return [(i0, d0)] + rest
