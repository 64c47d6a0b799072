"""argparse type functions: every kind of command-line value is checked here, once, at parse time.

Why at parse time: a value that is wrong (a zero rate, a NaN latency, a
vehicle id with a '/', an output folder that does not exist) must stop the
program before any work starts -- before a log file is created, a CAN bus is
opened or a manoeuvre is flown -- with one line that names the option, the
value and what is allowed (argparse prefixes "argument --opt: "; OneLineParser
makes it one line and exit 2). Deep in the run the same value surfaces as a
ZeroDivisionError, a FrameError from the CAN codec, or worse, as nothing.

Every runner's parser uses these (hil, ground-station, vehicle-agent, the
equilibrium and eqmap tools); the physical vehicle fields have their own types
next to their table (vehicle_agent/argtypes.py, bounds from params.FIELDS).
Each function takes the option's text and returns the converted value or
raises argparse.ArgumentTypeError; factories (rate_dividing, float_range)
return such a function. Pure: nothing here touches the disk except the output
path checks, which only stat and access() the parent folder.
"""
from __future__ import annotations

import argparse
import math
import os
from typing import Callable

from protocol import keys

PLANT_HZ = 1000  # the virtual car's step rate (hil lockstep, can_lockstep, plant_rt): a control rate must divide it
SEED_MAX = 2**63 - 1  # seeds go into run metadata and numpy SeedSequence; a signed 64-bit range keeps both exact

Type = Callable[[str], object]


def _bad(text: str, allowed: str) -> argparse.ArgumentTypeError:
    return argparse.ArgumentTypeError(f"invalid value {text!r}: {allowed}")


def _float(text: str, allowed: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise _bad(text, f"not a number; {allowed}") from None
    if not math.isfinite(v):
        raise _bad(text, allowed)
    return v


def _int(text: str, allowed: str) -> int:
    try:
        return int(text, 10)
    except (TypeError, ValueError):
        raise _bad(text, f"not a whole number; {allowed}") from None


def finite_float(text: str) -> float:
    """Any finite number (no nan, no inf)."""
    return _float(text, "expected a finite number")


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, time scales, rates given as floats)."""
    allowed = "expected a finite number > 0"
    v = _float(text, allowed)
    if not v > 0:
        raise _bad(text, allowed)
    return v


def nonneg_float(text: str) -> float:
    """A finite number >= 0 (latencies, windows, intervals where 0 means 'none')."""
    allowed = "expected a finite number >= 0"
    v = _float(text, allowed)
    if v < 0:
        raise _bad(text, allowed)
    return v


def float_range(lo: float, hi: float, unit: str = "", lo_open: bool = False) -> Type:
    """A finite number in [lo, hi] ((lo, hi] with lo_open): for values with a physical ceiling."""
    u = f" {unit}" if unit else ""
    allowed = f"expected a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}"

    def conv(text: str) -> float:
        v = _float(text, allowed)
        if v > hi or v < lo or (lo_open and v == lo):
            raise _bad(text, allowed)
        return v

    conv.__name__ = "float_range"
    return conv


time_scale = float_range(0.0, 1.0, lo_open=True)
"""--time-scale of the real-time programs: the clock may run slower than real time (emulation), never faster."""


def positive_int(text: str) -> int:
    """A whole number >= 1 (counts, queue sizes)."""
    allowed = "expected a whole number >= 1"
    v = _int(text, allowed)
    if v < 1:
        raise _bad(text, allowed)
    return v


def seed(text: str) -> int:
    """A noise seed: a whole number in [0, 2**63 - 1] (numpy's SeedSequence refuses negatives)."""
    allowed = "expected a whole number in [0, 2**63 - 1]"
    v = _int(text, allowed)
    if not 0 <= v <= SEED_MAX:
        raise _bad(text, allowed)
    return v


def divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0]


def rate_dividing(base_hz: int = PLANT_HZ, min_hz: int = 1) -> Type:
    """A rate in whole Hz in [min_hz, base_hz] that divides base_hz (so each period is whole plant steps)."""
    ok = [d for d in divisors(base_hz) if d >= min_hz]
    allowed = f"expected a rate in Hz that divides the plant's {base_hz} Hz: one of {', '.join(map(str, ok))}"

    def conv(text: str) -> int:
        v = _int(text, allowed)
        if v not in ok:
            raise _bad(text, allowed)
        return v

    conv.__name__ = "rate"
    return conv


CONTROL_HZ_MIN = 10  # below it the runs' arm (0.6 s) and start (0.8 s) fall on one period or none, and nothing flies
control_hz = rate_dividing(PLANT_HZ, CONTROL_HZ_MIN)
"""--control-hz of every runner (hil sim/run, vehicle-agent, and the sweeps that drive them)."""


def vehicle_id(text: str) -> str:
    """A vehicle id that is one safe Zenoh key chunk (protocol.keys: no '/', '*', '$', '?', '#', '@')."""
    try:
        return keys.validate_vehicle_id(text)
    except keys.KeyExprError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def vehicle_or_all(text: str) -> str:
    """vehicle_id, or '*' for every vehicle (recorders only)."""
    return text if text == "*" else vehicle_id(text)


ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def zenoh_endpoint(text: str) -> str:
    """A Zenoh endpoint <protocol>/<address>[?metadata][#config]; IP ones need host:port with a port <= 65535."""
    allowed = "expected a Zenoh endpoint <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
    proto, sep, rest = text.partition("/")
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in ZENOH_PROTOCOLS or not addr or any(c.isspace() for c in text):
        raise _bad(text, allowed)
    if proto in _IP_PROTOCOLS:
        host, colon, port = addr.rpartition(":")
        if not colon or not host or not port.isdigit() or int(port) > 65535:
            raise _bad(text, allowed)
    import json

    import zenoh

    try:  # and Zenoh's own parser, so what passes here passes the session's config
        zenoh.Config().insert_json5("listen/endpoints", json.dumps([text]))
    except Exception:  # noqa: BLE001 - zenoh raises its own ZError
        raise _bad(text, allowed) from None
    return text


def _writable_dir(d: str, text: str, what: str) -> None:
    if not os.path.isdir(d):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: {what} {d!r} does not exist")
    if not os.access(d, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: {what} {d!r} is not writable")


def output_file(text: str) -> str:
    """A file to write: its folder exists and is writable, and it is not a folder itself (checked before any work)."""
    if not text:
        raise argparse.ArgumentTypeError("invalid value '': expected a file path to write")
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: is a folder, expected a file path to write")
    if os.path.exists(text) and not os.access(text, os.W_OK):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: the file exists and is not writable")
    _writable_dir(os.path.dirname(os.path.abspath(text)), text, "folder")
    return text


def output_dir(text: str) -> str:
    """A folder to write into: it exists and is writable, or its parent does (it is created then)."""
    if not text:
        raise argparse.ArgumentTypeError("invalid value '': expected a folder path")
    if os.path.exists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: exists and is not a folder")
    if os.path.isdir(text):
        _writable_dir(text, text, "folder")
    else:
        _writable_dir(os.path.dirname(os.path.abspath(text)), text, "parent folder")
    return text


def output_file_or_off(text: str) -> str:
    """output_file, or the word 'off' (no file)."""
    return text if text == "off" else output_file(text)


def input_file(text: str) -> str:
    """A file to read: it exists, is a file and is readable."""
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: no such file")
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: is a folder, expected a file")
    if not os.access(text, os.R_OK):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: the file is not readable")
    return text
