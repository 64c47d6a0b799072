"""The agent's CAN side: opens the bus, sorts received frames, counts what it rejects.

Nothing but python-can touches the bus. `open_bus("can0")` / `open_bus("vcan0")`
gives a socketcan bus (with kernel receive filters from the driver's needs and
error frames enabled); `open_bus("virtual:<name>")` python-can's in-process
virtual bus. Any other python-can interface can be named as
`<interface>:<channel>`.

Receiving is non-blocking and bounded per call, so a flood of garbage can
delay the loop by at most `max_rx_per_poll` decodes and never stalls it.

A link that goes down (ENETDOWN: `ip link set can0 down`, a USB adapter
unplugged) is reported at once: `bus_down` is set by the first send or
receive that fails with it, the supervisor faults on it in the same step
(it does not wait for the IMU or the motor heartbeats to go stale), and it
clears when a frame is sent again or a frame *newer than the loss* is
received; `take_link_returned()` then tells the loop once, so it re-sends
the axes' idle state. A downed SocketCAN interface keeps the frames already
queued on the agent's socket and delivers them after the ENETDOWN: those are
older than the moment the loss was seen (the kernel's receive timestamps and
`time.time()` are both CLOCK_REALTIME) and say nothing about the link (a VM
tier run saw the link "back" one step after it went down, from such a frame).
"""
from __future__ import annotations

import errno
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import can

from protocol import can_frames, imu_node
from protocol import estop as estop_frames
from protocol.wire import FrameError

from . import can_socket
from .motor_driver import Frame, MotorDriver

_DRIVER, _IMU, _OTHER = 0, 1, 2  # who reads a frame id (CanIO._route)

Tap = Callable[[float, int, bytes, str, bool], None]  # (t, id, data, "rx"|"tx", is_error)

# errno of a send/recv that means the link itself is gone (not a full queue: ENOBUFS is transient)
LINK_DOWN_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO})


def _link_errno(e: BaseException) -> Optional[int]:
    """The errno of a python-can error or OSError if it says the link is down, else None."""
    code = getattr(e, "error_code", None)
    if code is None:
        code = getattr(e, "errno", None)
    return code if code in LINK_DOWN_ERRNOS else None


class BusOpenError(RuntimeError):
    """The CAN channel cannot be opened; the message says how to bring it up."""


def _socketcan_hint(channel: str) -> str:
    if channel.startswith("vcan"):
        return (f"create it with: sudo modprobe vcan && sudo ip link add dev {channel} type vcan && "
                f"sudo ip link set {channel} txqueuelen 1000 && sudo ip link set up {channel}")
    return (f"bring it up with: sudo ip link set {channel} type can bitrate 1000000 restart-ms 100 && "
            f"sudo ip link set {channel} txqueuelen 1000 && sudo ip link set {channel} up "
            f"(or enable deploy/systemd/can0.service)")


def open_bus(spec: str, can_filters: Optional[list[dict]] = None) -> can.BusABC:
    """Open a python-can bus from a channel spec (see module docstring)."""
    if not spec:
        raise BusOpenError("empty CAN channel spec")
    if ":" in spec:
        iface, channel = spec.split(":", 1)
        if iface == "udp_multicast":
            raise BusOpenError("the udp_multicast interface is not allowed (it sends off the loopback)")
        try:
            return can.Bus(interface=iface, channel=channel, receive_own_messages=False,
                           **({"can_filters": can_filters} if can_filters and iface != "virtual" else {}))
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise BusOpenError(f"cannot open {spec}: {e}") from None
    channel = spec
    if not os.path.exists(f"/sys/class/net/{channel}"):
        raise BusOpenError(f"no CAN interface {channel!r} on this machine; {_socketcan_hint(channel)}")
    try:
        filters = list(can_filters or [])
        bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters or None,
                      receive_own_messages=False)
    except (can.CanError, OSError) as e:
        if isinstance(e, OSError) and e.errno == errno.EAFNOSUPPORT:
            raise BusOpenError(f"this kernel has no SocketCAN support (AF_CAN unavailable) for {channel}") from None
        raise BusOpenError(f"cannot open {channel}: {e}; {_socketcan_hint(channel)}") from None
    return bus


@dataclass
class ImuState:
    sample: Optional[imu_node.ImuSample] = None
    t: Optional[float] = None  # receive time of the last valid sample
    counter_jump: bool = False  # since the last take_flags()
    checksum_errors: int = 0  # since the last take_flags()
    good: int = 0
    missed: int = 0


@dataclass
class CanStats:
    rx_frames: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    error_frames: int = 0
    rx_errors: Counter = field(default_factory=Counter)
    rx_bits: int = 0
    tx_bits: int = 0


class CanIO:
    """Sorts frames between the motor driver, the IMU assembler and e-stop detection.

    Thousands of frames a second pass here, so the common ones take short
    paths that keep every check: the route of an id (driver, IMU, other) is
    looked up once and cached, the driver reads its cyclic feedback straight
    from the payload, and IMU samples are assembled from the raw frames
    (ImuAssembler.push_frame). Rejects are counted by kind as on the long path.
    """

    def __init__(self, bus: can.BusABC, driver: MotorDriver, tap: Optional[Tap] = None,
                 max_rx_per_poll: int = 2000):
        self.bus = bus
        self.driver = driver
        self.tap = tap
        self.max_rx = max_rx_per_poll
        self.imu = ImuState()
        self._asm = imu_node.ImuAssembler()
        self.stats = CanStats()
        self.estop_seen = False  # latched until take_flags()
        self.estop_source = ""
        self.last_tx_error: Optional[str] = None
        self._routes: dict[int, int] = {}  # the driver's owns() is a function of the id alone
        self.bus_down = False  # the last send/recv said the link is down (LINK_DOWN_ERRNOS)
        self.bus_down_reason = ""
        self.bus_down_count = 0  # times the link went down
        self._down_wall = 0.0  # time.time() when the loss was seen: older received frames were queued before it
        self._link_returned = False  # latched until take_link_returned()
        self._sock = can_socket.raw_socket(bus)
        # a second of the bus in the kernel, for a loop that stalls (can_socket); None: no kernel socket
        self.rcvbuf = can_socket.raise_rcvbuf(self._sock) if self._sock is not None else None

    # ------------------------------------------------------------- the link
    def _down(self, e: BaseException, code: int) -> None:
        if not self.bus_down:
            self.bus_down = True
            self.bus_down_count += 1
            self.bus_down_reason = f"CAN link down ({errno.errorcode.get(code, code)}: {e})"
            self._down_wall = time.time()

    def _up(self) -> None:
        self.bus_down = False
        self._link_returned = True

    def _queued_before_loss(self, ts: float) -> bool:
        """A received frame's timestamp says it was on the socket before the loss was seen. An interface
        without timestamps (0) or with its own clock (not within a minute of time.time()) cannot tell:
        its frames count as news, as before."""
        return 0.0 < ts <= self._down_wall and self._down_wall - ts < 60.0

    def take_link_returned(self) -> bool:
        """True once after a downed link carried a frame again (then the loop re-sends the idle state)."""
        r, self._link_returned = self._link_returned, False
        return r

    def rx_dropped(self) -> Optional[int]:
        """Frames the kernel dropped on the agent's socket (receive buffer full), None where unreadable."""
        return can_socket.drops(self._sock)

    # ---------------------------------------------------------------- receive
    def poll(self, t: float) -> int:
        """Drain what has arrived (bounded); returns the number of frames read."""
        n = 0
        recv, handle, max_rx = self.bus.recv, self._handle, self.max_rx
        while n < max_rx:
            try:
                msg = recv(timeout=0.0)
            except (can.CanError, OSError) as e:
                self.stats.rx_errors["bus"] += 1
                self.last_tx_error = str(e)
                code = _link_errno(e)
                if code is not None:
                    self._down(e, code)
                break
            if msg is None:
                break
            if self.bus_down and not self._queued_before_loss(msg.timestamp):
                self._up()
            n += 1
            handle(msg, t)
        return n

    def _reject(self, kind: str) -> None:
        self.stats.rx_errors[kind] += 1

    def _route(self, aid: int) -> int:
        """Who reads a standard id: _DRIVER, _IMU or _OTHER (cached per id: 2048 at most)."""
        r = self._routes.get(aid)
        if r is None:
            r = _DRIVER if self.driver.owns(aid) else (_IMU if aid in imu_node.IMU_IDS else _OTHER)
            if aid.__class__ is int and 0 <= aid <= 0x7FF:
                self._routes[aid] = r
        return r

    def _handle(self, msg: can.Message, t: float) -> None:
        st = self.stats
        data = bytes(msg.data)
        aid = msg.arbitration_id
        err = msg.is_error_frame
        tap = self.tap
        if tap:
            tap(t, aid, data, "rx", bool(err))
        if err:
            st.error_frames += 1
            return
        st.rx_frames += 1
        st.rx_bits += 47 + 8 * len(data)
        if msg.is_remote_frame:
            return self._reject("rtr")
        if msg.is_extended_id:
            return self._reject("unknown_id")
        route = self._routes.get(aid)
        if route is None:
            route = self._route(aid)
        if route == _IMU and len(data) == 8:
            try:  # == push(can_frames.decode(aid, data)): an 8-byte IMU frame always decodes
                s = self._asm.push_frame(aid, data)
            except FrameError as e:
                return self._imu_reject(e)
            if s is not None:
                self._imu_sample(s, t)
            return
        try:
            if route == _DRIVER:
                if self.driver.handle(aid, data, t) == "estop":
                    self.estop_seen, self.estop_source = True, "can-odrive"
                return
            m = can_frames.decode(aid, data)
        except FrameError as e:
            if aid in imu_node.IMU_IDS and e.kind == "checksum":
                self.imu.checksum_errors += 1
            return self._reject(e.kind)
        if isinstance(m, estop_frames.DriftEstop):
            self.estop_seen, self.estop_source = True, f"can-{m.source}"
            return
        if isinstance(m, (imu_node.ImuGyro, imu_node.ImuAccel, imu_node.ImuStatus)):
            try:
                s = self._asm.push(m)
            except FrameError as e:
                return self._imu_reject(e)
            if s is not None:
                self._imu_sample(s, t)
            return
        self._reject("unexpected")  # a valid frame nobody here consumes (e.g. commands to ODrives)

    def _imu_reject(self, e: FrameError) -> None:
        """A frame that does not make a good sample with the ones before it (counted as imu_<kind>)."""
        if e.kind == "checksum":
            self.imu.checksum_errors += 1
        else:
            self.imu.counter_jump = True
        self._reject(f"imu_{e.kind}")

    def _imu_sample(self, s: imu_node.ImuSample, t: float) -> None:
        if s.missed:
            self.imu.counter_jump = True
            self.imu.missed += s.missed
        self.imu.sample, self.imu.t = s, t
        self.imu.good += 1

    def take_flags(self) -> tuple[bool, int, bool, str]:
        """(imu_counter_jump, imu_checksum_errors, estop_seen, estop_source) since the last call."""
        out = (self.imu.counter_jump, self.imu.checksum_errors, self.estop_seen, self.estop_source)
        self.imu.counter_jump = False
        self.imu.checksum_errors = 0
        self.estop_seen = False
        self.estop_source = ""
        return out

    # ------------------------------------------------------------------- send
    def send(self, frames: Sequence[Frame], t: float) -> bool:
        """Send frames in order; False (and counted) if the bus refused any."""
        ok = True
        send, Message = self.bus.send, can.Message
        for aid, data in frames:
            try:
                # Message(arbitration_id=aid, data=data, is_extended_id=False), positionally (cheaper)
                send(Message(0.0, aid, False, False, False, None, len(data), data), timeout=0.0)
            except (can.CanError, OSError) as e:
                self.stats.tx_errors += 1
                self.last_tx_error = str(e)
                ok = False
                code = _link_errno(e)
                if code is not None:
                    self._down(e, code)
                continue
            if self.bus_down:
                self._up()
            self.stats.tx_frames += 1
            self.stats.tx_bits += 47 + 8 * len(data)
            if self.tap:
                self.tap(t, aid, data, "tx", False)
        return ok

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except Exception:  # pragma: no cover - best effort at exit
            pass
