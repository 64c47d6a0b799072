"""Bits on the wire per classic CAN data frame, for bus-load budgeting.

Frame layout (ISO 11898-1, data frame):

* stuffable region, SOF..CRC: standard ``g = 34`` bits of overhead
  (SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15), extended ``g = 54``
  (SOF 1, base id 11, SRR 1, IDE 1, id ext 18, RTR 1, r1 1, r0 1, DLC 4,
  CRC 15), plus ``8 n`` data bits;
* not stuffed: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, and the
  intermission (IFS) 3 before the next frame may start = 13 bits.

Worst case (Davis, Burns, Bril, Lukkien 2007, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", eq. 2)::

    bits(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)

e.g. 8-byte standard frame: 34 + 64 + 13 + 24 = 135 bits; 8-byte extended:
160; 0-byte standard: 55. The stuff term counts the worst bit pattern where
the first stuff bit comes after 5 equal bits and every further one after 4
(a stuff bit starts the next run). :func:`frame_bits_exact` stuffs the real
bitstream, including the real CRC-15, so it gives the count for one
particular frame; it never exceeds the worst case.
"""
from __future__ import annotations

from typing import Iterable, Sequence

__all__ = [
    "OVERHEAD_UNSTUFFED",
    "frame_bits_worst_case",
    "crc15",
    "frame_bitstream",
    "stuff_bit_count",
    "frame_bits_exact",
    "bus_load",
]

OVERHEAD_UNSTUFFED = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF (7), IFS (3)


def _check_dlc(dlc: int) -> int:
    if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be an int 0..8, got {dlc!r}")
    return dlc


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Upper bound on bits a data frame of ``dlc`` bytes occupies, IFS included."""
    n = _check_dlc(dlc)
    g = 54 if extended else 34
    return g + 8 * n + OVERHEAD_UNSTUFFED + (g + 8 * n - 1) // 4


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 (poly 0x4599, init 0, no reflection) over a bit sequence, MSB first."""
    crc = 0
    for b in bits:
        nxt = (b & 1) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def frame_bitstream(arbitration_id: int, data: bytes, extended: bool = False) -> list[int]:
    """Unstuffed SOF..CRC bits of a data frame (0 = dominant)."""
    dlc = _check_dlc(len(data))
    if extended:
        if not 0 <= arbitration_id < (1 << 29):
            raise ValueError(f"extended id 0x{arbitration_id:X} does not fit 29 bits")
        head = [0] + _bits(arbitration_id >> 18, 11) + [1, 1] + _bits(arbitration_id & 0x3FFFF, 18) + [0, 0, 0]
    else:
        if not 0 <= arbitration_id < (1 << 11):
            raise ValueError(f"standard id 0x{arbitration_id:X} does not fit 11 bits")
        head = [0] + _bits(arbitration_id, 11) + [0, 0, 0]
    bits = head + _bits(dlc, 4)
    for byte in data:
        bits += _bits(byte, 8)
    return bits + _bits(crc15(bits), 15)


def stuff_bit_count(bits: Sequence[int]) -> int:
    """Stuff bits a transmitter inserts: one complement after every 5 equal bits.

    The inserted bit counts towards the next run, and a run completed by the
    last CRC bit still gets its stuff bit (before the CRC delimiter).
    """
    stuffed, last, run = 0, None, 0
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1
    return stuffed


def frame_bits_exact(arbitration_id: int, data: bytes, extended: bool = False) -> int:
    """Bits this particular data frame occupies on the bus, IFS included."""
    bits = frame_bitstream(arbitration_id, bytes(data), extended)
    return len(bits) + stuff_bit_count(bits) + OVERHEAD_UNSTUFFED


def bus_load(dlcs: Iterable[int], period_s: float, bitrate: float = 1e6, extended: bool = False) -> float:
    """Worst-case fraction of the bus used by frames of these DLCs sent once per period."""
    if not period_s > 0 or not bitrate > 0:
        raise ValueError("period_s and bitrate must be > 0")
    return sum(frame_bits_worst_case(d, extended) for d in dlcs) / (bitrate * period_s)
