"""Lockstep simulation without CAN: plant at 1 kHz, controller at 200 Hz, one simulated clock.

This is the reference loop of issue 2; the CAN runner (hil/can_lockstep.py)
runs the same controller through real frames and must reproduce it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from vehicle_agent import controller as ctl
from vehicle_agent.params import SIM, VehicleParams

from .metrics import RunSeries
from .plant import Plant
from .sensors import NoiseParams, SimSensors


@dataclass(frozen=True)
class SimConfig:
    plant_hz: int = 1000
    control_hz: int = 200
    seed: int = 0
    noise: NoiseParams = field(default_factory=NoiseParams)
    params: VehicleParams = SIM  # controller's model
    plant_params: Optional[VehicleParams] = None  # truth; defaults to params

    @property
    def substeps(self) -> int:
        if self.plant_hz % self.control_hz:
            raise ValueError("plant_hz must be a multiple of control_hz")
        return self.plant_hz // self.control_hz


@dataclass
class Record:
    t: float
    x: list
    tau_cmd: tuple
    phase: str
    ref: tuple
    u_m: float
    r_m: float
    ax_m: float
    ay_m: float


BETA_SIGMA = 0.0035  # rad (0.2 deg): the robust hold's sideslip "estimate" here is the truth plus this noise


def run(plan: ctl.Plan, cp: ctl.ControllerParams, cfg: SimConfig = SimConfig(),
        on_record: Optional[Callable[[Record], None]] = None, max_time: float | None = None,
        robust=None) -> list[Record]:
    """Run `plan` to completion (or max_time) and return one record per control period.

    robust = (RobustParams, designs) flies vehicle_agent.robust_hold instead of the paper's law. There is
    no estimator in this loop, so it reads the true sideslip plus BETA_SIGMA noise (a second generator
    seeded from cfg.seed: the paper's runs keep their noise stream bit for bit)."""
    plant = Plant(cfg.plant_params or cfg.params)
    sens = SimSensors(cfg.noise, cfg.seed)
    dt_c = 1.0 / cfg.control_hz
    dt_p = 1.0 / cfg.plant_hz
    n_sub = cfg.substeps
    cs = ctl.ControllerState()
    if robust is not None:
        from vehicle_agent import robust_hold

        rp, designs = robust
        rs = robust_hold.start(plan)
        beta_rng = np.random.default_rng([cfg.seed, 12])
        beta_sd = BETA_SIGMA if cfg.noise.u_sigma > 0 else 0.0
    recs: list[Record] = []
    total = sum(s.duration for s in plan.segments) if max_time is None else max_time
    n_steps = int(round(total / dt_c))
    for k in range(n_steps):
        t = k * dt_c
        x = plant.x
        ax, ay = plant.accel()
        u_m, r_m, ax_m, ay_m = sens.measure(x[3], x[5], ax, ay)
        if robust is None:
            cs, tau_cmd = ctl.step(cp, plan, cs, ctl.Measurement(u_m, r_m), dt_c)
            ref = ctl.reference(plan, cs)
        else:
            b_m = math.atan2(x[4], x[3]) + beta_sd * beta_rng.standard_normal()
            rs, tau_cmd = robust_hold.step(rp, cp, designs, rs, ctl.Measurement(u_m, r_m, b_m, BETA_SIGMA), dt_c)
            cs, ref = rs.inner, robust_hold.reference(rs)
        rec = Record(t, list(x), tau_cmd, ctl.phase(plan, cs), ref, u_m, r_m, ax_m, ay_m)
        recs.append(rec)
        if on_record:
            on_record(rec)
        if cs.done:
            break
        for _ in range(n_sub):
            plant.step(tau_cmd, dt_p)
    return recs


def series(recs: list[Record]) -> RunSeries:
    X = np.array([r.x for r in recs])
    return RunSeries(
        t=np.array([r.t for r in recs]),
        phase=[r.phase for r in recs],
        ref_u=np.array([r.ref[0] for r in recs]),
        ref_beta=np.array([r.ref[1] for r in recs]),
        ref_r=np.array([r.ref[2] for r in recs]),
        u=X[:, 3], beta=np.arctan2(X[:, 4], X[:, 3]), r=X[:, 5],
        tau=X[:, 6:10], tau_cmd=np.array([r.tau_cmd for r in recs]),
    )
