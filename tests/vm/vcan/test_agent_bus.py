"""The agent's CAN side (vehicle_agent.can_io: open_bus + CanIO) on a real SocketCAN vcan0.

Runs inside the VM tier; on a host without vcan0 tests/vm/conftest.py skips it.
test_socketcan_basics.py pins what python-can and the kernel do; this file
pins what the *agent's* code makes of it, with the bus opened exactly as
`vehicle-agent --can vcan0` opens it (same driver, same filters):

- the driver's receive filters are installed in the kernel and error frames
  are on, so an error frame reaches CanIO, which counts it and goes on;
- a 1000-frame burst arriving while the loop polls at its control period is
  received complete: CanIO's counters, the kernel's per-filter match counters
  (/proc/net/can/rcvlist_fil) and the interface's drop counters agree;
- `ip link set vcan0 down` makes CanIO.send return False (counted) and poll
  count one bus error and flag the link down (the supervisor's bus_down input),
  then both work again once the link is back up, and CanIO says once that it
  returned;
- the agent's socket gets a receive buffer of one second of the bus (root:
  SO_RCVBUFFORCE past net.core.rmem_max), and the kernel's per-socket drop
  counter (SO_MEMINFO) counts exactly the frames an undrained socket lost.

The two-process flight (test_flight.py) checks the same filters on the
running `vehicle-agent` process and what the safety supervisor does with a
link that goes down mid-run.
"""

from __future__ import annotations

import re
import socket
import struct
import subprocess
import threading
import time

import can
import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
SOL_CAN_RAW = 101
CAN_RAW_FILTER = 1
CAN_RAW_ERR_FILTER = 2
CAN_EFF_FLAG = 0x80000000
CAN_ERR_MASK = 0x1FFFFFFF
CAN_ERR_CRTL = 0x00000004
SEND_TIMEOUT_S = 1.0
BURST = 1000
OUTSIDE_EVERY = 10  # one frame the filters must drop per this many burst frames
CONTROL_PERIOD_S = 0.005  # the agent's 200 Hz period
DRAIN_DEADLINE_S = 60.0  # software-emulated guest: generous, still bounded


def agent_driver_and_filters():
    """The driver and the receive filters exactly as vehicle_agent/cli.py builds them (sim profile).

    cli.main adds the e-stop/IMU range (0x080/0x7E0: project e-stop 0x080 and
    IMU 0x090-0x092) to the driver's per-node filters inline; keep in step.
    """
    from vehicle_agent.odrive_driver import ODriveDriver
    from vehicle_agent.params import SIM

    driver = ODriveDriver(gear_ratio=SIM.gear_ratio, wheel_dir=SIM.wheel_dir, wheel_tau_max=SIM.tau_max)
    return driver, driver.can_filters() + [{"can_id": 0x080, "can_mask": 0x7E0, "extended": False}]


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", CHANNEL, *args], check=True, timeout=10)


def link_counters() -> dict[str, int]:
    """vcan0's kernel counters (`ip -s link`): rx/tx packets and drops."""
    out = subprocess.run(["ip", "-s", "link", "show", CHANNEL], capture_output=True, text=True, timeout=10,
                         check=True).stdout
    lines = [ln.split() for ln in out.splitlines()]
    res = {}
    for i, ln in enumerate(lines):
        if ln and ln[0] in ("RX:", "TX:") and i + 1 < len(lines):
            vals = dict(zip(ln[1:], lines[i + 1]))
            p = ln[0][:2].lower()
            res[f"{p}_packets"] = int(vals["packets"])
            res[f"{p}_dropped"] = int(vals["dropped"])
    return res


def rcvlist_filters(device: str = CHANNEL) -> list[tuple[int, int, int]]:
    """(can_id, can_mask, matches) of every id-filtered raw socket on device, from /proc/net/can/rcvlist_fil."""
    out = []
    with open("/proc/net/can/rcvlist_fil") as fh:
        for line in fh:
            tok = line.split()
            if len(tok) >= 6 and tok[0] == device and re.fullmatch(r"[0-9a-fA-F]+", tok[1]):
                out.append((int(tok[1], 16), int(tok[2], 16), int(tok[5])))
    return out


@pytest.fixture
def agent_io(link_up):
    """(CanIO as the agent builds it, a plain tx socket standing in for the motor controllers)."""
    from vehicle_agent.can_io import CanIO, open_bus

    driver, filters = agent_driver_and_filters()
    bus = open_bus(CHANNEL, can_filters=filters)
    io = CanIO(bus, driver)
    tx = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        yield io, tx, filters
    finally:
        io.close()
        tx.shutdown()


def _send(tx: can.BusABC, aid: int, data: bytes) -> None:
    tx.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False), timeout=SEND_TIMEOUT_S)


def test_agent_bus_has_the_drivers_filters_in_the_kernel_and_error_frames_on(agent_io) -> None:
    from protocol import can_frames, odrive as od

    io, tx, filters = agent_io
    n = len(filters)
    raw = io.bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, 8 * n)
    got = [struct.unpack_from("<II", raw, 8 * i) for i in range(n)]
    want = [(f["can_id"], f["can_mask"] | CAN_EFF_FLAG) for f in filters]
    assert got == want
    (err_mask,) = struct.unpack("<I", io.bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 4))
    assert err_mask == CAN_ERR_MASK
    # The kernel's view of the same socket: its filters are registered on vcan0.
    assert {(i, m) for i, m, _ in rcvlist_filters()} >= {(f["can_id"], f["can_mask"] | CAN_EFF_FLAG) for f in filters}

    inside = [can_frames.encode(od.Heartbeat(node, 0, int(od.AxisState.IDLE), 0, 1)) for node in range(4)]
    outside = [(0x0A1, bytes(8)), (0x123, bytes(8)), (0x7FF, bytes(2))]  # node 5's heartbeat, foreign ids
    for aid, data in outside + inside:
        _send(tx, aid, data)
    tx.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes(8), is_extended_id=False),
            timeout=SEND_TIMEOUT_S)
    end = time.monotonic() + 10.0
    while time.monotonic() < end and (io.stats.rx_frames < len(inside) or io.stats.error_frames < 1):
        io.poll(time.monotonic())
        time.sleep(0.01)
    print(f"agent bus: filters {[(hex(a), hex(b)) for a, b in got]}, error mask 0x{err_mask:08X}; "
          f"after {len(outside)} outside + {len(inside)} inside + 1 error frame: rx_frames {io.stats.rx_frames}, "
          f"error_frames {io.stats.error_frames}, rx_errors {dict(io.stats.rx_errors)}")
    assert io.stats.rx_frames == len(inside)  # the three foreign frames never left the kernel
    from vehicle_agent import can_socket

    assert io.rcvbuf is not None and io.rcvbuf.forced and io.rcvbuf.got >= can_socket.WANT_RCVBUF, io.rcvbuf
    assert io.bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == io.rcvbuf.got
    assert io.rx_dropped() == 0
    assert io.stats.error_frames == 1  # bypasses the id filters, counted, not decoded
    assert dict(io.stats.rx_errors) == {}
    assert all(s.hb_t is not None and not s.closed_loop for s in io.driver.status)


def test_burst_reaches_canio_complete_while_the_loop_polls_at_its_period(agent_io) -> None:
    from protocol import can_frames, odrive as od

    io, tx, filters = agent_io
    before_link = link_counters()
    before_fil = {(i, m): k for i, m, k in rcvlist_filters()}
    stop = threading.Event()
    polls = [0]

    def loop() -> None:  # the control loop's receive side: one bounded, non-blocking drain per period
        t_next = time.monotonic()
        while not stop.is_set():
            io.poll(time.monotonic())
            polls[0] += 1
            t_next += CONTROL_PERIOD_S
            time.sleep(max(0.0, t_next - time.monotonic()))

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    t0 = time.monotonic()
    sent_outside = 0
    try:
        for k in range(BURST):
            node = k % 4
            _send(tx, *can_frames.encode(od.GetEncoderEstimates(node, float(k), 0.0)))
            if k % OUTSIDE_EVERY == 0:
                _send(tx, 0x123, struct.pack("<I", k))
                sent_outside += 1
        send_s = time.monotonic() - t0
        end = time.monotonic() + DRAIN_DEADLINE_S
        while time.monotonic() < end and io.stats.rx_frames < BURST:
            time.sleep(0.05)
    finally:
        stop.set()
        th.join(timeout=10)
    assert not th.is_alive()
    io.poll(time.monotonic())
    after_link = link_counters()
    after_fil = {(i, m): k for i, m, k in rcvlist_filters()}
    matched = sum(after_fil.get(key, 0) - before_fil.get(key, 0)
                  for key in ((f["can_id"], f["can_mask"] | CAN_EFF_FLAG) for f in filters))
    sent = BURST + sent_outside
    print(f"burst: {BURST} encoder frames + {sent_outside} outside the filters sent in {send_s:.2f} s; "
          f"CanIO rx_frames {io.stats.rx_frames}, rx_errors {dict(io.stats.rx_errors)}, polls {polls[0]}; "
          f"kernel filter matches +{matched}; vcan0 tx_packets +{after_link['tx_packets'] - before_link['tx_packets']}"
          f" rx_packets +{after_link['rx_packets'] - before_link['rx_packets']}, "
          f"rx_dropped +{after_link['rx_dropped'] - before_link['rx_dropped']}, "
          f"tx_dropped +{after_link['tx_dropped'] - before_link['tx_dropped']}; "
          f"agent socket SO_RCVBUF {io.bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)} B")
    assert io.stats.rx_frames == BURST
    assert dict(io.stats.rx_errors) == {}
    assert matched == BURST  # what the kernel let through its filters is exactly what CanIO counted
    assert after_link["tx_packets"] - before_link["tx_packets"] == sent
    assert after_link["rx_dropped"] == before_link["rx_dropped"]
    assert after_link["tx_dropped"] == before_link["tx_dropped"]
    # The last encoder frame of each node is the one the driver holds.
    assert [s.fb_t is not None for s in io.driver.status] == [True] * 4


def test_link_down_is_a_counted_send_failure_and_one_receive_error_then_recovers(agent_io) -> None:
    from protocol import can_frames, odrive as od

    io, tx, _ = agent_io
    hb = can_frames.encode(od.Heartbeat(0, 0, int(od.AxisState.IDLE), 0, 1))
    _ip("down")
    try:
        # The loop's order: poll (the socket's pending ENETDOWN surfaces here, once), then send.
        io.poll(time.monotonic())
        ok = io.send(io.driver.torque_frames((0.1, 0.1, 0.1, 0.1)), time.monotonic())
        down_stats = (io.stats.tx_errors, dict(io.stats.rx_errors), io.last_tx_error)
        down_flag = (io.bus_down, io.bus_down_reason)
        with pytest.raises(can.CanOperationError):  # the stand-in's own socket was flagged too; clear it
            tx.recv(timeout=0.0)
    finally:
        _ip("up")
    assert ok is False
    assert down_flag[0] and "ENETDOWN" in down_flag[1], down_flag
    assert down_stats[0] == 4  # every frame of the period refused, each counted
    assert down_stats[1] == {"bus": 1}
    assert "Network is down" in (down_stats[2] or "")
    assert io.send(io.driver.torque_frames((0.0,) * 4), time.monotonic()) is True
    assert not io.bus_down and io.take_link_returned() and not io.take_link_returned()  # said once
    _send(tx, *hb)
    end = time.monotonic() + 10.0
    while time.monotonic() < end and io.stats.rx_frames < 1:
        io.poll(time.monotonic())
        time.sleep(0.01)
    print(f"link down: send -> False, tx_errors {down_stats[0]}, rx_errors {down_stats[1]}, "
          f"last error {down_stats[2]!r}; after up: tx_frames {io.stats.tx_frames}, rx_frames {io.stats.rx_frames}")
    assert io.stats.rx_frames == 1 and io.stats.tx_frames == 4


def test_kernel_drop_counter_counts_what_an_undrained_agent_socket_lost(agent_io) -> None:
    """CanIO.rx_dropped() reads the socket's sk_drops: with a tiny buffer and nobody reading, sent - read."""
    from protocol import can_frames, odrive as od

    io, tx, _ = agent_io
    io.bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the kernel's minimum-ish: a few frames
    small = io.bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    assert io.rx_dropped() == 0
    n = 200
    for k in range(n):
        _send(tx, *can_frames.encode(od.GetEncoderEstimates(k % 4, float(k), 0.0)))
    time.sleep(0.5)
    before = io.stats.rx_frames
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        if io.poll(time.monotonic()) == 0:
            break
    got = io.stats.rx_frames - before
    dropped = io.rx_dropped()
    print(f"undrained agent socket, SO_RCVBUF {small} B: {n} sent, {got} read, kernel drop counter {dropped}")
    assert 0 < got < n and dropped == n - got
