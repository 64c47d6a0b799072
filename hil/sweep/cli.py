"""`hil sweep`: the command line of a Monte-Carlo campaign (argument checks, the driver loop, the outputs).

Exit status: 0 every run of the campaign is in the table (whatever the pass
rate), 1 the cluster did not answer or some runs could not be completed
(run the same command again to finish them), 2 bad input, 130 interrupted
(the table keeps every finished run; the same command resumes).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Optional

from protocol import argtypes as at

from .spec import DESIGNS, KEEPS, RUNNERS, SCENARIOS, SpecError, SweepSpec, parse_range

EXIT_USAGE = 2


def _range_arg(text: str):
    from vehicle_agent.params import ParamError

    try:
        return parse_range(text)
    except ParamError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _hold_arg(text: str) -> float:
    import math

    from ..metrics import DEFAULT_WINDOW_S

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hold {text!r} is not a number of seconds") from None
    if not (math.isfinite(v) and v > DEFAULT_WINDOW_S):
        raise argparse.ArgumentTypeError(f"--hold must be longer than the report's {DEFAULT_WINDOW_S:g} s settling "
                                         f"window, got {text}")
    return v


def _fault_arg(text: str) -> str:
    from ..faults import parse_fault

    try:
        return str(parse_fault(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _address_arg(text: str) -> str:
    if text == "auto":
        return text
    from .runner import split_address

    try:
        split_address(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text.strip()


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    from vehicle_agent.params import field_names

    p = subparsers.add_parser(
        "sweep", help="Monte-Carlo campaign over car parameters and noise seeds, on Ray (local or a cluster)",
        description="Run SCENARIO on many virtual cars: a seeded scrambled Sobol (or Latin-hypercube) design over "
        "the --param ranges, times --seeds noise seeds, each run a lockstep `hil run` (or `hil sim`) executed as a "
        "Ray task. Writes DIR/runs.csv (one row per run), DIR/summary.json (pass rate with a 95 % Wilson "
        "interval, worst runs, Spearman sensitivity of the sideslip RMSE), DIR/sweep.png and the kept MCAP logs "
        "in DIR/logs/ (each reruns with `hil replay`). The same command on the same DIR resumes. Exit status: "
        "0 done, 1 cluster unreachable or runs left unfinished, 2 bad input, 130 interrupted.")
    p.add_argument("scenario", choices=SCENARIOS, help="manoeuvre to fly")
    p.add_argument("--samples", type=at.positive_int, required=True, metavar="N",
                   help="design points (cars)")
    p.add_argument("--param", type=_range_arg, action="append", default=[], metavar="NAME=LO:HI",
                   help=f"a swept field of the virtual car (repeatable; the agent keeps its profile); NAME one of "
                   f"{field_names()}")
    p.add_argument("--seeds", type=at.positive_int, default=1, metavar="K",
                   help="noise seeds 0..K-1 per design point (default 1)")
    p.add_argument("--controller", choices=["robust", "paper"], default=None,
                   help="the agent's drift controller (default: the agent's default)")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default", help="IMU model")
    p.add_argument("--fault", type=_fault_arg, action="append", default=[], metavar="KIND[:WHEEL]@T[+DURATION]",
                   help="inject this fault into every run (repeatable; the syntax of hil run --fault)")
    p.add_argument("--keep", choices=KEEPS, default="fail",
                   help="MCAP logs to keep in DIR/logs: fail (default: runs that did not pass), all, none; a "
                   "--runner run log reruns with `hil replay LOG --closed-loop`, a sim log is for `hil report`")
    p.add_argument("--address", type=_address_arg, default=None, metavar="auto|HOST:PORT",
                   help="join this Ray cluster (default: start a local Ray on this machine's cores)")
    p.add_argument("--workers", type=at.positive_int, default=None, metavar="W",
                   help="runs at a time (local default: the machine's cores; cluster default: all its CPUs)")
    p.add_argument("--runner", choices=RUNNERS, default="run",
                   help="run: the agent's real loop over CAN, lockstep (default); sim: hil sim, no CAN (faster)")
    p.add_argument("--hold", type=_hold_arg, default=None, metavar="S",
                   help="hold phase length [s] (default: the parameter file's); must exceed the 1 s settling window")
    p.add_argument("--design", choices=DESIGNS, default="sobol",
                   help="sobol (default; a longer campaign extends a shorter one) or lhs (Latin hypercube)")
    p.add_argument("--design-seed", type=at.seed, default=0, help="seed of the scrambled design (default 0)")
    p.add_argument("--out", type=at.output_dir, required=True, metavar="DIR", help="campaign directory (created; resumed if it exists)")
    p.set_defaults(func=cmd_sweep)
    return p


def _usage(msg: str) -> int:
    print(f"hil sweep: {msg}", file=sys.stderr)
    return EXIT_USAGE


class Progress:
    """A tqdm bar with ETA and the running pass rate on a TTY; a line every ~10 % elsewhere."""

    def __init__(self, total: int, stream=None):
        self.total, self.n, self.passed = total, 0, 0
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self.bar = None
        self.every = max(1, total // 10)
        if total and self.stream.isatty():
            from tqdm import tqdm

            try:
                cols = os.get_terminal_size(self.stream.fileno()).columns
            except (OSError, ValueError):
                cols = 0
            # a pty without a size (0 x 0) would hide the bar: a fixed size then
            fixed = {} if cols > 0 else {"ncols": 100, "nrows": 24}
            self.bar = tqdm(total=total, unit="run", file=self.stream, dynamic_ncols=cols > 0, smoothing=0.1,
                            **fixed)

    def update(self, ok: bool) -> None:
        self.n += 1
        self.passed += bool(ok)
        rate = self.passed / self.n
        if self.bar is not None:
            self.bar.set_postfix_str(f"pass {rate:.0%}", refresh=False)
            self.bar.update(1)
        elif self.n % self.every == 0 or self.n == self.total:
            el = time.monotonic() - self.t0
            eta = el / self.n * (self.total - self.n)
            print(f"  {self.n}/{self.total} runs, pass {rate:.0%}, {el:.0f} s, ETA {eta:.0f} s",
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _log_name(spec: dict) -> str:
    return os.path.join("logs", f"{spec['scenario']}-{spec['sample']:04d}-seed{spec['seed']}-{spec['key']}.mcap")


def _write_log(out: str, rel: str, data: bytes) -> None:
    path = os.path.join(out, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.part"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def make_row(spec: dict, res: dict, out: Optional[str] = None) -> dict:
    """runs.csv row of one result (writes the kept log into `out` first, so a row implies its log)."""
    from .table import flatten_report

    rel = None
    if res.get("log") and out:
        rel = _log_name(spec)
        _write_log(out, rel, res["log"])
    return {"key": spec["key"], "sample": spec["sample"], "seed": spec["seed"], **dict(spec["plant"]),
            "pass": bool(res["pass"]), "capture": res["capture"], **flatten_report(res["report"]),
            "error": res["error"], "node": res["node"], "wall_s": res["wall_s"], "log": rel}


def command_line(a, sw: SweepSpec) -> str:
    """The campaign as one command (summary.json), canonical: the same runs whatever the flags' order."""
    parts = ["hil", "sweep", sw.scenario, "--samples", str(sw.samples)]
    parts += [f"--param {p.name}={p.lo!r}:{p.hi!r}" for p in sw.ordered]
    for flag, val, default in (("--seeds", sw.seeds, 1), ("--runner", sw.runner, "run"), ("--hold", sw.hold_s, None),
                               ("--imu", sw.imu, "default"), ("--controller", sw.controller, None),
                               ("--design", sw.design, "sobol"), ("--design-seed", sw.design_seed, 0),
                               ("--keep", a.keep, "fail")):
        if val != default:
            parts.append(f"{flag} {val}")
    parts += [f"--fault {f}" for f in sw.faults]
    return " ".join([*parts, "--out", a.out])


def cmd_sweep(a) -> int:
    try:
        sw = SweepSpec(scenario=a.scenario, params=tuple(a.param), samples=a.samples, seeds=a.seeds,
                       runner=a.runner, design=a.design, design_seed=a.design_seed, hold_s=a.hold, imu=a.imu,
                       faults=tuple(a.fault), controller=a.controller)
    except SpecError as e:
        return _usage(str(e))
    from . import runner

    if a.address not in (None, "auto"):
        try:  # before anything slow or anything written: an unreachable cluster fails in seconds
            runner.probe(a.address)
        except runner.ClusterError as e:
            print(f"hil sweep: {e}", file=sys.stderr)
            return 1
    from . import worker
    from .summary import plot, summarize, write_summary
    from .table import RunsTable, TableError, columns

    if a.controller and not worker.controller_supported(a.runner):
        return _usage(f"--controller {a.controller}: this checkout's {'RunConfig' if a.runner == 'run' else 'run_sim'}"
                      f" has no controller choice yet (the robust controller, issue 12)")
    if os.path.exists(a.out) and not os.path.isdir(a.out):
        return _usage(f"--out {a.out!r} exists and is not a directory")
    os.makedirs(a.out, exist_ok=True)
    runs = sw.runs()
    try:
        table = RunsTable(os.path.join(a.out, "runs.csv"), columns(sw.names))
    except (TableError, OSError) as e:
        return _usage(str(e))
    todo = [r.to_dict() for r in runs if r.key not in table]
    foreign = len(table.rows) - (len(runs) - len(todo))
    if foreign:
        print(f"hil sweep: {foreign} rows of {a.out}/runs.csv are not runs of this campaign: kept, not summarised",
              file=sys.stderr)
    print(f"hil sweep {a.scenario}: {a.samples} samples x {a.seeds} seeds = {len(runs)} runs over "
          f"{', '.join(sw.names)} ({len(runs) - len(todo)} done, {len(todo)} to run) -> {a.out}", file=sys.stderr)
    status, lost, cluster = 0, [], None
    progress = Progress(len(todo))

    def on_result(spec: dict, res: dict) -> None:
        table.append(make_row(spec, res, a.out))
        progress.update(res["pass"])

    try:
        if todo:
            cluster = runner.connect(a.address, a.workers)
            print(f"  Ray: {cluster.address}, {cluster.nodes} node(s), {cluster.cpus} CPU(s)", file=sys.stderr)
            if cluster.local:
                in_flight = 2 * cluster.cpus
            else:
                in_flight = min(a.workers, cluster.cpus) if a.workers else 2 * cluster.cpus
            lost = runner.run_tasks(todo, a.keep, on_result, in_flight)
    except runner.ClusterError as e:
        print(f"hil sweep: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        status = 130
        print(f"\nhil sweep: interrupted; {len(table.rows)} runs in {a.out}/runs.csv, the same command resumes",
              file=sys.stderr)
    finally:
        progress.close()
        runner.disconnect()
    for spec, why in lost[:5]:
        print(f"hil sweep: run {spec['key']} (sample {spec['sample']}, seed {spec['seed']}) not completed: {why}",
              file=sys.stderr)
    if lost and status == 0:
        print(f"hil sweep: {len(lost)} runs not completed; the same command retries them", file=sys.stderr)
        status = 1
    rows = [table.rows[r.key] for r in runs if r.key in table]
    summary = summarize(rows, sw.names, sw.describe(), expected=len(runs))
    summary["command"] = command_line(a, sw)
    write_summary(os.path.join(a.out, "summary.json"), summary)
    plot(os.path.join(a.out, "sweep.png"), rows, sw.names, summary, title=f"hil sweep {a.scenario}")
    lo, hi = summary["pass_rate_wilson95"]
    caps = ", ".join(f"{k} {v}" for k, v in sorted(summary["capture"].items()))
    rate = f"{summary['pass_rate']:.1%}" if summary["runs"] else "-"
    print(f"pass {summary['passed']}/{summary['runs']} = {rate} (95 % Wilson {lo:.1%} - {hi:.1%}); capture: "
          f"{caps or '-'}; most influential: {', '.join(summary['most_influential'])} -> "
          f"{os.path.join(a.out, 'summary.json')}")
    return status
