"""vehicle_agent.telemetry: the agent's link, over Zenoh on loopback and in lockstep (LocalLink).

What is checked:
- seq is stamped by the link after decimation (no gaps for a decimated stream);
- a command goes loop-ward as a PendingCommand and the loop's answer comes back
  (query reply and telemetry/cmd_reply); garbage, an unknown verb, a verb that
  does not match the key and an empty payload are rejected at once with a
  counter and nothing else happens (no PendingCommand, no telemetry);
- a command the loop never answers gets "timeout: control loop did not answer"
  after reply_timeout_s, and one that timed out before the loop polled it is
  never handed to the loop;
- heartbeats arrive as Command(verb="heartbeat") and are never replied to;
- publish() never blocks: with the publisher thread stalled, or the session
  closed under it, each call returns in < 1 ms and the overflow is counted;
  a full buffer drops its oldest messages, the rest leave in seq order;
- the publisher thread drains a burst in batches (not a wake-up per message)
  and close() flushes what is buffered.
Every wait is bounded.
"""
from __future__ import annotations

import json
import socket
import threading
import time

import pytest
import zenoh

from protocol import keys
from protocol import messages as m
from vehicle_agent.telemetry import (TIMEOUT_REASON, AgentLink, LinkConfig, LinkError, LocalLink,
                                     encode_with_seq)
from waiting import wait_until

EX = m.example_messages()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimClock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        return self.t

    def advance(self, s: float) -> None:
        self.t += int(s * 1e9)


def cmd(verb: str, seq: int = 1, **args) -> m.Command:
    return m.Command(t_ns=5, seq=seq, verb=verb, args=args, sender="test.gs")


# --- LocalLink (lockstep) --------------------------------------------------------

def test_local_link_stamps_seq_after_decimation_and_forwards():
    got: list[tuple[str, m.Message]] = []
    link = LocalLink(LinkConfig(vehicle_id="car7", decimation={"state": 3}), on_message=lambda k, msg: got.append((k, msg)))
    st = EX["drift.State"]
    for _ in range(9):
        link.publish(st)
    link.publish(EX["drift.TorqueCmd"])
    states = [msg for k, msg in got if k == "drift/car7/telemetry/state"]
    assert [s.seq for s in states] == [0, 1, 2]  # every 3rd of 9, no gaps
    assert st.seq == 41_000  # the caller's object is untouched
    assert [msg.seq for k, msg in got if k.endswith("torque_cmd")] == [0]
    s = link.stats()
    assert s["published"]["state"] == 3 and s["decimated"] == {"state": 6}
    with pytest.raises(TypeError):
        link.publish(EX["drift.Command"])  # not a telemetry stream


def test_local_link_command_round_trip_and_cmd_reply_telemetry():
    clock = SimClock()
    link = LocalLink(LinkConfig(), clock_ns=clock)
    fut = link.submit(cmd("arm", seq=7))
    assert not fut.done()
    pcs = link.poll_commands()
    assert [p.cmd.verb for p in pcs] == ["arm"] and pcs[0].cmd.seq == 7
    pcs[0].reply(True, "armed")
    rep = fut.result(timeout=0)
    assert rep.accepted and rep.reason == "armed" and rep.req_seq == 7 and rep.req_sender == "test.gs"
    assert rep.verb == "arm" and rep.seq == 0
    replies = [msg for k, msg in link.messages if k == "drift/car0/telemetry/cmd_reply"]
    assert replies == [rep]
    pcs[0].reply(False, "again")  # a second answer is ignored and counted
    assert link.stats()["late_replies"] == 1
    assert fut.result().accepted


@pytest.mark.parametrize("payload, kind, reason_part", [
    (b"\xff\xfegarbage", "bad_payload", "not JSON"),
    (b"{not json", "bad_payload", "not JSON"),
    (b'{"t_ns":1,"seq":1,"verb":"fly"}', "unknown_verb", "verb"),
    (b'{"t_ns":1,"seq":1,"verb":"disarm"}', "verb_mismatch", "does not match"),
    (b'{"t_ns":-1,"seq":1,"verb":"arm"}', "bad_payload", "t_ns"),
    (b"", "no_payload", "empty payload"),
])
def test_local_link_rejects_garbage_at_once_and_nothing_else_changes(payload, kind, reason_part):
    link = LocalLink(LinkConfig())
    link.publish(EX["drift.State"])
    before = link.stats()
    fut = link.submit(payload, verb="arm")
    rep = fut.result(timeout=0)  # answered at once, without the loop
    assert rep is not None and rep.accepted is False and rep.verb == "arm"
    assert reason_part in rep.reason and rep.reason.startswith("bad command")
    assert link.poll_commands() == []
    after = link.stats()
    assert after["rejected_commands"] == {kind: 1}
    assert after["published"] == before["published"]  # no cmd_reply telemetry for garbage
    assert after["commands_received"] == before["commands_received"] == 0


def test_local_link_timeout_before_poll_is_never_handed_to_the_loop():
    clock = SimClock()
    link = LocalLink(LinkConfig(reply_timeout_s=0.5), clock_ns=clock)
    fut = link.submit(cmd("circle"))
    clock.advance(0.49)
    assert link.expire() == 0 and not fut.done()
    clock.advance(0.02)
    assert link.poll_commands() == []  # overdue: answered, not handed over
    rep = fut.result(timeout=0)
    assert not rep.accepted and rep.reason == TIMEOUT_REASON
    s = link.stats()
    assert s["command_timeouts"] == 1 and s["commands_expired_unpolled"] == 1 and s["commands_pending"] == 0


def test_local_link_polled_but_unanswered_times_out_and_late_reply_is_counted():
    clock = SimClock()
    link = LocalLink(LinkConfig(reply_timeout_s=0.5), clock_ns=clock)
    fut = link.submit(cmd("stop"))
    (pc,) = link.poll_commands()
    clock.advance(0.6)
    assert link.expire() == 1
    assert fut.result(timeout=0).reason == TIMEOUT_REASON
    pc.reply(True, "stopping")  # too late
    assert link.stats()["late_replies"] == 1
    assert fut.result().reason == TIMEOUT_REASON


def test_local_link_heartbeats_reach_the_loop_unanswered_and_bad_ones_are_counted():
    clock = SimClock()
    link = LocalLink(LinkConfig(), clock_ns=clock)
    link.heartbeat(sender="gs1")
    clock.advance(0.1)
    fut = link.submit(cmd("heartbeat", seq=9))
    assert fut.result(timeout=0) is None
    link.submit(b"junk", verb="heartbeat")
    link.submit(cmd("arm").encode(), verb="heartbeat")  # a non-heartbeat on the heartbeat key
    pcs = link.poll_commands()
    assert [p.is_heartbeat for p in pcs] == [True, True]
    assert [p.cmd.sender for p in pcs] == ["gs1", "test.gs"]
    assert pcs[1].received_ns - pcs[0].received_ns == 100_000_000
    pcs[0].reply(True, "ignored")  # no-op for heartbeats
    s = link.stats()
    assert s["heartbeats_received"] == 2 and s["rejected_commands"] == {"bad_heartbeat": 2}
    assert s["published"]["cmd_reply"] == 0


def test_local_link_busy_inbox_and_close_refuse_commands():
    clock = SimClock()
    link = LocalLink(LinkConfig(inbox_size=2), clock_ns=clock)
    f1, f2, f3 = (link.submit(cmd("arm", seq=i)) for i in range(3))
    assert f3.result(timeout=0).reason.startswith("busy")
    assert not f1.done() and not f2.done()
    link.close()
    assert f1.result(timeout=0).reason == "link closing" and f2.result(timeout=0).reason == "link closing"
    assert link.stats()["rejected_commands"] == {"busy": 1}


def test_link_config_validation():
    with pytest.raises(LinkError, match="vehicle id"):
        LocalLink(LinkConfig(vehicle_id="car/*"))
    with pytest.raises(LinkError, match="unknown stream"):
        LocalLink(LinkConfig(decimation={"nope": 2}))
    with pytest.raises(LinkError, match=">= 1"):
        LocalLink(LinkConfig(decimation={"state": 0}))
    with pytest.raises(LinkError, match="mode"):
        LocalLink(LinkConfig(mode="satellite"))
    with pytest.raises(LinkError, match="min_batch_interval_s"):
        LocalLink(LinkConfig(min_batch_interval_s=-0.001))


def test_encode_with_seq_keeps_field_order_and_validates():
    st = EX["drift.State"]
    b = encode_with_seq(st, 5)
    assert json.loads(b)["seq"] == 5 and list(json.loads(b)) == list(json.loads(st.encode()))
    assert m.State.decode(b).seq == 5
    bad = m.TorqueCmd(t_ns=1, seq=0, tau=[float("nan"), 0.0, 0.0, 0.0])
    with pytest.raises(m.MessageError):
        encode_with_seq(bad, 0)


@pytest.mark.parametrize("name", sorted(n for n, x in EX.items() if type(x).stream is not None))
def test_encode_with_seq_is_the_wire_encoding_with_only_seq_changed(name):
    msg = EX[name]
    d = json.loads(msg.encode())
    d["seq"] = 123
    want = json.dumps(d, separators=(",", ":"), ensure_ascii=True).encode()
    assert encode_with_seq(msg, 123) == want
    assert msg.seq != 123 and json.loads(msg.encode())["seq"] == msg.seq  # msg untouched


# --- AgentLink over Zenoh (loopback) ---------------------------------------------

def _client(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(c)


@pytest.fixture
def agent():
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), reply_timeout_s=0.5))
    gs = _client(port)
    yield link, gs
    gs.close()
    link.close()


def agent_alive(gs: zenoh.Session) -> bool:
    """The ground-station session sees the agent's liveliness token, declared after its queryables: a query
    sent now reaches them."""
    return wait_until(lambda: any(r.ok for r in gs.liveliness().get(keys.alive_key("car0", "agent"), timeout=1.0)), 5)


def heard_by_agent(link: AgentLink, *streams: str) -> bool:
    """The agent's publishers of these streams match a subscriber (its declaration has arrived)."""
    return wait_until(lambda: all(link._pubs[s].matching_status.matching for s in streams), 5)


@pytest.fixture
def connected(agent):
    """agent(), once the ground station's session sees the agent."""
    link, gs = agent
    assert agent_alive(gs)
    return link, gs


def _get(gs: zenoh.Session, key: str, payload: bytes, timeout: float = 3.0) -> list[m.CommandReply]:
    return [m.CommandReply.decode(r.ok.payload.to_bytes()) for r in gs.get(key, payload=payload, timeout=timeout)
            if r.ok is not None]


def test_timed_batches_send_everything_in_one_batch_per_interval():
    """min_batch_interval_s > 0: publish() never wakes the publisher thread; it sends what gathered once per
    interval (a late wake-up only makes fewer, larger batches), nothing lost, seq contiguous."""
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), min_batch_interval_s=0.02))
    gs = _client(port)
    try:
        got: list[bytes] = []
        gs.declare_subscriber(keys.telemetry_key("car0", "state"), lambda s: got.append(s.payload.to_bytes()))
        assert heard_by_agent(link, "state")
        b0 = link.batches
        t0 = time.monotonic()
        for _ in range(100):  # 100 messages over >= 100 ms
            link.publish(EX["drift.State"])
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        assert wait_until(lambda: len(got) == 100, 5)
        assert [m.State.decode(p).seq for p in got] == list(range(100))
        assert 1 <= link.batches - b0 <= elapsed / 0.02 + 3  # one per 20 ms (+ the first and the tail)
    finally:
        gs.close()
        link.close()


def test_agent_link_publishes_with_stamped_seq_and_declares_liveliness(connected):
    link, gs = connected
    got: list[tuple[str, bytes]] = []
    sub = gs.declare_subscriber(keys.telemetry_wildcard("car0"), lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    assert heard_by_agent(link, "state", "feedback")
    for _ in range(50):
        link.publish(EX["drift.State"])
        link.publish(EX["drift.Feedback"])
    assert wait_until(lambda: len(got) >= 100, 5)
    seqs = [m.State.decode(p).seq for k, p in got if k == "drift/car0/telemetry/state"]
    assert seqs == list(range(50))
    assert link.stats()["published"]["state"] == 50 and link.stats()["dropped_total"] == 0
    sub.undeclare()


def test_agent_link_command_round_trip_and_heartbeat(agent):
    link, gs = agent
    stop = threading.Event()
    seen: list[str] = []

    def loop():
        while not stop.is_set():
            for pc in link.poll_commands():
                seen.append(pc.cmd.verb)
                pc.reply(pc.cmd.verb == "arm", "armed" if pc.cmd.verb == "arm" else "not armed")
            time.sleep(0.005)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        replies_seen: list[m.CommandReply] = []
        sub = gs.declare_subscriber(keys.cmd_reply_key("car0"),
                                    lambda s: replies_seen.append(m.CommandReply.decode(s.payload.to_bytes())))
        assert agent_alive(gs) and heard_by_agent(link, "cmd_reply")
        (rep,) = _get(gs, keys.cmd_key("car0", "arm"), cmd("arm", seq=11).encode())
        assert rep.accepted and rep.reason == "armed" and rep.req_seq == 11
        (rep,) = _get(gs, keys.cmd_key("car0", "circle"), cmd("circle", seq=12, u=2.1).encode())
        assert not rep.accepted and rep.reason == "not armed"
        gs.put(keys.heartbeat_key("car0"), cmd("heartbeat", seq=1).encode())
        assert wait_until(lambda: "heartbeat" in seen, 3)
        assert wait_until(lambda: len(replies_seen) == 2, 3)
        assert [(r.verb, r.accepted) for r in replies_seen] == [("arm", True), ("circle", False)]
        assert [r.seq for r in replies_seen] == [0, 1]
        st = link.stats()
        assert st["commands_received"] == 2 and st["heartbeats_received"] == 1 and st["rejected_commands"] == {}
        sub.undeclare()
    finally:
        stop.set()
        th.join(2)


def test_agent_link_rejects_garbage_at_once_with_counter_and_nothing_else(connected):
    link, gs = connected
    before = link.stats()
    (r1,) = _get(gs, keys.cmd_key("car0", "arm"), b"\x00\x01garbled")
    (r2,) = _get(gs, keys.cmd_key("car0", "stop"), b'{"t_ns":1,"seq":2,"verb":"self-destruct"}')
    (r3,) = _get(gs, keys.cmd_key("car0", "estop"), cmd("reset").encode())
    # no loop runs here: a reply other than the timeout can only come from the callback itself
    assert TIMEOUT_REASON not in (r1.reason, r2.reason, r3.reason)
    assert (r1.accepted, r2.accepted, r3.accepted) == (False, False, False)
    assert "bad command" in r1.reason and "verb" in r2.reason and "does not match" in r3.reason
    after = link.stats()
    assert after["rejected_commands"] == {"bad_payload": 1, "unknown_verb": 1, "verb_mismatch": 1}
    assert link.poll_commands() == []
    for k in ("commands_received", "published_total", "command_timeouts", "commands_pending"):
        assert after[k] == before[k], k


def test_agent_link_times_out_when_the_loop_does_not_answer(connected):
    """Over Zenoh: the timeout answer reaches the querier (the deadline itself is tested on a SimClock above)."""
    link, gs = connected
    (rep,) = _get(gs, keys.cmd_key("car0", "figure-eight"), cmd("figure-eight").encode())
    assert rep.reason == TIMEOUT_REASON and not rep.accepted
    assert link.poll_commands() == []  # timed out unpolled: never reaches the loop
    assert link.stats()["command_timeouts"] == 1


def test_forwarded_messages_share_the_buffer_and_are_counted_as_forwarded_when_dropped():
    """A Forwarder's messages (hil demo's truth) wait in the link's one bounded buffer: when it is full the
    oldest goes, counted under its stream or under the Forwarder's key, never under the other's."""
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), queue_size=8))
    release, entered = threading.Event(), threading.Event()

    def stalled_put(stream: str, payload: bytes) -> None:
        entered.set()
        release.wait(10)

    key = keys.hil_truth_key("car0")
    fwd = link.forwarder(key)
    link._put = stalled_put  # type: ignore[method-assign]
    try:
        link.publish(EX["drift.State"])
        assert entered.wait(2)  # that one is inside the stalled put; the buffer is empty
        for _ in range(20):
            fwd.put(EX["drift.HilTruth"])
        s = link.stats()
        assert s["forward_dropped"] == {key: 12} and s["dropped"]["state"] == 0 and s["queue_depth"] == 8
        for _ in range(3):  # telemetry evicts the oldest forwarded messages
            link.publish(EX["drift.State"])
        s = link.stats()
        assert s["forward_dropped"] == {key: 15} and s["dropped_total"] == 0 and s["queue_depth"] == 8
    finally:
        release.set()
        fwd.close()
        link.close()
    fwd.put(EX["drift.HilTruth"])  # after close: dropped, counted
    assert link.stats()["forward_dropped"] == {key: 16}


def test_publish_never_blocks_when_the_publisher_is_stalled_or_the_session_closed():
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), queue_size=64))
    release = threading.Event()
    entered = threading.Event()

    def stalled_put(stream: str, payload: bytes) -> None:  # a session stuck in a blocking send
        entered.set()
        release.wait(10)

    link._put = stalled_put  # type: ignore[method-assign]
    try:
        st = EX["drift.State"]
        link.publish(st)
        assert entered.wait(2)
        worst = 0.0
        for _ in range(500):
            t0 = time.perf_counter()
            link.publish(st)
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 1e-3, f"publish took {worst * 1e6:.0f} us"
        s = link.stats()
        # one message is inside the stalled put, 64 fit in the queue, the rest are dropped
        assert s["dropped"]["state"] == 500 - 64
        assert s["queue_high_water"] == 64
    finally:
        release.set()
    # now close the Zenoh session under the link: puts fail, publish still returns at once
    del link._put
    assert wait_until(lambda: link.stats()["queue_depth"] == 0, 5)
    link.session.close()
    worst = 0.0
    for _ in range(200):
        t0 = time.perf_counter()
        link.publish(EX["drift.TorqueCmd"])
        worst = max(worst, time.perf_counter() - t0)
    assert worst < 1e-3
    assert wait_until(lambda: link.stats()["send_errors"] + link.stats()["dropped_total"] >= 200 + 436, 5)
    link.close()
    t0 = time.perf_counter()
    link.publish(EX["drift.TorqueCmd"])  # after close: dropped and counted, never an error
    assert time.perf_counter() - t0 < 1e-3
    assert link.stats()["dropped"]["torque_cmd"] >= 1


def test_full_buffer_drops_the_oldest_and_the_rest_leave_in_seq_order():
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), queue_size=64))
    release = threading.Event()
    entered = threading.Event()
    sent: list[int] = []

    def capture(stream: str, payload: bytes) -> None:
        entered.set()
        release.wait(10)  # the first put stalls until the burst is over
        sent.append(json.loads(payload)["seq"])

    link._put = capture  # type: ignore[method-assign]
    try:
        st = EX["drift.State"]
        link.publish(st)  # seq 0: taken by the publisher thread, stalled in put
        assert entered.wait(2)
        for _ in range(500):  # seq 1..500 into a 64-deep buffer
            link.publish(st)
        assert link.stats()["dropped"]["state"] == 500 - 64
    finally:
        release.set()
    assert wait_until(lambda: len(sent) == 65, 5)
    assert sent == [0] + list(range(437, 501))  # the newest 64 survive, in order
    link.close()
    assert link.stats()["published"]["state"] == 65


def test_a_burst_is_sent_in_a_few_batches_and_close_flushes_it(connected):
    link, gs = connected
    got: list[int] = []
    sub = gs.declare_subscriber(keys.telemetry_key("car0", "torque_cmd"),
                                lambda s: got.append(m.TorqueCmd.decode(s.payload.to_bytes()).seq))
    assert heard_by_agent(link, "torque_cmd")
    before = link.stats()["batches"]
    tc = EX["drift.TorqueCmd"]
    for _ in range(300):  # one loop-side burst: one wake-up, not one per message
        link.publish(tc)
    link.close()  # flushes what is still buffered before undeclaring
    st = link.stats()
    assert st["published"]["torque_cmd"] == 300 and st["dropped_total"] == 0 and st["queue_depth"] == 0
    assert 1 <= st["batches"] - before <= 10, st["batches"] - before
    assert wait_until(lambda: len(got) == 300, 5)
    assert got == list(range(300))
    sub.undeclare()


def test_cmd_replies_answered_from_several_threads_leave_in_seq_order():
    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",), inbox_size=1000))
    sent: list[int] = []
    link._put = lambda stream, payload: sent.append(json.loads(payload)["seq"])  # type: ignore[method-assign]
    answered: list[m.CommandReply] = []
    for i in range(800):  # as if from Zenoh queries; respond() collects the query answers
        assert link.desk.on_query("arm", cmd("arm", seq=i).encode(), answered.append) is not None
    pcs = link.poll_commands()
    assert len(pcs) == 800

    def answer(part: list) -> None:
        for pc in part:
            pc.reply(True, "ok")

    threads = [threading.Thread(target=answer, args=(pcs[k::4],)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(10)
    assert wait_until(lambda: len(sent) == 800, 5)
    assert sent == list(range(800))  # stamped and queued together: send order is seq order
    assert sorted(r.seq for r in answered) == list(range(800))
    link.close()
