"""The agent's raw CAN socket, kernel side: a receive buffer for a second of the bus, and its drop counter.

Why (tests/vm/README.md, "Things the kernel taught us"): a raw CAN socket's
default receive buffer (212992 B) holds ~278 frames; a loop that stalls
for longer than that much bus traffic loses frames silently. So the
agent's socket asks for one second of a fully loaded bus, and the kernel's
count of frames dropped on that socket is read for telemetry/can_stats.

- The buffer: SO_RCVBUFFORCE (root or CAP_NET_ADMIN), else SO_RCVBUF, which
  the kernel caps at net.core.rmem_max (deploy/sysctl.d/ raises it on the
  car). What the kernel granted is read back; the caller warns when short.
- The drop counter: SO_MEMINFO's SK_MEMINFO_DROPS (Linux >= 4.12), the
  same per-socket sk_drops that SO_RXQ_OVFL would report per message;
  python-can's recv accepts no second control message, so the counter is
  read with one getsockopt per telemetry period instead. None where there
  is no such socket (python-can's virtual bus) or the kernel cannot say.
"""
from __future__ import annotations

import errno
import socket
import struct
from dataclasses import dataclass
from typing import Any, Optional

BITRATE = 1_000_000  # the car's bus (deploy/systemd/can0.service); vcan has none, so size it the same
FRAME_BITS = 111  # a classic 8-byte data frame without stuffing: the most frames a loaded bus carries
FRAME_COST = 768  # bytes of receive buffer one frame takes (sk_buff truesize; 212992 B hold ~278 frames)
SECONDS = 1.0
WANT_RCVBUF = int(SECONDS * BITRATE / FRAME_BITS) * FRAME_COST  # ~6.9 MB

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # asm-generic/socket.h
SO_MEMINFO = 55  # asm-generic/socket.h; u32[SK_MEMINFO_VARS]
_SK_MEMINFO_DROPS = 8
_MEMINFO = struct.Struct("<9I")


@dataclass(frozen=True)
class RcvBuf:
    wanted: int  # bytes asked for (the kernel doubles a request: this is the value it reports)
    got: int  # SO_RCVBUF after the request
    forced: bool  # SO_RCVBUFFORCE was allowed (the rmem_max cap did not apply)

    @property
    def short(self) -> bool:
        return self.got < self.wanted

    @property
    def frames(self) -> int:
        return self.got // FRAME_COST

    def describe(self) -> str:
        s = f"CAN socket receive buffer {self.got} B (~{self.frames} frames, {self.frames * FRAME_BITS / BITRATE:.2f} s "
        s += f"of a loaded {BITRATE // 1000} kbit/s bus)"
        if self.short:
            s += (f"; wanted {self.wanted} B: raise net.core.rmem_max (deploy/sysctl.d/90-drift-hil-can.conf, "
                  f"sysctl -w net.core.rmem_max={self.wanted})")
        return s


def raw_socket(bus: Any) -> Optional[socket.socket]:
    """The kernel socket under a python-can bus (socketcan), or None (virtual, lockstep, others)."""
    s = getattr(bus, "socket", None)
    return s if isinstance(s, socket.socket) else None


def raise_rcvbuf(sock: socket.socket, wanted: int = WANT_RCVBUF) -> RcvBuf:
    """Ask for `wanted` bytes of receive buffer (forced if allowed) and report what the kernel gave."""
    forced = True
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, wanted // 2)
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.EACCES, errno.ENOPROTOOPT, errno.EINVAL):
            raise
        forced = False
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, wanted // 2)
    return RcvBuf(wanted, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF), forced)


def drops(sock: Optional[socket.socket]) -> Optional[int]:
    """Frames the kernel dropped on this socket since it opened (its receive buffer was full), or None."""
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
    except OSError:
        return None
    if len(raw) < _MEMINFO.size:
        return None
    return _MEMINFO.unpack_from(raw)[_SK_MEMINFO_DROPS]
