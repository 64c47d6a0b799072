"""Primitives shared by every CAN codec in this package.

One error type for every way a frame can be wrong, so a receive loop needs
a single ``except FrameError`` and can count failures by ``kind`` instead of
parsing messages. Also the little-endian packing helpers and the CRC-8 used
by the project's own frames (IMU sample, e-stop).
"""
from __future__ import annotations

import math
import numbers
import struct

__all__ = [
    "FrameError",
    "KINDS",
    "check_dlc",
    "pack_f32",
    "unpack_f32",
    "check_finite",
    "crc8",
    "sign_extend",
    "to_raw",
    "is_int",
]

#: Every ``FrameError.kind`` this package raises. Receivers may switch on these.
KINDS = frozenset(
    {
        "unknown_id",  # arbitration id is not on this bus (unknown node or cmd)
        "bad_dlc",  # data length not one the message allows
        "nan",  # a float field is NaN or +-inf
        "range",  # a value is outside its configured / representable range
        "checksum",  # CRC of a project frame (IMU sample, e-stop) does not match
        "counter",  # IMU frames of one sample disagree on the rolling counter
        "magic",  # e-stop frame without its magic byte pattern
        "type",  # encode() was given something that is not a known message
    }
)


class FrameError(ValueError):
    """A CAN frame (or a message to be encoded) that must not be used.

    ``kind`` is short and machine-readable (one of :data:`KINDS`); ``reason``
    is for humans and logs. Subclasses ValueError so generic callers that
    only know "bad input" still catch it.
    """

    def __init__(self, reason: str, kind: str) -> None:
        if kind not in KINDS:
            raise ValueError(f"FrameError kind {kind!r} is not one of {sorted(KINDS)}")
        super().__init__(f"[{kind}] {reason}")
        self.reason = reason
        self.kind = kind

    def __reduce__(self):  # keep picklable across processes (multiprocessing, logging)
        return (FrameError, (self.reason, self.kind))


def is_int(value) -> bool:
    """An integer (Python or numpy), but not a bool."""
    if value.__class__ is int:  # the common case, without the ABC isinstance (~0.5 us)
        return True
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_dlc(name: str, data: bytes, allowed: tuple[int, ...]) -> None:
    if len(data) not in allowed:  # (tuple membership: as cheap as a comparison for 1-2 entries)
        raise FrameError(f"{name}: DLC {len(data)}, expected {' or '.join(map(str, allowed))}", "bad_dlc")


_F32 = struct.Struct("<f")


def check_finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise FrameError(f"{name} is {value!r}", "nan")
    return value


def pack_f32(name: str, value: float) -> bytes:
    """Little-endian IEEE-754 single; refuses NaN/inf and values f32 cannot hold."""
    check_finite(name, value)
    try:
        return _F32.pack(value)
    except (OverflowError, struct.error):
        raise FrameError(f"{name}={value!r} does not fit a float32", "range") from None


def unpack_f32(name: str, data: bytes, offset: int) -> float:
    (value,) = _F32.unpack_from(data, offset)
    return check_finite(name, value)


def sign_extend(raw: int, bits: int) -> int:
    sign = 1 << (bits - 1)
    return (raw & (sign - 1)) - (raw & sign)


def to_raw(name: str, value: float, scale: float, bits: int) -> int:
    """Scaled signed integer as cantools computes it: round(value / scale).

    Same expression as cantools' LinearConversion so both encoders agree to
    the bit, including on exact half-LSB ties (Python's round-half-even).
    """
    check_finite(name, value)
    raw = round(value / scale)
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not lo <= raw <= hi:
        raise FrameError(
            f"{name}={value!r} outside the representable range [{lo * scale:g}, {hi * scale:g}]", "range"
        )
    return raw


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(0x1D)


def crc8(data: bytes) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF; check("123456789") = 0x4B).

    The AUTOSAR E2E profile-1 CRC: a well-known automotive choice, so any
    tool (or the IMU firmware) can reproduce it from the catalogue entry.
    """
    table = _CRC8_TABLE
    crc = 0xFF
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF
