"""`hil fit LOG.mcap [LOG2 ...] [--out car.toml] [--json] [--plot fit.png]`.

Exit status: 0 every requested parameter identified (and --out written); 1 some parameter is not
identified by these logs (named on stderr with the reason; nothing is written); 2 bad arguments or
an unusable log or profile.
"""
from __future__ import annotations

import argparse
import shlex
import sys

from protocol import argtypes as at

EXIT_OK, EXIT_UNIDENTIFIED, EXIT_USAGE = 0, 1, 2


def _free_list(text: str) -> tuple[str, ...]:
    from vehicle_agent.params import FIELDS, field_names

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in FIELDS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--free {text!r}: comma-separated fields of {field_names()}")
    return names


def _profile_spec(text: str) -> str:
    """--base: a profile name or file that loads (checked when the command line is read); kept as the text."""
    from vehicle_agent.profiles import ProfileError, resolve

    try:
        resolve(text)
    except ProfileError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _profile_name(text: str) -> str:
    if not text.strip() or any(c in text for c in "\n\r\"\\"):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: expected a non-empty profile name on one line")
    return text.strip()


def add_fit_parser(sub) -> None:
    from .solve import DEFAULT_FREE

    p = sub.add_parser("fit", help="identify the car's parameters from its own logs (a sysid run) and write a profile",
                       description="Fit the car's friction coefficient, cornering stiffness, motor lag, yaw inertia "
                       "and mass to what the car itself logged (wheel speeds, measured and commanded torques, the "
                       "IMU frames on CAN) by multiple shooting on the agent's own model; print each with its "
                       "1-sigma interval and their correlations. Never reads the hil/* truth channels or the "
                       "plant's parameters. Exit 1 (nothing written) if a parameter is not identified.")
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="logs of the car (hil run sysid, or recorded on the car)")
    p.add_argument("--out", metavar="CAR.toml", type=at.output_file, help="write the fitted profile here, and its equilibrium map next to "
                   "it (<stem>.eqmap.npz), so the agent never solves online")
    p.add_argument("--name", type=_profile_name, default=None, help="profile name (default: the --out file's stem)")
    p.add_argument("--json", action="store_true", help='print one JSON object {"mu": {"value": x, "std": s}, ...}')
    p.add_argument("--plot", metavar="PNG", type=at.output_file, help="draw measured vs fitted model and the residuals")
    p.add_argument("--vehicle", type=at.vehicle_id, default=None, help="vehicle id in the logs (default: the only one)")
    p.add_argument("--base", type=_profile_spec, default=None, metavar="NAME|FILE.toml",
                   help="the car's known fields (geometry, mass if not fitted) and the fit's start (default: the "
                   "profile the agent flew with, from the log's metadata)")
    p.add_argument("--free", type=_free_list, default=DEFAULT_FREE, metavar="NAMES",
                   help=f"comma-separated fields to fit (default {','.join(DEFAULT_FREE)})")
    p.add_argument("--window", type=at.positive_float, default=0.5, help="shooting window length [s] (default 0.5)")
    p.add_argument("--max-rel-std", type=at.positive_float, default=0.25,
                   help="a parameter whose 1-sigma exceeds this fraction of its value is not identified (default 0.25)")
    p.add_argument("--no-eqmap", action="store_true", help="with --out: do not build the equilibrium map")
    p.set_defaults(func=cmd_fit)


def cmd_fit(a) -> int:
    from vehicle_agent.profiles import ProfileError, resolve

    from .logread import LogError, agent_profile, read_log
    from .report import dumps, format_table, plot, write_profile_and_map
    from .solve import fit

    try:
        base = resolve(a.base) if a.base else None  # a bad profile fails before minutes of log reading
        logs = [read_log(path, a.vehicle) for path in a.logs]
        base = base or agent_profile(logs[0])
    except (LogError, ProfileError) as e:
        print(f"hil fit: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        res = fit(logs, base, a.free, window_s=a.window, max_rel_std=a.max_rel_std)
    except ValueError as e:  # no usable stretch of driving
        print(f"hil fit: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(dumps(res) if a.json else format_table(res))
    if a.plot:
        plot(res, a.plot)
    if not res.ok:
        names = ", ".join(e.name for e in res.unidentified)
        print(f"hil fit: these logs do not identify {names}:", file=sys.stderr)
        for e in res.unidentified:
            print(f"  {e.name}: {e.why}", file=sys.stderr)
        if a.out:
            print(f"hil fit: {a.out} not written", file=sys.stderr)
        return EXIT_UNIDENTIFIED
    if a.out:
        command = "hil fit " + " ".join(shlex.quote(x) for x in sys.argv[2:]) if sys.argv[1:2] == ["fit"] else ""
        prof, m = write_profile_and_map(res, a.out, a.name, command=command, build_map=not a.no_eqmap)
        print(f"wrote {prof}" + (f" and {m}" if m else ""), file=sys.stderr)
    return EXIT_OK
