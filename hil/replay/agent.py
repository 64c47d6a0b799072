"""Agent replay: the logged received frames and commands fed to a fresh agent; what it sends compared.

Same code and parameters -> byte-identical sent frames; a changed
controller -> the first diverging frame and the torque deltas.
"""
from __future__ import annotations

import math
import os
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Optional

from .config import ReplayOptions, _controller_file, _profile, agent_config
from .log import _SET_INPUT_TORQUE, LoggedFrame, ReplayError, ReplayLog, _step_time, describe_frame
from protocol.timebase import to_ns


@dataclass
class FrameDiff:
    t_ns: int
    index: int  # position among the step's sent frames
    logged: Optional[LoggedFrame]
    replayed: Optional[LoggedFrame]


@dataclass
class AgentReplayResult:
    path: str
    steps: int
    logged_frames: int
    replayed_frames: int
    differing_frames: int
    first: Optional[FrameDiff]
    torque_rms_diff: list[float]  # per wheel FL..RR, motor N m, over steps where both sent a torque
    torque_max_diff: list[float]
    torque_steps_missing: int  # steps with a torque frame on one side only
    state_diff: dict  # first step where phase / safety state differ, max |beta_est| difference
    config: dict
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return self.differing_frames == 0 and self.logged_frames == self.replayed_frames

    def format(self) -> str:
        L = [f"agent replay of {self.path}: {self.steps} control steps, "
             f"{self.logged_frames} logged / {self.replayed_frames} replayed sent frames"]
        L.append("  agent: " + ", ".join(f"{k}={v}" for k, v in self.config.items()))
        L += [f"  note: {n}" for n in self.notes]
        if self.identical:
            L.append("  PASS: every sent frame identical")
            return "\n".join(L)
        L.append(f"  FAIL: {self.differing_frames} sent frames differ")
        f = self.first
        if f is not None:
            L.append(f"  first diverging frame: t = {f.t_ns / 1e9:.3f} s, frame #{f.index} of the step")
            for side, fr in (("logged  ", f.logged), ("replayed", f.replayed)):
                L.append(f"    {side}: {describe_frame(fr)}")
        w = ("FL", "FR", "RL", "RR")
        L.append("  torque command difference (motor N m):  " + "  ".join(
            f"{w[i]} rms {self.torque_rms_diff[i]:.4f} max {self.torque_max_diff[i]:.4f}" for i in range(4)))
        if self.torque_steps_missing:
            L.append(f"  steps with a torque frame on one side only: {self.torque_steps_missing}")
        sd = self.state_diff
        for k in ("phase", "safety_state"):
            if sd.get(k):
                t, a, b = sd[k]
                L.append(f"  {k} first differs at t = {t / 1e9:.3f} s: logged {a!r}, replayed {b!r}")
        if sd.get("beta_est_max_diff") is not None:
            L.append(f"  max |beta_est difference|: {math.degrees(sd['beta_est_max_diff']):.4f} deg")
        return "\n".join(L)


def agent_replay(log: ReplayLog, opts: Optional[ReplayOptions] = None) -> AgentReplayResult:
    """Feed the logged received frames and commands to a fresh agent; compare what it sends."""
    import can

    from hil.can_lockstep import LockstepLink
    from vehicle_agent.can_io import CanIO
    from vehicle_agent.clock import SimClock
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.manoeuvres import ParamsError
    from vehicle_agent.odrive_driver import ODriveDriver

    opts = opts or ReplayOptions()
    cfg, notes = agent_config(log, opts)
    notes = list(log.notes) + notes
    if log.truncation:
        notes.insert(0, log.truncation)
    p = _profile(log)
    hz = cfg["control_hz"]
    chan = f"replay-agent-{id(log)}-{os.getpid()}"
    agent_bus = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    feeder = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    sent: dict[int, list[LoggedFrame]] = defaultdict(list)

    def tap(t: float, aid: int, data: bytes, d: str, err: bool) -> None:
        if d == "tx":
            sent[to_ns(t)].append(LoggedFrame(to_ns(t), aid, bytes(data), "tx", err))

    published: list = []
    cfile, tmp = _controller_file(opts)
    try:
        driver = ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir, wheel_tau_max=p.tau_max)
        io = CanIO(agent_bus, driver, tap=tap)
        link = LockstepLink(published.append)
        step_set = set(log.steps)
        times = sorted(step_set | ({log.shutdown_ns} if log.shutdown_ns is not None else set()))
        clock = SimClock(min(0.0, times[0] / 1e9))  # the lockstep runner's clock starts at 0
        try:
            agent = Agent(AgentConfig(vehicle_id=log.vehicle_id, control_hz=hz, params=p, estimator=cfg["estimator"],
                                      controller=cfg["controller"],
                                      plan_overrides=tuple(cfg["plan_overrides"].items()), controller_file=cfile,
                                      safety_file=opts.safety_file), io, link, clock)
        except (ParamsError, ValueError, TypeError, KeyError) as e:
            raise ReplayError(f"cannot build the agent with these parameters: {e}") from None
        rx = log.frames_by_step("rx")
        cmds: dict[int, list[tuple[str, dict]]] = defaultdict(list)
        for t_ns, verb, args in log.commands:
            cmds[t_ns].append((verb, args))
        for t_ns in times:
            t = _step_time(t_ns, hz)
            clock.advance_to(max(t, clock.t))
            for f in rx.get(t_ns, ()):
                feeder.send(can.Message(arbitration_id=f.id, data=f.data, is_extended_id=f.ext,
                                        is_error_frame=f.err, is_remote_frame=f.rtr,
                                        dlc=len(f.data) if not f.rtr else 0))
            for verb, args in cmds.get(t_ns, ()):
                link.submit(verb, t, args)
            if t_ns in step_set:
                agent.step()
            if t_ns == log.shutdown_ns:
                agent.shutdown()
            while feeder.recv(timeout=0.0) is not None:  # the agent's frames also land here: drop them
                pass
    finally:
        if tmp:
            os.unlink(tmp)
        agent_bus.shutdown()
        feeder.shutdown()
    replayed_states = [m for m in published if type(m).__name__ == "State"]
    refused = [f"{v}: {why}" for v, ok, why in link.replies if not ok]
    if refused:
        notes.append(f"the replayed agent refused {len(refused)} command(s): " + "; ".join(refused[:3]))
    return _compare_agent(log, sent, replayed_states, cfg, notes)


def _torques(frames: dict[int, list[LoggedFrame]], times: list[int]) -> "Any":
    import numpy as np

    out = np.full((len(times), 4), np.nan)
    for i, t in enumerate(times):
        for f in frames.get(t, ()):
            if not f.err and f.id & 0x1F == _SET_INPUT_TORQUE and (f.id >> 5) < 4 and len(f.data) >= 4:
                out[i, f.id >> 5] = struct.unpack("<f", f.data[:4])[0]
    return out


def _compare_agent(log: ReplayLog, sent: dict, replayed_states: list, cfg: dict, notes: list) -> AgentReplayResult:
    import numpy as np

    logged = log.frames_by_step("tx")
    times = sorted(set(log.steps) | set(logged) | set(sent))
    n_diff = 0
    first = None
    for t in times:
        a, b = logged.get(t, []), sent.get(t, [])
        for i in range(max(len(a), len(b))):
            fa = a[i] if i < len(a) else None
            fb = b[i] if i < len(b) else None
            if fa is None or fb is None or fa.key != fb.key:
                n_diff += 1
                if first is None:
                    first = FrameDiff(t, i, fa, fb)
    ta, tb = _torques(logged, times), _torques(sent, times)
    both = np.isfinite(ta) & np.isfinite(tb)
    d = np.where(both, ta - tb, 0.0)
    cnt = np.maximum(both.sum(axis=0), 1)
    rms = np.sqrt((d ** 2).sum(axis=0) / cnt).tolist()
    mx = np.abs(d).max(axis=0).tolist() if len(times) else [0.0] * 4
    missing = int((np.isfinite(ta) != np.isfinite(tb)).any(axis=1).sum())
    return AgentReplayResult(log.path, len(log.steps), sum(map(len, logged.values())),
                             sum(map(len, sent.values())), n_diff, first, rms, mx, missing,
                             _compare_states(log.states, replayed_states), cfg, notes)


def _compare_states(logged: list[dict], replayed: list) -> dict:
    out: dict = {"phase": None, "safety_state": None, "beta_est_max_diff": None}
    if not logged:
        return out
    bmax = None
    for a, b in zip(logged, replayed):
        for k in ("phase", "safety_state"):
            if out[k] is None and a.get(k) != getattr(b, k):
                out[k] = (int(a["t_ns"]), a.get(k), getattr(b, k))
        x, y = a.get("beta_est"), b.beta_est
        if x is not None and y is not None:
            bmax = max(bmax or 0.0, abs(x - y))
    out["beta_est_max_diff"] = bmax
    return out
