"""What telemetry costs the control loop: compute per period with it on vs off, and period jitter.

1. Compute: the agent's step() (lockstep virtual car on the same thread, UKF on) with
   (a) a null link that drops every message, (b) the Zenoh AgentLink publishing every stream on loopback
   (scouting off) to a subscriber in this process; CPU time per step of the agent only, medians of repeats,
   interleaved so both see the same machine load.
2. Jitter: a real-time 200 Hz loop's wake-up lateness (p50/p99/max) for (a) a bare sleep loop doing nothing,
   (b) the agent + virtual car with telemetry off, (c) with telemetry on; side by side in one run.
Usage: python bench/bench_loop_jitter.py [--seconds 4] [--repeats 3]
"""
from __future__ import annotations

import argparse
import socket
import statistics
import sys
import time

import numpy as np


class ScenarioLink:
    """Commands from the scenario (heartbeat, arm, circle) as in a lockstep run; telemetry to `sink`."""

    def __init__(self, sink=None):
        from hil.can_lockstep import LockstepLink

        self.cmds = LockstepLink(lambda m: None)
        self.sink = sink

    def publish(self, m):
        if self.sink is not None:
            self.sink.publish(m)

    def poll_commands(self):
        return self.cmds.poll_commands()

    def close(self):
        if self.sink is not None:
            self.sink.close()


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make(link_kind):
    from hil.can_lockstep import LockstepRun, RunConfig

    run = LockstepRun(RunConfig(scenario="circle", seed=1), out=None)
    sub = None
    if link_kind == "zenoh":
        import zenoh

        from vehicle_agent.telemetry import AgentLink, LinkConfig

        ep = f"tcp/127.0.0.1:{_port()}"
        link = ScenarioLink(AgentLink(LinkConfig(listen=(ep,))))
        from protocol import zenoh_rules

        sess = zenoh.open(zenoh_rules.apply(zenoh.Config(), zenoh_rules.session_overrides(False, connect=[ep])))
        n = [0]
        sub = (sess, sess.declare_subscriber("drift/car0/telemetry/**", lambda s: n.__setitem__(0, n[0] + 1)), n)
        time.sleep(0.5)
    else:
        link = ScenarioLink()
    run.agent.link = link
    # hand the agent a heartbeat each step so it arms and flies like in a run
    return run, link, sub


def _drive(run, steps, timer=None, realtime=False, lateness=None):
    """Step car + agent like LockstepRun.run, timing only agent.step()."""
    agent, car = run.agent, run.car
    n_sub = 5
    rc = run.rc
    t_wall0 = time.monotonic()
    for k in range(steps):
        t = k / rc.control_hz
        run.clock.advance_to(t)
        cmds = agent.link.cmds
        if k % 20 == 0:
            cmds.submit("heartbeat", t)
        if k == 120:
            cmds.submit("arm", t)
        if k == 160:
            cmds.submit("circle", t)
        c0 = time.thread_time()  # the control thread only: Zenoh's and the publisher's threads are not the loop
        agent.step()
        if timer is not None:
            timer.append(time.thread_time() - c0)
        for _ in range(n_sub):
            car.step()
        if realtime:
            target = t_wall0 + (k + 1) / rc.control_hz
            now = time.monotonic()
            if now < target:
                time.sleep(target - now)
            lateness.append(max(0.0, time.monotonic() - target))


def _close(run, link):
    link.close()
    run.agent_bus.shutdown()
    run.car_bus.shutdown()


def bare_sleep(steps, lateness):
    t0 = time.monotonic()
    for k in range(steps):
        target = t0 + (k + 1) / 200.0
        now = time.monotonic()
        if now < target:
            time.sleep(target - now)
        lateness.append(max(0.0, time.monotonic() - target))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    steps = int(a.seconds * 200)
    print(f"command: python bench/bench_loop_jitter.py --seconds {a.seconds} --repeats {a.repeats}")
    med = {"null": [], "zenoh": []}
    for _ in range(a.repeats):
        for kind in ("null", "zenoh"):
            run, link, sub = _make(kind)
            tm: list = []
            _drive(run, steps, timer=tm)
            med[kind].append(statistics.median(tm[200:]))
            _close(run, link)
            if sub:
                sub[0].close()
    off, on = statistics.median(med["null"]), statistics.median(med["zenoh"])
    print("\nagent step compute (CPU, median per step, median of repeats)")
    print(f"  telemetry off (no link)       {off * 1e6:8.0f} us")
    print(f"  telemetry on  (Zenoh, 6 streams at 200 Hz) {on * 1e6:8.0f} us   (+{(on / off - 1):.1%})")
    print("\nreal-time 200 Hz loop wake-up lateness (ms): p50 / p99 / max")
    rows = []
    lat: list = []
    bare_sleep(steps, lat)
    rows.append(("bare sleep loop", lat))
    for kind in ("null", "zenoh"):
        run, link, sub = _make(kind)
        lat = []
        _drive(run, steps, realtime=True, lateness=lat)
        rows.append((f"agent + car, telemetry {'on' if kind == 'zenoh' else 'off'}", lat))
        _close(run, link)
        if sub:
            sub[0].close()
    for name, lat in rows:
        x = np.array(lat) * 1e3
        print(f"  {name:<34}{np.percentile(x, 50):7.2f} {np.percentile(x, 99):7.2f} {x.max():7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
