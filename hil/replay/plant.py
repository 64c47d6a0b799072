"""Plant replay: the virtual car driven by the logged sent frames from the logged initial state.

Its trajectory is compared with the logged truth within stated tolerances,
and the emulators' own output with the frames the agent received.
"""
from __future__ import annotations

import math
import os
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Optional

from protocol.odrive_defs import Cmd

from .config import _meta_int, _parse_faults, _profile, plant_config
from .log import STATE_KEYS, LoggedFrame, ReplayError, ReplayLog, _step_time, agent_sent, describe_frame


# Why these: the replay runs the same double-precision code on the same
# frames, so a healthy replay is exactly 0. The open-loop plant (a drift is
# unstable without its controller) amplifies differences: over the
# figure-eight golden log a relative change of mu of 1e-12 moves X by 9e-9 m,
# 1e-9 by 9e-6 m, 1e-6 by 9e-3 m (gain ~1e4). So 1e-3 sits ~8 orders above
# what last-bit differences of another libm/numpy build can do, and still
# flags a model change of ~1e-7 relative. Torques follow the (replayed,
# identical) commands through the motor lag alone, so they get tighter bounds.
DEFAULT_TOLERANCES = {"X": 1e-3, "Y": 1e-3, "psi": 1e-3, "u": 1e-3, "v": 1e-3, "r": 1e-3, "tau": 1e-4,
                      "tau_cmd": 1e-6}
_UNITS = {"X": "m", "Y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s", "tau": "N m", "tau_cmd": "N m"}


@dataclass
class PlantReplayResult:
    path: str
    samples: int
    errors: dict[str, tuple[float, int]]  # quantity -> (max abs error, t_ns where it occurs)
    tolerances: dict[str, float]
    feedback_compared: int
    feedback_identical: int
    first_feedback_diff: Optional[tuple[int, LoggedFrame, LoggedFrame]]  # (t_ns, logged, replayed)
    encoder_vel_rms_diff: Optional[float]  # turns/s, logged vs replayed encoder estimates
    final_state: dict[str, float]
    has_truth: bool
    faults: list[str]
    notes: list[str] = field(default_factory=list)

    @property
    def within_tolerance(self) -> bool:
        return all(e <= self.tolerances[k] for k, (e, _) in self.errors.items())

    @property
    def passed(self) -> bool:
        return self.has_truth and self.within_tolerance

    def format(self) -> str:
        L = [f"plant replay of {self.path}: {self.samples} control steps"
             + (f", faults replayed on the plant: {', '.join(self.faults)}" if self.faults else "")]
        L += [f"  note: {n}" for n in self.notes]
        if self.has_truth:
            L.append(f"  {'quantity':<10}{'max |error|':>14}{'tolerance':>12}  at t [s]")
            for k, (e, t) in self.errors.items():
                flag = "" if e <= self.tolerances[k] else "   <-- exceeds"
                at = f"{t / 1e9:8.3f}" if e > 0 else "       -"
                L.append(f"  {k + ' [' + _UNITS[k] + ']':<14}{e:>10.3g}{self.tolerances[k]:>12.3g}  {at}{flag}")
        else:
            L.append("  no truth in this source: the trajectory cannot be checked; final plant state "
                     + ", ".join(f"{k}={v:.3f}" for k, v in self.final_state.items()))
        if self.feedback_compared:
            L.append(f"  received frames reproduced (emulators, and third nodes of replayed faults): "
                     f"{self.feedback_identical}/{self.feedback_compared}"
                     + (f"; encoder velocity rms difference {self.encoder_vel_rms_diff:.3g} turns/s"
                        if self.encoder_vel_rms_diff is not None else ""))
            if self.first_feedback_diff:
                t, a, b = self.first_feedback_diff
                L.append(f"    first difference at t = {t / 1e9:.3f} s:")
                L.append(f"      logged  : {describe_frame(a)}")
                L.append(f"      replayed: {describe_frame(b)}")
        if self.has_truth:
            L.append("  PASS: trajectory within tolerances" if self.within_tolerance
                     else "  FAIL: trajectory outside tolerances")
        return "\n".join(L)


class _FaultShim:
    """The parts of a LockstepRun that hil.faults.FaultInjector touches, for a plant replay.

    Plant-side faults act on the replayed car; bus-side ones (a third node's
    e-stop or fuzz frames) get a real third member on the replay's channel,
    so they reach the car at the plant steps they did in the run (the log has
    them only at the agent's next poll); agent- and link-side ones change
    nothing here (their effect is in the logged commands and frames)."""

    def __init__(self, car, bus, cc, log: ReplayLog):
        from types import SimpleNamespace

        from vehicle_agent.odrive_driver import ODriveDriver

        p = _profile(log)
        self.car = car
        self.agent_bus = bus  # the channel a third member joins
        self.rc = SimpleNamespace(bus_interface="lockstep", bus_channel=getattr(bus, "_chan", None),
                                  plant_hz=cc.plant_hz, seed=cc.seed)
        self.io = SimpleNamespace(driver=ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir,
                                                      wheel_tau_max=p.tau_max))
        self.heartbeat = True
        self.agent_alive = True
        self.link = SimpleNamespace(submit=lambda *a, **k: None)


def plant_replay(log: ReplayLog, tolerances: Optional[dict] = None, seed: Optional[int] = None,
                 car_config=None) -> PlantReplayResult:
    """Drive the virtual car with the logged sent frames from the logged initial state; compare with truth."""
    import can

    from vehicle_agent import model

    from ..faults import FaultInjector
    from ..virtual_car import VirtualCar

    tol = dict(DEFAULT_TOLERANCES)
    if tolerances:
        unknown = set(tolerances) - set(tol)
        if unknown:
            raise ReplayError(f"unknown tolerance keys {sorted(unknown)}; known: {', '.join(tol)}")
        tol.update(tolerances)
    notes = []
    if log.truncation:
        notes.append(log.truncation)
    cc = car_config or plant_config(log, seed)
    hz = _meta_int(log.meta, "control_hz", 200)
    if cc.plant_hz % hz:
        raise ReplayError(f"plant rate {cc.plant_hz} Hz is not a multiple of the control rate {hz} Hz")
    n_sub = cc.plant_hz // hz
    truth = {int(d["t_ns"]): d for d in log.truth}
    if log.truth:
        times = sorted(truth)
    else:
        times = list(log.steps)
        if log.shutdown_ns is not None and log.shutdown_ns not in times:
            times.append(log.shutdown_ns)
        times.sort()
    if not times:
        raise ReplayError(f"{log.path}: no control steps to replay")
    chan = f"replay-plant-{id(log)}-{os.getpid()}"
    car_bus = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    feeder = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    t0 = times[0] / 1e9
    inj = None
    try:
        car = VirtualCar(cc, car_bus, t0=t0)
        if log.truth:
            d = truth[times[0]]
            x0 = [float(d[k]) for k in STATE_KEYS] + [float(v) for v in d["tau"]]
            if len(x0) != model.N_STATE:
                raise ReplayError(f"truth has {len(x0)} states, the plant {model.N_STATE}")
            car.plant.x = x0
            car.plant.t = t0
        faults = _parse_faults(log.meta)
        inj = FaultInjector(_FaultShim(car, feeder, cc, log), faults)
        # what reaches the car: the agent's frames (a third node's come from the fault injector, on time)
        to_car = log.frames_by_step("tx")
        err = {k: (0.0, times[0]) for k in tol}
        produced: list[LoggedFrame] = []
        dt_p = 1.0 / cc.plant_hz
        for i, t_ns in enumerate(times):
            t = _step_time(t_ns, hz)
            try:
                inj.on_control(t)
            except (NotImplementedError, AttributeError, RuntimeError) as e:
                raise ReplayError(f"a logged fault cannot be replayed on the plant: {e}") from None
            for f in to_car.get(t_ns, ()):
                feeder.send(can.Message(arbitration_id=f.id, data=f.data, is_extended_id=f.ext,
                                        is_remote_frame=f.rtr, dlc=len(f.data) if not f.rtr else 0))
            d = truth.get(t_ns)
            if d is not None:
                x = car.plant.x
                vals = {k: abs(x[j] - float(d[k])) for j, k in enumerate(STATE_KEYS)}
                vals["psi"] = abs(math.remainder(x[2] - float(d["psi"]), 2 * math.pi))
                vals["tau"] = max(abs(x[6 + w] - float(d["tau"][w])) for w in range(4))
                vals["tau_cmd"] = max(abs(car.tau_cmd[w] - float(d["tau_cmd"][w])) for w in range(4))
                for k, v in vals.items():
                    if not v <= err[k][0]:  # NaN counts as an error
                        err[k] = (v if math.isfinite(v) else math.inf, t_ns)
            if i == len(times) - 1:
                break  # the last logged sample is before the plant's last steps
            for j in range(n_sub):
                try:
                    inj.on_plant(t + j * dt_p)
                except (NotImplementedError, AttributeError, RuntimeError) as e:
                    raise ReplayError(f"a logged fault cannot be replayed on the plant: {e}") from None
                car.step()
            nxt = times[i + 1]
            while True:
                m = feeder.recv(timeout=0.0)
                if m is None:
                    break
                produced.append(LoggedFrame(nxt, m.arbitration_id, bytes(m.data), "rx", bool(m.is_error_frame),
                                            bool(m.is_extended_id), bool(m.is_remote_frame)))
        x = car.plant.x
        final = {k: x[j] for j, k in enumerate(STATE_KEYS)}
    finally:
        if inj is not None and hasattr(inj, "close"):
            inj.close()
        car_bus.shutdown()
        feeder.shutdown()
    fb = _compare_feedback(log, produced)
    return PlantReplayResult(log.path, len(times), err if log.truth else {}, tol, *fb, final_state=final,
                             has_truth=bool(log.truth), faults=[str(f) for f in faults], notes=notes)


def _compare_feedback(log: ReplayLog, produced: list[LoggedFrame]):
    """Pair the k-th logged and replayed frame of each id (frames the car sends); count identical payloads."""
    logged = [f for f in log.frames if f.dir == "rx" and not f.err and not agent_sent(f.id, f.ext)]
    if not logged:
        return 0, 0, None, None
    last = max(f.t_ns for f in logged)
    by_id_a: dict[int, list[LoggedFrame]] = defaultdict(list)
    by_id_b: dict[int, list[LoggedFrame]] = defaultdict(list)
    for f in logged:
        by_id_a[f.id].append(f)
    for f in produced:
        if f.t_ns <= last:
            by_id_b[f.id].append(f)
    n = same = 0
    first = None
    dv = []
    for aid, a in by_id_a.items():
        b = by_id_b.get(aid, [])
        for i, fa in enumerate(a):
            fb = b[i] if i < len(b) else None
            n += 1
            if fb is not None and fa.data == fb.data:
                same += 1
            elif first is None or fa.t_ns < first[0]:
                first = (fa.t_ns, fa, fb)
            if fb is not None and aid & 0x1F == Cmd.GET_ENCODER_ESTIMATES and len(fa.data) == 8 and len(fb.data) == 8:
                d = struct.unpack("<f", fa.data[4:])[0] - struct.unpack("<f", fb.data[4:])[0]
                if math.isfinite(d):  # a fuzzing node's frames may carry NaN
                    dv.append(d)
    rms = math.sqrt(sum(x * x for x in dv) / len(dv)) if dv else None
    return n, same, first, rms
