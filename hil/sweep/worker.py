"""One campaign run, flown and scored in the calling process (a Ray worker, or a plain test/benchmark).

The project is imported here at module level, on purpose: a Ray worker
imports this module once, the first time it gets a task, and then runs many
tasks with the runners, the numba kernels and the equilibrium cache already
warm -- no process start and no import per run.

`execute` takes and returns plain data (dicts, str, bytes), so nothing but
this module's name crosses the wire and a worker on another machine needs
only the same checkout installed. The MCAP log is written to the worker's
own temporary directory and comes back as bytes only when `keep` asks for it
(the driver writes it into DIR/logs), so a cluster needs no shared disk.
"""
from __future__ import annotations

import dataclasses
import inspect
import os
import tempfile
import time
from typing import Optional

from vehicle_agent.params import SIM, with_overrides

from .. import metrics
from ..can_lockstep import LockstepRun, RunConfig
from ..faults import parse_fault
from ..report import run_table
from ..runlog import load_series
from ..sim_run import run_sim
from .capture import classify

TEST_KILL_ENV = "HIL_SWEEP_TEST_KILL_ONCE"  # tests only: path of a marker file, see _test_kill_hook


def controller_supported(runner: str) -> bool:
    """Whether this checkout's runner takes a controller choice (RunConfig.controller, issue 12)."""
    if runner == "run":
        return "controller" in {f.name for f in dataclasses.fields(RunConfig)}
    return "controller" in inspect.signature(run_sim).parameters


def _node_id() -> str:
    try:
        import ray

        if ray.is_initialized():
            return ray.get_runtime_context().get_node_id()
    except Exception:  # noqa: BLE001 -- no Ray here: an in-process run
        pass
    return "local"


def _test_kill_hook() -> None:
    """Tests of the retry path: the first task (on this machine) to find no marker file creates it and
    kills its own worker process, as an OOM kill or a crashed node would. Off unless the variable is set."""
    marker = os.environ.get(TEST_KILL_ENV)
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    os._exit(17)


def fly(spec: dict, out: str, log_frames: bool = True) -> None:
    """Run one spec (RunSpec.to_dict()) and write its MCAP log to `out`."""
    plant = with_overrides(SIM, dict(spec["plant"]))
    over = {"hold_s": spec["hold_s"]} if spec.get("hold_s") is not None else {}
    ctl = {"controller": spec["controller"]} if spec.get("controller") is not None else {}
    if spec["runner"] == "sim":
        run_sim(spec["scenario"], out, seed=spec["seed"], params=SIM, plant_params=plant, **ctl, **over)
        return
    rc = RunConfig(scenario=spec["scenario"], seed=spec["seed"], imu=spec.get("imu", "default"), params=SIM,
                   plant_params=plant, faults=[parse_fault(f) for f in spec.get("faults", ())],
                   plan_overrides=over, log_frames=log_frames, **ctl)
    LockstepRun(rc, out=out).run()


def score(path: str, scenario: str) -> tuple[dict, bool, str, str]:
    """(hil report --json object, pass, capture, error) of a written log."""
    s = load_series(path)
    cap = classify(s)
    try:
        tab = run_table(s)
    except ValueError as e:  # e.g. no hold longer than the settling window
        return {}, False, cap, str(e)
    return tab, not metrics.meets_paper(tab, scenario), cap, ""


def execute(spec: dict, keep: str = "fail") -> dict:
    """Fly and score one run; a run that raises is a result too (error set, pass False), never a lost task.

    Returns {key, report, pass, capture, error, node, wall_s, cpu_s, log}: log is the MCAP's bytes when kept
    (keep 'all', or 'fail' and the run did not pass), else None.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    _test_kill_hook()
    fd, path = tempfile.mkstemp(prefix=f"hil-sweep-{spec['key']}-", suffix=".mcap")
    os.close(fd)
    tab, ok, cap, err = {}, False, "error", ""
    log: Optional[bytes] = None
    try:
        try:
            fly(spec, path, log_frames=keep != "none")
            tab, ok, cap, err = score(path, spec["scenario"])
        except Exception as e:  # noqa: BLE001 -- recorded in the row
            err = f"{type(e).__name__}: {e}".splitlines()[0]
        if keep == "all" or (keep == "fail" and not ok):
            try:
                with open(path, "rb") as f:
                    log = f.read() or None
            except OSError:
                log = None
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass
    return {"key": spec["key"], "report": tab, "pass": ok, "capture": cap, "error": err, "node": _node_id(),
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "log": log}
