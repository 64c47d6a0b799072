"""Live Foxglove view: recorder receive -> WebSocket client, beside recorder receive -> MCAP write, in one run.

An agent-like publisher process puts the agent's telemetry (state, torque_cmd, feedback, safety,
can_stats, event at 200 Hz, plus HIL truth and CAN frames: 1600 messages/s) on loopback Zenoh. This
process records it with the real Recorder, LogSink, McapLogWriter and FoxgloveLive (as
`ground-station --foxglove` does, no Rerun). Client processes speak the Foxglove WebSocket protocol
(websockets): `--clients` fast ones subscribed to every channel and `--slow` ones that subscribe to
every channel and never read.

Both latencies start at the recorder's receive stamp (the time the drain thread took the sample from
Zenoh, which the MCAP log_time and the messageData timestamp carry) on CLOCK_MONOTONIC, which every
process on the host shares: MCAP = the writer thread returned from McapLogWriter.write; live = the
client process decoded the messageData frame. Medians over --repeats runs of the per-run p50/p99.

    python bench/bench_foxglove.py [--seconds 5] [--repeats 3] [--clients 1] [--slow 1] [--without] [--publish-cost]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import struct
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_zenoh import free_port, pct  # noqa: E402  (one copy of the port and percentile helpers)
from protocol import keys  # noqa: E402
from protocol import messages as m  # noqa: E402

VID = "car0"
STREAMS = ("state", "torque_cmd", "feedback", "safety", "can_stats", "event")


def publisher(endpoint: str, seconds: float, start_evt, hz: float = 200.0) -> None:
    """The agent's load: AgentLink (its publisher thread, seq per stream) at hz, plus truth and CAN frames."""
    from vehicle_agent.telemetry import AgentLink, LinkConfig

    link = AgentLink(LinkConfig(vehicle_id=VID, listen=(endpoint,)))
    truth = link.session.declare_publisher(keys.hil_truth_key(VID))
    frames = link.session.declare_publisher(keys.can_frames_key(VID))
    ex = m.example_messages()
    by_stream = {s: ex[c.schema_name] for s, c in m.STREAM_TYPES.items() if s in STREAMS}
    start_evt.wait(60)
    period, n = 1.0 / hz, 0
    t_next = time.monotonic()
    end = t_next + seconds
    while time.monotonic() < end:
        t = time.monotonic_ns()
        for s in STREAMS:
            link.publish(by_stream[s].__class__.from_dict({**by_stream[s].to_dict(), "t_ns": t, "seq": 0}))
        truth.put(m.HilTruth(t_ns=t, seq=n, X=1.0, Y=2.0, psi=0.3, u=2.0, v=-0.8, r=2.3, beta=-0.4,
                             tau=[0.1] * 4, tau_cmd=[0.1] * 4).encode())
        frames.put(m.CanFrame(t_ns=t, seq=n, id=0x0E, dlc=4, data="cdcc4c3e", dir="tx").encode())
        n += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(1.0)
    link.close()


def client(url: str, read: bool, seconds: float, out_q) -> None:
    """A Foxglove WebSocket client: subscribe to every advertised channel; (topic, log_time, mono at decode)."""
    from websockets.sync.client import connect

    got: list[tuple[str, int, int]] = []
    subs: dict[int, str] = {}
    seen: set[int] = set()
    sub_ch: dict[int, int] = {}
    with connect(url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"], max_size=None) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if not read and subs:
                time.sleep(0.05)
                continue
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # the server closed (the run is over)
                break
            if isinstance(frame, str):
                d = json.loads(frame)
                if d["op"] == "advertise":
                    new = []
                    for ch in d["channels"]:
                        if ch["id"] in seen:
                            continue
                        seen.add(ch["id"])
                        sid = len(subs) + 1
                        subs[sid] = ch["topic"]
                        sub_ch[sid] = ch["id"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif d["op"] == "status" and d.get("message", "").startswith("Unknown channel ID: "):
                    cid = int(d["message"].rsplit(" ", 1)[1])  # foxglove-sdk's advertise/subscribe race: again
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": sid, "channelId": c} for sid, c in sub_ch.items() if c == cid]}))
                elif d["op"] != "serverInfo":
                    print(f"client: {d}", file=sys.stderr)
            elif frame[0] == 0x01:
                now = time.monotonic_ns()
                sid, t = struct.unpack_from("<IQ", frame, 1)
                got.append((subs[sid], t, now))
    out_q.put((read, got))


class _TimedWriter:
    """McapLogWriter with the monotonic time after each write(), per (topic, log_time)."""

    def __init__(self, w, stamps: list):
        self._w, self._stamps = w, stamps

    def write(self, topic, schema_name, schema, message, log_time_ns, publish_time_ns=None, sequence=0):
        self._w.write(topic, schema_name, schema, message, log_time_ns, publish_time_ns, sequence)
        self._stamps.append((topic, log_time_ns, time.monotonic_ns()))

    def write_encoded(self, topic, schema_name, data, log_time_ns, *args, **kw):  # the recorder's hot path
        self._w.write_encoded(topic, schema_name, data, log_time_ns, *args, **kw)
        self._stamps.append((topic, log_time_ns, time.monotonic_ns()))

    def __getattr__(self, name):
        return getattr(self._w, name)


def one_run(seconds: float, n_fast: int, n_slow: int, live_on: bool = True) -> dict:
    from ground_station.foxglove_live import FoxgloveLive
    from ground_station.recorder import LogSink, Recorder, RecorderConfig
    from ground_station.zconf import open_session
    from protocol.mcap_log import McapLogWriter

    ctx = mp.get_context("spawn")
    ep = f"tcp/127.0.0.1:{free_port()}"
    start = ctx.Event()
    pub = ctx.Process(target=publisher, args=(ep, seconds, start))
    pub.start()
    tmp = tempfile.mkdtemp(prefix="bench-fox-")
    stamps: list = []
    live = FoxgloveLive(port=free_port()) if live_on else None
    q = ctx.Queue()
    clients = [ctx.Process(target=client, args=(live.url, i < n_fast, seconds + 8, q))
               for i in range(n_fast + n_slow)] if live else []
    for c in clients:
        c.start()
    time.sleep(3.0)  # client processes import websockets and connect; the publisher's session is up
    session = open_session(None, [ep], [], "peer")
    sink = LogSink(_TimedWriter(McapLogWriter(os.path.join(tmp, "run.mcap")), stamps), None, pose_hz=50.0,
                   out=lambda s: None, live=live)
    # the sink's clock is wall-anchored monotonic: log_time - offset is the receive stamp on CLOCK_MONOTONIC
    offset = sink.clock.offset
    rec = Recorder(session, RecorderConfig(vehicle=VID, heartbeat_hz=0.0), sink, out=lambda s: None)
    time.sleep(1.0)
    load0 = os.getloadavg()[0]
    start.set()
    pub.join(seconds + 30)
    summary = rec.stop()
    results = [q.get(timeout=30) for _ in clients]
    for c in clients:
        c.join(10)
    if live:
        live.close()
    session.close()
    load1 = os.getloadavg()[0]
    telemetry = {keys.telemetry_key(VID, s) for s in STREAMS}
    mcap_lat = [(done - (t - offset)) / 1e6 for topic, t, done in stamps if topic in telemetry]
    state = keys.telemetry_key(VID, "state")
    mcap_state = [(done - (t - offset)) / 1e6 for topic, t, done in stamps if topic == state]
    out = {"received": summary["received"], "lost": summary["lost_total"], "gs_dropped": summary["gs_dropped_total"],
           "mcap_p50_ms": pct(mcap_lat, 50), "mcap_p90_ms": pct(mcap_lat, 90), "mcap_p99_ms": pct(mcap_lat, 99),
           "mcap_state_p50_ms": pct(mcap_state, 50), "mcap_state_p99_ms": pct(mcap_state, 99),
           "mcap_over_5ms_pct": 100 * sum(x > 5 for x in mcap_lat) / max(1, len(mcap_lat)),
           "load1": (load0 + load1) / 2}
    if live:
        fast = [got for read, got in results if read]
        lat = [(now - (t - offset)) / 1e6 for r in fast for topic, t, now in r if topic in telemetry]
        st = [(now - (t - offset)) / 1e6 for r in fast for topic, t, now in r if topic == state]
        out.update({"live_p50_ms": pct(lat, 50), "live_p90_ms": pct(lat, 90), "live_p99_ms": pct(lat, 99), "live_state_p50_ms": pct(st, 50),
                    "live_state_p99_ms": pct(st, 99),
                    "live_over_5ms_pct": 100 * sum(x > 5 for x in lat) / max(1, len(lat)), "live_msgs_per_fast_client": len(lat) // max(1, n_fast),
                    "mcap_msgs": len(mcap_lat), "live_published": live.published, "live_errors": live.errors})
    return out


def publish_cost(n: int = 20000) -> dict:
    """FoxgloveLive.publish on the writer thread, per message (us): no client, then one subscribed client
    that reads everything in another process, then one that never reads (its queue full: drop-oldest)."""
    from ground_station.foxglove_live import FoxgloveLive

    ctx = mp.get_context("spawn")
    ex = m.example_messages()["drift.State"]
    schema, payload = type(ex).json_schema(), ex.encode()
    out = {}
    for label, read in (("no_client", None), ("reading_client", True), ("never_reading_client", False)):
        live = FoxgloveLive(port=free_port())
        c = None
        if read is not None:
            q = ctx.Queue()
            c = ctx.Process(target=client, args=(live.url, read, 12.0, q))
            c.start()
            live.publish("bench/state", ex.schema_name, schema, payload, time.time_ns())  # advertise
            end = time.monotonic() + 10
            while time.monotonic() < end and not live._channels["bench/state"].has_sinks():
                time.sleep(0.05)
        samples = []
        for _ in range(5):
            t0 = time.perf_counter_ns()
            for _ in range(n // 5):
                live.publish("bench/state", ex.schema_name, schema, payload, time.time_ns())
            samples.append((time.perf_counter_ns() - t0) / (n // 5) / 1e3)
            time.sleep(0.2)  # the reading client keeps up between bursts
        out[f"publish_us_{label}"] = statistics.median(samples)
        live.close()
        if c is not None:
            c.join(20)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clients", type=int, default=1, help="fast clients (read everything)")
    ap.add_argument("--slow", type=int, default=1, help="clients that subscribe to everything and never read")
    ap.add_argument("--without", action="store_true", help="also run without the live server (MCAP latency only)")
    ap.add_argument("--publish-cost", action="store_true", help="also time FoxgloveLive.publish per message")
    a = ap.parse_args()
    if a.publish_cost:
        print("publish cost: " + json.dumps({k: round(v, 2) for k, v in publish_cost().items()}))
    runs = [one_run(a.seconds, a.clients, a.slow) for _ in range(a.repeats)]
    if not runs:
        return
    for r in runs:
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}))
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print("median of runs: " + json.dumps({k: round(v, 3) for k, v in med.items()}))
    if a.without:
        base = [one_run(a.seconds, 0, 0, live_on=False) for _ in range(a.repeats)]
        for r in base:
            print("without live: " + json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}))
        print("median without live: " + json.dumps({k: round(statistics.median(r[k] for r in base), 3)
                                                    for k in base[0]}))


if __name__ == "__main__":
    main()
