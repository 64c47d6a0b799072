"""`hil`: the virtual car's command line (simulate, run over CAN, report, replay, faults, demo)."""
from __future__ import annotations

import argparse

from protocol.cli import OneLineParser
import sys


def _progress(t: float, total: float) -> None:
    print(f"  sim t = {t:5.1f} / {total:.1f} s", file=sys.stderr, flush=True)


def cmd_sim(a) -> int:
    from .report import report
    from .sim_run import run_sim

    print(f"hil sim {a.scenario}: seed {a.seed}, noise {'on' if a.noise == 'on' else 'off'} -> {a.out}",
          file=sys.stderr)
    run_sim(a.scenario, a.out, seed=a.seed, noise=a.noise == "on", vehicle_id=a.vehicle, params=a.profile,
            plant_params=_plant_params(a), control_hz=a.control_hz, progress=None if a.quiet else _progress,
            controller=a.controller)
    if not a.quiet:
        print(report(a.out)[0])
    return 0


def cmd_report(a) -> int:
    from protocol.mcap_log import McapLogError

    from .report import report

    try:
        text, _ = report(a.log, window_s=a.window, as_json=a.json, plot_out=a.plot, vehicle_id=a.vehicle)
    except (ValueError, McapLogError, OSError) as e:
        print(f"hil report: {e}", file=sys.stderr)
        return 1
    print(text)
    return 0


def _plant_assignment(text: str):
    """argparse type of --plant NAME=VALUE: checked against vehicle_agent.params.FIELDS at parse time."""
    from vehicle_agent.params import ParamError, parse_assignment

    try:
        return parse_assignment(text)
    except ParamError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _field_value(name: str):
    """argparse type of the --plant-mu / --plant-calpha aliases: the same check as --plant NAME=VALUE."""
    def conv(text: str) -> float:
        from vehicle_agent.params import ParamError, check_field

        try:
            return check_field(name, float(text))
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e) if isinstance(e, ParamError) else f"{name}={text!r}: not a number")
    conv.__name__ = name
    return conv


def _profile_arg(text: str):
    from vehicle_agent.profiles import ProfileError, resolve

    try:
        return resolve(text)
    except ProfileError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def plant_overrides(a) -> dict:
    """--plant NAME=VALUE (repeatable) merged with its aliases --plant-mu / --plant-calpha (the aliases win)."""
    kw = dict(getattr(a, "plant", None) or ())
    if getattr(a, "plant_mu", None) is not None:
        kw["mu"] = a.plant_mu
    if getattr(a, "plant_calpha", None) is not None:
        kw["C_alpha"] = a.plant_calpha
    return kw


def _plant_params(a):
    """The virtual car: the agent's profile with the --plant overrides (None: the same car as the agent)."""
    from vehicle_agent.params import with_overrides

    kw = plant_overrides(a)
    return with_overrides(a.profile, kw) if kw else None


def add_car_args(p: argparse.ArgumentParser) -> None:
    """--profile and the plant overrides, one syntax for every runner (DESIGN.md: cars that differ)."""
    from vehicle_agent.params import SIM, field_names

    p.add_argument("--profile", type=_profile_arg, default=SIM, metavar="NAME|FILE.toml",
                   help="the agent's vehicle profile: sim, hardware or a profile file (default sim); the virtual "
                   "car starts as the same car")
    p.add_argument("--plant", type=_plant_assignment, action="append", default=[], metavar="NAME=VALUE",
                   help=f"change the virtual car only (repeatable; the agent keeps its profile); NAME one of "
                   f"{field_names()}")
    p.add_argument("--plant-mu", type=_field_value("mu"), default=None, help="alias of --plant mu=VALUE")
    p.add_argument("--plant-calpha", type=_field_value("C_alpha"), default=None,
                   help="alias of --plant C_alpha=VALUE [N/rad]")


def add_controller_arg(p: argparse.ArgumentParser, sim: bool = False) -> None:
    """--controller robust|paper (DESIGN.md: cars that differ); paper is the paper's open-beta law, bit for bit."""
    extra = (" In hil sim (no estimator) robust reads the true sideslip plus 0.2 deg noise." if sim else "")
    p.add_argument("--controller", choices=["robust", "paper"], default="robust",
                   help="drift hold law: robust (paper capture, then integral action on u, beta and r with all "
                   "four torques; default) or paper (the paper's open-beta law)." + extra)


def cmd_run(a) -> int:
    from .can_lockstep import LockstepRun, RunConfig
    from .report import report

    try:
        faults = [_parse_fault(f) for f in a.fault]
    except ValueError as e:
        print(f"hil run: {e}", file=sys.stderr)
        return 2
    rc = RunConfig(scenario=a.scenario, seed=a.seed, vehicle_id=a.vehicle, control_hz=a.control_hz, imu=a.imu,
                   imu_latency_s=a.imu_latency_ms * 1e-3, params=a.profile, plant_params=_plant_params(a),
                   estimator=a.estimator, controller=a.controller,
                   bus_interface=a.bus, faults=faults)
    print(f"hil run {a.scenario}: seed {a.seed}, imu {a.imu}, bus {a.bus}, estimator {a.estimator}, "
          f"controller {a.controller} -> {a.out}",
          file=sys.stderr)
    run = LockstepRun(rc, out=a.out, progress=None if a.quiet else _progress)
    replies = run.run()
    for verb, ok, why in replies:
        if not ok:
            print(f"  command {verb} refused: {why}", file=sys.stderr)
    if not a.quiet:
        print(report(a.out)[0])
    return 0


def cmd_plant(a) -> int:
    import signal
    import threading

    from vehicle_agent.can_io import BusOpenError

    from .plant_rt import run_plant

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"hil plant: virtual car {a.vehicle} on {a.can} (time scale {a.time_scale})", file=sys.stderr, flush=True)
    try:
        rt = run_plant(a.can, a.vehicle, a.seed, a.imu, a.time_scale, a.duration, a.out, tuple(a.zenoh_connect),
                       tuple(a.zenoh_listen), _plant_params(a) or a.profile, stop)
    except BusOpenError as e:
        print(f"hil plant: {e}", file=sys.stderr)
        return 1
    print(f"hil plant: {rt.steps} plant steps, max lag {rt.max_lag_s * 1e3:.1f} ms", file=sys.stderr)
    return 0


def cmd_demo(a) -> int:
    from .demo import run_demo

    try:
        r = run_demo(a.manoeuvre, a.duration, a.out, a.headless, a.seed, a.imu, hold_s=a.hold, params=a.profile,
                     plant_params=_plant_params(a), controller=a.controller)
    except (RuntimeError, OSError, ValueError) as e:
        print(f"hil demo: {e}", file=sys.stderr)
        return 1
    print(f"logs: {r['mcap']}" + (f" and {r['rrd']}" if a.headless else ""))
    return 0


def _parse_fault(spec: str):
    from .faults import parse_fault

    return parse_fault(spec)


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="hil", description="The drift-hil virtual car: a plant model of the paper's "
                                 "steering-free 4WID car, its motor controllers and IMU on a CAN bus.")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND", help="what to do (each has its own --help)")

    p = sub.add_parser("sim", help="lockstep simulation without CAN (controller + plant), written to MCAP",
                       description="Run a manoeuvre in lockstep (plant 1 kHz, controller 200 Hz) faster than real "
                       "time and write an MCAP log; prints the paper's error table.")
    p.add_argument("scenario", choices=["circle", "figure-eight"], help="manoeuvre to fly")
    p.add_argument("--seed", type=int, default=0, help="noise seed (same seed -> byte-identical log)")
    p.add_argument("--out", default="run.mcap", help="MCAP log to write (default run.mcap)")
    p.add_argument("--noise", choices=["on", "off"], default="on", help="sensor noise (default on)")
    p.add_argument("--vehicle", default="car0", help="vehicle id in the log's topics (default car0)")
    p.add_argument("--control-hz", type=int, default=200, help="controller rate (default 200; plant runs at 1 kHz)")
    add_car_args(p)
    add_controller_arg(p, sim=True)
    p.add_argument("--quiet", action="store_true", help="no progress and no table")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("run", help="the agent's real loop and the virtual car over CAN frames, in lockstep",
                       description="Run a manoeuvre with the vehicle agent's control loop and the emulated motor "
                       "controllers and IMU exchanging real CAN frames on an in-process bus, on one simulated "
                       "clock. Logs truth, telemetry and every CAN frame to MCAP; prints the paper's table.")
    p.add_argument("scenario", choices=["circle", "figure-eight"], help="manoeuvre to fly")
    p.add_argument("--seed", type=int, default=0, help="noise seed (same seed -> byte-identical log)")
    p.add_argument("--out", default="run.mcap", help="MCAP log to write (default run.mcap)")
    p.add_argument("--vehicle", default="car0", help="vehicle id (default car0)")
    p.add_argument("--control-hz", type=int, default=200, help="agent control rate (default 200)")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default",
                   help="IMU model: ideal (quantisation only), default (white noise), realistic (+ turn-on "
                   "bias and bias random walk)")
    p.add_argument("--imu-latency-ms", type=float, default=0.0, help="delay on every IMU sample [ms]")
    add_car_args(p)
    p.add_argument("--estimator", choices=["ukf", "none"], default="ukf", help="agent's sideslip estimator")
    add_controller_arg(p)
    p.add_argument("--bus", choices=["lockstep", "virtual"], default="lockstep",
                   help="python-can interface: lockstep (no threads, fast) or virtual (python-can's)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:WHEEL]@T[+DURATION]",
                   help="inject a fault at T seconds, for DURATION (default: to the end; repeatable): link-loss, "
                   "imu-stale, imu-garbage, motor-error:<wheel>, motor-heartbeat-loss:<wheel>, can-fuzz, "
                   "agent-stall, estop-zenoh, estop-can (project e-stop frame) or estop-can:<wheel> (ODrive "
                   "Estop to that axis); wheels FL FR RL RR")
    p.add_argument("--quiet", action="store_true", help="no progress and no table")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="the full stack in real time: virtual car + agent over CAN, ground station "
                       "over Zenoh, MCAP + Rerun out, metrics printed",
                       description="Run plant + emulators + vehicle agent in this process on a python-can virtual "
                       "bus, a ground-station process recording MCAP and streaming to Rerun over loopback Zenoh, "
                       "command the manoeuvre over Zenoh, stop cleanly and print the paper's table.")
    p.add_argument("--manoeuvre", choices=["circle", "figure-eight"], default="figure-eight", help="what to fly")
    p.add_argument("--duration", type=float, default=40.0, help="longest time to wait for the manoeuvre [s]")
    p.add_argument("--out", default=None, help="run directory (default runs/demo-<time>/ here)")
    p.add_argument("--headless", action="store_true", help="save a .rrd instead of spawning the Rerun viewer")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default", help="IMU model")
    p.add_argument("--hold", type=float, default=None, help="hold phase length [s] (default: the parameter file's)")
    add_car_args(p)
    add_controller_arg(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("plant", help="only the virtual car (plant + ODrive and IMU emulators), in real time",
                       description="Run the virtual car in real time on a CAN channel, so a vehicle-agent in "
                       "another process drives it (e.g. both on vcan0).")
    p.add_argument("--can", required=True, metavar="CHANNEL", help="vcan0 / can0 (socketcan) or virtual:<name>")
    p.add_argument("--vehicle", default="car0", help="vehicle id for the truth topic (default car0)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default", help="IMU model")
    add_car_args(p)
    p.add_argument("--time-scale", type=float, default=1.0, help="slow the clock (e.g. 0.1 under emulation)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many (scaled) seconds")
    p.add_argument("--out", default=None, help="write truth to this MCAP file")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="publish truth on hil/<vid>/truth via this Zenoh endpoint (repeatable)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen for Zenoh peers on this endpoint (repeatable)")
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("report", help="the paper's error table (and a plot) for a logged run",
                       description="Read a HIL MCAP log and print max/RMSE of yaw-rate, sideslip and velocity "
                       "error over the hold phases, and commanded-vs-actual torque per wheel.")
    p.add_argument("log", help="MCAP file written by hil sim / hil run / ground-station")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.add_argument("--plot", metavar="PNG", help="also draw r/beta/u vs reference, torques and trajectory")
    p.add_argument("--window", type=float, default=1.0, help="settling window excluded after each hold start [s]")
    p.add_argument("--vehicle", default=None, help="vehicle id to report (default: the only one in the log)")
    p.set_defaults(func=cmd_report)

    from .fault_matrix import add_faults_parser
    from .replay import add_replay_parser

    add_replay_parser(sub)
    add_faults_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        return a.func(a)
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
