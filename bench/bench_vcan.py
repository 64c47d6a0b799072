#!/usr/bin/env python3
"""Latency and loop jitter over a real SocketCAN vcan0, between two processes (run it inside the VM tier).

    python tests/vm/vmctl.py run --timeout 600 -- python bench/bench_vcan.py
    python tests/vm/vmctl.py run --timeout 900 -- python bench/bench_vcan.py --time-scale 0.05,0.1

The machine's own kernel has no CAN, so this runs in the VM tier's guest
(tests/vm/README.md), which has vcan0; on a host with vcan0 (or can0) it runs
as it is. Two child processes, as on the car:

  "agent"  vehicle_agent's Agent loop on open_bus(<channel>) with the driver's
           kernel filters (as `vehicle-agent` builds them), commanded by an
           in-process link (heartbeat, arm, circle), clock slowed by --time-scale.
  "plant"  hil.plant_rt's PlantSession / RealtimeCar: the virtual car and its
           ODrive + IMU emulators, same clock.

Measured (all on CLOCK_REALTIME, which both processes and the kernel's frame
stamps share):

  ping-pong      raw python-can, no loop: agent process sends, plant process echoes
                 from a blocking recv; round trip, and one way split into
                 send() -> kernel stamp at the receiving socket -> recv() returns.
  torque frame   every Set_Input_Torque the agent sends, matched (k-th per id) with
                 the plant's receipt: agent's send() call -> kernel stamp on the
                 plant's socket (msg.timestamp) -> the plant's recv() returning, which
                 is when its emulated ODrive takes the torque (same plant step).
  loop jitter    the agent's step start times against its nominal period; the plant's
                 worst lag behind the clock.

Under software emulation (qemu TCG) Python runs 10-40x slower than on the host
and the loops run on a slowed clock, so every figure here is an upper bound
for the plumbing (kernel + python-can + the loops' polling), not the car's.
Wall-clock latencies barely depend on the time scale except the wait for the
plant's next step (1 ms of scaled time = 1/scale ms of wall time).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PING_ID, PONG_ID, PING_END_ID = 0x7F0, 0x7F1, 0x7F2
SET_INPUT_TORQUE = 0x0E
READY_S = 600.0  # wall s for a child to import and open its bus (emulated Python is slow)


# ----------------------------------------------------------------- children


class RecordingBus:
    """A python-can bus proxy that records frames of interest (send times or receipt times)."""

    def __init__(self, bus, on_send=None, on_recv=None):
        self.bus, self.on_send, self.on_recv = bus, on_send, on_recv
        self.socket = getattr(bus, "socket", None)

    def send(self, msg, timeout=None):
        t0 = time.time()
        self.bus.send(msg, timeout=timeout)
        if self.on_send:
            self.on_send(msg, t0, time.time())

    def recv(self, timeout=None):
        m = self.bus.recv(timeout=timeout)
        if m is not None and self.on_recv:
            self.on_recv(m, time.time())
        return m

    def shutdown(self):
        self.bus.shutdown()


def _is_torque(aid: int) -> bool:
    return aid <= 0x7F and (aid & 0x1F) == SET_INPUT_TORQUE


def _wait_go(go: Path) -> dict:
    end = time.monotonic() + READY_S
    while time.monotonic() < end:
        if go.exists():
            try:
                return json.loads(go.read_text())
            except ValueError:
                pass
        time.sleep(0.05)
    raise SystemExit("bench_vcan child: no go signal")


def role_plant(a) -> dict:
    import can

    from hil.plant_rt import PlantSession

    ping_bus = can.Bus(interface="socketcan", channel=a.channel)
    print("READY", flush=True)
    go = _wait_go(Path(a.go))
    pings = []
    end = time.monotonic() + 120.0
    while time.monotonic() < end:  # echo until the agent says it is done
        m = ping_bus.recv(timeout=1.0)
        if m is None:
            continue
        t_user = time.time()
        if m.arbitration_id == PING_END_ID:
            break
        if m.arbitration_id == PING_ID:
            ping_bus.send(can.Message(arbitration_id=PONG_ID, data=m.data, is_extended_id=False), timeout=1.0)
            pings.append((struct.unpack("<I", bytes(m.data[:4]))[0], m.timestamp, t_user))
    ping_bus.shutdown()

    ps = PlantSession(a.channel, time_scale=a.scale)
    rx = []

    def on_recv(m, t_user):
        if not m.is_error_frame and _is_torque(m.arbitration_id):
            rx.append((m.arbitration_id, bytes(m.data).hex(), m.timestamp, t_user))

    ps.rt.car.bus = RecordingBus(ps.bus, on_recv=on_recv)
    t_end = ps.clock.now() + a.seconds + 1.0  # outlive the agent by a second (scaled)
    try:
        ps.rt.run(lambda: ps.clock.now() >= t_end)
    finally:
        ps.close()
    return {"pings": pings, "torque_rx": rx, "plant_steps": ps.rt.steps, "max_lag_s": ps.rt.max_lag_s,
            "start_s": go["t"]}


def role_agent(a) -> dict:
    import can

    from hil.can_lockstep import LockstepLink
    from vehicle_agent.can_io import CanIO, open_bus
    from vehicle_agent.clock import MonotonicClock
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.odrive_driver import ODriveDriver
    from vehicle_agent.params import SIM

    ping_bus = can.Bus(interface="socketcan", channel=a.channel, can_filters=[
        {"can_id": PONG_ID, "can_mask": 0x7FF, "extended": False}])
    driver = ODriveDriver(gear_ratio=SIM.gear_ratio, wheel_dir=SIM.wheel_dir, wheel_tau_max=SIM.tau_max)
    filters = driver.can_filters() + [{"can_id": 0x080, "can_mask": 0x7E0, "extended": False}]  # as vehicle_agent/cli.py
    raw_bus = open_bus(a.channel, can_filters=filters)
    print("READY", flush=True)
    _wait_go(Path(a.go))
    time.sleep(0.5)  # let the plant process reach its blocking recv
    rtts = []
    for seq in range(a.pings):
        t_send = time.time()
        ping_bus.send(can.Message(arbitration_id=PING_ID, data=struct.pack("<I", seq), is_extended_id=False),
                      timeout=1.0)
        m = ping_bus.recv(timeout=2.0)
        t_back = time.time()
        if m is not None and m.arbitration_id == PONG_ID and struct.unpack("<I", bytes(m.data[:4]))[0] == seq:
            rtts.append((seq, t_send, m.timestamp, t_back))
        time.sleep(0.002)
    ping_bus.send(can.Message(arbitration_id=PING_END_ID, data=b"", is_extended_id=False), timeout=1.0)
    ping_bus.shutdown()

    tx = []

    def on_send(m, t0, t1):
        if _is_torque(m.arbitration_id):
            tx.append((m.arbitration_id, bytes(m.data).hex(), t0, t1))

    clock = MonotonicClock(a.scale)
    link = LockstepLink(on_publish=lambda m: None, clock_ns=lambda: int(clock.now() * 1e9))
    agent = Agent(AgentConfig(control_hz=200, estimator="none"), CanIO(RecordingBus(raw_bus, on_send=on_send), driver),
                  link, clock)
    steps = []
    step = agent.step

    def timed_step():
        steps.append((clock.now(), time.monotonic()))
        return step()

    agent.step = timed_step
    t0 = clock.now()  # the plant starts now too; arming at +0.6 s leaves the agent its gyro calibration
    script = [(0.0, "heartbeat"), (0.6, "arm"), (0.8, "circle")]
    state = {"next_hb": t0}

    def should_stop() -> bool:
        now = clock.now()
        if now >= state["next_hb"]:
            link.submit("heartbeat", now)
            state["next_hb"] += 0.1
        while len(script) > 1 and now >= t0 + script[1][0]:
            link.submit(script.pop(1)[1], now)
        return now >= t0 + a.seconds

    try:
        agent.run_realtime(should_stop)
    finally:
        raw_bus.shutdown()
    return {"rtts": rtts, "torque_tx": tx, "steps": steps, "replies": link.replies, "dt": agent.dt,
            "final_state": agent.supervisor.state.value}


def child_main(a) -> int:
    out = role_plant(a) if a.role == "plant" else role_agent(a)
    Path(a.out).write_text(json.dumps(out))
    return 0


# ----------------------------------------------------------------- orchestrator


def _q(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))]


def _row(name: str, xs_s: list[float]) -> str:
    ms = [x * 1e3 for x in xs_s]
    if not ms:
        return f"  {name:<50}{'(no samples)':>10}"
    return (f"  {name:<50}{statistics.median(ms):>9.3f}{_q(ms, 0.9):>9.3f}{_q(ms, 0.99):>9.3f}{max(ms):>9.3f}"
            f"{len(ms):>7d}")


def _host_note() -> str:
    try:
        load = Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        load = "?"
    emu = "software emulation (qemu TCG)" if os.environ.get("DRIFT_HIL_IN_VM") == "1" else "this machine"
    return f"{emu}, {os.cpu_count()} CPUs, load {load}"


def run_one(scale: float, a) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-vcan-"))
    go = tmp / "go.json"
    procs = {}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t_launch = time.monotonic()
    for role in ("plant", "agent"):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--role", role, "--channel", a.channel,
               "--time-scale", repr(scale), "--seconds", repr(a.seconds), "--pings", str(a.pings),
               "--go", str(go), "--out", str(tmp / f"{role}.json")]
        if a.nice:
            cmd = ["nice", "-n", str(a.nice)] + cmd
        procs[role] = subprocess.Popen(cmd, stdout=open(tmp / f"{role}.out", "w"), stderr=subprocess.STDOUT,
                                       env=env, cwd=REPO)
    end = time.monotonic() + READY_S
    while time.monotonic() < end:
        if all("READY" in (tmp / f"{r}.out").read_text() for r in procs):
            break
        dead = [r for r, p in procs.items() if p.poll() is not None]
        if dead:
            raise SystemExit(f"bench_vcan: {dead} exited early:\n" + "\n".join(
                (tmp / f"{r}.out").read_text()[-3000:] for r in dead))
        time.sleep(0.2)
    else:
        raise SystemExit("bench_vcan: children never became ready")
    ready_s = time.monotonic() - t_launch
    go.write_text(json.dumps({"t": time.time()}))
    budget = 120.0 + (a.seconds + 2.0) / scale + 10.0 * a.pings / 100
    for role, p in procs.items():
        try:
            p.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            p.kill()
            raise SystemExit(f"bench_vcan: {role} did not finish within {budget:.0f} s")
        if p.returncode != 0:
            raise SystemExit(f"bench_vcan: {role} exited {p.returncode}:\n{(tmp / f'{role}.out').read_text()[-3000:]}")
    plant = json.loads((tmp / "plant.json").read_text())
    agent = json.loads((tmp / "agent.json").read_text())
    return {"scale": scale, "plant": plant, "agent": agent, "ready_s": ready_s}


def report(res: dict) -> tuple[str, dict]:
    scale, plant, agent = res["scale"], res["plant"], res["agent"]
    pings = {s: (k, u) for s, k, u in plant["pings"]}
    rtt = [back - send for _, send, _, back in agent["rtts"]]
    ping_k = [pings[s][0] - send for s, send, _, _ in agent["rtts"] if s in pings]
    ping_u = [pings[s][1] - pings[s][0] for s, _, _, _ in agent["rtts"] if s in pings]
    # k-th Set_Input_Torque per id on both sides
    by_id_tx: dict[int, list] = {}
    by_id_rx: dict[int, list] = {}
    for aid, data, t0, t1 in agent["torque_tx"]:
        by_id_tx.setdefault(aid, []).append((data, t0, t1))
    for aid, data, k, u in plant["torque_rx"]:
        by_id_rx.setdefault(aid, []).append((data, k, u))
    send_call, to_kernel, kernel_to_user, e2e = [], [], [], []
    mismatched = 0
    for aid, txs in by_id_tx.items():
        rxs = by_id_rx.get(aid, [])
        for (d_tx, t0, t1), (d_rx, k, u) in zip(txs, rxs):
            if d_tx != d_rx:
                mismatched += 1
                continue
            send_call.append(t1 - t0)
            to_kernel.append(k - t0)
            kernel_to_user.append(u - k)
            e2e.append(u - t0)
    n_tx = sum(len(v) for v in by_id_tx.values())
    n_rx = sum(len(v) for v in by_id_rx.values())
    mono = [m for _, m in agent["steps"]]
    nominal = agent["dt"] / scale
    periods = [b - a for a, b in zip(mono, mono[1:])]
    dev = [p - nominal for p in periods]
    late = sum(1 for p in periods if p > 1.5 * nominal)

    L = [f"vcan0 between two processes, time scale {scale:g} ({_host_note()})",
         f"  {'wall clock, ms':<50}{'median':>9}{'p90':>9}{'p99':>9}{'max':>9}{'n':>7}",
         "  ping-pong (raw python-can, blocking recv)",
         _row("  round trip", rtt),
         _row("  one way: send() -> kernel stamp at receiver", ping_k),
         _row("  one way: kernel stamp -> recv() returns", ping_u),
         f"  agent Set_Input_Torque -> plant applies it ({n_tx} sent, {n_rx} received, {mismatched} mismatched)",
         _row("  end to end: agent send() -> plant recv()", e2e),
         _row("    agent's send() call", send_call),
         _row("    send() -> kernel stamp on the plant's socket", to_kernel),
         _row("    kernel stamp -> plant's recv() (its next step)", kernel_to_user),
         f"  agent loop: nominal period {nominal * 1e3:.1f} ms wall ({agent['dt'] * 1e3:.1f} ms scaled), "
         f"{len(periods)} periods",
         _row("    |period - nominal|", [abs(x) for x in dev]),
         f"    period std {statistics.pstdev(periods) * 1e3 if len(periods) > 1 else float('nan'):.3f} ms "
         f"({(statistics.pstdev(periods) / nominal * 100) if len(periods) > 1 else float('nan'):.1f} % of the "
         f"period), late (> 1.5 periods): {late}; in scaled time the worst deviation is "
         f"{max((abs(x) for x in dev), default=float('nan')) * scale * 1e3:.2f} ms",
         f"  plant: {plant['plant_steps']} steps, worst lag behind the clock "
         f"{plant['max_lag_s'] * 1e3:.1f} ms scaled ({plant['max_lag_s'] / scale * 1e3:.0f} ms wall)",
         f"  agent replies: {[(v, ok) for v, ok, _ in agent['replies']]}; final supervisor state "
         f"{agent['final_state']}; children ready after {res['ready_s']:.0f} s",
         ]
    summary = {"scale": scale, "e2e_ms_median": statistics.median(e2e) * 1e3 if e2e else None,
               "e2e_ms_p99": _q(e2e, 0.99) * 1e3 if e2e else None, "e2e_ms_max": max(e2e) * 1e3 if e2e else None,
               "rtt_ms_median": statistics.median(rtt) * 1e3 if rtt else None,
               "period_dev_ms_p99": _q([abs(x) for x in dev], 0.99) * 1e3 if dev else None,
               "period_std_ms": statistics.pstdev(periods) * 1e3 if len(periods) > 1 else None,
               "late_periods": late, "periods": len(periods), "torque_frames": len(e2e),
               "plant_max_lag_ms_scaled": plant["max_lag_s"] * 1e3}
    return "\n".join(L), summary


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--time-scale", default="0.05", help="comma-separated list, e.g. 0.05,0.1 (default 0.05, "
                    "the VM tier's; 1.0 on a machine fast enough for real time)")
    ap.add_argument("--seconds", type=float, default=3.0, help="scaled seconds of agent loop per run (default 3)")
    ap.add_argument("--pings", type=int, default=300, help="ping-pong round trips (default 300)")
    ap.add_argument("--nice", type=int, default=-10, help="nice of both children (default -10, as "
                    "deploy/systemd/vehicle-agent.service; 0 = unchanged)")
    ap.add_argument("--json", default=None, help="also write the summaries to this file")
    ap.add_argument("--role", choices=["plant", "agent"], help=argparse.SUPPRESS)
    ap.add_argument("--go", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role:
        a.scale = float(a.time_scale)
        return child_main(a)
    if not os.path.exists(f"/sys/class/net/{a.channel}"):
        print(f"bench_vcan: no {a.channel} on this machine (its kernel has no CAN?); run it in the VM tier:\n"
              f"  python tests/vm/vmctl.py run --timeout 600 -- python bench/bench_vcan.py", file=sys.stderr)
        return 2
    scales = [float(s) for s in a.time_scale.split(",") if s.strip()]
    print("command: " + " ".join([os.path.relpath(sys.argv[0], REPO) if sys.argv[0] else "bench/bench_vcan.py",
                                  *(sys.argv[1:] if argv is None else argv)]))
    summaries = []
    for scale in scales:
        text, summary = report(run_one(scale, a))
        print(text, flush=True)
        summaries.append(summary)
    print("Under software emulation these are upper bounds for the plumbing (kernel + python-can + the loops' "
          "polling), not the car's figures.")
    if a.json:
        Path(a.json).write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
