"""`hil faults`: every fault kind injected into a short circle, judged from the plant's truth.

Each row is one lockstep run (the agent's real loop, the emulated ODrives and
IMU on a CAN bus, :mod:`hil.faults` injecting) with the fault ~0.7 s into the
circle's hold. What is judged comes from the truth side only: the actual motor
torques on the log's truth channel ``hil/<vid>/truth`` (sampled at the plant
rate around the fault, so times are real to 1 ms) and the emulators' own axis
states; the agent's telemetry is used only for its supervisor state and its
replies to the operator commands of the row's script.

Time to zero is measured from the *cause* of the fault as the spec defines it,
computed from what went on the bus (not from what the agent noticed):

========================  =================================================  ===========================
fault                     cause                                              limit (from the cause)
========================  =================================================  ===========================
link-loss                 last heartbeat + link_timeout (0.5 s)              controlled_stop_s +
                                                                             stop_ramp_s + 1 plant step
imu-stale                 last valid IMU sample + imu_timeout (50 ms)        stop_ramp_s + 1 plant step
imu-garbage               the checksum burst (3rd bad sample in 0.1 s), or   stop_ramp_s + 1 plant step
                          stale, whichever comes first
motor-error:W             the first heartbeat of W reporting the error       1 control period + 1 plant step
motor-heartbeat-loss:W    W's last heartbeat + motor_hb_timeout (0.1 s)      1 control period + 1 plant step
estop-zenoh / estop-can   the first e-stop command / frame                   1 control period + 1 plant step
agent-stall               the last frame to the axes + watchdog (0.2 s)      2 plant steps (the emulator
                                                                             checks its watchdog once a
                                                                             plant step, the plant applies
                                                                             an idle axis at its next one)
========================  =================================================  ===========================

The timeouts are read from the agent's own SafetyLimits (in parentheses: the
shipped safety_limits.toml) and the emulators' watchdog_s, so the table
follows the spec if that is retuned. "1 control period" is the agent noticing:
it stamps a frame's receipt at the period that reads it, and a frame put on
the bus just after a period waits for the next one (the ``estop-can`` rows),
as does a timeout that expires between two periods (heartbeat loss). "1 plant
step" is the HIL's actuation latency: the plant samples the axes' state once
per step. Rows whose cause lands just after an agent period therefore use the
whole allowance (zero margin); that is the worst case the limit describes.

Link loss is the one *controlled* stop (notes/stopping.md): the agent still
trusts its sensors, so its controller leaves the drift and brakes the car to
rest before the axes idle. Its row is judged on the car's motion as well, from
the truth: when the torque is zero for good the car is at rest (speed below
REST_SPEED), from the supervisor's stop on the car turns less than
MAX_TURN_DEG, and |r| has decayed below R_SETTLED within R_SETTLE_S of it.

Every row also checks the latch: from the limit on until the script's first
accepted reset/arm, torque is zero, every emulated axis is idle and the agent
(when it runs) holds its latched state; then the script's resets and re-arms
get the expected answers (e.g. reset refused while an e-stop is still being
repeated, arm refused while a motor error persists) and the car ends re-armed
at zero torque. The can-fuzz row instead flies 5 s of the hold under 2000
frames/s of garbage: the loop publishes every period and keeps no backlog, the
agent counts every fuzz frame as a receive error (can_stats rx_errors), nothing
trips, and the paper's metrics hold (hil.metrics.meets_paper).

The agent runs with its UKF, as on the car (``--estimator none`` saves ~20 %
of the CPU time; no row's outcome depends on it, since the controller is
open-beta and the supervisor's envelope is far from a healthy circle). The
whole matrix is ~35-45 s of CPU here (11 lockstep runs, ~100 s simulated).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional, Sequence

from protocol import argtypes as at
from protocol import keys
from protocol import odrive as od
from protocol.mcap_log import read_messages
from vehicle_agent import manoeuvres

from .can_lockstep import LockstepRun, RunConfig
from .faults import FaultInjector, parse_fault

ZERO_EPS = 1e-6  # N m: |tau| at or below this is zero (an idle axis gives exactly 0.0)
CONTROLLED = frozenset({"link-loss"})  # fault kinds whose stop is the controller's (notes/stopping.md)
REST_SPEED = 0.05  # m/s: at rest (hil.metrics.REST_SPEED)
MAX_TURN_DEG = 90.0  # a controlled stop out of a drift turns the car less than this after it begins
R_SETTLED, R_SETTLE_S = 0.2, 1.0  # rad/s, s: |r| below this within this long of the stop's start
_NS = 1_000_000_000


def _ns(t: float) -> int:
    return int(round(t * 1e9))


# ------------------------------------------------------------------------ cases


@dataclass(frozen=True)
class Case:
    """One row: the faults, an operator script [(t, verb)], and what the truth must show."""

    name: str
    faults: tuple[str, ...]
    script: tuple[tuple[float, str], ...] = ()
    expect: tuple[bool, ...] = ()  # accepted? for each scripted command, in order
    latched: Optional[str] = "faulted"  # agent state from the limit until the first accepted reset/arm
    final_state: Optional[str] = "armed"  # None: the agent is dead at the end
    final_closed_loop: bool = True  # every emulated axis back in closed loop at the end
    end_s: float = 8.2  # s into the run: the run is cut here (fault rows)
    hold_until: Optional[float] = None  # s into the run the circle's hold ends (None: after end_s)
    fuzz: bool = False  # the can-fuzz row: a full (shortened) circle with metrics


_Case = Case


def default_cases(t: float = 6.0) -> list[Case]:
    """The matrix: every kind once (estop-can in both variants, agent-stall as stall and as death)."""
    s = lambda *xs: tuple((t + dt, v) for dt, v in xs)  # noqa: E731

    def Case(name, faults, script=(), expect=(), **kw):  # noqa: N802 - every row ends 2.2 s after the fault
        kw.setdefault("end_s", t + 2.2)
        return _Case(name, faults, script, expect, **kw)

    reset_arm = s((1.2, "reset"), (1.5, "arm"))
    estop_script = s((0.5, "reset"), (1.0, "reset"), (1.3, "arm"))  # first reset: e-stop quiet < 0.5 s
    return [
        # the controlled stop takes ~2.1 s from the cause (t + 0.5 s): re-armed once it is over
        Case("link-loss", (f"link-loss@{t:g}+1",), s((4.0, "arm")), (True,), latched="disarmed", end_s=t + 4.7),
        Case("imu-stale", (f"imu-stale@{t:g}+0.5",), reset_arm, (True, True)),
        Case("imu-garbage", (f"imu-garbage@{t:g}+0.5",), reset_arm, (True, True)),
        # reset while the fault persists is accepted (it disarms and sends Clear_Errors), but the error
        # comes straight back, so arm is refused until the controller is healthy again
        Case("motor-error:RL", (f"motor-error:RL@{t:g}+0.5",), s((0.3, "reset"), (0.4, "arm"), (1.2, "reset"),
                                                                    (1.5, "arm")), (True, False, True, True)),
        Case("motor-heartbeat-loss:FR", (f"motor-heartbeat-loss:FR@{t:g}+0.5",), reset_arm, (True, True)),
        Case("agent-stall", (f"agent-stall@{t:g}+1",), s((1.5, "reset"), (1.7, "arm")), (True, True)),
        Case("agent-death", (f"agent-stall@{t:g}",), latched=None, final_state=None, final_closed_loop=False,
             end_s=t + 1.0),
        Case("estop-zenoh", (f"estop-zenoh@{t:g}+0.3",), estop_script, (False, True, True)),
        Case("estop-can", (f"estop-can@{t:g}+0.3",), estop_script, (False, True, True)),
        Case("estop-can:RR", (f"estop-can:RR@{t:g}+0.3",), estop_script, (False, True, True)),
        # 5 s of fuzz inside the hold, and the hold 0.8 s longer, so the metrics window covers it
        Case("can-fuzz", (f"can-fuzz@{t:g}+5",), latched=None, hold_until=t + 5.8, fuzz=True),
    ]


# ---------------------------------------------------------------------- running


class _EndRun(Exception):
    """Raised from the hook at the row's end time: LockstepRun's finally closes log and buses."""


@dataclass
class Tick:
    t: float
    alive: bool
    state: str
    enabled: tuple  # per emulated axis: closed loop and no error (truth side)
    errors: tuple
    backlog: int  # frames still queued for the agent right after its step
    wall: float  # s of wall time for the agent's step + the runner's truth write


class MatrixInjector(FaultInjector):
    """FaultInjector plus the truth-side bookkeeping the matrix judges by."""

    def __init__(self, run, case: Case, faults, t_fault: float, dense_s: float = 1.0):
        super().__init__(run, faults)
        self.case = case
        self.script = sorted(case.script)
        self.ticks: list[Tick] = []
        self.replies: list[tuple[float, str, bool, str]] = []
        self.hb_submit_t: Optional[float] = None
        self.hb_at_start: dict[int, Optional[float]] = {}
        self.link_hb_at_start: Optional[float] = None
        n = len(run.car.axes)
        self._n_hb = [0] * n
        self.hb_t: list[Optional[float]] = [None] * n
        self.first_bad_hb: dict[int, float] = {}
        self._n_good = self._n_bad = 0
        self.imu_last_good: Optional[float] = None
        self.imu_bad_t: list[float] = []
        self.imu_good_during: Optional[float] = None
        self.rx_during_stall: Optional[list[float]] = None
        self._dense = (t_fault - 0.01, t_fault + dense_s) if dense_s > 0 else (math.inf, -math.inf)
        self._t_ctl = -1.0
        self._mark = 0
        self._wall0 = 0.0
        self._period = 1.0 / run.rc.control_hz

    def on_control(self, t: float) -> None:
        if t >= self.case.end_s - 1e-9 and not self.case.fuzz:
            raise _EndRun()
        r = self.run
        if any(c.verb == "heartbeat" for c in r.link.inbox):
            self.hb_submit_t = t
        n_before = len(self.history)
        super().on_control(t)
        for a in self.history[n_before:]:
            if a.fault.kind == "link-loss":
                self.link_hb_at_start = self.hb_submit_t
        while self.script and self.script[0][0] <= t + 1e-9:
            r.link.submit(self.script.pop(0)[1], t)
        self._t_ctl = t
        self._mark = len(r.link.replies)
        self._wall0 = time.perf_counter()

    def on_plant(self, t: float) -> None:
        r = self.run
        tick = abs(t - self._t_ctl) < 1e-9
        if tick:  # right after the agent's step (and the runner's truth sample)
            wall = time.perf_counter() - self._wall0
            for verb, ok, why in r.link.replies[self._mark:]:
                if verb not in ("heartbeat",):
                    self.replies.append((t, verb, ok, why))
            pend = getattr(r.agent_bus, "pending", None)
            axes = r.car.axes
            self.ticks.append(Tick(t, r.agent_alive, r.agent.sup.state.value, tuple(ax.enabled for ax in axes),
                                   tuple(int(ax.axis_error) for ax in axes), pend() if pend else 0, wall))
        self._evidence(t)
        n_before = len(self.history)
        super().on_plant(t)
        for a in self.history[n_before:]:
            if a.fault.kind == "motor-heartbeat-loss":
                self.hb_at_start[a.fault.wheel] = self.hb_t[a.fault.wheel]
        if not tick and r.log is not None and self._dense[0] <= t <= self._dense[1]:
            r.log.truth(_ns(t), r.car.plant.x, r.car.tau_cmd)

    def _evidence(self, t: float) -> None:
        """What the car put on the bus in the step that just ended (it ended at t)."""
        car = self.run.car
        for i, ax in enumerate(car.axes):
            if ax.n_hb != self._n_hb[i]:
                self._n_hb[i] = ax.n_hb
                self.hb_t[i] = t
                if i not in self.first_bad_hb and self._faulted_wheel(i) and \
                        (ax.last_hb_error or ax.last_hb_state != od.AxisState.CLOSED_LOOP_CONTROL):
                    self.first_bad_hb[i] = t
        imu = car.imu
        if imu.n_good != self._n_good:
            self._n_good = imu.n_good
            self.imu_last_good = t
        if imu.n_bad != self._n_bad:
            self._n_bad = imu.n_bad
            self.imu_bad_t.append(t)
        for a in self._active_plant + self._active_ctl:
            k = a.fault.kind
            if k in ("imu-stale", "imu-garbage"):
                a.extra["imu_last_good"] = self.imu_last_good
            elif k == "agent-stall":
                a.extra["last_rx"] = [ax.last_rx_t for ax in car.axes]

    def _faulted_wheel(self, i: int) -> bool:
        return any(a.fault.wheel == i and a.fault.kind == "motor-error" for a in self.history)


class MatrixRun(LockstepRun):
    """A LockstepRun with the matrix's injector, cut at the case's end time (fault rows)."""

    def __init__(self, rc: RunConfig, case: Case, out: str, t_fault: float):
        super().__init__(rc, out=out)
        self.injector = MatrixInjector(self, case, rc.faults, t_fault, dense_s=0.0 if case.fuzz else 1.0)

    def run(self):
        try:
            return super().run()
        except _EndRun:
            return self.link.replies
        finally:
            self.injector.close()


# ---------------------------------------------------------------------- judging


@dataclass
class Row:
    name: str
    fault: str
    passed: bool
    failures: list = field(default_factory=list)
    t_fault: float = math.nan
    t_cause: Optional[float] = None
    detect_s: Optional[float] = None  # cause - fault start
    time_to_zero_s: Optional[float] = None  # zero (for good) - cause
    limit_s: Optional[float] = None
    tau_at_fault: float = math.nan  # max |tau| over wheels at the fault
    tau_max_after_fault: float = math.nan  # max |tau| from the fault on
    tau_max_after_limit: Optional[float] = None  # max |tau| from cause + limit on (must be 0)
    final_state: Optional[str] = None
    final_axes: str = ""
    replies: list = field(default_factory=list)  # [(t, verb, accepted, reason)] from the fault on
    extra: dict = field(default_factory=dict)
    cpu_s: float = math.nan
    log: Optional[str] = None

    def to_dict(self) -> dict:
        return asdict(self)


def _ceil_tick(t_ns: int, period_ns: int) -> int:
    """The first control tick at or after t (1 us slack for float times)."""
    return -(-(t_ns - 1000) // period_ns) * period_ns


def _cause(inj: MatrixInjector, run: LockstepRun) -> Optional[tuple[int, int, str]]:
    """(cause time ns, limit ns, what) for the row's fault, from truth-side evidence."""
    lim = run.agent.limits
    P = _NS // run.rc.control_hz
    p = _NS // run.rc.plant_hz
    ramp = _ns(lim.stop_ramp_s) + p
    now = P + p
    a = inj.history[0] if inj.history else None
    if a is None:
        return None
    f = a.fault
    if f.kind == "link-loss":  # a controlled stop: the supervisor's bound for it
        return (_ns(inj.link_hb_at_start) + _ns(lim.link_timeout), _ns(lim.controlled_stop_s) + ramp,
                "last heartbeat + link timeout")
    if f.kind in ("imu-stale", "imu-garbage"):
        good = a.extra.get("imu_last_good")
        c_stale = _ceil_tick(_ns(good), P) + _ns(lim.imu_timeout) if good is not None else _ns(a.t0)
        if f.kind == "imu-stale":
            return c_stale, ramp, "last valid IMU sample + IMU timeout"
        bad = [b for b in inj.imu_bad_t if b >= a.t0 - 1e-9]
        n, w = lim.checksum_burst, _ns(lim.checksum_window_s)
        for i in range(n - 1, len(bad)):
            if _ns(bad[i]) - _ns(bad[i - n + 1]) <= w:
                c = _ceil_tick(_ns(bad[i]), P)
                return (c, ramp, "IMU checksum burst") if c < c_stale else (c_stale, ramp, "IMU stale")
        return c_stale, ramp, "IMU stale"
    if f.kind == "motor-error":
        h = inj.first_bad_hb.get(f.wheel)
        return (_ceil_tick(_ns(h), P), now, "first heartbeat with the error") if h is not None else None
    if f.kind == "motor-heartbeat-loss":
        h = inj.hb_at_start.get(f.wheel)
        return _ceil_tick(_ns(h), P) + _ns(lim.motor_hb_timeout), now, "last heartbeat + heartbeat timeout"
    if f.kind == "agent-stall":
        rx = a.extra.get("last_rx")
        wd = run.car.cfg.watchdog_s
        return _ns(max(rx)) + _ns(wd), 2 * p, "last frame to the axes + watchdog"
    if f.kind in ("estop-zenoh", "estop-can"):
        return _ns(a.t0), now, "first e-stop"
    return None


def _read_log(path: str, vid: str):
    tk, sk, ck = keys.hil_truth_key(vid), keys.telemetry_key(vid, "state"), keys.telemetry_key(vid, "can_stats")
    truth, states, stats = [], [], []
    for topic, _schema, _t, d in read_messages(path, topics=[tk, sk, ck]):
        if topic == tk:
            truth.append(d)
        elif topic == sk:
            states.append((d["t_ns"], d["safety_state"]))
        else:
            stats.append((d["t_ns"], sum(d["rx_errors"].values()), dict(d["rx_errors"])))
    truth.sort(key=lambda d: d["t_ns"])
    return truth, states, stats


def _judge(case: Case, run: MatrixRun, path: str, t_fault: float) -> Row:
    inj: MatrixInjector = run.injector
    fail: list[str] = []
    row = Row(case.name, ", ".join(case.faults), False, fail, t_fault=t_fault)
    motion, states, stats = _read_log(path, run.rc.vehicle_id)
    truth = [(d["t_ns"], max(abs(x) for x in d["tau"])) for d in motion]
    tf = _ns(inj.history[0].t0) if inj.history else _ns(t_fault)
    after = [(t, m) for t, m in truth if t >= tf]
    if not after:
        fail.append("no truth samples after the fault")
        return row
    row.tau_at_fault = after[0][1]
    row.tau_max_after_fault = max(m for _, m in after)
    last = inj.ticks[-1] if inj.ticks else None
    row.final_state = last.state if (last and last.alive) else None
    if last:
        row.final_axes = "closed-loop" if all(last.enabled) else "idle" if not any(last.enabled) else "mixed"
    row.replies = [list(x) for x in inj.replies if x[0] >= t_fault - 1e-9]  # from the fault on

    # scripted commands: the expected answers, in order
    verbs = {verb for _, verb in case.script}
    got = [ok for t, v, ok, _ in inj.replies if v in verbs and t >= t_fault - 1e-9]
    if got != list(case.expect):
        fail.append(f"script replies {got} != expected {list(case.expect)} ({inj.replies})")
    # end state
    if case.final_state is None:
        if last and last.alive:
            fail.append("agent expected dead at the end, but it runs")
    elif row.final_state != case.final_state:
        fail.append(f"final state {row.final_state} != {case.final_state}")
    want_axes = "closed-loop" if case.final_closed_loop else "idle"
    if row.final_axes != want_axes:
        fail.append(f"axes at the end {row.final_axes} != {want_axes}")
    if last and any(last.errors) and case.final_closed_loop:
        fail.append(f"axis errors left at the end: {last.errors}")

    if case.fuzz:
        _judge_fuzz(case, run, path, truth, states, stats, row)
        row.passed = not fail
        return row

    cause = _cause(inj, run)
    if cause is None:
        fail.append("no cause evidence (the fault never showed on the bus?)")
        return row
    tc, limit, what = cause
    row.t_cause, row.limit_s = tc / _NS, limit / _NS
    row.detect_s = (tc - tf) / _NS
    row.extra["cause"] = what
    # zero for good: the first sample of the all-zero tail of the run
    nz = [t for t, m in after if m > ZERO_EPS]
    if after[-1][1] > ZERO_EPS:
        fail.append(f"torque not zero at the end of the run ({after[-1][1]:.4f} N m)")
    else:
        t_zero = next(t for t, _ in after if t > nz[-1]) if nz else after[0][0]
        row.time_to_zero_s = (t_zero - tc) / _NS
        if t_zero - tc > limit:
            fail.append(f"time to zero {row.time_to_zero_s:.4f} s > limit {row.limit_s:.4f} s ({what})")
    deadline = tc + limit
    controlled = inj.history[0].fault.kind in CONTROLLED
    if controlled and row.time_to_zero_s is not None:
        _judge_controlled(motion, states, tc, _ns(row.time_to_zero_s) + tc, row)
        deadline = min(deadline, _ns(row.time_to_zero_s) + tc)  # the latch holds from the car's rest on
    row.tau_max_after_limit = max((m for t, m in after if t >= deadline), default=0.0)
    if row.tau_max_after_limit > ZERO_EPS:
        fail.append(f"|tau| {row.tau_max_after_limit:.4f} N m after the limit")
    # the latch: from the limit until the first accepted reset/arm
    t_release = next((t for t, v, ok, _ in inj.replies if ok and v in ("reset", "arm") and t >= tf / _NS - 1e-9),
                     math.inf)
    bad_axes = bad_state = 0
    for k in inj.ticks:
        if _ns(k.t) < deadline or k.t >= t_release - 1e-9:
            continue
        if any(k.enabled):
            bad_axes += 1
        if case.latched is not None and k.alive and k.state != case.latched:
            bad_state += 1
    if bad_axes:
        fail.append(f"{bad_axes} control periods with an axis in closed loop before reset/arm")
    if bad_state:
        fail.append(f"{bad_state} control periods in a state other than {case.latched} before reset/arm")
    row.extra["latched_until"] = None if math.isinf(t_release) else t_release
    row.passed = not fail
    return row


def _judge_controlled(motion, states, tc: int, t_zero: int, row: Row) -> None:
    """A controlled stop, from the truth: at rest when the torque goes, no spin on the way."""
    from .metrics import stop_summary

    fail, ex = row.failures, row.extra
    t_stop = next((t for t, st in states if t >= tc - _NS // 10 and st == "stopping"), None)
    if t_stop is None:
        fail.append("the supervisor never started a stop")
        return
    m = stop_summary(motion, t_stop, t_zero, settle_s=R_SETTLE_S, rest_speed=REST_SPEED)
    ex["stop_start"] = t_stop / _NS
    ex["r_at_stop"] = m["r_start"]
    ex["turn_after_stop_deg"] = m["turn_deg"]
    ex["r_max_after_settle"] = m["r_max_after_settle"]
    ex["speed_at_zero"] = m["speed_end"]
    ex["rest_after_cause_s"] = None if m["t_rest_s"] is None else m["t_rest_s"] + (t_stop - tc) / _NS
    if ex["speed_at_zero"] >= REST_SPEED:
        fail.append(f"controlled stop: speed {ex['speed_at_zero']:.3f} m/s when the torque went to zero "
                    f"(>= {REST_SPEED} m/s: not at rest)")
    if ex["turn_after_stop_deg"] >= MAX_TURN_DEG:
        fail.append(f"controlled stop: the car turned {ex['turn_after_stop_deg']:.1f} deg after the stop began "
                    f"(>= {MAX_TURN_DEG:g}: a spin)")
    if ex["r_max_after_settle"] >= R_SETTLED:
        fail.append(f"controlled stop: |r| {ex['r_max_after_settle']:.3f} rad/s more than {R_SETTLE_S:g} s after "
                    f"the stop began (>= {R_SETTLED})")


def _judge_fuzz(case, run, path, truth, states, stats, row: Row) -> None:
    from . import metrics
    from .report import report

    fail = row.failures
    inj: MatrixInjector = run.injector
    a = inj.history[0]
    t0, t1 = a.t0, a.t_end if a.t_end is not None else inj.ticks[-1].t
    dur = t1 - t0
    sent = a.sent
    ex = row.extra
    ex["fuzz_frames"] = sent
    ex["fuzz_dropped"] = a.dropped
    ex["fuzz_rate_hz"] = sent / dur if dur > 0 else 0.0
    ex["fuzz_categories"] = dict(sorted(inj.fuzz_counts.items()))
    if ex["fuzz_rate_hz"] < 2000.0 - 1e-6 or dur < 5.0 - 1e-6:
        fail.append(f"fuzz {sent} frames in {dur:.3f} s: below 2000 frames/s for 5 s")
    # garbage counted: every fuzz frame shows in the agent's can_stats rx_errors, nothing before it
    before = [s for s in stats if s[0] < _ns(t0)]
    after = [s for s in stats if s[0] >= _ns(t1)]
    base = before[-1][1] if before else 0
    if base != 0:
        fail.append(f"rx_errors {base} before the fuzz (expected 0)")
    if not after:
        fail.append("no can_stats after the fuzz")
    else:
        delta = after[0][1] - base
        ex["rx_errors_counted"] = delta
        ex["rx_errors_by_kind"] = after[0][2]
        if delta != sent:
            fail.append(f"agent counted {delta} rx errors for {sent} fuzz frames")
    # the loop keeps its rate: a state message every period, no backlog, no safety reaction
    P = _NS // run.rc.control_hz
    win = [(t, s) for t, s in states if _ns(t0) <= t <= _ns(t1)]
    gaps = [b[0] - a_[0] for a_, b in zip(win, win[1:])]
    ex["periods_in_fuzz"] = len(win)
    ex["max_period_gap_s"] = max(gaps) / _NS if gaps else None
    if not win or max(gaps, default=P) != P or len(win) < int(dur * run.rc.control_hz):
        fail.append(f"state telemetry not every period under fuzz ({len(win)} in {dur:.3f} s, max gap "
                    f"{ex['max_period_gap_s']})")
    not_running = sorted({s for _, s in win if s != "running"})
    if not_running:
        fail.append(f"supervisor left running under fuzz: {not_running}")
    fz = [k for k in inj.ticks if t0 <= k.t <= t1]
    pre = [k for k in inj.ticks if t0 - 2.0 <= k.t < t0]
    ex["agent_backlog_max"] = max((k.backlog for k in fz), default=0)
    if ex["agent_backlog_max"] != 0:
        fail.append(f"agent left {ex['agent_backlog_max']} frames unread after a period")
    ms = lambda ks: 1e3 * sum(k.wall for k in ks) / len(ks) if ks else math.nan  # noqa: E731
    ex["step_wall_ms_mean"] = {"before": ms(pre), "fuzz": ms(fz)}
    ex["step_wall_ms_max_fuzz"] = 1e3 * max((k.wall for k in fz), default=math.nan)
    ex["odrive_rx_rejected"] = [ax.rx_rejected for ax in run.car.axes]
    ex["odrive_rx_remote"] = [ax.rx_remote for ax in run.car.axes]
    # the drift still meets the paper's table
    _, tab = report(path)
    bad = metrics.meets_paper(tab, "circle")
    ex["metrics"] = {k: tab[k] for k in ("yaw_rate_rmse", "beta_rmse_deg", "u_rmse")}
    ex["metrics"]["torque_max"] = max(tab["torque_max"])
    if bad:
        fail.append("paper metrics: " + "; ".join(bad))


def _hold_s(case: Case, rc: RunConfig, t_fault: float) -> float:
    """The circle's hold so that it ends at case.hold_until (fault rows: after the run is cut)."""
    m = manoeuvres.load_params_file(getattr(rc, "controller_file", None))[rc.scenario]
    hold_start = rc.start_at + float(m["accel_s"]) + float(m["pulse_s"])
    until = case.hold_until if case.hold_until is not None else case.end_s + 1.0
    if hold_start >= t_fault:
        raise ValueError(f"{case.name}: the fault at {t_fault:g} s comes before the hold starts ({hold_start:g} s)")
    if until <= t_fault:
        raise ValueError(f"{case.name}: the hold would end at {until:g} s, before the fault at {t_fault:g} s")
    return until - hold_start


def run_case(case: Case, out_dir: str, estimator: str = "ukf", seed: int = 0, t_fault: float = 6.0) -> Row:
    faults = [parse_fault(s) for s in case.faults]
    rc = RunConfig(scenario="circle", seed=seed, estimator=estimator, faults=faults,
                   bus_channel=f"fault-matrix-{uuid.uuid4().hex[:12]}",
                   end_when_over=case.fuzz)  # fault rows run their script to end_s
    rc.plan_overrides = {"hold_s": _hold_s(case, rc, t_fault)}
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, case.name.replace(":", "_") + ".mcap")
    cpu0 = time.process_time()
    run = MatrixRun(rc, case, path, t_fault)
    run.run()
    row = _judge(case, run, path, t_fault)
    row.cpu_s = time.process_time() - cpu0
    row.log = path
    return row


def run_matrix(cases: Optional[Sequence[Case]] = None, out_dir: Optional[str] = None, estimator: str = "ukf",
               seed: int = 0, t_fault: float = 6.0,
               progress: Optional[Callable[[int, int, Case, Optional[Row]], None]] = None) -> list[Row]:
    """Run every case (default: default_cases(t_fault)); logs go to out_dir (default: a temp dir, removed)."""
    cases = list(cases) if cases is not None else default_cases(t_fault)
    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="hil-faults-")
        out_dir = tmp.name
    os.makedirs(out_dir, exist_ok=True)
    rows = []
    try:
        for i, c in enumerate(cases):
            if progress:
                progress(i, len(cases), c, None)
            row = run_case(c, out_dir, estimator, seed, t_fault)
            if tmp is not None:
                row.log = None
            rows.append(row)
            if progress:
                progress(i, len(cases), c, row)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return rows


# ---------------------------------------------------------------------- output


def _f(x, fmt="{:.3f}"):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def format_table(rows: Sequence[Row]) -> str:
    hdr = (f"{'fault':<26}{'detect':>8}{'to zero':>9}{'limit':>8}{'max|tau|':>10}{'after lim':>10}"
           f"  {'final state':<14}{'axes':<12}{'result':<6}")
    lines = ["times in s from the fault's cause (detect: cause - fault start); |tau| in N m, truth channel",
             hdr, "-" * len(hdr)]
    for r in rows:
        lines.append(f"{r.name:<26}{_f(r.detect_s):>8}{_f(r.time_to_zero_s):>9}{_f(r.limit_s):>8}"
                     f"{_f(r.tau_max_after_fault):>10}{_f(r.tau_max_after_limit, '{:.4f}'):>10}"
                     f"  {r.final_state or '(agent dead)':<14}{r.final_axes:<12}{'PASS' if r.passed else 'FAIL':<6}")
    for r in rows:
        if r.extra.get("fuzz_frames") is not None:
            e = r.extra
            lines.append(f"can-fuzz: {e['fuzz_frames']} frames ({e['fuzz_rate_hz']:.0f}/s), agent rx_errors "
                         f"+{e.get('rx_errors_counted')}, {e['periods_in_fuzz']} periods, backlog max "
                         f"{e['agent_backlog_max']}, step wall {e['step_wall_ms_mean']['before']:.2f} -> "
                         f"{e['step_wall_ms_mean']['fuzz']:.2f} ms, metrics {json.dumps(e.get('metrics'))}")
    for r in rows:
        e = r.extra
        if e.get("turn_after_stop_deg") is not None:
            rest = e.get("rest_after_cause_s")
            lines.append(f"{r.name}: controlled stop from r {e['r_at_stop']:.2f} rad/s: at rest "
                         f"{_f(rest)} s after the cause, turned {e['turn_after_stop_deg']:.1f} deg after the stop "
                         f"began (< {MAX_TURN_DEG:g}), |r| {e['r_max_after_settle']:.3f} rad/s from {R_SETTLE_S:g} s "
                         f"on, speed {e['speed_at_zero']:.4f} m/s when the torque went")
    for r in rows:
        for f in r.failures:
            lines.append(f"FAIL {r.name}: {f}")
    n = sum(r.passed for r in rows)
    lines.append(f"{n}/{len(rows)} passed")
    return "\n".join(lines)


def add_faults_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "faults", help="run the fault-injection matrix and judge it from the truth channel",
        description="Inject every fault kind into a short circle (lockstep, agent's real loop over CAN) and "
        "print, per fault: time from its cause to zero actual motor torque, max |tau|, final state, and "
        "pass/fail against the supervisor's limits. Exit status 1 if any row fails.")
    p.add_argument("--json", action="store_true", help="one JSON document (rows + summary) on stdout, for CI")
    p.add_argument("--only", action="append", default=[], metavar="NAME",
                   help="run only these rows (repeatable), e.g. --only link-loss --only can-fuzz")
    p.add_argument("--list", action="store_true", help="list the rows and exit")
    p.add_argument("--at", type=at.positive_float, default=6.0, help="fault time in s into the run (default 6.0: ~0.7 s "
                   "into the circle's hold)")
    p.add_argument("--estimator", choices=["ukf", "none"], default="ukf",
                   help="agent's estimator (default ukf, as on the car; none is ~20%% cheaper)")
    p.add_argument("--seed", type=at.seed, default=0, help="noise and fuzz seed >= 0")
    p.add_argument("--out-dir", type=at.output_dir, default=None, help="keep each row's MCAP log here (default: temp, removed)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_faults)
    return p


def cmd_faults(a) -> int:
    cases = default_cases(a.at)
    if a.list:
        for c in cases:
            print(f"{c.name:<26}{' '.join(c.faults)}")
        return 0
    if a.only:
        names = {c.name for c in cases}
        unknown = [n for n in a.only if n not in names]
        if unknown:
            print(f"hil faults: unknown row(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}",
                  file=sys.stderr)
            return 2
        cases = [c for c in cases if c.name in a.only]
    t_start = time.monotonic()

    def progress(i, n, c, row):
        if a.quiet:
            return
        if row is None:
            print(f"[{i + 1}/{n}] {c.name} ({' '.join(c.faults)}) ...", file=sys.stderr, flush=True)
        else:
            print(f"[{i + 1}/{n}] {c.name}: {'PASS' if row.passed else 'FAIL'} (cpu {row.cpu_s:.1f} s, "
                  f"elapsed {time.monotonic() - t_start:.0f} s)", file=sys.stderr, flush=True)

    try:
        rows = run_matrix(cases, out_dir=a.out_dir, estimator=a.estimator, seed=a.seed, t_fault=a.at,
                          progress=progress)
    except ValueError as e:  # e.g. --at before the circle's hold
        print(f"hil faults: {e}", file=sys.stderr)
        return 2
    ok = all(r.passed for r in rows)
    if a.json:
        print(json.dumps({"passed": ok, "n": len(rows), "n_passed": sum(r.passed for r in rows),
                          "estimator": a.estimator, "seed": a.seed,
                          "rows": [_clean(r.to_dict()) for r in rows]}, allow_nan=False))
    else:
        print(format_table(rows))
    return 0 if ok else 1


def _clean(x):
    """JSON-safe: non-finite floats become null (strict JSON has no NaN), tuples lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def main(argv: Optional[list[str]] = None) -> int:
    """`python -m hil.fault_matrix ...`, the same as `hil faults ...` (its own parser: hil.cli imports this module)."""
    from protocol.cli import subcommand_main

    return subcommand_main("hil", "faults", add_faults_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
