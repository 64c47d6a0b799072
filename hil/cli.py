"""`hil`: the virtual car's command line (simulate, run over CAN, report, replay, faults, demo)."""
from __future__ import annotations

import argparse
import sys

from protocol import argtypes as at
from protocol import keys
from protocol.cli import OneLineParser, add_debug_flag, guarded
from vehicle_agent import argtypes as car_types


IMU_LATENCY_MAX_MS = 1000.0  # a sanity ceiling: the whole pulse lasts 1.5 s; a latency past 1 s is a typo (s for ms)


def _progress(t: float, total: float) -> None:
    print(f"  sim t = {t:5.1f} / {total:.1f} s", file=sys.stderr, flush=True)


def cmd_sim(a) -> int:
    from .sim_run import run_sim

    print(f"hil sim {a.scenario}: seed {a.seed}, noise {'on' if a.noise == 'on' else 'off'} -> {a.out}",
          file=sys.stderr)
    run_sim(a.scenario, a.out, seed=a.seed, noise=a.noise == "on", vehicle_id=a.vehicle, params=a.profile,
            plant_params=_plant_params(a), control_hz=a.control_hz, progress=None if a.quiet else _progress,
            controller=a.controller)
    return 0 if a.quiet else _print_report("hil sim", a.out)


def _print_report(prog: str, path: str) -> int:
    """The table after a run; a run that cannot be scored (it never held a drift) is exit 1, one line."""
    from .report import report

    try:
        print(report(path)[0])
    except ValueError as e:
        print(f"{prog}: {path}: cannot score the run: {e}", file=sys.stderr)
        return 1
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


# the argparse types of the car flags live in vehicle_agent/argtypes.py (bounds: params.FIELDS); old names kept
_plant_assignment = car_types.field_assignment
_field_value = car_types.field_value
_profile_arg = car_types.profile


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

    faults = a.fault  # hil.faults.Fault list, parsed by _parse_fault at parse time
    rc = RunConfig(scenario=a.scenario, seed=a.seed, vehicle_id=a.vehicle, control_hz=a.control_hz, imu=a.imu,
                   imu_latency_s=a.imu_latency_ms * 1e-3, params=a.profile, plant_params=_plant_params(a),
                   estimator=a.estimator, controller=a.controller,
                   bus_interface=a.bus, faults=faults)
    print(f"hil run {a.scenario}: seed {a.seed}, imu {a.imu}, bus {a.bus}, estimator {a.estimator}, "
          f"controller {a.controller} -> {a.out}",
          file=sys.stderr)
    run = LockstepRun(rc, out=a.out, progress=None if a.quiet else _progress)
    replies = run.run()
    refused = [(verb, why) for verb, ok, why in replies if not ok]
    for verb, why in refused:
        print(f"  command {verb} refused: {why}", file=sys.stderr)
    if any(verb in ("arm", a.scenario) for verb, _ in refused):  # never flown: not a success, whatever the log says
        print(f"hil run: the {a.scenario} was not flown (the agent refused it); the log {a.out} shows why",
              file=sys.stderr)
        return 1
    if a.scenario == "sysid":
        if not a.quiet:
            print(f"identification log {a.out}: fit it with hil fit {a.out}")
        return 0
    return 0 if a.quiet else _print_report("hil run", a.out)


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
                     plant_params=_plant_params(a), controller=a.controller, foxglove=a.foxglove)
    except (RuntimeError, OSError, ValueError) as e:
        print(f"hil demo: {e}", file=sys.stderr)
        return 1
    print(f"logs: {r['mcap']}" + (f" and {r['rrd']}" if a.headless else ""))
    return 0


def _parse_fault(spec: str):
    """argparse type of --fault KIND[:WHEEL]@T[+DURATION] (hil.faults.parse_fault's checks)."""
    from .faults import parse_fault

    try:
        return parse_fault(spec)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="hil", description="The drift-hil virtual car: a plant model of the paper's "
                                 "steering-free 4WID car, its motor controllers and IMU on a CAN bus.")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND", help="what to do (each has its own --help)")

    p = sub.add_parser("sim", help="lockstep simulation without CAN (controller + plant), written to MCAP",
                       description="Run a manoeuvre in lockstep (plant 1 kHz, controller 200 Hz) faster than real "
                       "time and write an MCAP log; prints the paper's error table.")
    p.add_argument("scenario", choices=["circle", "figure-eight"], help="manoeuvre to fly")
    p.add_argument("--seed", type=at.seed, default=0, help="noise seed >= 0 (same seed -> byte-identical log)")
    p.add_argument("--out", type=at.output_file, default="run.mcap", help="MCAP log to write (default run.mcap)")
    p.add_argument("--noise", choices=["on", "off"], default="on", help="sensor noise (default on)")
    p.add_argument("--vehicle", type=at.vehicle_id, default="car0", help="vehicle id in the log's topics (default car0)")
    p.add_argument("--control-hz", type=at.control_hz, default=200,
                   help="controller rate, a divisor of the plant's 1000 Hz (default 200)")
    add_car_args(p)
    add_controller_arg(p, sim=True)
    p.add_argument("--quiet", action="store_true", help="no progress and no table")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("run", help="the agent's real loop and the virtual car over CAN frames, in lockstep",
                       description="Run a manoeuvre with the vehicle agent's control loop and the emulated motor "
                       "controllers and IMU exchanging real CAN frames on an in-process bus, on one simulated "
                       "clock. Logs truth, telemetry and every CAN frame to MCAP; prints the paper's table.")
    p.add_argument("scenario", choices=keys.MANOEUVRE_VERBS,
                   help="manoeuvre to fly (sysid: the identification manoeuvre for hil fit)")
    p.add_argument("--seed", type=at.seed, default=0, help="noise seed >= 0 (same seed -> byte-identical log)")
    p.add_argument("--out", type=at.output_file, default="run.mcap", help="MCAP log to write (default run.mcap)")
    p.add_argument("--vehicle", type=at.vehicle_id, default="car0", help="vehicle id (default car0)")
    p.add_argument("--control-hz", type=at.control_hz, default=200,
                   help="agent control rate, a divisor of the plant's 1000 Hz (default 200)")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default",
                   help="IMU model: ideal (quantisation only), default (white noise), realistic (+ turn-on "
                   "bias and bias random walk)")
    p.add_argument("--imu-latency-ms", type=at.float_range(0.0, IMU_LATENCY_MAX_MS, "ms"), default=0.0,
                   help=f"delay on every IMU sample, 0..{IMU_LATENCY_MAX_MS:g} ms (default 0)")
    add_car_args(p)
    p.add_argument("--estimator", choices=["ukf", "none"], default="ukf", help="agent's sideslip estimator")
    add_controller_arg(p)
    p.add_argument("--bus", choices=["lockstep", "virtual"], default="lockstep",
                   help="python-can interface: lockstep (no threads, fast) or virtual (python-can's)")
    p.add_argument("--fault", type=_parse_fault, action="append", default=[], metavar="KIND[:WHEEL]@T[+DURATION]",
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
    p.add_argument("--manoeuvre", choices=keys.MANOEUVRE_VERBS, default="figure-eight",
                   help="what to fly (sysid: the identification manoeuvre for hil fit)")
    p.add_argument("--duration", type=at.positive_float, default=40.0,
                   help="longest time to wait for the manoeuvre [s] (> 0)")
    p.add_argument("--out", type=at.output_dir, default=None, help="run directory (default runs/demo-<time>/ here)")
    p.add_argument("--headless", action="store_true", help="save a .rrd instead of spawning the Rerun viewer")
    p.add_argument("--seed", type=at.seed, default=0, help="sensor noise seed >= 0")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default", help="IMU model")
    p.add_argument("--hold", type=at.positive_float, default=None,
                   help="hold phase length [s] (> 0; default: the parameter file's)")
    p.add_argument("--foxglove", metavar="PORT", type=at.tcp_port, default=None,
                   help="the ground station also serves the run live to Foxglove on ws://127.0.0.1:PORT")
    add_car_args(p)
    add_controller_arg(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("plant", help="only the virtual car (plant + ODrive and IMU emulators), in real time",
                       description="Run the virtual car in real time on a CAN channel, so a vehicle-agent in "
                       "another process drives it (e.g. both on vcan0).")
    p.add_argument("--can", required=True, metavar="CHANNEL", help="vcan0 / can0 (socketcan) or virtual:<name>")
    p.add_argument("--vehicle", type=at.vehicle_id, default="car0", help="vehicle id for the truth topic (default car0)")
    p.add_argument("--seed", type=at.seed, default=0, help="sensor noise seed >= 0")
    p.add_argument("--imu", choices=["ideal", "default", "realistic"], default="default", help="IMU model")
    add_car_args(p)
    p.add_argument("--time-scale", type=at.time_scale, default=1.0,
                   help="slow the clock, in (0, 1] (e.g. 0.1 under emulation; default 1)")
    p.add_argument("--duration", type=at.positive_float, default=None, help="stop after this many (scaled) seconds")
    p.add_argument("--out", type=at.output_file, default=None, help="write truth to this MCAP file")
    p.add_argument("--zenoh-connect", type=at.zenoh_endpoint, action="append", default=[], metavar="ENDPOINT",
                   help="publish truth on hil/<vid>/truth via this Zenoh endpoint (repeatable)")
    p.add_argument("--zenoh-listen", type=at.zenoh_endpoint, action="append", default=[], metavar="ENDPOINT",
                   help="listen for Zenoh peers on this endpoint (repeatable)")
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("report", help="the paper's error table (and a plot) for a logged run",
                       description="Read a HIL MCAP log and print max/RMSE of yaw-rate, sideslip and velocity "
                       "error over the hold phases, and commanded-vs-actual torque per wheel.")
    p.add_argument("log", help="MCAP file written by hil sim / hil run / ground-station")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.add_argument("--plot", metavar="PNG", type=at.output_file,
                   help="also draw r/beta/u vs reference, torques and trajectory")
    p.add_argument("--window", type=at.nonneg_float, default=1.0,
                   help="settling window excluded after each hold start [s] (>= 0)")
    p.add_argument("--vehicle", type=at.vehicle_id, default=None,
                   help="vehicle id to report (default: the only one in the log)")
    p.set_defaults(func=cmd_report)

    from .fault_matrix import add_faults_parser
    from .fit.cli import add_fit_parser
    from .replay import add_replay_parser
    from .sweep.cli import add_sweep_parser

    add_replay_parser(sub)
    add_faults_parser(sub)
    add_sweep_parser(sub)
    add_fit_parser(sub)
    add_debug_flag(ap)
    return ap


def _main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    return a.func(a)


def main(argv: list[str] | None = None) -> int:
    """Exit 2: bad command line (one line); 1: the run failed (one line, traceback in a crash file or --debug)."""
    return guarded("hil", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
