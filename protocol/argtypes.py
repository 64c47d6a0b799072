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


def _checked(parse: Callable[[str, str], float], ok: Callable[[float], bool], allowed: str, name: str) -> Type:
    """An argparse type: parse the text (a number, finite), then ok(value), else 'invalid value ...: allowed'."""
    def conv(text: str):
        v = parse(text, allowed)
        if not ok(v):
            raise _bad(text, allowed)
        return v

    conv.__name__ = name  # argparse names the type in some messages
    return conv


finite_float = _checked(_float, lambda v: True, "expected a finite number", "finite_float")
"""Any finite number (no nan, no inf)."""
positive_float = _checked(_float, lambda v: v > 0, "expected a finite number > 0", "positive_float")
"""Durations, time-outs, speeds, grid steps."""
nonneg_float = _checked(_float, lambda v: v >= 0, "expected a finite number >= 0", "nonneg_float")
"""Latencies, windows, intervals where 0 means 'none'."""
positive_int = _checked(_int, lambda v: v >= 1, "expected a whole number >= 1", "positive_int")
"""Counts, queue sizes."""
seed = _checked(_int, lambda v: 0 <= v <= SEED_MAX, "expected a whole number in [0, 2**63 - 1]", "seed")
"""A noise seed (numpy's SeedSequence refuses negatives)."""


def float_range(lo: float, hi: float, unit: str = "", lo_open: bool = False) -> Type:
    """A finite number in [lo, hi] ((lo, hi] with lo_open): for values with a physical ceiling."""
    u = f" {unit}" if unit else ""
    allowed = f"expected a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}"
    return _checked(_float, lambda v: (lo < v if lo_open else lo <= v) and v <= hi, allowed, "float_range")


time_scale = float_range(0.0, 1.0, lo_open=True)
"""--time-scale of the real-time programs: the clock may run slower than real time (emulation), never faster."""


def divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0]


def rate_dividing(base_hz: int = PLANT_HZ, min_hz: int = 1) -> Type:
    """A rate in whole Hz in [min_hz, base_hz] that divides base_hz (so each period is whole plant steps)."""
    ok = [d for d in divisors(base_hz) if d >= min_hz]
    allowed = f"expected a rate in Hz that divides the plant's {base_hz} Hz: one of {', '.join(map(str, ok))}"
    return _checked(_int, lambda v: v in ok, allowed, "rate")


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


tcp_port = _checked(_int, lambda v: 1 <= v <= 65535, "expected a TCP port in [1, 65535]", "tcp_port")
"""A port to listen on (0, "any free port", is refused: the user must know where to connect)."""


def bind_host(text: str) -> str:
    """An address to listen on: an IPv4/IPv6 literal or a host name (looked up when the server starts).

    Only the form is checked here; a host other than loopback is allowed
    because the user typed it (the default stays 127.0.0.1)."""
    import ipaddress
    import re

    allowed = "expected an IP address or host name to listen on, e.g. 127.0.0.1, 0.0.0.0, ::1"
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    labels = text.split(".")
    if (not text or len(text) > 253 or labels[-1].isdigit()
            or not all(re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?", x) for x in labels)):
        raise _bad(text, allowed)
    return text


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
