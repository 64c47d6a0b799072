"""`hil sim`: the lockstep simulation without CAN, written to MCAP."""
from __future__ import annotations

from typing import Optional

from protocol import messages as msg
from vehicle_agent import manoeuvres
from vehicle_agent.params import SIM, VehicleParams

from . import lockstep
from .runlog import RunLog, car_metadata
from .sensors import NoiseParams
from protocol.timebase import to_ns


def run_sim(scenario: str, out: str, seed: int = 0, noise: bool = True, vehicle_id: str = "car0",
            params: VehicleParams = SIM, plant_params: Optional[VehicleParams] = None,
            control_hz: int = 200, plant_hz: int = 1000, progress=None, controller: str = "robust", **plan_over):
    cfg = manoeuvres.load_params_file()
    plan = manoeuvres.plan(scenario, cfg, params, **plan_over)
    cp = manoeuvres.controller_params(cfg, params)
    robust = None
    if controller == "robust":
        from vehicle_agent import design_cache, robust_hold

        rp = robust_hold.robust_params(cfg)
        robust = (rp, design_cache.design_plan(plan, params, rp, 1.0 / control_hz))
    elif controller != "paper":
        raise ValueError(f"controller {controller!r}: must be robust or paper")
    sc = lockstep.SimConfig(plant_hz=plant_hz, control_hz=control_hz, seed=seed,
                            noise=NoiseParams() if noise else NoiseParams.off(),
                            params=params, plant_params=plant_params)
    log = RunLog(out, vehicle_id, metadata={"scenario": scenario, "seed": seed, "noise": noise,
                                            "runner": "hil sim (lockstep, no CAN)", "profile": params.name,
                                            "control_hz": control_hz, "plant_hz": plant_hz,
                                            "controller": controller,
                                            **car_metadata(params, plant_params)})
    total = sum(s.duration for s in plan.segments)
    next_tick = [0.0]
    State, TorqueCmd, Ref = msg.State, msg.TorqueCmd, msg.Ref
    state_json, torque_json = State.json_bytes, TorqueCmd.json_bytes

    def on_record(rec: lockstep.Record) -> None:
        t_ns = to_ns(rec.t)
        tau = [float(t) for t in rec.tau_cmd]  # Python floats: msgspec writes them natively, numpy scalars
        log.truth(t_ns, rec.x, tau)            # would each take its enc_hook (a fifth of hil sim's CPU)
        u, b, r = (float(v) for v in rec.ref)
        # the bytes of State(...).encode() / TorqueCmd(...).encode()
        seq = log.seq("state")
        log.telemetry_json(State, state_json(t_ns, seq, rec.phase, Ref(u, b, r), float(rec.u_m), float(rec.r_m), None,
                                             None, None, None, None, None, None, None, None, "running"), t_ns, seq)
        seq = log.seq("torque_cmd")
        log.telemetry_json(TorqueCmd, torque_json(t_ns, seq, tau), t_ns, seq)
        if progress and rec.t >= next_tick[0]:
            progress(rec.t, total)
            next_tick[0] += 5.0

    try:
        recs = lockstep.run(plan, cp, sc, on_record=on_record, robust=robust)
    finally:
        log.close()
    return recs
