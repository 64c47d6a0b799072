"""Lockstep speed as a multiple of real time, and where the time goes.

Runs, side by side in one process and repeated (median reported):
  sim        issue 2's loop without CAN (plant 1 kHz + controller 200 Hz), MCAP log
  run/none   the agent's real loop over CAN frames against the emulated car, no estimator, MCAP log
  run/ukf    the same with the UKF (the default agent)
  run/ukf/virtual  the same on python-can's threaded `virtual` bus instead of the `lockstep` interface
then one profiled run/ukf split by component (timers wrapped around the component entry points).

With --baseline REV, instead: every configuration is run alternately by the code at git revision REV
(checked out into a temporary worktree) and by the working tree, each run in a fresh process, and
the table shows both medians, the speed-up, and whether the two wrote byte-identical MCAP logs
(they must, for the same seed, unless a change was meant to alter results).

Usage: python bench/bench_lockstep.py [--repeats 3] [--hold 4] [--baseline REV]
CPU seconds (process_time) are used for the ratio: the machine is shared, wall time is noise.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _sim(hold, out=None):
    from hil.sim_run import run_sim

    out = out or tempfile.mktemp(suffix=".mcap")
    recs = run_sim("circle", out, seed=1, hold_s=hold)
    return recs[-1].t


def _run(hold, estimator, bus="lockstep", timers=None, out=None):
    from hil.can_lockstep import LockstepRun, RunConfig

    out = out or tempfile.mktemp(suffix=".mcap")
    r = LockstepRun(RunConfig(scenario="circle", seed=1, estimator=estimator, bus_interface=bus,
                              plan_overrides={"hold_s": hold}), out=out)
    if timers is not None:
        _instrument(r, timers)
    r.run()
    return r.clock.now()


def _plant_only(seconds, out=None):
    from hil.plant import Plant

    p = Plant()
    p.x[3] = 2.0
    n = int(seconds * 1000)
    for _ in range(n):
        p.step((0.1, 0.4, 0.0, 0.3), 1e-3)
    return seconds


def _wrap(obj, name, label, timers):
    f = getattr(obj, name)

    def w(*a, **k):
        t0 = time.process_time()  # CPU time: on a shared host wall time is mostly other processes
        try:
            return f(*a, **k)
        finally:
            timers[label] += time.process_time() - t0

    setattr(obj, name, w)


def _instrument(r, timers):
    import vehicle_agent.controller as ctl
    import vehicle_agent.loop as loop
    import vehicle_agent.safety as safety

    _wrap(r.car.plant, "step", "plant (RK4 1 kHz)", timers)
    _wrap(r.car, "_send", "car: CAN send", timers)
    _wrap(r.car, "_drain", "car: CAN receive + emulators", timers)
    _wrap(r.io, "poll", "agent: CAN receive + decode", timers)
    _wrap(r.io, "send", "agent: CAN encode + send", timers)
    _wrap(r.agent, "_estimate", "agent: estimator", timers)
    _wrap(r.agent, "_publish", "agent: telemetry (-> MCAP)", timers)
    _wrap(r.log, "truth", "log: truth + pose", timers)
    _wrap(r.log, "can_frame", "log: CAN frames", timers)
    loop.ctl = type("C", (), {k: getattr(ctl, k) for k in dir(ctl) if not k.startswith("__")})
    _wrap(loop.ctl, "step", "agent: controller", timers)
    loop.safety = type("S", (), {k: getattr(safety, k) for k in dir(safety) if not k.startswith("__")})
    _wrap(loop.safety, "step", "agent: safety supervisor", timers)
    _wrap(r.agent, "step", "agent: whole step", timers)
    _wrap(r.car, "step", "car: whole step", timers)


def measure(fn, repeats):
    xs = []
    for _ in range(repeats):
        c0 = time.process_time()
        sim_t = fn()
        xs.append(sim_t / (time.process_time() - c0))
    return statistics.median(xs), min(xs), max(xs)


# name, what --child runs, whether it writes a log
CONFIGS = {
    "sim": ("sim (no CAN)", lambda hold, out: _sim(hold, out), True),
    "run-none": ("run over CAN, no estimator", lambda hold, out: _run(hold, "none", out=out), True),
    "run-ukf": ("run over CAN, UKF", lambda hold, out: _run(hold, "ukf", out=out), True),
    "run-ukf-virtual": ("run over CAN, UKF, python-can virtual bus",
                        lambda hold, out: _run(hold, "ukf", "virtual", out=out), True),
    "plant": ("plant alone (RK4 at 1 kHz)", lambda hold, out: _plant_only(hold + 7.0), False),
}


def _child(name: str, hold: float, out: str | None) -> int:
    """One timed run in this process (after a short untimed one for the imports); prints the ratio."""
    fn = CONFIGS[name][1]
    fn(min(hold, 0.5), None)
    c0 = time.process_time()
    sim_t = fn(hold, out)
    print(sim_t / (time.process_time() - c0))
    return 0


def _worktree(rev: str, where: str) -> None:
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", where, rev],
                   check=True, capture_output=True, text=True)


def _baseline(rev: str, repeats: int, hold: float) -> int:
    """Alternate fresh processes of REV and of the working tree; medians, speed-up, log identity."""
    tmp = tempfile.mkdtemp(prefix="bench-lockstep-")
    wt = os.path.join(tmp, "baseline")
    _worktree(rev, wt)
    try:
        print(f"baseline: {rev} ({wt}); current: the working tree {REPO}")
        print(f"{'configuration':<44}{'before':>9}{'after':>9}{'speed-up':>10}  identical log")
        for name, (label, _, logs) in CONFIGS.items():
            ratios: dict[str, list[float]] = {"before": [], "after": []}
            digests: dict[str, set] = {"before": set(), "after": set()}
            for i in range(repeats):
                for side, root in (("before", wt), ("after", str(REPO))):
                    out = os.path.join(tmp, f"{name}-{side}-{i}.mcap") if logs else None
                    env = dict(os.environ, PYTHONPATH=root)
                    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--hold", str(hold)]
                    if out:
                        cmd += ["--out", out]
                    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
                    if p.returncode != 0:
                        print(f"{label}: {side} run failed:\n{p.stderr.strip()[-2000:]}")
                        return 1
                    ratios[side].append(float(p.stdout.strip().splitlines()[-1]))
                    if out:
                        digests[side].add(hashlib.sha256(Path(out).read_bytes()).hexdigest())
                        os.unlink(out)
            b, a = statistics.median(ratios["before"]), statistics.median(ratios["after"])
            same = "-" if not logs else ("yes" if digests["before"] == digests["after"]
                                         and len(digests["after"]) == 1 else "NO")
            print(f"{label:<44}{b:>8.1f}x{a:>8.1f}x{a / b:>9.2f}x  {same}")
        print(f"(medians of {repeats} alternating runs each, x real time in CPU seconds, hold {hold} s)")
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", wt], capture_output=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hold", type=float, default=4.0, help="hold seconds of the circle (run length ~ hold + 7 s)")
    ap.add_argument("--baseline", metavar="REV", help="compare with the code at this git revision (fresh processes)")
    ap.add_argument("--child", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.repeats < 1 or not a.hold > 0:
        ap.error("--repeats must be >= 1 and --hold > 0")
    if a.child:
        return _child(a.child, a.hold, a.out)
    if a.baseline:
        return _baseline(a.baseline, a.repeats, a.hold)
    print(f"command: python bench/bench_lockstep.py --repeats {a.repeats} --hold {a.hold}")
    print(f"{'configuration':<44}{'x real time (CPU)':>20}{'min':>8}{'max':>8}")
    for name, (label, fn, _) in CONFIGS.items():
        med, lo, hi = measure(lambda: fn(a.hold, None), a.repeats)
        print(f"{label:<44}{med:>20.1f}{lo:>8.1f}{hi:>8.1f}")
    timers: dict = defaultdict(float)
    c0 = time.process_time()
    sim_t = _run(a.hold, "ukf", timers=timers)
    total = time.process_time() - c0
    print(f"\nprofile of one 'run over CAN, UKF' ({sim_t:.1f} s simulated, {total:.2f} s CPU, "
          f"{sim_t / total:.1f}x):")
    for k, v in sorted(timers.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<36}{v:>8.2f} s  {v / total:>6.1%}   {v / sim_t * 1e3:>7.1f} ms per simulated s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
