"""`hil replay`: the command line over the replays (a thin shell: parse, run, print, exit status)."""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from typing import Any, Iterable, Optional

from .agent import agent_replay
from .config import ReplayOptions
from .decode import decode_check
from .log import ReplayError
from .plant import DEFAULT_TOLERANCES, plant_replay
from .readers import open_log
from .rerun import closed_loop_rerun

from protocol import argtypes as at

REGENERATE_HINT = "if this change is intended, run python tests/data/regenerate.py (and commit the new golden logs)"


def _parse_set(items: Iterable[str]) -> dict:
    """['circle.gains.kp_r=0.7'] -> {'circle': {'gains': {'kp_r': 0.7}}} (values are TOML values)."""
    import tomllib

    out: dict = {}
    for s in items:
        key, sep, val = s.partition("=")
        if not sep or not key.strip():
            raise ReplayError(f"--set {s!r}: expected TABLE.KEY=VALUE, e.g. circle.gains.kp_r=0.7")
        try:
            v = tomllib.loads(f"v = {val.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            v = val.strip()
        d = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def _parse_kv(items: Iterable[str], what: str) -> dict:
    out = {}
    for s in items:
        k, sep, v = s.partition("=")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ReplayError(f"{what} {s!r}: expected KEY=NUMBER") from None
        if not sep or not math.isfinite(out[k.strip()]):
            raise ReplayError(f"{what} {s!r}: expected KEY=NUMBER, a finite number")
    return out


def _parse_commands(items: Iterable[str]) -> list[tuple[str, float]]:
    out = []
    for s in items:
        v, sep, t = s.rpartition("@")
        try:
            out.append((v, float(t)))
        except ValueError:
            raise ReplayError(f"--command {s!r}: expected VERB@SECONDS, e.g. arm@0.6") from None
        if not sep or not v or not 0 <= out[-1][1] < math.inf:
            raise ReplayError(f"--command {s!r}: expected VERB@SECONDS, e.g. arm@0.6")
    return out


def add_replay_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "replay", help="replay a log against a fresh agent and against the plant (CI regression check)",
        description="Agent replay: feed the logged received CAN frames and commands to a fresh agent on a "
        "simulated clock and compare the frames it sends with the logged ones (identical, or the first "
        "diverging frame and the torque deltas). Plant replay: drive the virtual car with the logged sent "
        "frames from the logged initial state and compare its trajectory with the logged truth. Accepts an "
        "MCAP run log or a CAN capture (candump -L .log or any python-can log format). Exit status: 0 pass, "
        "1 regression, 2 unusable input.")
    p.add_argument("log", help="MCAP run log (hil run) or CAN capture (.log candump -L, .asc, .blf, ...)")
    p.add_argument("--mode", choices=["auto", "agent", "plant"], default="auto",
                   help="auto: every replay the source allows (default)")
    p.add_argument("--vehicle", type=at.vehicle_id, default=None, help="vehicle id (default: the only one in the log)")
    p.add_argument("--controller-file", type=at.input_file, default=None, metavar="TOML",
                   help="agent replay with this controller parameter file instead of the built-in one")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override a controller parameter for the agent replay (repeatable), "
                   "e.g. circle.gains.kp_r=0.7")
    p.add_argument("--estimator", choices=["ukf", "none"], default=None,
                   help="agent's estimator (default: the log's metadata, else ukf)")
    p.add_argument("--control-hz", type=at.control_hz, default=None,
                   help="agent rate (default: metadata, else inferred from the log's timestamps: the State stream, "
                        "a capture's send bursts; else 200)")
    p.add_argument("--controller", choices=["robust", "paper"], default=None,
                   help="agent's drift hold law (default: the log's metadata; a log without it: paper)")
    p.add_argument("--plan-override", action="append", default=[], metavar="KEY=NUMBER",
                   help="manoeuvre table override the run used, e.g. hold_s=2 (default: metadata)")
    p.add_argument("--tol", action="append", default=[], metavar="KEY=NUMBER",
                   help=f"plant replay tolerance override ({', '.join(DEFAULT_TOLERANCES)})")
    p.add_argument("--seed", type=at.seed, default=None, help="plant/sensor seed >= 0 (default: metadata, else 0)")
    p.add_argument("--command", action="append", default=[], metavar="VERB@SECONDS",
                   help="capture only: a command the agent got (repeatable; default: inferred from the frames)")
    p.add_argument("--scenario", choices=["circle", "figure-eight"], default=None,
                   help="capture only: the manoeuvre started (default circle)")
    p.add_argument("--closed-loop", metavar="OUT.mcap", nargs="?", const="", default=None, type=at.output_file,
                   help="also fly the logged run again, closed loop, with the replay's agent (same seed, faults "
                   "and command times) and print the report table deltas; the rerun is written to OUT.mcap")
    p.add_argument("--window", type=at.nonneg_float, default=1.0,
                   help="--closed-loop: settling window of the table [s] (>= 0)")
    p.add_argument("--strict", action="store_true",
                   help="capture only: count a non-identical agent replay as a failure (for lockstep captures)")
    p.add_argument("--json", action="store_true", help="one JSON summary line after the report")
    p.set_defaults(func=cmd_replay)
    return p


def cmd_replay(a) -> int:
    from vehicle_agent.manoeuvres import ParamsError
    from vehicle_agent.safety import SafetyConfigError

    try:
        return _cmd_replay(a)
    except (ReplayError, ParamsError, SafetyConfigError) as e:  # unusable input (log, --controller-file, --set)
        print(f"hil replay: {e}", file=sys.stderr)
        return 2


def _cmd_replay(a) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = open_log(a.log, a.vehicle, control_hz=a.control_hz, commands=_parse_commands(a.command) or None,
                       scenario=a.scenario)
    plan_over = _parse_kv(a.plan_override, "--plan-override") or None
    opts = ReplayOptions(controller_file=a.controller_file, controller_overrides=_parse_set(a.set) or None,
                         estimator=a.estimator, control_hz=a.control_hz, plan_overrides=plan_over,
                         controller=a.controller)
    tol = _parse_kv(a.tol, "--tol")
    ok = True
    summary: dict[str, Any] = {"log": a.log, "kind": log.kind, "truncated": log.truncation is not None}
    if log.truncation:
        print(f"hil replay: WARNING: {log.truncation}", file=sys.stderr)
    if log.kind == "capture":
        dc = decode_check(log)
        print(dc.format())
        ok &= dc.ok
        summary["decode_ok"] = dc.ok
    want_agent = a.mode in ("auto", "agent")
    want_plant = a.mode in ("auto", "plant")
    if want_agent:
        has_tx = any(f.dir == "tx" for f in log.frames)
        has_rx = any(f.dir == "rx" for f in log.frames)
        if log.kind == "capture" and not (has_tx and has_rx):
            msg = "agent replay needs both directions (agent commands and feedback) in the capture"
            if a.mode == "agent":
                raise ReplayError(msg)
            print(f"agent replay: skipped: {msg}")
        else:
            r = agent_replay(log, opts)
            print(r.format())
            if log.kind == "mcap" or a.strict:
                ok &= r.identical
            elif not r.identical:
                print("  (a capture's steps and commands are inferred, so a real-time capture need not replay "
                      "identically: not counted in the verdict; --strict counts it)")
            summary["agent"] = {"identical": r.identical, "differing_frames": r.differing_frames,
                                "torque_rms_diff": r.torque_rms_diff,
                                "first_t": r.first.t_ns / 1e9 if r.first else None}
    if want_plant:
        if not any(f.dir == "tx" for f in log.frames):
            msg = "plant replay needs the agent's sent frames; the source has none"
            if a.mode == "plant":
                raise ReplayError(msg)
            print(f"plant replay: skipped: {msg}")
        else:
            pr = plant_replay(log, tol or None, seed=a.seed)
            print(pr.format())
            if pr.has_truth:
                ok &= pr.within_tolerance
            summary["plant"] = {"has_truth": pr.has_truth, "within_tolerance": pr.within_tolerance,
                                "max_error": {k: e for k, (e, _) in pr.errors.items()},
                                "feedback_identical": [pr.feedback_identical, pr.feedback_compared]}
    if a.closed_loop is not None:
        cl = closed_loop_rerun(log, opts, out=a.closed_loop or None, window_s=a.window)
        print(cl.format())
        summary["closed_loop"] = {"out": cl.out, "truth_first_diff_s": (
            None if cl.truth_first_diff_ns is None else cl.truth_first_diff_ns / 1e9),
            "yaw_rate_rmse_delta": cl.rerun["yaw_rate_rmse"] - cl.logged["yaw_rate_rmse"],
            "beta_rmse_deg_delta": cl.rerun["beta_rmse_deg"] - cl.logged["beta_rmse_deg"]}
    if not ok:
        hint = f"; {REGENERATE_HINT}" if log.kind == "mcap" else ""
        print(f"hil replay: REGRESSION against {a.log}{hint}", file=sys.stderr)
    summary["pass"] = bool(ok)
    if a.json:
        print(json.dumps(summary))
    return 0 if ok else 1


def main(argv: Optional[list[str]] = None) -> int:
    """`python -m hil.replay ...`, the same as `hil replay ...` (its own parser: hil.cli imports this module)."""
    from protocol.cli import subcommand_main

    return subcommand_main("hil", "replay", add_replay_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
