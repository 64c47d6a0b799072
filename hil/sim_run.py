"""`hil sim`: the lockstep simulation without CAN, written to MCAP."""
from __future__ import annotations

import sys
from dataclasses import replace
from typing import Optional

from protocol import messages as msg
from vehicle_agent import manoeuvres
from vehicle_agent.params import SIM, VehicleParams

from . import lockstep
from .runlog import RunLog
from .sensors import NoiseParams


def run_sim(scenario: str, out: str, seed: int = 0, noise: bool = True, vehicle_id: str = "car0",
            params: VehicleParams = SIM, plant_params: Optional[VehicleParams] = None,
            control_hz: int = 200, plant_hz: int = 1000, progress=None, **plan_over):
    cfg = manoeuvres.load_params_file()
    plan = manoeuvres.plan(scenario, cfg, params, **plan_over)
    cp = manoeuvres.controller_params(cfg, params)
    sc = lockstep.SimConfig(plant_hz=plant_hz, control_hz=control_hz, seed=seed,
                            noise=NoiseParams() if noise else NoiseParams.off(),
                            params=params, plant_params=plant_params)
    log = RunLog(out, vehicle_id, metadata={"scenario": scenario, "seed": seed, "noise": noise,
                                            "runner": "hil sim (lockstep, no CAN)", "profile": params.name,
                                            "control_hz": control_hz, "plant_hz": plant_hz})
    total = sum(s.duration for s in plan.segments)
    next_tick = [0.0]

    def on_record(rec: lockstep.Record) -> None:
        t_ns = int(round(rec.t * 1e9))
        log.truth(t_ns, rec.x, rec.tau_cmd)
        u, b, r = rec.ref
        log.telemetry(msg.State(t_ns=t_ns, seq=log.seq("state"), phase=rec.phase, ref=msg.Ref(u=u, beta=b, r=r),
                                u=rec.u_m, r=rec.r_m, beta_est=None, beta_std=None, beta_int=None,
                                u_est=None, v_est=None, r_est=None, X=None, Y=None, psi=None,
                                safety_state="running"))
        log.telemetry(msg.TorqueCmd(t_ns=t_ns, seq=log.seq("torque_cmd"), tau=list(rec.tau_cmd)))
        if progress and rec.t >= next_tick[0]:
            progress(rec.t, total)
            next_tick[0] += 5.0

    try:
        recs = lockstep.run(plan, cp, sc, on_record=on_record)
    finally:
        log.close()
    return recs
