"""The recorder: Zenoh telemetry in, MCAP (+ Foxglove channels) and Rerun out.

Data path (DESIGN.md "Zenoh": a subscriber's default FIFO of 256 blocks the
session when full, so nothing slow may run in a Zenoh callback):

    Zenoh rx thread -> RingChannel per subscription (Rust side, no GIL needed: a Python
        thread that is not scheduled for a while never stalls the session; on overflow the
        oldest samples go, which shows as seq gaps)
    one drain thread per subscription -> Recorder._enqueue, a batch per wake-up (RecorderConfig.batch_s):
        [(key, payload bytes, receive time)] -> SimpleQueue bounded in messages (full: drop + count per key)
    writer thread -> LogSink.handle:
        validating decode (undecodable: counted + an event, never written)
        -> seq-gap accounting -> MCAP write of the raw payload bytes
        -> derived Foxglove messages (PoseInFrame, Log) -> Rerun buffers

MCAP log_time is the ground station's receive clock, read once per batch (so
within batch_s of the sample's arrival; wall-clock anchored, monotonic:
time.time_ns() at start + monotonic offset, clamped so the file is in
log-time order across topics); publish_time is the sender's t_ns, the
MCAP sequence its seq.

Topics: every Zenoh key as-is (drift/<v>/telemetry/<stream>, hil/<v>/truth,
can/<v>/frames); derived drift/<v>/foxglove/pose (from the state's dead
reckoning), hil/<v>/foxglove/pose (from HIL truth), drift/<v>/foxglove/log
(events, safety state changes, command replies); and the recorder's own
ground_station/event (drift.Event) + ground_station/log (foxglove.Log):
agent up/down, undecodable payloads, and the final loss summary.
"""
from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from protocol import keys, zenoh_rules
from protocol import messages as m
from protocol.mcap_log import McapLogWriter

from .seqtrack import SeqTracker

GS_EVENT_TOPIC = "ground_station/event"
GS_LOG_TOPIC = "ground_station/log"
_FOX_POSE = "foxglove.PoseInFrame"
_FOX_LOG = "foxglove.Log"


def default_sender() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:32] or "host"
    return f"ground-station.{host}.{os.getpid()}"



# Foxglove log level of a supervisor state (safety.State values; ground_station does not import vehicle_agent)
_SAFETY_LEVEL = {"faulted": "error", "stopping": "warn"}

class WallClock:
    """ns since the epoch that never goes backwards (wall time at start + monotonic elapsed)."""

    def __init__(self) -> None:
        self.offset = time.time_ns() - time.monotonic_ns()

    def __call__(self) -> int:
        return time.monotonic_ns() + self.offset


@dataclass
class _KeyInfo:
    cls: Optional[type]
    kind: str  # stream name, "truth", "frames" or "" (unknown)
    vid: str
    schema_name: str = ""
    schema: Optional[bytes] = None
    pose_topic: str = ""  # derived foxglove.PoseInFrame topic (state: the agent's, truth: the HIL's)


@dataclass
class SinkStats:
    written: int = 0
    derived: int = 0
    undecodable: dict[str, int] = field(default_factory=dict)
    unknown: dict[str, int] = field(default_factory=dict)
    write_errors: int = 0


class LogSink:
    """Everything the writer thread does with one received payload (no Zenoh in here)."""

    def __init__(self, writer: Optional[McapLogWriter], view: Any = None, pose_hz: float = 50.0,
                 out: Callable[[str], None] = print, clock: Optional[Callable[[], int]] = None,
                 live: Any = None):
        self.w = writer
        self.live = live  # ground_station.foxglove_live.FoxgloveLive: every MCAP message, live (never blocks)
        self.view = view
        self.out = out
        self.clock = clock or WallClock()
        self.pose_period_ns = int(1e9 / pose_hz) if pose_hz > 0 else 0
        self.seq = SeqTracker()
        self.stats = SinkStats()
        self._info: dict[str, _KeyInfo] = {}
        self._last_log_ns = 0
        self._last_pose: dict[str, int] = {}
        self._safety_state: dict[str, str] = {}
        self._ev_seq = 0
        self._gap_events: dict[str, int] = {}
        self.vehicles: set[str] = set()

    # classification (once per key)

    def _classify(self, key: str) -> _KeyInfo:
        try:
            pk = keys.parse_key(key, strict=False)
        except keys.KeyExprError:
            info = _KeyInfo(None, "", "")
        else:
            cls: Optional[type] = None
            if pk.kind == "telemetry":
                cls = m.STREAM_TYPES.get(pk.name)
                kind = pk.name
            elif pk.kind == "truth":
                cls, kind = m.HilTruth, "truth"
            elif pk.kind == "can":
                cls, kind = m.CanFrame, "frames"
            else:
                kind = ""
            info = _KeyInfo(cls, kind if cls else "", pk.vehicle_id)
            if cls is not None:
                info.schema_name = cls.schema_name
                info.schema = cls.schema_json
                if kind == "state":
                    info.pose_topic = keys.foxglove_topic(pk.vehicle_id, "pose")
                elif kind == "truth":
                    info.pose_topic = keys.hil_foxglove_topic(pk.vehicle_id, "pose")
        self._info[key] = info
        return info

    # the hot path

    def handle(self, key: str, payload: bytes, rx_ns: int) -> None:
        info = self._info.get(key)
        if info is None:
            info = self._classify(key)
        if info.cls is None:
            n = self.stats.unknown[key] = self.stats.unknown.get(key, 0) + 1
            if n == 1:
                self.event("warn", f"unknown topic {key!r}: not recorded (no schema in protocol.messages)", rx_ns)
            return
        try:
            msg = info.cls.decode(payload)
        except m.MessageError as e:
            n = self.stats.undecodable[key] = self.stats.undecodable.get(key, 0) + 1
            if n <= 3:
                self.event("warn", f"undecodable payload on {key} ({len(payload)} bytes), not recorded: {e.reason}",
                           rx_ns)
            elif n in (10, 100, 1000, 10000):
                self.event("warn", f"{n} undecodable payloads on {key} so far", rx_ns)
            return
        vid = info.vid
        if vid not in self.vehicles:
            self.vehicles.add(vid)
        lost = self.seq.observe(key, msg.seq)
        if lost:
            g = self._gap_events[key] = self._gap_events.get(key, 0) + 1
            if g <= 3:
                self.event("warn", f"{key}: {lost} message(s) lost before seq {msg.seq}", rx_ns)
        t = rx_ns if rx_ns > self._last_log_ns else self._last_log_ns
        self._last_log_ns = t
        if self.w is not None:
            try:
                self.w.write_encoded(key, info.schema_name, payload, t, msg.seq, info.schema, msg.t_ns)
                self.stats.written += 1
            except Exception as e:
                self.stats.write_errors += 1
                if self.stats.write_errors == 1:
                    self.out(f"ground-station: MCAP write failed: {e}")
        if self.live is not None:
            self.live.publish(key, info.schema_name, info.schema, payload, t)
        kind = info.kind
        if kind == "state":
            if msg.X is not None and msg.Y is not None and msg.psi is not None:  # type: ignore[attr-defined]
                self._pose(info.pose_topic, t, msg.X, msg.Y, msg.psi)  # type: ignore[attr-defined]
        elif kind == "truth":
            self._pose(info.pose_topic, t, msg.X, msg.Y, msg.psi)  # type: ignore[attr-defined]
        elif kind == "event":
            self._fox_log(vid, t, msg.level, msg.text, msg.source)  # type: ignore[attr-defined]
        elif kind == "safety":
            st = msg.state  # type: ignore[attr-defined]
            if self._safety_state.get(vid) != st:
                prev = self._safety_state.get(vid)
                self._safety_state[vid] = st
                level = _SAFETY_LEVEL.get(st, "info")  # an e-stop is state "faulted" with event "estop"
                text = f"safety {prev or '?'} -> {st}: {msg.reason}"  # type: ignore[attr-defined]
                self._fox_log(vid, t, level, text, "safety")
                if self.view is not None:
                    self.view.text(f"/{vid}/events", text, level, t)
        elif kind == "cmd_reply":
            ok = msg.accepted  # type: ignore[attr-defined]
            self._fox_log(vid, t, "info" if ok else "warn",
                          f"cmd {msg.verb} from {msg.req_sender or '?'}: "  # type: ignore[attr-defined]
                          f"{'accepted' if ok else 'REJECTED'} ({msg.reason})", "cmd")  # type: ignore[attr-defined]
        if self.view is not None and kind != "frames":
            self.view.add(vid, kind, msg, t)

    def _pose(self, topic: str, t: int, X: float, Y: float, psi: float) -> None:
        if self.w is None and self.live is None:
            return
        if self.pose_period_ns:
            last = self._last_pose.get(topic)
            if last is not None and t - last < self.pose_period_ns:
                return
            self._last_pose[topic] = t
        pose = m.pose_in_frame_json(t, X, Y, psi)
        if self.live is not None:
            self.live.publish(topic, _FOX_POSE, None, pose, t)
        if self.w is None:
            return
        self.w.write_encoded(topic, _FOX_POSE, pose, t)
        self.stats.derived += 1

    def _fox_log(self, vid: str, t: int, level: str, text: str, name: str) -> None:
        log = m.dumps(m.foxglove_log(t, level, text, name=name))  # encoded once, for the live view and MCAP
        topic = keys.foxglove_topic(vid, "log")
        if self.live is not None:
            self.live.publish(topic, _FOX_LOG, None, log, t)
        if self.w is None:
            return
        self.w.write_encoded(topic, _FOX_LOG, log, t)
        self.stats.derived += 1

    # recorder events

    def event(self, level: str, text: str, rx_ns: Optional[int] = None, echo: bool = False) -> None:
        """An event of the ground station itself: MCAP (drift.Event + foxglove.Log), Rerun, maybe stdout."""
        t = self.clock() if rx_ns is None else rx_ns
        t = t if t > self._last_log_ns else self._last_log_ns
        self._last_log_ns = t
        if echo:
            self.out(f"ground-station: {text}")
        ev = m.Event(t_ns=t, seq=self._ev_seq, level=level, source="ground-station", text=text)
        self._ev_seq += 1
        data, log = ev.encode(), m.dumps(m.foxglove_log(t, level, text, name="ground-station"))  # once, for both
        if self.live is not None:
            self.live.publish(GS_EVENT_TOPIC, ev.schema_name, type(ev).schema_json, data, t)
            self.live.publish(GS_LOG_TOPIC, _FOX_LOG, None, log, t)
        if self.w is not None:
            try:
                self.w.write_encoded(GS_EVENT_TOPIC, ev.schema_name, data, t, ev.seq, type(ev).schema_json)
                self.w.write_encoded(GS_LOG_TOPIC, _FOX_LOG, log, t)
            except Exception:
                self.stats.write_errors += 1
        if self.view is not None:
            try:
                self.view.text("/ground_station/events", text, level, t)
            except Exception:
                pass

    def agent_presence(self, vid: str, alive: bool) -> None:
        self.event("info" if alive else "warn", f"{vid}: agent {'alive' if alive else 'GONE (liveliness token dropped)'}",
                   echo=True)

    def tick(self, now_ns: int) -> None:
        if self.view is not None:
            try:
                self.view.maybe_flush(now_ns)
            except Exception as e:
                self.out(f"ground-station: rerun flush failed, rerun disabled: {e}")
                self.view = None

    def finish(self, extra: dict) -> dict:
        """Final loss summary (stdout, an MCAP event and metadata), then close the outputs."""
        summary = {
            "lost_total": self.seq.total_lost,
            "topics": self.seq.summary(),
            "undecodable": dict(self.stats.undecodable),
            "unknown_topics": dict(self.stats.unknown),
            "written": self.stats.written,
            "derived": self.stats.derived,
            "write_errors": self.stats.write_errors,
            **extra,
        }
        gs_drops = extra.get("gs_dropped", {})
        lost_by_topic = {k: v["lost"] for k, v in summary["topics"].items()}
        text = ("loss summary: " + json.dumps({"lost_total": summary["lost_total"], "lost": lost_by_topic,
                                               "gs_dropped": gs_drops, "undecodable": summary["undecodable"]},
                                              sort_keys=True))
        self.event("warn" if summary["lost_total"] or gs_drops or summary["undecodable"] else "info", text)
        if self.w is not None:
            try:
                self.w.add_metadata("ground-station", {
                    "lost_total": str(summary["lost_total"]),
                    "lost_by_topic": json.dumps(lost_by_topic, sort_keys=True),
                    "gs_dropped": json.dumps(gs_drops, sort_keys=True),
                    "undecodable": json.dumps(summary["undecodable"], sort_keys=True),
                    "received_by_topic": json.dumps({k: v["received"] for k, v in summary["topics"].items()},
                                                    sort_keys=True),
                })
            except Exception:
                pass
            self.w.close()
        if self.view is not None:
            self.view.close()
        return summary


@dataclass
class RecorderConfig:
    vehicle: str = "car0"  # a vehicle id, or "*" for every vehicle on the network
    heartbeat_hz: float = 10.0  # 0: passive (no heartbeat, no liveliness token)
    queue_size: int = 200_000
    ring_size: int = 65_536  # per subscription, Rust side
    sender: str = field(default_factory=default_sender)
    status_interval_s: float = 0.0
    batch_s: float = 0.02  # a drain thread gathers this long after a batch's first sample (0: no wait)

    @property
    def all_vehicles(self) -> bool:
        return self.vehicle == "*"


_STOP = object()
_BATCH = object()  # a queue item's tag: a batch of received samples


class Recorder:
    """Subscriptions, liveliness, heartbeats and the writer thread around a LogSink."""

    def __init__(self, session: Any, cfg: RecorderConfig, sink: LogSink, out: Callable[[str], None] = print):
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.cfg = cfg
        self.sink = sink
        self.out = out
        vid = None if cfg.all_vehicles else keys.validate_vehicle_id(cfg.vehicle)
        self._vid = vid
        self._clock = sink.clock
        self._q: "queue.SimpleQueue[Any]" = queue.SimpleQueue()
        self._cap = cfg.queue_size
        self._backlog = 0  # messages queued for the writer (bounded by queue_size)
        self._backlog_lock = threading.Lock()
        self.gs_dropped: dict[str, int] = {}
        self.received = 0
        self.queue_high_water = 0
        self.alive_agents: set[str] = set()
        self._stop = threading.Event()
        self._abort = False
        self._hb_sent = 0
        self._hb_errors = 0
        self._tokens: dict[str, Any] = {}
        self._hb_pubs: dict[str, Any] = {}
        self._decl: list[Any] = []
        self.subscriptions = [keys.telemetry_wildcard(vid), keys.hil_truth_wildcard(vid), keys.can_frames_wildcard(vid)]
        self._writer = threading.Thread(target=self._write_loop, name="gs-writer", daemon=True)
        self._writer.start()
        self._closing = threading.Event()
        self._drains: list[tuple[threading.Thread, threading.Event]] = []
        self._subs: list[Any] = []
        for kexpr in self.subscriptions:
            sub = session.declare_subscriber(kexpr, zenoh.handlers.RingChannel(cfg.ring_size))
            self._subs.append(sub)
            ev = threading.Event()
            th = threading.Thread(target=self._drain, args=(sub, ev), name=f"gs-drain {kexpr}", daemon=True)
            th.start()
            self._drains.append((th, ev))
        agent_keys = f"drift/{vid or '*'}/alive/agent"
        self._decl.append(session.liveliness().declare_subscriber(agent_keys, self._on_liveliness, history=True))
        self._hb_thread: Optional[threading.Thread] = None
        if cfg.heartbeat_hz > 0:
            if vid is not None:
                self._ensure_vehicle(vid)
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="gs-heartbeat", daemon=True)
            self._hb_thread.start()

    # Zenoh side: enqueue only

    def _drain(self, sub: Any, drained: threading.Event) -> None:
        """Move samples from the subscription's ring into the writer's queue, in batches.

        After the first sample of a batch the thread waits batch_s and then
        takes everything the ring holds: one wake-up and one queue put per
        batch (<= 1/batch_s per subscription) instead of one thread handoff
        per message; the receive time is taken when a batch is collected.
        Undeclaring a subscriber deletes its ring with whatever is still in
        it, so stop() first sets _closing: the next sample received makes this
        thread empty the ring without blocking and say so; a thread still
        blocked on an empty ring is ended by the undeclare, losing nothing.
        """
        handler = sub.handler
        recv, try_recv = handler.recv, handler.try_recv
        closing = self._closing
        wait = self.cfg.batch_s
        sleep = time.sleep
        try:
            while True:
                first = recv()
                if wait > 0 and not closing.is_set():
                    sleep(wait)
                batch = [first]
                while True:
                    sample = try_recv()
                    if sample is None:
                        break
                    batch.append(sample)
                self._enqueue(batch)
                if closing.is_set():
                    while True:
                        sample = try_recv()
                        if sample is None:
                            drained.set()
                            return
                        self._enqueue([sample])
        except Exception:  # the ring was closed: subscriber undeclared, or the session closed
            return

    def _enqueue(self, samples: list) -> None:
        """Samples -> one (_BATCH, [(key, payload, rx)...], n) queue item; beyond queue_size messages: drop + count."""
        rx = self._clock()
        with self._backlog_lock:
            room = self._cap - self._backlog
            n = len(samples)
            if n > room:
                for sample in samples[max(room, 0):]:
                    key = str(sample.key_expr)
                    self.gs_dropped[key] = self.gs_dropped.get(key, 0) + 1
                samples = samples[:max(room, 0)]
                n = len(samples)
            if not n:
                return
            self._backlog += n
            if self._backlog > self.queue_high_water:
                self.queue_high_water = self._backlog
        self._q.put((_BATCH, [(str(s.key_expr), s.payload.to_bytes(), rx) for s in samples], n))

    def _on_liveliness(self, sample: Any) -> None:
        try:
            pk = keys.parse_key(str(sample.key_expr), strict=False)
        except keys.KeyExprError:
            return
        alive = sample.kind == self._zenoh.SampleKind.PUT
        if alive:
            self.alive_agents.add(pk.vehicle_id)
        else:
            self.alive_agents.discard(pk.vehicle_id)
        self._q.put((None, (pk.vehicle_id, alive), self._clock()))

    # heartbeats and our own liveliness

    def _ensure_vehicle(self, vid: str) -> None:
        if vid in self._hb_pubs:
            return
        z = self._zenoh
        self._hb_pubs[vid] = self.session.declare_publisher(
            keys.heartbeat_key(vid), priority=z.Priority.INTERACTIVE_HIGH, express=True)
        self._tokens[vid] = self.session.liveliness().declare_token(keys.alive_key(vid, "ground-station"))

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.cfg.heartbeat_hz
        seq = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            targets = [self._vid] if self._vid is not None else sorted(self.alive_agents)
            for vid in targets:
                try:
                    self._ensure_vehicle(vid)
                    cmd = m.Command(t_ns=time.monotonic_ns(), seq=seq, verb=keys.HEARTBEAT_VERB, sender=self.cfg.sender)
                    self._hb_pubs[vid].put(cmd.encode())
                    self._hb_sent += 1
                except Exception:
                    self._hb_errors += 1
            seq += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (suspended?): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    # writer thread

    def _write_loop(self) -> None:
        get = self._q.get
        handle = self.sink.handle
        last_status = time.monotonic()
        status_every = self.cfg.status_interval_s
        last_count = 0
        while True:
            try:
                item = get(timeout=0.1)
            except queue.Empty:
                item = None
            if item is _STOP or self._abort:
                break
            if item is not None:
                tag, payload, rx = item
                if tag is _BATCH:
                    for key, data, t in payload:
                        self.received += 1
                        try:
                            handle(key, data, t)
                        except Exception as e:  # never let one bad message end the recording
                            self.sink.event("error", f"recorder error on {key}: {type(e).__name__}: {e}", t)
                    with self._backlog_lock:
                        self._backlog -= rx  # rx: the batch's message count
                else:
                    self.sink.agent_presence(*payload)
            now = time.monotonic()
            self.sink.tick(self._clock())
            if status_every and now - last_status >= status_every:
                rate = (self.received - last_count) / (now - last_status)
                self.out(f"ground-station: {self.received} msgs ({rate:.0f}/s), lost {self.sink.seq.total_lost}, "
                         f"gs-dropped {sum(self.gs_dropped.values())}, agents alive: "
                         f"{', '.join(sorted(self.alive_agents)) or 'none'}")
                last_status, last_count = now, self.received

    # shutdown

    def stop(self, drain_timeout_s: float = 5.0) -> dict:
        """Stop heartbeats and subscriptions, drain the queue, finish the outputs; returns the summary."""
        self._stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
        zenoh_rules.undeclare_all([*self._tokens.values(), *reversed(self._decl), *self._hb_pubs.values()])
        # empty the rings before undeclaring the subscribers (which deletes the rings)
        self._closing.set()
        end = time.monotonic() + 0.3
        for th, ev in self._drains:
            ev.wait(max(0.0, end - time.monotonic()))
        zenoh_rules.undeclare_all(self._subs)
        for th, _ in self._drains:
            th.join(timeout=2.0)
        self._q.put(_STOP)
        self._writer.join(timeout=drain_timeout_s)
        drained = not self._writer.is_alive()
        if not drained:  # give up on the backlog, but never write from two threads
            self._abort = True
            self._writer.join(timeout=5.0)
        extra = {
            "received": self.received,
            "gs_dropped": dict(self.gs_dropped),
            "gs_dropped_total": sum(self.gs_dropped.values()),
            "queue_high_water": self.queue_high_water,
            "heartbeats_sent": self._hb_sent,
            "heartbeat_errors": self._hb_errors,
            "drained": drained,
        }
        if not drained:
            extra["undrained"] = self._backlog
        return self.sink.finish(extra)
