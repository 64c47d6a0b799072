"""The agent when its CAN link goes down and comes back, in lockstep (python-can's lockstep bus).

SocketCAN's behaviour (tests/vm/README.md, pinned on a real vcan0 in tests/vm/vcan/) is reproduced by a
bus wrapper: while the link is down every send raises CanOperationError(ENETDOWN), the next receive raises
it once, then the frames already queued on the socket before the loss are still delivered (the kernel keeps
them), and nothing new crosses. Checked here, on the agent's real loop flying a circle:

- the supervisor faults in the same control step the link is seen down (kind "bus"), torque zero then,
  without waiting for the IMU (50 ms) or motor heartbeats (100 ms) to go stale;
- the refused sends are counted in telemetry/can_stats `tx_errors` (the kernel drop counter is None on a
  bus without a kernel socket);
- when the link returns the agent re-sends every axis its idle state (zero torque, IDLE) once, says so in
  an event, and applies no torque until reset + arm, which the supervisor refuses while the link is down.

The kernel side (ENETDOWN on vcan0, SO_RCVBUF, the drop counter) runs in tests/vm/vcan/test_agent_bus.py.
"""
from __future__ import annotations

import errno
import json
import socket

import can
import pytest

from hil.can_lockstep import LockstepRun, RunConfig
from protocol import can_frames, keys
from protocol import odrive as od
from protocol.mcap_log import read_messages
from vehicle_agent import can_socket
from vehicle_agent.can_io import _link_errno

T_DOWN, T_UP = 4.5, 4.9  # s: in the circle's drift (start at 0.8 s, pulse from ~4.0 s), down for 0.4 s
T_RESET, T_ARM, T_END = 5.3, 5.5, 5.8


class LinkDownBus(can.BusABC):
    """A bus whose link is down on [t_down, t_up) of the run's clock, as SocketCAN reports it."""

    def __init__(self, inner: can.BusABC, clock, t_down: float, t_up: float):
        self.inner, self.clock, self.t_down, self.t_up = inner, clock, t_down, t_up
        self._flagged = False
        self._queued: list = []  # on the socket when the link went down: delivered after the error
        super().__init__(channel="link-down")

    def _down(self) -> bool:
        return self.t_down <= self.clock.now() < self.t_up

    def send(self, msg, timeout=None):
        if self._down():
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        if self._down():
            if not self._flagged:
                self._flagged = True
                while (m := self.inner.recv(timeout=0.0)) is not None:  # sent before the loss: kept
                    self._queued.append(m)
                raise can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN)
            while self.inner.recv(timeout=0.0) is not None:  # nothing new crosses a downed link
                pass
            return (self._queued.pop(0) if self._queued else None), False
        self._flagged = False
        return self.inner.recv(timeout=timeout), False

    def shutdown(self):
        super().shutdown()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("canlink") / "run.mcap"
    rc = RunConfig(scenario="circle", estimator="none", plan_overrides={"hold_s": 4.0})
    run = LockstepRun(rc, out=str(path))
    run.io.bus = LinkDownBus(run.agent_bus, run.clock, T_DOWN, T_UP)
    n_sub = rc.plant_hz // rc.control_hz
    states = []
    for k in range(int(T_END * rc.control_hz)):  # bounded: T_END s of simulated time
        t = k / rc.control_hz
        run.clock.advance_to(t)
        if k % 20 == 0:
            run.link.submit("heartbeat", t)
        for verb, at in (("arm", rc.arm_at), (rc.scenario, rc.start_at), ("reset", T_RESET), ("arm", T_ARM),
                         ("arm", T_UP - 0.1)):
            if k == int(round(at * rc.control_hz)):
                run.link.submit(verb, t)
        run.agent.step()
        states.append((t, run.agent.supervisor.state.value, run.agent.last_out.tau))
        if run.log:
            run.log.truth(int(round(t * 1e9)), run.car.plant.x, run.car.tau_cmd)
        for _ in range(n_sub):
            run.car.step()
    run.agent.shutdown()
    run.io.bus.shutdown()
    run.log.close()
    run.agent_bus.shutdown()
    run.car_bus.shutdown()
    return {"states": states, "replies": run.link.replies, "path": path, "io": run.io}


def _log(path, stream):
    return [d for _, _, _, d in read_messages(path, topics=[keys.telemetry_key("car0", stream)])]


def test_link_down_faults_in_the_step_it_is_seen_with_torque_cut(flight):
    st = flight["states"]
    before = [s for s in st if s[0] < T_DOWN]
    assert before[-1][1] == "running" and max(abs(x) for x in before[-1][2]) > 0.1  # driving
    first = next(s for s in st if s[0] >= T_DOWN)
    assert first[0] == pytest.approx(T_DOWN) and first[1] == "faulted" and first[2] == (0.0,) * 4
    ev = [d["text"] for d in _log(flight["path"], "event") if "-> faulted" in d["text"]]
    assert len(ev) == 1 and "CAN link down" in ev[0] and "[bus]" in ev[0], ev


def test_torque_stays_zero_through_the_return_until_reset_and_arm(flight):
    st = flight["states"]
    after = [s for s in st if s[0] >= T_DOWN]
    assert all(s[2] == (0.0,) * 4 for s in after)
    assert {s[1] for s in after if s[0] < T_RESET} == {"faulted"}  # latched through the link's return
    assert {s[1] for s in after if T_RESET <= s[0] < T_ARM} == {"disarmed"}
    assert {s[1] for s in after if s[0] >= T_ARM} == {"armed"}
    arms = [(ok, why) for verb, ok, why in flight["replies"] if verb == "arm"]
    assert arms[0][0] and not arms[1][0] and arms[2][0], arms  # the one while down was refused ("faulted")
    safety = _log(flight["path"], "safety")
    assert any("CAN link down" in d["reason"] for d in safety)


def test_the_idle_state_is_re_sent_once_when_the_link_returns(flight):
    frames = [(t / 1e9, d) for _, _, t, d in read_messages(flight["path"], topics=[keys.can_frames_key("car0")])
              if d["dir"] == "tx"]
    sent_down = [f for t, f in frames if T_DOWN <= t < T_UP]
    assert not sent_down  # nothing left the agent while down (every send refused)
    back = [(t, can_frames.decode(d["id"], bytes.fromhex(d["data"]))) for t, d in frames if T_UP <= t < T_RESET]
    assert back and back[0][0] == pytest.approx(T_UP, abs=0.011)  # the first received frame says: back
    idle = [m for _, m in back if isinstance(m, od.SetAxisState)]
    zero = [m for _, m in back if isinstance(m, od.SetInputTorque)]
    assert sorted(m.node_id for m in idle) == [0, 1, 2, 3] and all(m.requested_state == od.AxisState.IDLE
                                                                   for m in idle)
    assert sorted(m.node_id for m in zero) == [0, 1, 2, 3] and all(m.torque_nm == 0.0 for m in zero)
    texts = [d["text"] for d in _log(flight["path"], "event")]
    assert sum("CAN link back: idle state re-sent" in x for x in texts) == 1


def test_can_stats_carry_tx_errors_and_no_kernel_drop_counter_here(flight):
    stats = _log(flight["path"], "can_stats")
    during = [d for d in stats if T_DOWN <= d["t_ns"] / 1e9]
    before = [d for d in stats if d["t_ns"] / 1e9 < T_DOWN]
    assert all(d.get("tx_errors", 0) == 0 for d in before)
    assert during and during[-1]["tx_errors"] == flight["io"].stats.tx_errors > 0
    assert all("rx_dropped" not in d for d in stats)  # None (no kernel socket): left out of the JSON
    assert flight["io"].rx_dropped() is None and flight["io"].rcvbuf is None


def test_link_errnos_and_the_drop_counter_on_a_real_socket():
    assert _link_errno(can.CanOperationError("x", errno.ENETDOWN)) == errno.ENETDOWN
    assert _link_errno(OSError(errno.ENODEV, "gone")) == errno.ENODEV
    assert _link_errno(can.CanOperationError("x", errno.ENOBUFS)) is None  # a full queue is not a dead link
    assert _link_errno(can.CanOperationError("x")) is None
    # SO_MEMINFO's drop counter is per socket and kernel-wide the same for every family: a loopback UDP
    # socket with a tiny buffer, flooded, shows it (the CAN socket's own is pinned on vcan0 in the VM tier)
    rx, tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        assert can_socket.drops(rx) == 0
        for _ in range(200):
            tx.sendto(b"x" * 200, rx.getsockname())
        got = 0
        rx.setblocking(False)
        try:
            while True:
                rx.recv(512)
                got += 1
        except BlockingIOError:
            pass
        assert can_socket.drops(rx) == 200 - got > 0
        buf = can_socket.raise_rcvbuf(rx)
        assert buf.got >= min(buf.wanted, 2 * int(open("/proc/sys/net/core/rmem_max").read()))
        assert json.dumps(buf.describe())
    finally:
        rx.close()
        tx.close()
    assert can_socket.WANT_RCVBUF // can_socket.FRAME_COST * can_socket.FRAME_BITS >= can_socket.BITRATE * 0.99
