#!/usr/bin/env python3
"""Regenerate the golden logs that tests/test_replay.py replays on every CI run.

Run from the repository root, inside the project's venv:

    python tests/data/regenerate.py            # all golden logs
    python tests/data/regenerate.py circle     # only some (names below)
    python tests/data/regenerate.py --check    # regenerate into a temp dir, compare, change nothing

Each log is a lockstep run (hil.can_lockstep.LockstepRun: the agent's real
loop and the virtual car over CAN on one simulated clock), shortened with
plan overrides so it stays under 2 MB. A lockstep run is a pure function of
its RunConfig and the code, so regenerating without a code change gives
byte-identical files (--check verifies that). Regenerate, and commit the new
files, whenever the agent or the controller legitimately changes: the
replay test fails until you do.
"""
from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

MAX_BYTES = 2_000_000


def golden_configs():
    """name -> RunConfig; the durations keep every file < 2 MB (about 190 kB per simulated second)."""
    from hil.can_lockstep import RunConfig
    from hil.faults import parse_fault

    return {
        # accelerate 3 s, pulse (to |r| 1.8), hold 2 s, the stop phase to rest (~2.1 s), 0.5 s tail
        "circle": RunConfig(scenario="circle", seed=11, plan_overrides={"hold_s": 2.0}),
        # both holds 0.7 s, the stop phase, a 0.3 s tail
        "figure-eight": RunConfig(scenario="figure-eight", seed=12, plan_overrides={"hold_s": 0.7}, tail_s=0.3),
        # the ground-station heartbeat stops in the hold: the supervisor's controlled stop from the drift
        "fault-link-loss": RunConfig(scenario="circle", seed=13, plan_overrides={"hold_s": 2.5},
                                     faults=[parse_fault("link-loss@5.6")]),
    }


def generate(name: str, out_dir: Path) -> Path:
    from hil.can_lockstep import LockstepRun

    rc = golden_configs()[name]
    out = out_dir / f"{name}.mcap"
    replies = LockstepRun(rc, out=str(out)).run()
    refused = [r for r in replies if not r[1]]
    if refused:
        raise SystemExit(f"{name}: commands refused: {refused}")
    size = out.stat().st_size
    if size >= MAX_BYTES:
        raise SystemExit(f"{name}: {size} bytes >= {MAX_BYTES}: shorten its plan_overrides")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help=f"which logs (default all: {', '.join(golden_configs())})")
    ap.add_argument("--check", action="store_true", help="regenerate into a temp dir and compare with tests/data")
    a = ap.parse_args(argv)
    names = a.names or list(golden_configs())
    unknown = set(names) - set(golden_configs())
    if unknown:
        ap.error(f"unknown golden logs {sorted(unknown)}; known: {', '.join(golden_configs())}")
    if a.check:
        with tempfile.TemporaryDirectory() as d:
            bad = []
            for n in names:
                new = generate(n, Path(d))
                old = HERE / new.name
                same = old.exists() and filecmp.cmp(old, new, shallow=False)
                print(f"{n}: {'identical' if same else 'DIFFERS'}")
                if not same:
                    bad.append(n)
            return 1 if bad else 0
    for n in names:
        out = generate(n, HERE)
        print(f"{out.relative_to(HERE.parents[1])}: {out.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
