"""Closed-loop rerun (`hil replay --closed-loop`): the logged run flown again with the replay's agent."""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from typing import Optional

from .config import ReplayOptions, _controller_file, _parse_faults, _profile, agent_config, plant_config
from .log import STATE_KEYS, ReplayError, ReplayLog
from .readers import read_mcap


@dataclass
class ClosedLoopResult:
    """The logged run flown again with the replay's agent options (same seed, faults, commands' times)."""

    path: str
    out: str
    logged: dict  # hil.report tables (metrics.table + estimator errors)
    rerun: dict
    truth_first_diff_ns: Optional[int]  # first truth sample that differs from the log (None: identical)
    window_s: float

    def format(self) -> str:
        L = [f"closed-loop rerun of {self.path} (same seed and faults, the replay's agent) -> {self.out}"]
        t = self.truth_first_diff_ns
        L.append("  truth identical to the log" if t is None else f"  truth first differs at t = {t / 1e9:.3f} s")
        L.append(f"  hold phases after a {self.window_s:g} s settling window:")
        L.append(f"  {'metric':<22}{'logged':>10}{'rerun':>10}{'delta':>10}")
        rows = [("yaw rate rmse [rad/s]", "yaw_rate_rmse"), ("yaw rate max [rad/s]", "yaw_rate_max"),
                ("sideslip rmse [deg]", "beta_rmse_deg"), ("sideslip max [deg]", "beta_max_deg"),
                ("velocity rmse [m/s]", "u_rmse"), ("velocity max [m/s]", "u_max")]
        for name, k in rows:
            a, b = self.logged.get(k), self.rerun.get(k)
            if a is not None and b is not None:
                L.append(f"  {name:<22}{a:>10.4f}{b:>10.4f}{b - a:>+10.4f}")
        for i, w in enumerate(("FL", "FR", "RL", "RR")):
            a, b = self.logged["torque_rmse"][i], self.rerun["torque_rmse"][i]
            L.append(f"  {'torque rmse ' + w + ' [N m]':<22}{a:>10.4f}{b:>10.4f}{b - a:>+10.4f}")
        return "\n".join(L)


def run_config_from_log(log: ReplayLog, opts: Optional[ReplayOptions] = None):
    """The RunConfig that made an MCAP log, from its metadata and its commands' times."""
    from ..can_lockstep import RunConfig

    if log.kind != "mcap" or not log.truth:
        raise ReplayError("a closed-loop rerun needs an MCAP run log with truth (hil run / LockstepRun)")
    meta = log.meta
    missing = [k for k in ("scenario", "seed") if k not in meta]
    if missing:
        raise ReplayError(f"a closed-loop rerun needs the metadata keys {missing}")
    cfg, _ = agent_config(log, opts or ReplayOptions())
    cc = plant_config(log)
    p = _profile(log)
    first = {}
    hb = []
    for t, v, _ in log.commands:
        first.setdefault(v, t)
        if v == "heartbeat":
            hb.append(t)
    scen = meta["scenario"]
    if "arm" not in first or scen not in first:
        raise ReplayError(f"the log has no arm / {scen} command: cannot tell when the run armed and started")
    hb_hz = 1e9 / (hb[1] - hb[0]) if len(hb) > 1 else 10.0
    return RunConfig(scenario=scen, seed=int(meta["seed"]), vehicle_id=log.vehicle_id,
                     control_hz=cfg["control_hz"], plant_hz=cc.plant_hz, imu=meta.get("imu", "default"),
                     imu_latency_s=float(meta.get("imu_latency_s", 0.0)), params=p,
                     plant_params=cc.params if cc.params != p else None, estimator=cfg["estimator"],
                     controller=cfg["controller"],
                     heartbeat_hz=hb_hz, arm_at=first["arm"] / 1e9, start_at=first[scen] / 1e9,
                     faults=_parse_faults(meta), plan_overrides=dict(cfg["plan_overrides"]))


def closed_loop_rerun(log: ReplayLog, opts: Optional[ReplayOptions] = None, out: Optional[str] = None,
                      window_s: float = 1.0) -> ClosedLoopResult:
    """Fly the logged run again, closed loop, with the replay's agent (e.g. a changed controller).

    RunConfig has no controller file, so the runner's agent is swapped for
    one built with the replay's options before the run starts."""
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.manoeuvres import ParamsError

    from .. import report as rep
    from ..can_lockstep import LockstepRun

    opts = opts or ReplayOptions()
    rc = run_config_from_log(log, opts)
    cfg, _ = agent_config(log, opts)
    if not out:
        fd, out = tempfile.mkstemp(prefix="replay-rerun-", suffix=".mcap")
        os.close(fd)
    cfile, tmp = _controller_file(opts)
    try:
        run = LockstepRun(rc, out=out)
        try:
            run.agent = Agent(AgentConfig(vehicle_id=rc.vehicle_id, control_hz=rc.control_hz, params=rc.params,
                                          estimator=rc.estimator, controller=rc.controller,
                                          plan_overrides=tuple(rc.plan_overrides.items()),
                                          controller_file=cfile, safety_file=opts.safety_file),
                              run.io, run.link, run.clock)
        except (ParamsError, ValueError, TypeError, KeyError) as e:
            run.log.close()
            raise ReplayError(f"cannot build the agent with these parameters: {e}") from None
        # same length as the logged run: the tail absorbs any change of the plan's duration
        plan = run.agent.plans[rc.scenario]
        n_log = len(log.truth)
        run.rc = rc.__class__(**{**rc.__dict__, "tail_s": n_log / rc.control_hz - rc.start_at
                                 - sum(sg.duration for sg in plan.segments), "end_when_over": False})
        run.run()
    finally:
        if tmp:
            os.unlink(tmp)
    new = read_mcap(out, log.vehicle_id)
    diff = next((int(a["t_ns"]) for a, b in zip(log.truth, new.truth)
                 if any(a[k] != b[k] for k in (*STATE_KEYS, "tau"))), None)
    try:
        tabs = [rep.report(pth, window_s=window_s, vehicle_id=log.vehicle_id)[1] for pth in (log.path, out)]
    except ValueError as e:
        raise ReplayError(f"closed-loop rerun written to {out}, but no table: {e} (try a shorter --window)") from None
    return ClosedLoopResult(log.path, out, tabs[0], tabs[1], diff, window_s)
