"""One row as a lockstep run: the injector that keeps the truth-side book, and the run that
ends at the row's time."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

from protocol import odrive as od

from hil.can_lockstep import LockstepRun, RunConfig
from hil.faults import FaultInjector
from hil.fault_matrix.cases import Case
from protocol.timebase import to_ns


class EndRun(Exception):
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
            raise EndRun()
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
            self.ticks.append(Tick(t, r.agent_alive, r.agent.supervisor.state.value, tuple(ax.enabled for ax in axes),
                                   tuple(int(ax.axis_error) for ax in axes), pend() if pend else 0, wall))
        self._evidence(t)
        n_before = len(self.history)
        super().on_plant(t)
        for a in self.history[n_before:]:
            if a.fault.kind == "motor-heartbeat-loss":
                self.hb_at_start[a.fault.wheel] = self.hb_t[a.fault.wheel]
        if not tick and r.log is not None and self._dense[0] <= t <= self._dense[1]:
            r.log.truth(to_ns(t), r.car.plant.x, r.car.tau_cmd)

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
        except EndRun:
            return self.link.replies
        finally:
            self.injector.close()
