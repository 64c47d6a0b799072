"""A row's verdict from the truth: the cause of each fault, time to zero against the limit,
the latch, the controlled stop's motion, the fuzz row's metrics."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Optional

from protocol import keys
from protocol.mcap_log import read_messages

from hil.can_lockstep import LockstepRun
from hil.fault_matrix.cases import Case, ns_of
from hil.fault_matrix.running import MatrixInjector, MatrixRun


ZERO_EPS = 1e-6  # N m: |tau| at or below this is zero (an idle axis gives exactly 0.0)
CONTROLLED = frozenset({"link-loss"})  # fault kinds whose stop is the controller's (notes/stopping.md)
REST_SPEED = 0.05  # m/s: at rest (hil.metrics.REST_SPEED)
MAX_TURN_DEG = 90.0  # a controlled stop out of a drift turns the car less than this after it begins
R_SETTLED, R_SETTLE_S = 0.2, 1.0  # rad/s, s: |r| below this within this long of the stop's start
NS = 1_000_000_000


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
    P = NS // run.rc.control_hz
    p = NS // run.rc.plant_hz
    ramp = ns_of(lim.stop_ramp_s) + p
    now = P + p
    a = inj.history[0] if inj.history else None
    if a is None:
        return None
    f = a.fault
    if f.kind == "link-loss":  # a controlled stop: the supervisor's bound for it
        return (ns_of(inj.link_hb_at_start) + ns_of(lim.link_timeout), ns_of(lim.controlled_stop_s) + ramp,
                "last heartbeat + link timeout")
    if f.kind in ("imu-stale", "imu-garbage"):
        good = a.extra.get("imu_last_good")
        c_stale = _ceil_tick(ns_of(good), P) + ns_of(lim.imu_timeout) if good is not None else ns_of(a.t0)
        if f.kind == "imu-stale":
            return c_stale, ramp, "last valid IMU sample + IMU timeout"
        bad = [b for b in inj.imu_bad_t if b >= a.t0 - 1e-9]
        n, w = lim.checksum_burst, ns_of(lim.checksum_window_s)
        for i in range(n - 1, len(bad)):
            if ns_of(bad[i]) - ns_of(bad[i - n + 1]) <= w:
                c = _ceil_tick(ns_of(bad[i]), P)
                return (c, ramp, "IMU checksum burst") if c < c_stale else (c_stale, ramp, "IMU stale")
        return c_stale, ramp, "IMU stale"
    if f.kind == "motor-error":
        h = inj.first_bad_hb.get(f.wheel)
        return (_ceil_tick(ns_of(h), P), now, "first heartbeat with the error") if h is not None else None
    if f.kind == "motor-heartbeat-loss":
        h = inj.hb_at_start.get(f.wheel)
        return _ceil_tick(ns_of(h), P) + ns_of(lim.motor_hb_timeout), now, "last heartbeat + heartbeat timeout"
    if f.kind == "agent-stall":
        rx = a.extra.get("last_rx")
        wd = run.car.cfg.watchdog_s
        return ns_of(max(rx)) + ns_of(wd), 2 * p, "last frame to the axes + watchdog"
    if f.kind in ("estop-zenoh", "estop-can"):
        return ns_of(a.t0), now, "first e-stop"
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


def judge(case: Case, run: MatrixRun, path: str, t_fault: float) -> Row:
    inj: MatrixInjector = run.injector
    fail: list[str] = []
    row = Row(case.name, ", ".join(case.faults), False, fail, t_fault=t_fault)
    motion, states, stats = _read_log(path, run.rc.vehicle_id)
    truth = [(d["t_ns"], max(abs(x) for x in d["tau"])) for d in motion]
    tf = ns_of(inj.history[0].t0) if inj.history else ns_of(t_fault)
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
    row.t_cause, row.limit_s = tc / NS, limit / NS
    row.detect_s = (tc - tf) / NS
    row.extra["cause"] = what
    # zero for good: the first sample of the all-zero tail of the run
    nz = [t for t, m in after if m > ZERO_EPS]
    if after[-1][1] > ZERO_EPS:
        fail.append(f"torque not zero at the end of the run ({after[-1][1]:.4f} N m)")
    else:
        t_zero = next(t for t, _ in after if t > nz[-1]) if nz else after[0][0]
        row.time_to_zero_s = (t_zero - tc) / NS
        if t_zero - tc > limit:
            fail.append(f"time to zero {row.time_to_zero_s:.4f} s > limit {row.limit_s:.4f} s ({what})")
    deadline = tc + limit
    controlled = inj.history[0].fault.kind in CONTROLLED
    if controlled and row.time_to_zero_s is not None:
        _judge_controlled(motion, states, tc, ns_of(row.time_to_zero_s) + tc, row)
        deadline = min(deadline, ns_of(row.time_to_zero_s) + tc)  # the latch holds from the car's rest on
    row.tau_max_after_limit = max((m for t, m in after if t >= deadline), default=0.0)
    if row.tau_max_after_limit > ZERO_EPS:
        fail.append(f"|tau| {row.tau_max_after_limit:.4f} N m after the limit")
    # the latch: from the limit until the first accepted reset/arm
    t_release = next((t for t, v, ok, _ in inj.replies if ok and v in ("reset", "arm") and t >= tf / NS - 1e-9),
                     math.inf)
    bad_axes = bad_state = 0
    for k in inj.ticks:
        if ns_of(k.t) < deadline or k.t >= t_release - 1e-9:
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
    from hil.metrics import stop_summary

    fail, ex = row.failures, row.extra
    t_stop = next((t for t, st in states if t >= tc - NS // 10 and st == "stopping"), None)
    if t_stop is None:
        fail.append("the supervisor never started a stop")
        return
    m = stop_summary(motion, t_stop, t_zero, settle_s=R_SETTLE_S, rest_speed=REST_SPEED)
    ex["stop_start"] = t_stop / NS
    ex["r_at_stop"] = m["r_start"]
    ex["turn_after_stop_deg"] = m["turn_deg"]
    ex["r_max_after_settle"] = m["r_max_after_settle"]
    ex["speed_at_zero"] = m["speed_end"]
    ex["rest_after_cause_s"] = None if m["t_rest_s"] is None else m["t_rest_s"] + (t_stop - tc) / NS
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
    from hil import metrics
    from hil.report import report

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
    before = [s for s in stats if s[0] < ns_of(t0)]
    after = [s for s in stats if s[0] >= ns_of(t1)]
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
    P = NS // run.rc.control_hz
    win = [(t, s) for t, s in states if ns_of(t0) <= t <= ns_of(t1)]
    gaps = [b[0] - a_[0] for a_, b in zip(win, win[1:])]
    ex["periods_in_fuzz"] = len(win)
    ex["max_period_gap_s"] = max(gaps) / NS if gaps else None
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
