"""`hil faults` / `python -m hil.fault_matrix`: the parser, the table and the JSON."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Optional, Sequence

from protocol import argtypes as at
from hil.fault_matrix.cases import default_cases
from hil.fault_matrix.judging import MAX_TURN_DEG, R_SETTLE_S, Row
from hil.fault_matrix.matrix import run_matrix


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
