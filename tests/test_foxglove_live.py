"""`ground-station --foxglove`: the recorder's channels live over the Foxglove WebSocket protocol.

One run (module fixture): a fake agent on loopback (tests/test_ground_station.FakeAgent, 200 Hz, every
stream), two recorders of it at the same time -- one with --foxglove, one without -- and three WebSocket
clients speaking foxglove.websocket.v1: two that read everything they subscribe to, one that subscribes to
every channel and never reads (a slow client). Checked: serverInfo, advertise with the MCAP file's topics,
schema names and schemas; messageData on drift/car0/telemetry/state that decodes and validates against the
advertised JSON Schema, in seq order with nothing missing; the two MCAP files hold the same channels and the
same messages (decoded, the ground station's own clock stamps left out), so the live server neither changes
nor loses anything in the log, slow client or not.
"""
from __future__ import annotations

import json
import re
import struct
import threading
import time
from collections import defaultdict

import jsonschema
import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect

from ground_station.foxglove_live import FoxgloveLive, FoxgloveLiveError
from protocol import keys
from test_ground_station import GS, FakeAgent, Proc, free_port, wait_until

# foxglove-sdk's server names the foxglove.websocket.v1 protocol "foxglove.sdk.v1" (same messages, renamed in
# the SDK; Foxglove's app offers both names). A client offers both, as the app does; the old name alone is refused.
SUBPROTOCOL = "foxglove.sdk.v1"
OLD_NAME = "foxglove.websocket.v1"
STATE = keys.telemetry_key("car0", "state")


class Client:
    """A foxglove.websocket.v1 client in a thread: collects serverInfo/advertise, subscribes, stores messages."""

    def __init__(self, url: str, topics: set[str] | None, read: bool = True):
        self._conn = connect(url, subprotocols=[OLD_NAME, SUBPROTOCOL], open_timeout=10, max_size=None)
        self.ws = self._conn.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.topics = topics  # None: every channel
        self.read = read
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.sub_topic: dict[int, str] = {}
        self.sub_channel: set[int] = set()
        self.sub_ids: dict[int, int] = {}  # subscription id -> channel id
        self.resubscribed = 0
        self.messages: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self._next_sub = 1
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _subscribe(self, chans: list[dict]) -> None:
        subs = []
        for ch in chans:
            if ch["id"] in self.sub_channel:  # advertised twice (a channel opened while we connected): once
                continue
            if self.topics is None or ch["topic"] in self.topics:
                self.sub_channel.add(ch["id"])
                sid = self._next_sub
                self._next_sub += 1
                self.sub_ids[sid] = ch["id"]
                self.sub_topic[sid] = ch["topic"]
                subs.append({"id": sid, "channelId": ch["id"]})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _loop(self) -> None:
        end = time.monotonic() + 60
        while not self._stop.is_set() and time.monotonic() < end:
            if not self.read and self.sub_topic:  # slow client: subscribed, then reads nothing
                self._stop.wait(0.05)
                continue
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            if isinstance(frame, str):
                d = json.loads(frame)
                if d["op"] == "serverInfo":
                    self.server_info = d
                elif d["op"] == "advertise":
                    for ch in d["channels"]:
                        self.channels[ch["id"]] = ch
                    self._subscribe(d["channels"])
                elif d["op"] == "status" and (u := re.match(r"Unknown channel ID: (\d+)", d.get("message", ""))):
                    # foxglove-sdk 0.30 sometimes takes a subscribe that follows its advertise at once for an
                    # unknown channel (it registers the channel after sending the advertise): ask again
                    cid = int(u.group(1))
                    self.resubscribed += 1
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": sid, "channelId": cid} for sid, c in self.sub_ids.items() if c == cid]}))
            elif frame[0] == 0x01:  # messageData: op, subscription id, log time, payload
                sid, t = struct.unpack_from("<IQ", frame, 1)
                self.messages[self.sub_topic[sid]].append((t, bytes(frame[13:])))

    def by_topic(self) -> dict[str, dict]:
        return {ch["topic"]: ch for ch in self.channels.values()}

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        self._conn.__exit__(None, None, None)


def _mcap(path) -> tuple[dict[str, tuple[str, str, bytes]], dict[str, list]]:
    """(topic -> (schema name, message encoding, schema bytes), topic -> decoded messages in order)."""
    chans, msgs = {}, defaultdict(list)
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            chans[channel.topic] = (schema.name, channel.message_encoding, schema.data)
            msgs[channel.topic].append(json.loads(message.data))
    return chans, dict(msgs)


def _without_gs_clock(topic: str, d: dict) -> dict:
    """The ground station's own receive-clock stamps differ between two recorders; everything else must not."""
    d = dict(d)
    d.pop("timestamp", None)  # foxglove.PoseInFrame / foxglove.Log: the receive time
    if topic.startswith("ground_station/"):
        d.pop("t_ns", None)
    return d


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fox")
    agent = FakeAgent("car0", 0, free_port())
    fport = free_port()
    with_fox, without = tmp / "with.mcap", tmp / "without.mcap"
    common = ["--connect", agent.endpoint, "--vehicle", "car0", "--pose-hz", "0", "--duration", "60"]
    gs_a = Proc(GS + common + ["--record", str(with_fox), "--foxglove", str(fport)])
    gs_b = Proc(GS + common + ["--record", str(without), "--no-heartbeat"])
    clients: list[Client] = []
    try:
        assert wait_until(lambda: agent.heartbeats > 0, 25), gs_a.text()
        assert wait_until(lambda: all("recording" in g.text() for g in (gs_a, gs_b)), 25), gs_b.text()
        url = f"ws://127.0.0.1:{fport}"
        clients = [Client(url, {STATE}), Client(url, None), Client(url, None, read=False)]
        assert wait_until(lambda: all(c.server_info for c in clients), 10)
        time.sleep(1.0)  # the passive recorder's subscriptions reach the agent's session
        agent.publish_for(0.3)  # channels open at their first message; the clients subscribe on advertise
        assert wait_until(lambda: all(STATE in c.sub_topic.values() for c in clients[:2]) and not agent.publishing,
                          10)
        n0 = agent.periods
        agent.publish_for(2.0)
        assert wait_until(lambda: not agent.publishing, 10)
        time.sleep(0.5)
        rc_a, rc_b = gs_a.stop(), gs_b.stop()
    finally:
        for c in clients:
            c.close()
        agent.close()
        for g in (gs_a, gs_b):
            if g.p.poll() is None:
                g.p.kill()
    assert rc_a == 0 and rc_b == 0, gs_a.text() + gs_b.text()
    return {"agent": agent, "clients": clients, "n0": n0, "with": with_fox, "without": without, "out": gs_a.text(),
            "url": url}


def test_client_gets_server_info_and_the_mcap_channels(run):
    c = run["clients"][1]
    assert c.subprotocol == SUBPROTOCOL
    assert c.server_info["name"] == "drift-hil ground-station"
    assert f"foxglove {run['url']}" in run["out"]
    adv = c.by_topic()
    chans, _ = _mcap(run["with"])
    assert STATE in adv and keys.foxglove_topic("car0", "pose") in adv
    for topic, ch in adv.items():  # every advertised channel is an MCAP channel, same schema byte for byte
        name, enc, data = chans[topic]
        assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (name, enc, "jsonschema"), topic
        assert ch["schema"].encode() == data, topic
    assert set(chans) - set(adv) <= {"ground_station/event", "ground_station/log"}  # the last summary after close
    assert adv[keys.foxglove_topic("car0", "pose")]["schemaName"] == "foxglove.PoseInFrame"
    assert adv[keys.foxglove_topic("car0", "log")]["schemaName"] == "foxglove.Log"


def test_state_messages_decode_and_validate_against_the_advertised_schema(run):
    n = run["agent"].periods
    assert n - run["n0"] >= 200
    for c in run["clients"][:2]:
        schema = json.loads(c.by_topic()[STATE]["schema"])
        got = c.messages[STATE]
        decoded = [json.loads(p) for _, p in got]
        for d in decoded:
            jsonschema.validate(d, schema)
        seqs = [d["seq"] for d in decoded]
        assert seqs == list(range(seqs[0], n)) and seqs[0] <= run["n0"], seqs[:10]  # nothing lost once subscribed
        times = [t for t, _ in got]
        assert times == sorted(times) and times[0] > 1.6e18  # the recorder's receive time (wall clock, ns)


def test_the_everything_client_gets_every_telemetry_stream(run):
    c = run["clients"][1]
    n = run["agent"].periods
    for stream in ("state", "torque_cmd", "feedback", "safety", "can_stats", "event"):
        seqs = [json.loads(p)["seq"] for _, p in c.messages[keys.telemetry_key("car0", stream)]]
        assert seqs and seqs[-1] == n - 1 and seqs == sorted(seqs), stream
    poses = [json.loads(p) for _, p in c.messages[keys.foxglove_topic("car0", "pose")]]
    assert len(poses) >= n - run["n0"] and {"timestamp", "frame_id", "pose"} <= set(poses[0])


def test_mcap_is_the_same_with_and_without_foxglove(run):
    ca, ma = _mcap(run["with"])
    cb, mb = _mcap(run["without"])
    assert ca == cb
    n = run["agent"].periods
    assert [d["seq"] for d in ma[STATE]] == list(range(n))
    assert set(ma) == set(mb)
    for topic in ma:
        assert [_without_gs_clock(topic, d) for d in ma[topic]] == [_without_gs_clock(topic, d) for d in mb[topic]], \
            topic


def test_the_old_subprotocol_name_alone_is_refused_by_the_sdk():
    """Pinned so a foxglove-sdk that accepts the old name again shows up here (then clients need not offer both)."""
    from websockets.exceptions import InvalidStatus

    live = FoxgloveLive(port=free_port())
    try:
        with pytest.raises(InvalidStatus), connect(live.url, subprotocols=[OLD_NAME], open_timeout=10):
            pass
        with connect(live.url, subprotocols=[OLD_NAME, SUBPROTOCOL], open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL and json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
    finally:
        live.close()


def test_port_in_use_is_one_clear_error():
    live = FoxgloveLive(port=free_port())
    try:
        with pytest.raises(FoxgloveLiveError, match=f"cannot serve Foxglove on 127.0.0.1:{live.port}: .*in use"):
            FoxgloveLive(port=live.port)
    finally:
        live.close()


def test_cli_defaults_loopback_8765_and_host_needs_foxglove(capsys):
    from ground_station import cli

    p = cli.build_parser()
    a = p.parse_args(["--foxglove"])
    assert (a.foxglove, a.foxglove_host) == (8765, None)  # cmd_record listens on 127.0.0.1 then
    a = p.parse_args(["--foxglove", "9001", "--foxglove-host", "0.0.0.0"])
    assert (a.foxglove, a.foxglove_host) == (9001, "0.0.0.0")  # another address only when typed
    assert p.parse_args([]).foxglove is None
    with pytest.raises(SystemExit) as e:
        cli.main(["--foxglove-host", "0.0.0.0", "--duration", "1"])
    assert e.value.code == 2 and "--foxglove-host: needs --foxglove" in capsys.readouterr().err
