"""python-can's ``socketcan`` interface against a real kernel vcan0.

Runs inside the VM tier (tests/vm/test_vm_tier.py boots it); on a host without
vcan0 tests/vm/conftest.py skips these with the reason.

What these pin down, because the onboard agent and the HIL plant rely on it:
kernel-side receive filters really are in the kernel, error frames reach only
sockets that asked for them, a 1000-frame burst arrives complete and in order
when the receiving socket's buffer can hold it, an undrained socket with the
default buffer silently loses everything past ~278 frames, and a link going down surfaces as
``can.CanOperationError`` (ENETDOWN) on send and once on each bound socket's
next receive, after which the bus works again.
"""

from __future__ import annotations

import errno
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Iterator

import can
import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
BURST = 1000
DATA_ID = 0x123  # inside the receiver's filter 0x100/0x700
FILTERED_OUT_ID = 0x321  # outside it
SENTINEL_ID = 0x1FF  # inside it; marks the end of a burst
RX_FILTERS = [{"can_id": 0x100, "can_mask": 0x700, "extended": False}]
# Not all of these are in Python's socket module (3.11 lacks the last two).
SOL_CAN_RAW = 101  # linux/can.h: SOL_CAN_BASE + CAN_RAW
CAN_RAW_FILTER = 1  # linux/can/raw.h
CAN_RAW_ERR_FILTER = 2  # linux/can/raw.h
SO_RCVBUFFORCE = 33  # asm-generic/socket.h
CAN_ERR_MASK = 0x1FFFFFFF  # linux/can/error.h: every error class
CAN_ERR_CRTL = 0x00000004  # "controller problems" error class
CAN_EFF_FLAG = 0x80000000
SEND_TIMEOUT_S = 1.0
DRAIN_DEADLINE_S = 60.0  # generous: the guest is software-emulated
BURST_RCVBUF = 4 << 20  # bytes; a classic CAN frame costs ~760 B of socket buffer


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", CHANNEL, *args], check=True, timeout=10)


def _bus(**kwargs) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


def _frame(i: int, arb_id: int = DATA_ID) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=struct.pack("<I", i), is_extended_id=False)


@pytest.fixture
def buses(link_up) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(tx, rx): two sockets on vcan0; rx has kernel filters, both have error frames on."""
    tx = _bus()
    rx = _bus(can_filters=RX_FILTERS)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _drain(bus: can.BusABC, until_id: int, deadline_s: float, out: list[can.Message]) -> None:
    """Collect frames until one with ``until_id`` or the deadline; bounded in time and count."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and len(out) < 10 * BURST:
        msg = bus.recv(timeout=0.2)
        if msg is None:
            continue
        out.append(msg)
        if msg.arbitration_id == until_id:
            return


def _recv_all(bus: can.BusABC, idle_s: float = 0.3, limit: int = 10 * BURST) -> list[can.Message]:
    got: list[can.Message] = []
    while len(got) < limit:
        msg = bus.recv(timeout=idle_s)
        if msg is None:
            break
        got.append(msg)
    return got


def test_kernel_holds_filters_and_error_mask(buses) -> None:
    tx, rx = buses
    raw_filter = rx.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, 64)
    # python-can adds CAN_EFF_FLAG to the mask for a standard-id filter, so the
    # kernel matches 11-bit frames only.
    assert struct.unpack("<II", raw_filter) == (0x100, 0x700 | CAN_EFF_FLAG)
    for bus in (tx, rx):
        (err_mask,) = struct.unpack("<I", bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 4))
        assert err_mask == CAN_ERR_MASK


def test_burst_arrives_complete_in_order_and_filtered_id_does_not(buses) -> None:
    tx, rx = buses
    # vcan has no bit rate, so the sender outruns a Python receiver; with the
    # default buffer (~278 frames, see the next test) whether a burst survives
    # depends on thread scheduling (it lost 406 of 1000 once under host load).
    # Size the buffer for the burst, as the plant and the agent must.
    rx.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, BURST_RCVBUF)
    rcvbuf = rx.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    got: list[can.Message] = []
    drainer = threading.Thread(target=_drain, args=(rx, SENTINEL_ID, DRAIN_DEADLINE_S, got), daemon=True)
    drainer.start()
    t0 = time.monotonic()
    sent_filtered = 0
    for i in range(BURST):
        tx.send(_frame(i), timeout=SEND_TIMEOUT_S)
        if i % 10 == 0:
            tx.send(_frame(i, FILTERED_OUT_ID), timeout=SEND_TIMEOUT_S)
            sent_filtered += 1
    tx.send(_frame(BURST, SENTINEL_ID), timeout=SEND_TIMEOUT_S)
    send_s = time.monotonic() - t0
    drainer.join(timeout=DRAIN_DEADLINE_S + 5)
    assert not drainer.is_alive(), "receiver thread did not finish"
    elapsed = time.monotonic() - t0

    data = [m for m in got if m.arbitration_id == DATA_ID]
    seqs = [struct.unpack("<I", m.data[:4])[0] for m in data]
    leaked = [m for m in got if m.arbitration_id == FILTERED_OUT_ID]
    print(
        f"burst (rcvbuf {rcvbuf} B): sent {BURST} data + {sent_filtered} filtered-out + 1 sentinel in {send_s:.2f} s; "
        f"received {len(data)} data, {len(leaked)} filtered-out, {len(got)} total in {elapsed:.2f} s"
    )
    assert got and got[-1].arbitration_id == SENTINEL_ID, "sentinel frame never arrived"
    assert seqs == list(range(BURST)), f"missing or reordered: first bad index {next(i for i, s in enumerate(seqs + [-1]) if s != i)}"
    assert leaked == []
    assert all(not m.is_error_frame and not m.is_extended_id and m.channel == CHANNEL for m in data)
    # Timestamps come from the kernel (SO_TIMESTAMPNS) and must not go backwards.
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)
    # receive_own_messages defaults to False: the sender hears nothing of its own.
    assert tx.recv(timeout=0.2) is None


def test_undrained_socket_drops_past_its_receive_buffer(link_up) -> None:
    """Why the plant and the agent must read promptly: the kernel drops silently when a socket's buffer is full."""
    tx = _bus()
    small = _bus(can_filters=RX_FILTERS)
    big = _bus(can_filters=RX_FILTERS)
    try:
        # As root SO_RCVBUFFORCE may exceed net.core.rmem_max.
        big.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, BURST_RCVBUF)
        small_buf = small.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        big_buf = big.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        for i in range(BURST):
            tx.send(_frame(i), timeout=SEND_TIMEOUT_S)
        small_seqs = [struct.unpack("<I", m.data[:4])[0] for m in _recv_all(small)]
        big_seqs = [struct.unpack("<I", m.data[:4])[0] for m in _recv_all(big)]
    finally:
        for bus in (tx, small, big):
            bus.shutdown()
    print(f"undrained: rcvbuf {small_buf} B kept {len(small_seqs)}/{BURST}; rcvbuf {big_buf} B kept {len(big_seqs)}/{BURST}")
    assert 0 < len(small_seqs) < BURST
    assert small_seqs == list(range(len(small_seqs)))  # tail drop: what is kept is the in-order head
    assert big_seqs == list(range(BURST))


def test_error_frames_reach_only_sockets_that_enabled_them(buses) -> None:
    tx, rx = buses
    deaf = _bus(ignore_rx_error_frames=True)
    try:
        err = can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes(8), is_extended_id=False)
        tx.send(err, timeout=SEND_TIMEOUT_S)
        got = rx.recv(timeout=2.0)
        heard_by_deaf = deaf.recv(timeout=0.5)
    finally:
        deaf.shutdown()
    # Error frames bypass the id filters: rx's 0x100/0x700 filter does not cover 0x004.
    assert got is not None and got.is_error_frame and got.arbitration_id == CAN_ERR_CRTL
    assert heard_by_deaf is None


def test_link_down_raises_on_send_and_once_on_recv_then_recovers(buses) -> None:
    tx, rx = buses
    tx.send(_frame(1), timeout=SEND_TIMEOUT_S)
    assert rx.recv(timeout=2.0) is not None

    _ip("down")
    try:
        with pytest.raises(can.CanOperationError) as down_send:
            tx.send(_frame(2), timeout=SEND_TIMEOUT_S)
        # The kernel flags every socket bound to the interface with ENETDOWN;
        # python-can raises it on the next recv, once, then reads nothing.
        with pytest.raises(can.CanOperationError) as down_recv:
            rx.recv(timeout=0.5)
        quiet = rx.recv(timeout=0.3)
    finally:
        _ip("up")
    assert down_send.value.error_code == errno.ENETDOWN
    assert "Failed to transmit" in str(down_send.value)
    assert down_recv.value.error_code == errno.ENETDOWN
    assert quiet is None

    received = None
    for attempt in range(5):  # bounded: the link is up at once on vcan, but be tolerant
        tx.send(_frame(3), timeout=SEND_TIMEOUT_S)
        received = rx.recv(timeout=1.0)
        if received is not None:
            break
    assert received is not None and struct.unpack("<I", received.data[:4])[0] == 3
    print(f"link down: send -> {down_send.value!r}; recv -> {down_recv.value!r}; recovered after {attempt + 1} send(s)")
