"""What telemetry costs the control loop: CPU per step with it on vs off, side by side, and period jitter.

The question (issue #5): how much more CPU does the control thread burn per agent step when the agent
publishes its telemetry over Zenoh than when it publishes nothing? Target: < 10 %.

Method. One lockstep run (virtual car on the same thread, UKF on, the circle scenario, the agent armed and
flying) whose link switches between *off* (publish() drops every message before it reaches any link) and
*on* (the Zenoh AgentLink on loopback, scouting off, every stream at the agent's rate, a subscriber in
another process as a ground station would be) every --block periods: off/on/off/on... in one run, so both
see the same machine load, scenario phase and caches. The first --skip periods of each block are not
counted (the publisher thread may still be sending the previous on-block's last messages). Per step the
control thread's own CPU clock (time.thread_time) is read around agent.step(); per repeat the median step of
each configuration and their ratio; reported: medians over repeats.

Two pacings, both reported:
- paced: the loop sleeps to the next 200 Hz period, as the agent runs (Agent.run_realtime). This is the
  target's operating point: the publisher thread does its work while the loop sleeps, and what remains on
  the control thread is publish() plus the interference of that thread and Zenoh's (wake-ups, GIL
  hand-offs, caches).
- free: steps back to back with no sleep. A stress case, not the operating point: the loop holds the GIL
  ~100 % of the time, so all of the publisher thread's work is squeezed into the loop's compute (each Zenoh
  put releases and re-takes the GIL) and the per-step cost depends on how often that thread wakes and on
  what else runs on the host (the same code measures anywhere from +4 % to +30 % here); the publisher can
  also fall behind (the "sent" column: published / produced). The old version of this bench measured only
  this case, with the two configurations in separate runs.
  (A paced step itself costs more CPU than a back-to-back one: caches are cold after each sleep.)

The thread CPU clock does not charge time spent waiting for the GIL (--clock-check shows it: the same work
with a GIL-hogging thread beside it takes twice the wall time and the same CPU time), so "on" is not
inflated by waiting, only by work and by the cache/context-switch damage of the other threads.

Jitter: wake-up lateness (p50/p99/max) of a bare 200 Hz sleep loop, and of the paced run's off and on
blocks.

Usage: python bench/bench_loop_jitter.py [--seconds 3] [--repeats 3] [--block 40] [--mode both|paced|free]
"""
from __future__ import annotations

import argparse
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

CONTROL_HZ = 200.0
WARMUP = 200  # periods before measuring: arm at 120, circle at 160, running by 200

# a ground station in another process: counts what it receives; when stdin closes, waits for the count to
# settle (samples still in flight, at most 2 s) and prints it
_SUBSCRIBER = r"""
import sys, time, zenoh
from protocol import zenoh_rules
s = zenoh.open(zenoh_rules.apply(zenoh.Config(), zenoh_rules.session_overrides(False, connect=[sys.argv[1]])))
n = [0]
sub = s.declare_subscriber("drift/car0/telemetry/**", lambda x: n.__setitem__(0, n[0] + 1))
print("ready", flush=True)
sys.stdin.read()
end, last = time.monotonic() + 2.0, -1
while n[0] != last and time.monotonic() < end:
    last = n[0]
    time.sleep(0.2)
print(n[0], flush=True)
s.close()
"""


class SwitchLink:
    """The agent's link: scenario commands as in a lockstep run; telemetry to `sink` while `on`."""

    def __init__(self, sink):
        from hil.can_lockstep import LockstepLink

        self.cmds = LockstepLink(lambda m: None)
        self.sink = sink
        self.on = False
        self.produced = 0  # messages handed to the sink

    def publish(self, m):
        if self.on:
            self.produced += 1
            self.sink.publish(m)

    def poll_commands(self):
        return self.cmds.poll_commands()


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _thread_cpu(th: threading.Thread) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(th.ident))


class Setup:
    """One lockstep run + Zenoh AgentLink + subscriber process."""

    def __init__(self):
        from hil.can_lockstep import LockstepRun, RunConfig
        from vehicle_agent.telemetry import AgentLink, LinkConfig

        self.run = LockstepRun(RunConfig(scenario="circle", seed=1), out=None)
        ep = f"tcp/127.0.0.1:{_port()}"
        self.link = AgentLink(LinkConfig(listen=(ep,)))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [os.path.dirname(os.path.dirname(
            os.path.abspath(__file__))), os.environ.get("PYTHONPATH")])))
        self.sub = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, ep], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, env=env)
        if self.sub.stdout.readline().strip() != "ready":
            raise RuntimeError("subscriber process did not start")
        time.sleep(0.5)  # let the subscription reach the agent
        self.sw = SwitchLink(self.link)
        self.run.agent.link = self.sw
        self.k = 0
        self.t_wall0 = time.monotonic()

    def drive(self, n: int, on: bool, paced: bool, cpu: list, late: list) -> None:
        """n control periods; CPU of agent.step() on the control thread into cpu, wake-up lateness into late."""
        run, sw = self.run, self.sw
        agent, car, clock = run.agent, run.car, run.clock
        sw.on = on
        tt, mono = time.thread_time, time.monotonic
        for _ in range(n):
            k = self.k
            t = k / CONTROL_HZ
            clock.advance_to(t)
            if k % 20 == 0:
                sw.cmds.submit("heartbeat", t)
            if k == 120:
                sw.cmds.submit("arm", t)
            if k == 160:
                sw.cmds.submit("circle", t)
            c0 = tt()
            agent.step()
            cpu.append(tt() - c0)
            for _ in range(5):
                car.step()
            self.k += 1
            if paced:
                target = self.t_wall0 + self.k / CONTROL_HZ
                now = mono()
                if now < target:
                    time.sleep(target - now)
                elif now > target + 0.1:  # fell far behind (host stall): resynchronise, like run_realtime
                    self.t_wall0 = now - self.k / CONTROL_HZ
                late.append(max(0.0, mono() - target))

    def close(self) -> int:
        self.link.close()
        self.sub.stdin.close()
        got = int(self.sub.stdout.readline().strip() or -1)
        self.sub.wait(10)
        self.run.agent_bus.shutdown()
        self.run.car_bus.shutdown()
        return got


def measure(periods: int, block: int, skip: int, paced: bool) -> dict:
    """One run, off/on blocks alternating; medians per configuration and side information."""
    s = Setup()
    try:
        s.t_wall0 = time.monotonic()
        s.drive(WARMUP, True, paced, [], [])
        cpu: dict = {False: [], True: []}
        late: dict = {False: [], True: []}
        csw = {False: [0, 0], True: [0, 0]}
        pairs, last_off = [], None
        n_on = 0
        pub0 = _thread_cpu(s.link._thread)
        for b in range(2 * max(1, periods // (2 * block))):
            on = b % 2 == 1
            c: list = []
            lt: list = []
            r0 = resource.getrusage(resource.RUSAGE_THREAD)
            s.drive(block, on, paced, c, lt)
            r1 = resource.getrusage(resource.RUSAGE_THREAD)
            csw[on][0] += r1.ru_nvcsw - r0.ru_nvcsw
            csw[on][1] += r1.ru_nivcsw - r0.ru_nivcsw
            cpu[on] += c[skip:]
            late[on] += lt[skip:]
            if on:
                n_on += block
                pairs.append(statistics.median(c[skip:]) / last_off)
            else:
                last_off = statistics.median(c[skip:])
        pub_cpu = _thread_cpu(s.link._thread) - pub0  # all of it: its off-block time is the on-blocks' tail
        st = s.link.stats()
    finally:
        received = s.close()
    per = 1.0 / n_on
    return {
        "off": statistics.median(cpu[False]), "on": statistics.median(cpu[True]),
        "pair_ratio": statistics.median(pairs), "pub_cpu_per_step": pub_cpu * per,
        "csw_off": [x * per for x in csw[False]], "csw_on": [x * per for x in csw[True]],
        "produced": s.sw.produced, "published_before_close": st["published_total"],
        "msgs_per_period": s.sw.produced / (WARMUP + n_on),
        "dropped": st["dropped_total"], "received": received, "late": late,
    }


def bare_sleep(steps: int) -> list:
    lat = []
    t0 = time.monotonic()
    for k in range(steps):
        target = t0 + (k + 1) / CONTROL_HZ
        now = time.monotonic()
        if now < target:
            time.sleep(target - now)
        lat.append(max(0.0, time.monotonic() - target))
    return lat


def clock_check() -> None:
    """Show that time.thread_time() does not charge time spent waiting for the GIL."""
    def work():
        s = 0
        for i in range(2_000_000):
            s += i * i
        return s

    def timed():
        c0, w0 = time.thread_time(), time.perf_counter()
        work()
        return (time.thread_time() - c0) * 1e3, (time.perf_counter() - w0) * 1e3

    alone = timed()
    stop = threading.Event()
    th = threading.Thread(target=lambda: [sum(range(1000)) for _ in iter(stop.is_set, True)], daemon=True)
    th.start()
    shared = timed()
    stop.set()
    th.join(2)
    print(f"clock check: fixed work alone {alone[0]:.0f} ms CPU / {alone[1]:.0f} ms wall; with a GIL-hogging "
          f"thread beside it {shared[0]:.0f} ms CPU / {shared[1]:.0f} ms wall (GIL waits are not charged)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0,
                    help="periods per configuration (off, on) per pacing per repeat, in seconds at 200 Hz")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--block", type=int, default=40, help="periods per off or on block")
    ap.add_argument("--skip", type=int, default=4, help="periods not counted at the start of each block")
    ap.add_argument("--mode", choices=("both", "paced", "free"), default="both")
    ap.add_argument("--clock-check", action="store_true", help="also show that GIL waits are not charged")
    a = ap.parse_args(argv)
    if a.block <= a.skip + 1:
        ap.error("--block must be larger than --skip + 1")
    periods = 2 * int(a.seconds * CONTROL_HZ)  # off + on
    print(f"command: python bench/bench_loop_jitter.py --seconds {a.seconds:g} --repeats {a.repeats} "
          f"--block {a.block} --mode {a.mode}")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    if a.clock_check:
        clock_check()
    modes = ("paced", "free") if a.mode == "both" else (a.mode,)
    res: dict = {m: [] for m in modes}
    print("\nagent step, control-thread CPU (median us), telemetry off vs on, interleaved in blocks of "
          f"{a.block} periods")
    print(f"  {'pacing':<6} {'rep':>3} {'off':>6} {'on':>6} {'ratio':>6} {'pairs':>6} {'pub-thr':>8} "
          f"{'csw off v/i':>11} {'csw on v/i':>11} {'sent':>11} {'drop':>5}")
    for r in range(a.repeats):
        for mode in modes:  # paced and free alternate too
            x = measure(periods, a.block, a.skip, mode == "paced")
            res[mode].append(x)
            print(f"  {mode:<6} {r + 1:>3} {x['off'] * 1e6:6.0f} {x['on'] * 1e6:6.0f} {x['on'] / x['off']:6.3f} "
                  f"{x['pair_ratio']:6.3f} {x['pub_cpu_per_step'] * 1e6:6.0f}us "
                  f"{x['csw_off'][0]:5.2f}/{x['csw_off'][1]:<5.2f} {x['csw_on'][0]:5.2f}/{x['csw_on'][1]:<5.2f} "
                  f"{x['published_before_close']:>5}/{x['produced']:<5} {x['dropped']:>5}", flush=True)
            if x["received"] != x["produced"]:
                print(f"         (subscriber received {x['received']} of {x['produced']} after close)")
    print("\n  columns: off/on = median step CPU; ratio = on/off; pairs = median of per-block-pair ratios;")
    print("  pub-thr = publisher thread CPU per on-step; csw = control-thread context switches per step")
    print("  (voluntary / involuntary); sent = published when the run ended / produced; drop = dropped")
    print("\nsummary (medians over repeats)")
    for mode in modes:
        off = statistics.median(x["off"] for x in res[mode])
        on = statistics.median(x["on"] for x in res[mode])
        ratio = statistics.median(x["on"] / x["off"] for x in res[mode])
        pairs = statistics.median(x["pair_ratio"] for x in res[mode])
        what = "200 Hz real time, as the agent runs: the target" if mode == "paced" else "back to back: stress"
        print(f"  {mode:<6} off {off * 1e6:5.0f} us  on {on * 1e6:5.0f} us  ratio {ratio:.3f} "
              f"({ratio - 1:+.1%}; block pairs {pairs - 1:+.1%})   [{what}]")
    mpp = statistics.median(x["msgs_per_period"] for m in modes for x in res[m])
    print(f"  (telemetry on: {mpp:.2f} messages per period, {mpp * CONTROL_HZ:.0f} msg/s at 200 Hz)")
    if "paced" in res:
        print("\nreal-time 200 Hz loop wake-up lateness (ms): p50 / p99 / max")
        rows = [("bare sleep loop", bare_sleep(periods // 2))]
        for on in (False, True):
            rows.append((f"agent + car, telemetry {'on' if on else 'off'}",
                         [v for x in res["paced"] for v in x["late"][on]]))
        for name, lat in rows:
            v = np.array(lat) * 1e3
            print(f"  {name:<34}{np.percentile(v, 50):7.2f} {np.percentile(v, 99):7.2f} {v.max():7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
