"""`hil demo`: the whole stack in real time on the virtual car.

One process runs the virtual car (plant + ODrive and IMU emulators) and the
vehicle agent on an in-process CAN bus -- the agent still talks only CAN
to the plant; the car is integrated up to the real-time clock just before
each control period, on the agent's thread, so the bus is the copy-free
`lockstep` interface (hil/lockstep_bus.py) -- with the agent's Zenoh endpoint
on loopback; the car's truth leaves in the agent link's batches. A separate
`ground-station` process records MCAP and streams to Rerun; the demo then
commands arm and a manoeuvre over Zenoh (`ground-station cmd`), waits for it
to finish, disarms, stops everything cleanly and prints the metrics table.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Optional


DEMO_BATCH_S = 0.02  # the agent link's min_batch_interval_s in the demo


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gs(*args: str) -> list[str]:
    return [sys.executable, "-m", "ground_station.cli", *args]


def gs_counts(gs_out: str) -> list[str]:
    """The ground station's closing report: its totals line and the per-stream table (header included).

    The recorder prints "ground-station: N messages, ..." and then one table
    row per topic; the demo shows all of it under a header line (a fixed
    tail cut the table's column header off once there were more topics)."""
    lines = (gs_out or "").strip().splitlines()
    start = next((i for i in range(len(lines) - 1, -1, -1) if " messages, " in lines[i]
                  and lines[i].startswith("ground-station: ")), None)
    return lines[start:] if start is not None else lines[-6:]


def run_demo(manoeuvre: str = "figure-eight", duration: float = 40.0, out: Optional[str] = None,
             headless: bool = True, seed: int = 0, imu: str = "default", vehicle: str = "car0",
             log=print, hold_s: Optional[float] = None, params=None, plant_params=None,
             controller: str = "robust", foxglove: Optional[int] = None) -> dict:
    from protocol import keys
    from vehicle_agent.can_io import CanIO, open_bus
    from vehicle_agent.clock import MonotonicClock
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.odrive_driver import ODriveDriver
    from vehicle_agent.params import SIM
    from vehicle_agent.telemetry import AgentLink, LinkConfig

    from .plant_rt import PlantSession
    from .report import report

    run_dir = Path(out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    mcap_path, rrd_path = run_dir / "run.mcap", run_dir / "run.rrd"
    ep = f"tcp/127.0.0.1:{free_port()}"  # the agent listens here; the car's truth goes out on the same session
    # one thread steps car and agent (below), so the bus needs no locks and no per-receiver deep copies
    # (python-can's `virtual` bus: ~8 % of this process's CPU)
    chan = f"lockstep:demo-{os.getpid()}"
    stop = threading.Event()
    clock = MonotonicClock()
    log(f"hil demo: {manoeuvre} on the virtual car; agent Zenoh endpoint {ep}; logs in {run_dir}/"
        + (f"; live in Foxglove: ws://127.0.0.1:{foxglove}" if foxglove else ""))
    # The car is advanced by the agent's own thread just before each control period: two Python
    # threads on a loaded host starve each other for 100 ms at a time (the agent then rightly
    # faults on stale heartbeats), while one thread keeps the car exactly on the real-time clock.
    params = params or SIM
    # telemetry leaves in 20 ms batches (4 periods): every network write costs both ends ~0.1 ms of Zenoh's
    # threads whatever it carries, and the ground station gathers 20 ms per batch anyway (RecorderConfig.batch_s)
    link = AgentLink(LinkConfig(vehicle_id=vehicle, listen=(ep,), min_batch_interval_s=DEMO_BATCH_S),
                     clock_ns=lambda: int(clock.now() * 1e9))
    # truth leaves in the agent link's batches: one Zenoh session here, one connection for the ground station
    # and one network write per period for both (Zenoh's receive side costs per write, not per message)
    plant = PlantSession(chan, vehicle, seed, imu, plant_params=plant_params or params, clock=clock,
                         truth_pub=link.forwarder(keys.hil_truth_key(vehicle)))
    over = (("hold_s", hold_s),) if hold_s else ()
    driver = ODriveDriver(gear_ratio=params.gear_ratio, wheel_dir=params.wheel_dir, wheel_tau_max=params.tau_max)
    agent = Agent(AgentConfig(vehicle_id=vehicle, params=params, plan_overrides=over, controller=controller), CanIO(open_bus(chan), driver),
                  link, clock)
    agent_step = agent.step
    plan = agent.plans.get(manoeuvre)
    if plan is not None:  # wait at least as long as the manoeuvre lasts (sysid: ~2 min)
        duration = max(duration, sum(s.duration for s in plan.segments) + 5.0)

    def step():
        plant.rt.catch_up(clock.now())
        return agent_step()

    agent.step = step
    agent_thread = threading.Thread(target=agent.run_realtime, args=(stop.is_set,), name="agent", daemon=True)
    agent_thread.start()
    rerun = f"save:{rrd_path}" if headless else "spawn"
    gs = subprocess.Popen(_gs("--connect", ep, "--vehicle", vehicle, "--record", str(mcap_path), "--rerun", rerun,
                              "--duration", str(duration + 15),
                              *(("--foxglove", str(foxglove)) if foxglove else ())), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True)
    result = {"dir": str(run_dir), "mcap": str(mcap_path), "rrd": str(rrd_path), "replies": []}
    try:
        # the agent refuses to arm until it hears the ground station's heartbeat and has calibrated its gyro
        t_end = time.monotonic() + 15
        while agent.link_t is None and time.monotonic() < t_end:
            time.sleep(0.05)
        if agent.link_t is None:
            raise RuntimeError("the ground station never connected (no heartbeat within 15 s)")
        time.sleep(1.0)
        for verb in ("arm", manoeuvre):
            r = subprocess.run(_gs("cmd", verb, "--connect", ep, "--vehicle", vehicle, "--timeout", "5"),
                               capture_output=True, text=True, timeout=30)
            log(f"  ground-station cmd {verb}: {(r.stdout or r.stderr).strip()}")
            result["replies"].append((verb, r.returncode))
            if r.returncode != 0:
                why = (r.stdout or r.stderr).strip().splitlines()[-1:] or ["no reply"]
                raise RuntimeError(f"{verb} was not accepted ({why[0]}); supervisor {agent.supervisor.state.value}, "
                                   f"{agent.supervisor.fault_reason or ''}")
            time.sleep(0.2)
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:  # until the manoeuvre is over (back to armed) or the duration
            time.sleep(0.25)
            if agent.plan is None and agent.supervisor.state.value in ("armed", "faulted", "disarmed"):
                break
        log(f"  manoeuvre finished after {time.monotonic() - t0:.1f} s, supervisor {agent.supervisor.state.value}")
        subprocess.run(_gs("cmd", "disarm", "--connect", ep, "--vehicle", vehicle, "--timeout", "5"),
                       capture_output=True, text=True, timeout=30)
        time.sleep(0.5)
    finally:
        if gs.poll() is None:
            gs.send_signal(signal.SIGINT)
        try:
            gs_out, _ = gs.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            gs.kill()
            gs_out, _ = gs.communicate()
        stop.set()
        agent_thread.join(timeout=5)
        plant.close()
        agent.io.close()
        link.close()
        result["gs_output"] = gs_out
        result["gs_returncode"] = gs.returncode
    started = next((ln for ln in (gs_out or "").splitlines() if ln.startswith("ground-station: recording ")), None)
    if started:
        log(f"  [ground-station] {started}")
    log("ground station, per stream (received, lost to seq gaps, restarts, duplicates, dropped here):")
    for line in gs_counts(gs_out):
        log(f"  [ground-station] {line}")
    if manoeuvre == "sysid":  # no hold phases to score: the log is for `hil fit`
        log(f"identification log {mcap_path}: fit it with hil fit {mcap_path}")
        return result
    text, tab = report(str(mcap_path))
    result["table"] = tab
    log(text)
    return result
