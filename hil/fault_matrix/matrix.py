"""Running the rows: each case a lockstep run judged by its truth, logs kept or in a temp dir."""
from __future__ import annotations

import os
import tempfile
import time
import uuid
from typing import Callable, Optional, Sequence

from vehicle_agent import manoeuvres

from hil.can_lockstep import RunConfig
from hil.faults import parse_fault
from hil.fault_matrix.cases import Case, default_cases
from hil.fault_matrix.judging import Row, judge
from hil.fault_matrix.running import MatrixRun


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
    row = judge(case, run, path, t_fault)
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
