"""`vehicle-agent`: the onboard program (same binary on the car, on vcan0 and against the HIL)."""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from protocol import argtypes as at
from protocol.cli import OneLineParser, add_debug_flag, guarded, one_line

from . import argtypes as car_types

EXIT_DEVICE = 1  # CAN device missing or unusable (systemd may retry: it can appear later); also a crash
EXIT_USAGE = 2  # bad command line, checked before anything starts (do not restart)
EXIT_CONFIG = 78  # EX_CONFIG: a config file is missing or has a bad value (do not restart)

EXIT_CODES = """exit status:
  0   stopped cleanly (SIGINT/SIGTERM or --duration), axes idle
  1   the CAN device is missing or unusable (systemd retries: it may appear later), or a runtime failure
      (one line here; the traceback in a crash file, or on stderr with --debug)
  2   usage error: a bad flag or value, e.g. --control-hz 0, --vehicle a/b, --listen bogus, --profile nope
      (or a profile file with a bad value), --log in a missing folder (nothing was started)
  78  a config file is missing or has a bad value: --config (Zenoh JSON5), --controller-params,
      --safety-limits (all loaded before the CAN bus is opened)
deploy/systemd/vehicle-agent.service does not restart on 2 or 78 (RestartPreventExitStatus)."""


class ConfigError(Exception):
    """A config file the agent was given cannot be used: exit EXIT_CONFIG before the bus opens."""


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="vehicle-agent",
        description="Drive the four motor controllers over CAN, estimate the car's state, run the pulse-hold "
        "drift controller behind the safety supervisor, and publish telemetry / take commands over Zenoh. "
        "Starts disarmed; a ground station must arm it and keep its heartbeat alive.",
        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--can", required=True, metavar="CHANNEL",
                    help="CAN channel: can0 / vcan0 (socketcan), virtual:<name> (python-can in-process bus), "
                    "or <python-can interface>:<channel>")
    ap.add_argument("--vehicle", type=at.vehicle_id, default="car0",
                    help="vehicle id used in every Zenoh key (default car0)")
    ap.add_argument("--config", default=None, help="Zenoh JSON5 config file (deploy/zenoh/agent.json5)")
    ap.add_argument("--listen", type=at.zenoh_endpoint, action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; overrides --config)")
    ap.add_argument("--connect", type=at.zenoh_endpoint, action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (repeatable; overrides --config)")
    ap.add_argument("--profile", type=car_types.profile, default="sim", metavar="NAME|FILE.toml",
                    help="vehicle profile: sim (tau_max 0.8 N m), hardware (1.2 N m) or a profile file (hil fit --out)")
    ap.add_argument("--control-hz", type=at.control_hz, default=200,
                    help="control rate [Hz], a divisor of 1000 (the HIL plant's rate) >= 10 (default 200)")
    ap.add_argument("--estimator", choices=["ukf", "none"], default="ukf", help="sideslip estimator (default ukf)")
    ap.add_argument("--controller", choices=["robust", "paper"], default="robust",
                    help="drift hold law: robust (default; falls back to paper without a usable estimate) or paper "
                    "(the paper's open-beta law)")
    ap.add_argument("--time-scale", type=at.time_scale, default=1.0,
                    help="run the clock slower than real time, in (0, 1] (e.g. 0.1 under emulation); 1.0 on the car")
    ap.add_argument("--duration", type=at.positive_float, default=None,
                    help="exit (axes idle) after this many seconds (> 0)")
    ap.add_argument("--controller-params", default=None, help="controller parameter file (TOML)")
    ap.add_argument("--safety-limits", default=None, help="safety limits file (TOML)")
    ap.add_argument("--telemetry-batch-ms", type=at.float_range(0.0, 100.0, "ms"), default=0.0, metavar="MS",
                    help="send the telemetry of every MS milliseconds as one Zenoh write (default 0: one write per "
                    "control period). Zenoh costs per write at both ends, so 20 cuts the link's CPU on the car and "
                    "the ground station to about a third, for up to MS ms of extra latency; command replies are "
                    "never held back (deploy/realtime.md)")
    ap.add_argument("--log", type=at.output_file, default=None, metavar="PATH.mcap",
                    help="also record this agent's CAN traffic and telemetry locally (crash-tolerant MCAP)")
    add_debug_flag(ap)
    return ap


def link_config(a: argparse.Namespace):
    """The agent link's LinkConfig from the command line (one place: preflight checks what the agent opens)."""
    from .telemetry import LinkConfig

    return LinkConfig(vehicle_id=a.vehicle, listen=tuple(a.listen), connect=tuple(a.connect), config_file=a.config,
                      min_batch_interval_s=a.telemetry_batch_ms / 1000.0)


def preflight(a: argparse.Namespace, p) -> None:
    """Load every config file the agent will use, as the agent will, before the CAN bus is opened.

    A bad value found here stops the agent disarmed with one line; found in
    Agent(), it would be after the bus (and the Zenoh session) were up.
    """
    from . import manoeuvres, safety
    from .telemetry import LinkError, zenoh_config

    try:
        cfg = manoeuvres.load_params_file(a.controller_params)
        manoeuvres.controller_params(cfg, p)
        for name in manoeuvres.MANOEUVRES:
            manoeuvres.plan(name, cfg, p)  # solves the equilibria: a plan this car cannot fly is refused now
        safety.load_limits(a.safety_limits, p)
        zenoh_config(link_config(a).validated())
    except (ValueError, LinkError) as e:  # ParamsError, SafetyConfigError, InfeasibleEquilibrium, LinkError
        raise ConfigError(one_line(e)) from None


def _main(argv: list[str]) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    p = a.profile  # a VehicleParams: car_types.profile resolved it (argparse also converts the default "sim")
    try:
        preflight(a, p)
    except ConfigError as e:
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_CONFIG
    from .can_io import BusOpenError, CanIO, open_bus
    from .clock import MonotonicClock
    from .loop import Agent, AgentConfig
    from .odrive_driver import ODriveDriver
    clock = MonotonicClock(a.time_scale)
    driver = ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir, wheel_tau_max=p.tau_max)
    filters = driver.can_filters() + [{"can_id": 0x080, "can_mask": 0x7E0, "extended": False}]
    try:
        bus = open_bus(a.can, can_filters=filters)
    except BusOpenError as e:
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_DEVICE
    from .telemetry import AgentLink, LinkError

    try:
        link = AgentLink(link_config(a), clock_ns=lambda: int(clock.now() * 1e9))
    except LinkError as e:
        bus.shutdown()
        print(f"vehicle-agent: {e}", file=sys.stderr)
        return EXIT_CONFIG
    box = None
    if a.log:
        from .blackbox import BlackBox, TeeLink

        try:
            box = BlackBox(a.log, a.vehicle)
        except OSError as e:  # the folder was checked at parse time; this is a runtime failure (disk, race)
            link.close()
            bus.shutdown()
            print(f"vehicle-agent: cannot write {a.log}: {e.strerror or e}", file=sys.stderr)
            return EXIT_DEVICE
        link = TeeLink(link, box)
    try:
        agent = Agent(AgentConfig(vehicle_id=a.vehicle, control_hz=a.control_hz, params=p, estimator=a.estimator,
                                  controller=a.controller,
                                  controller_file=a.controller_params, safety_file=a.safety_limits),
                      CanIO(bus, driver, tap=box.frame if box else None), link, clock)
    except (ValueError, OSError) as e:  # preflight() loaded the same files: only a file changed since gets here
        link.close()
        bus.shutdown()
        if box:
            box.close()
        print(f"vehicle-agent: {one_line(e)}", file=sys.stderr)
        return EXIT_CONFIG
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t_end = None if a.duration is None else clock.now() + a.duration
    print(f"vehicle-agent {a.vehicle}: CAN {a.can}, profile {p.name}, {a.control_hz} Hz, disarmed", file=sys.stderr,
          flush=True)
    if agent.io.rcvbuf is not None:  # a socketcan bus: say what the kernel granted (short: rmem_max)
        print(f"vehicle-agent {a.vehicle}: {'warning: ' if agent.io.rcvbuf.short else ''}{agent.io.rcvbuf.describe()}",
              file=sys.stderr, flush=True)
    try:
        agent.run_realtime(lambda: stop.is_set() or (t_end is not None and clock.now() >= t_end))
    finally:
        link.close()
        bus.shutdown()
        if box:
            box.close()
    print(f"vehicle-agent {a.vehicle}: stopped, axes idle", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Exit codes: EXIT_CODES above (the systemd unit relies on 2 and 78 meaning "do not restart")."""
    return guarded("vehicle-agent", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
