"""`vehicle-agent`: the onboard program (same binary on the car, on vcan0 and against the HIL)."""
from __future__ import annotations

import argparse

from protocol.cli import OneLineParser
import signal
import sys
import threading

EXIT_DEVICE = 1  # CAN device missing or unusable (systemd may retry: it can appear later)
EXIT_CONFIG = 78  # EX_CONFIG: bad configuration, do not restart (deploy/systemd/vehicle-agent.service)


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="vehicle-agent",
        description="Drive the four motor controllers over CAN, estimate the car's state, run the pulse-hold "
        "drift controller behind the safety supervisor, and publish telemetry / take commands over Zenoh. "
        "Starts disarmed; a ground station must arm it and keep its heartbeat alive.")
    ap.add_argument("--can", required=True, metavar="CHANNEL",
                    help="CAN channel: can0 / vcan0 (socketcan), virtual:<name> (python-can in-process bus), "
                    "or <python-can interface>:<channel>")
    ap.add_argument("--vehicle", default="car0", help="vehicle id used in every Zenoh key (default car0)")
    ap.add_argument("--config", default=None, help="Zenoh JSON5 config file (deploy/zenoh/agent.json5)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; overrides --config)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (repeatable; overrides --config)")
    ap.add_argument("--profile", default="sim", metavar="NAME|FILE.toml",
                    help="vehicle profile: sim (tau_max 0.8 N m), hardware (1.2 N m) or a profile file (hil fit --out)")
    ap.add_argument("--control-hz", type=int, default=200, help="control rate [Hz] (default 200)")
    ap.add_argument("--estimator", choices=["ukf", "none"], default="ukf", help="sideslip estimator (default ukf)")
    ap.add_argument("--controller", choices=["robust", "paper"], default="robust",
                    help="drift hold law: robust (default; falls back to paper without a usable estimate) or paper "
                    "(the paper's open-beta law)")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="run the clock slower than real time (e.g. 0.1 under emulation); 1.0 on the car")
    ap.add_argument("--duration", type=float, default=None, help="exit (axes idle) after this many seconds")
    ap.add_argument("--controller-params", default=None, help="controller parameter file (TOML)")
    ap.add_argument("--safety-limits", default=None, help="safety limits file (TOML)")
    ap.add_argument("--log", default=None, metavar="PATH.mcap",
                    help="also record this agent's CAN traffic and telemetry locally (crash-tolerant MCAP)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    from .profiles import ProfileError, resolve

    try:
        p = resolve(a.profile)  # before the bus opens: a bad profile never gets near the car
    except ProfileError as e:
        ap.error(f"--profile: {e}")
    from .can_io import BusOpenError, CanIO, open_bus
    from .clock import MonotonicClock
    from .loop import Agent, AgentConfig
    from .odrive_driver import ODriveDriver
    try:
        clock = MonotonicClock(a.time_scale)
    except ValueError as e:
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return 2
    driver = ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir, wheel_tau_max=p.tau_max)
    filters = driver.can_filters() + [{"can_id": 0x080, "can_mask": 0x7E0, "extended": False}]
    try:
        bus = open_bus(a.can, can_filters=filters)
    except BusOpenError as e:
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_DEVICE
    from .telemetry import AgentLink, LinkConfig, LinkError

    try:
        link = AgentLink(LinkConfig(vehicle_id=a.vehicle, listen=tuple(a.listen), connect=tuple(a.connect),
                                    config_file=a.config), clock_ns=lambda: int(clock.now() * 1e9))
    except LinkError as e:
        bus.shutdown()
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_CONFIG
    box = None
    if a.log:
        from .blackbox import BlackBox, TeeLink

        try:
            box = BlackBox(a.log, a.vehicle)
        except OSError as e:
            link.close()
            bus.shutdown()
            print(f"vehicle-agent: cannot write {a.log}: {e}", file=sys.stderr)
            return EXIT_CONFIG
        link = TeeLink(link, box)
    try:
        agent = Agent(AgentConfig(vehicle_id=a.vehicle, control_hz=a.control_hz, params=p, estimator=a.estimator,
                                  controller=a.controller,
                                  controller_file=a.controller_params, safety_file=a.safety_limits),
                      CanIO(bus, driver, tap=box.frame if box else None), link, clock)
    except (ValueError, OSError) as e:
        link.close()
        bus.shutdown()
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_CONFIG
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t_end = None if a.duration is None else clock.now() + a.duration
    print(f"vehicle-agent {a.vehicle}: CAN {a.can}, profile {p.name}, {a.control_hz} Hz, disarmed", file=sys.stderr,
          flush=True)
    try:
        agent.run_realtime(lambda: stop.is_set() or (t_end is not None and clock.now() >= t_end))
    finally:
        link.close()
        bus.shutdown()
        if box:
            box.close()
    print(f"vehicle-agent {a.vehicle}: stopped, axes idle", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
