"""`hil sim` / `hil run` CPU for the same manoeuvre, whole processes, beside an older checkout.

`hil sim` is the controller on the plant without CAN; `hil run` is the
agent's real loop against the emulated car over CAN frames, logging every
frame. Both are lockstep (deterministic, faster than real time). Each
repeat runs, in fresh processes and alternating, sim and run of this tree
and (with --tree DIR, e.g. `git archive 1cf9f7f | tar -x -C DIR`) of the
other checkout through the same venv (PYTHONPATH=DIR). Reported per
variant: median CPU seconds (user + system of the whole process, from
getrusage of the reaped child), the simulated duration as a multiple of
that CPU time and of the wall time, and the ratio CPU(sim) / CPU(run).

    python bench/bench_sim_run.py [--repeats 3] [--manoeuvre figure-eight] [--tree DIR]
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def once(tree: str, cmd: str, manoeuvre: str, out: str) -> tuple[float, float, float]:
    """(cpu s, wall s, simulated s) of one `hil <cmd> <manoeuvre>` process."""
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "hil.cli", cmd, manoeuvre, "--seed", "3", "--out", out, "--quiet"],
                       env=env, cwd=tree or REPO, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"hil {cmd} failed ({tree or 'this tree'}):\n{p.stdout}\n{p.stderr}")
    from protocol.mcap_log import summarize

    s = summarize(out)
    return (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime), wall, (s.end_ns - s.start_ns) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--manoeuvre", default="figure-eight", choices=("circle", "figure-eight"))
    ap.add_argument("--tree", default="", help="another checkout to run beside this one")
    a = ap.parse_args()
    trees = {"this tree": ""}
    if a.tree:
        trees[f"tree {a.tree}"] = str(Path(a.tree).resolve())
    print(f"hil sim|run {a.manoeuvre} --seed 3, {a.repeats} repeats, load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores at start")
    res: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as d:
        for name, tree in trees.items():  # warm-up: byte-compile, numba caches
            for cmd in ("sim", "run"):
                once(tree, cmd, a.manoeuvre, os.path.join(d, "warm.mcap"))
        for k in range(a.repeats):
            for name, tree in trees.items():
                for cmd in ("sim", "run"):
                    res.setdefault((name, cmd), []).append(once(tree, cmd, a.manoeuvre, os.path.join(d, f"{k}.mcap")))
    print(f"{'variant':<34} {'CPU s':>7} {'wall s':>7} {'sim s':>6} {'x real time (CPU)':>18} {'(wall)':>7}")
    cpu = {}
    for (name, cmd), runs in res.items():
        c = statistics.median(r[0] for r in runs)
        w = statistics.median(r[1] for r in runs)
        sim_s = runs[0][2]
        cpu[(name, cmd)] = c
        print(f"{name + ' hil ' + cmd:<34} {c:>7.2f} {w:>7.2f} {sim_s:>6.1f} {sim_s / c:>18.2f} {sim_s / w:>7.2f}")
    for name in trees:
        print(f"{name}: CPU(sim) / CPU(run) = {cpu[(name, 'sim')] / cpu[(name, 'run')]:.2f}")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
