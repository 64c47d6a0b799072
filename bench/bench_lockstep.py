"""Lockstep speed as a multiple of real time, and where the time goes.

Runs, side by side in one process and repeated (median reported):
  sim        issue 2's loop without CAN (plant 1 kHz + controller 200 Hz), MCAP log
  run/none   the agent's real loop over CAN frames against the emulated car, no estimator, MCAP log
  run/ukf    the same with the UKF (the default agent)
  run/ukf/virtual  the same on python-can's threaded `virtual` bus instead of the `lockstep` interface
then one profiled run/ukf split by component (timers wrapped around the component entry points).
Usage: python bench/bench_lockstep.py [--repeats 3] [--hold 4]
CPU seconds (process_time) are used for the ratio: the machine is shared, wall time is noise.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict


def _sim(hold):
    from hil.sim_run import run_sim

    out = tempfile.mktemp(suffix=".mcap")
    recs = run_sim("circle", out, seed=1, hold_s=hold)
    return recs[-1].t


def _run(hold, estimator, bus="lockstep", timers=None):
    from hil.can_lockstep import LockstepRun, RunConfig

    out = tempfile.mktemp(suffix=".mcap")
    r = LockstepRun(RunConfig(scenario="circle", seed=1, estimator=estimator, bus_interface=bus,
                              plan_overrides={"hold_s": hold}), out=out)
    if timers is not None:
        _instrument(r, timers)
    r.run()
    return r.clock.now()


def _plant_only(seconds):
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hold", type=float, default=4.0, help="hold seconds of the circle (run length ~ hold + 7 s)")
    a = ap.parse_args(argv)
    print(f"command: python bench/bench_lockstep.py --repeats {a.repeats} --hold {a.hold}")
    rows = [("sim (no CAN)", lambda: _sim(a.hold)),
            ("run over CAN, no estimator", lambda: _run(a.hold, "none")),
            ("run over CAN, UKF", lambda: _run(a.hold, "ukf")),
            ("run over CAN, UKF, python-can virtual bus", lambda: _run(a.hold, "ukf", "virtual")),
            ("plant alone (RK4 at 1 kHz)", lambda: _plant_only(a.hold + 7.0))]
    print(f"{'configuration':<44}{'x real time (CPU)':>20}{'min':>8}{'max':>8}")
    for name, fn in rows:
        med, lo, hi = measure(fn, a.repeats)
        print(f"{name:<44}{med:>20.1f}{lo:>8.1f}{hi:>8.1f}")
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
