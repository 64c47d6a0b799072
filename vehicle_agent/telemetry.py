"""The agent's network side: telemetry out, commands and heartbeats in.

Two links with one interface (publish / poll_commands / stats / close):

- ``AgentLink`` speaks Zenoh (DESIGN.md "Zenoh"): one publisher per
  telemetry stream, one queryable per command verb, a subscriber for the
  ground station's heartbeat, and the liveliness token
  ``drift/<vid>/alive/agent``.
- ``LocalLink`` has no network at all, for lockstep runs: ``publish`` hands
  the message to a callback (or keeps it), and ``submit`` injects a
  command or heartbeat through the *same* validation code
  (``CommandDesk``, in vehicle_agent/command_desk.py) the Zenoh
  queryables use, so in a lockstep scenario a lost link is a heartbeat
  that really does not arrive.

Why the shape:

- ``publish`` never blocks the control loop and costs it as little as
  possible: it stamps the per-stream ``seq``, applies decimation and appends
  the message to a bounded deque (no lock, no encoding). When the deque is
  full the *oldest* message is dropped and counted, so the link sends the
  freshest state. ``seq`` is stamped by the link (the loop's value is
  ignored) *after* decimation and *before* the buffer, so a decimated stream
  has no seq gaps while a message dropped here or anywhere downstream shows
  up as a gap at the recorder. ``publish`` takes ownership of the message:
  do not mutate it afterwards.
- One publisher thread drains the buffer in batches: it encodes and puts
  everything that is waiting and parks only when nothing is; a parked
  thread is woken by the next ``publish`` (one lock release per batch, not
  per message; the loop publishes a period's messages in one burst, so that
  is one wake-up per period). What telemetry costs the loop is mostly not
  ``publish`` itself but the publisher thread and Zenoh's running beside it:
  wake-ups, GIL hand-offs (each Zenoh put releases and re-takes the GIL) and
  cache evictions while the loop computes. At the nominal rate that work
  happens while the loop sleeps and a period's messages leave right after
  the loop publishes them. ``min_batch_interval_s`` > 0 instead sends on
  the thread's own clock, one batch per interval: ``publish`` then never
  wakes the thread (no Event hand-off inside the loop's period, ~10 % of the
  demo's agent thread with a wake per batch), messages wait up to that long,
  and a Zenoh link carries a quarter of the network writes at 20 ms (each
  costs both ends ~0.1 ms of Zenoh's threads); command replies still wake it
  at once. Off by default. bench/bench_loop_jitter.py measures the cost.
- ``AgentLink.forwarder(key)`` lets another producer in the same process
  (``hil demo``'s virtual car: HIL truth) send in the link's batches: a
  Zenoh link costs per network write, not per message, at both ends.
- A command query is never held inside a Zenoh callback. The callback
  validates the payload and either rejects it at once (garbage, unknown
  verb, verb that does not match the key: a rejection reply, a counter,
  nothing else) or parks it as a ``PendingCommand`` for the loop, with a
  deadline. The loop answers it from ``poll_commands``; a command the loop
  has not answered by its deadline (``reply_timeout_s``, 0.5 s) gets
  "timeout: control loop did not answer", and a command that timed out
  before the loop polled it is never handed to the loop (so a ground station
  told "timeout" cannot have the car act on it later). Blocking the callback
  instead would block the callback's thread, fill Zenoh's 256-deep handler
  FIFO behind it, and stall the session.
- Replies leave from the publisher thread too (``Query.reply`` may block
  under congestion), so ``PendingCommand.reply`` is as cheap as ``publish``.
  Each accepted-or-not answer from the loop is also published on
  ``drift/<vid>/telemetry/cmd_reply`` so every recorder logs it;
  the link's own rejections of garbage are only replied and counted.

Threading: call ``publish``, ``poll_commands`` and ``PendingCommand.reply``
from one thread (the control loop). Zenoh callbacks only touch the
``CommandDesk`` (locked) and its counters.

In the loop, once per period (vehicle_agent/loop.py's Agent.step does this)::

    for pc in link.poll_commands():
        if pc.is_heartbeat:
            link_alive_t = now                        # never replied to
            continue
        ok, why = safety.accepted(verb_of(pc.cmd.verb), supervisor_state)
        pc.reply(ok, why)                             # within reply_timeout_s of arrival
    link.publish(m.State(...)); link.publish(m.TorqueCmd(...))   # seq is stamped by the link
"""
from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Optional, Union

import msgspec

from protocol import keys, zenoh_rules
from protocol import messages as m

from .command_desk import COMMAND_VERBS, TIMEOUT_REASON, CommandDesk, PendingCommand

log = logging.getLogger("vehicle_agent.telemetry")


class LinkError(RuntimeError):
    """The link cannot be set up (bad config file, endpoint in use, bad vehicle id...)."""


@dataclass(frozen=True)
class LinkConfig:
    """How the agent joins the Zenoh network and shapes its telemetry.

    config_file is a Zenoh JSON5 file (deploy/zenoh/agent.json5 style);
    listen / connect given here override its endpoints when non-empty; mode
    overrides the file's mode unless it is the default "peer". Multicast scouting and gossip are
    always turned off. decimation maps a stream to "publish every Nth".
    """

    vehicle_id: str = "car0"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"
    config_file: Optional[str] = None
    decimation: dict[str, int] = field(default_factory=dict)
    queue_size: int = 4096
    # > 0: one batch per this interval on the publisher thread's own clock (publish never wakes it; telemetry
    # waits up to this long; replies wake it at once); 0: every burst the loop publishes leaves at once
    min_batch_interval_s: float = 0.0
    reply_timeout_s: float = 0.5
    inbox_size: int = 256  # commands + heartbeats waiting for the loop

    def validated(self) -> "LinkConfig":
        """Raise LinkError for anything that would fail later and less clearly."""
        try:
            keys.validate_vehicle_id(self.vehicle_id)
        except keys.KeyExprError as e:
            raise LinkError(str(e)) from None
        if self.mode not in ("peer", "client", "router"):
            raise LinkError(f"mode must be peer, client or router, got {self.mode!r}")
        for stream, n in self.decimation.items():
            if stream not in keys.TELEMETRY_STREAMS:
                raise LinkError(f"decimation: unknown stream {stream!r}; known: {', '.join(keys.TELEMETRY_STREAMS)}")
            if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                raise LinkError(f"decimation[{stream!r}] must be an int >= 1, got {n!r}")
        if self.queue_size < 1 or self.inbox_size < 1:
            raise LinkError("queue_size and inbox_size must be >= 1")
        if not 0 <= self.min_batch_interval_s <= 0.1:
            raise LinkError(f"min_batch_interval_s must be in [0, 0.1] s, got {self.min_batch_interval_s!r}")
        if not self.reply_timeout_s > 0:
            raise LinkError(f"reply_timeout_s must be > 0, got {self.reply_timeout_s!r}")
        return self


# --- seq stamping and decimation (shared) -----------------------------------

class _Stamper:
    """Per-stream decimation and seq stamping; single producer (the loop) plus rare reply threads."""

    def __init__(self, decimation: dict[str, int]):
        self._every = {s: n for s, n in decimation.items() if n > 1}
        self._count: dict[str, int] = {}
        self._seq = {s: itertools.count() for s in keys.TELEMETRY_STREAMS}
        self.decimated: dict[str, int] = {}

    def stamp(self, stream: str, decimate: bool = True) -> Optional[int]:
        """The seq for the next message of stream, or None if decimation skips it."""
        if decimate:
            n = self._every.get(stream)
            if n is not None:
                c = self._count.get(stream, 0)
                self._count[stream] = c + 1
                if c % n:
                    self.decimated[stream] = self.decimated.get(stream, 0) + 1
                    return None
        return next(self._seq[stream])  # itertools.count: atomic under the GIL


def _admit(link: Any, msg: m.Message) -> Optional[tuple[str, int]]:
    """What both links do first with a message: (stream, seq), or None when decimation skips it or the link
    is closed (then counted as dropped)."""
    stream = _stream_of(msg)
    seq = link._stamper.stamp(stream)
    if seq is None:
        return None
    if link._closed:
        link.dropped[stream] += 1
        return None
    return stream, seq


def _link_stats(link: Any, **extra: Any) -> dict:
    """The counters both links report (AgentLink over Zenoh, LocalLink in lockstep)."""
    out = {
        "published": dict(link.published),
        "published_total": sum(link.published.values()),
        "dropped": dict(link.dropped),
        "dropped_total": sum(link.dropped.values()),
        "decimated": dict(link._stamper.decimated),
        **extra,
    }
    out.update(link.desk.stats())
    return out


def _stream_of(msg: Any) -> str:
    if not isinstance(msg, m.Message):
        raise TypeError(f"publish() takes a protocol.messages telemetry message, got {type(msg).__name__}")
    stream = type(msg).stream
    if stream is None:
        raise TypeError(f"{type(msg).__name__} is not a telemetry stream message")
    return stream


def encode_with_seq(msg: m.Message, seq: int) -> bytes:
    """msg's wire bytes with seq replaced (field order kept, msg itself untouched; no copy when it already has it)."""
    return (msg if msg.seq == seq else msgspec.structs.replace(msg, seq=seq)).encode()


# --- Zenoh config -----------------------------------------------------------

def zenoh_config(cfg: LinkConfig):
    """zenoh.Config from the file (if any) plus endpoint/mode overrides, scouting and gossip off."""
    import zenoh

    try:
        zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    except Exception as e:  # ZError, OSError
        raise LinkError(f"cannot load Zenoh config {cfg.config_file}: {e}") from None
    try:
        # the file's mode stands unless a non-default one was asked for
        mode = cfg.mode if (not cfg.config_file or cfg.mode != "peer") else None
        zenoh_rules.apply(zc, zenoh_rules.session_overrides(bool(cfg.config_file), mode, cfg.listen, cfg.connect))
    except Exception as e:
        raise LinkError(f"bad Zenoh endpoint or mode: {e}") from None
    return zc


# --- the Zenoh link ---------------------------------------------------------

class Outgoing(NamedTuple):
    """A telemetry message on its way out, with the seq the link stamped (None: a Forwarder's, stream is its key)."""

    stream: str
    msg: m.Message
    seq: Optional[int]


class QueryAnswer(NamedTuple):
    """The answer to one Zenoh command query (sent on the query, not published)."""

    reply: m.CommandReply
    query: Any
    key: str


class AgentLink:
    """Zenoh telemetry publisher and command server for one vehicle.

    Buffers (both bounded by cfg.queue_size, drop-oldest, counted):
    ``_buf`` holds telemetry from the loop (Outgoing); only the loop
    appends to it. ``_ctl`` holds what command handling sends: stamped
    cmd_reply telemetry (Outgoing) and query answers (QueryAnswer); the loop, the Zenoh callbacks and
    the publisher thread (timeouts) append to it under ``_ctl_lock`` so that
    cmd_reply seq order is send order. The publisher thread empties ``_ctl``
    first (a ground station is waiting on those), then ``_buf``.
    """

    def __init__(self, cfg: LinkConfig = LinkConfig(), clock_ns: Callable[[], int] = time.monotonic_ns):
        import zenoh

        self.cfg = cfg.validated()
        self.vid = cfg.vehicle_id
        self._clock = clock_ns
        self._stamper = _Stamper(cfg.decimation)
        self._buf: deque[Outgoing] = deque()
        self._ctl: deque[Union[Outgoing, QueryAnswer]] = deque()
        self._ctl_lock = threading.Lock()
        self._cap = cfg.queue_size
        self._closed = False
        self._wake = threading.Event()  # set by publish()/replies, cleared by the publisher thread before a batch
        self._timed = cfg.min_batch_interval_s > 0  # batches on the thread's clock: publish() does not set _wake
        self.published: dict[str, int] = {s: 0 for s in keys.TELEMETRY_STREAMS}
        self.dropped: dict[str, int] = {s: 0 for s in keys.TELEMETRY_STREAMS}
        self.forwarded: dict[str, int] = {}  # per key of a Forwarder: sent, and dropped here (buffer full / closed)
        self.forward_dropped: dict[str, int] = {}
        self.send_errors = 0
        self.encode_errors = 0
        self.reply_errors = 0
        self.replies_dropped = 0
        self.queue_high_water = 0
        self.batches = 0
        self.last_error = ""
        self.desk = CommandDesk(self.vid, clock_ns, cfg.reply_timeout_s, cfg.inbox_size,
                                publish_reply=self._publish_reply, reject=self._send_rejection)
        try:
            self._session = zenoh.open(zenoh_config(cfg))
        except LinkError:
            raise
        except Exception as e:
            raise LinkError(f"cannot open Zenoh session (listen={list(cfg.listen)}, connect={list(cfg.connect)}): {e}") from None
        self._decl: list[Any] = []
        try:
            self._pubs = {s: self._session.declare_publisher(keys.telemetry_key(self.vid, s))
                          for s in keys.TELEMETRY_STREAMS}
            self._decl += list(self._pubs.values())
            for verb in COMMAND_VERBS:
                key = keys.cmd_key(self.vid, verb)
                self._decl.append(self._session.declare_queryable(key, self._query_callback(verb, key)))
            self._decl.append(self._session.declare_subscriber(keys.heartbeat_key(self.vid), self._on_heartbeat))
            self._token = self._session.liveliness().declare_token(keys.alive_key(self.vid, "agent"))
        except Exception as e:
            self._session.close()
            raise LinkError(f"cannot declare Zenoh entities for {self.vid}: {e}") from None
        self._thread = threading.Thread(target=self._run, name=f"agent-link-{self.vid}", daemon=True)
        self._thread.start()

    @property
    def session(self) -> Any:
        """The Zenoh session (e.g. to watch drift/<vid>/alive/ground-station); do not close it."""
        return self._session

    # the loop's API

    def publish(self, msg: m.Message) -> None:
        """Buffer msg for publishing; never blocks. When the buffer is full the oldest message is dropped (counted)."""
        admitted = _admit(self, msg)
        if admitted is None:
            return
        stream, seq = admitted
        depth = self._enqueue(Outgoing(stream, msg, seq))
        if depth >= self.queue_high_water:
            self.queue_high_water = depth + 1
        if not self._timed and not self._wake.is_set():
            self._wake.set()

    def forwarder(self, key: str) -> "Forwarder":
        """A publisher on key for another producer in this process (`hil demo`'s virtual car: its truth).

        Its messages leave in the link's batches, so a period's telemetry and
        truth are one network write (Zenoh's receive side costs per write, not
        per message: half the ground station's receive wake-ups). Forwarded
        messages keep their own seq, are never decimated, and do not wake the
        publisher thread: they leave with the loop's next burst (every period),
        or within 50 ms. Call put() from the loop's thread, like publish()."""
        pub = self._session.declare_publisher(key)
        self._decl.append(pub)
        self._pubs[key] = pub
        self.forwarded.setdefault(key, 0)
        self.forward_dropped.setdefault(key, 0)
        return Forwarder(self, key, pub)

    def _forward(self, key: str, msg: m.Message) -> None:
        if self._closed:
            self.forward_dropped[key] += 1
            return
        self._enqueue(Outgoing(key, msg, None))

    def _enqueue(self, item: Outgoing) -> int:
        """Append item to the buffer; when it is full the oldest item goes, counted under its stream (or its
        Forwarder's key). Returns the depth the item found."""
        buf = self._buf
        depth = len(buf)
        if depth >= self._cap:
            try:
                old = buf.popleft()  # the publisher thread may have emptied it meanwhile
            except IndexError:
                pass
            else:
                (self.dropped if old.seq is not None else self.forward_dropped)[old.stream] += 1
                depth -= 1
        buf.append(item)
        return depth

    def poll_commands(self) -> list[PendingCommand]:
        """Commands and heartbeats received since the last call (answer each command with reply())."""
        return self.desk.poll()

    def stats(self) -> dict:
        return _link_stats(self, send_errors=self.send_errors, encode_errors=self.encode_errors,
                           forwarded=dict(self.forwarded), forward_dropped=dict(self.forward_dropped),
                           reply_errors=self.reply_errors, replies_dropped=self.replies_dropped,
                           queue_depth=len(self._buf) + len(self._ctl), queue_high_water=self.queue_high_water,
                           queue_size=self._cap, batches=self.batches, last_error=self.last_error)

    def close(self, timeout_s: float = 2.0) -> None:
        """Refuse pending commands, flush what is buffered (bounded), undeclare, close the session."""
        if self._closed:
            return
        self.desk.close("link closing")
        self._closed = True
        self._ring()
        self._thread.join(timeout=timeout_s)
        zenoh_rules.undeclare_all([self._token, *reversed(self._decl)])
        try:
            self._session.close()
        except Exception:
            pass

    def __enter__(self) -> "AgentLink":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # Zenoh callbacks (run on zenoh-python's callback threads: must return fast)

    def _query_callback(self, verb: str, key: str) -> Callable[[Any], None]:
        def on_query(query: Any) -> None:
            try:
                payload = query.payload
                data = payload.to_bytes() if payload is not None else None
            except Exception:
                data = None

            def respond(reply: m.CommandReply, _q=query, _key=key) -> None:
                with self._ctl_lock:
                    self._push_ctl(QueryAnswer(reply, _q, _key))
                self._ring()

            self.desk.on_query(verb, data, respond)

        return on_query

    def _on_heartbeat(self, sample: Any) -> None:
        try:
            data = sample.payload.to_bytes()
        except Exception:
            data = None
        self.desk.on_heartbeat(data)

    # replies

    def _publish_reply(self, reply: m.CommandReply, respond: Optional[Callable[[m.CommandReply], None]]) -> None:
        """An answer from the loop (or a timeout): stamp, publish on cmd_reply, answer the query."""
        with self._ctl_lock:  # stamp and append together: cmd_reply leaves in seq order whichever thread answers
            seq = self._stamper.stamp("cmd_reply", decimate=False)
            reply = msgspec.structs.replace(reply, seq=seq)
            if not self._closed:
                self._push_ctl(Outgoing("cmd_reply", reply, seq))
            else:
                self.dropped["cmd_reply"] += 1
        if respond is not None:
            respond(reply)
        self._ring()

    def _send_rejection(self, reply: m.CommandReply, respond: Callable[[m.CommandReply], None]) -> None:
        respond(reply)

    def _push_ctl(self, item: "Union[Outgoing, QueryAnswer]") -> None:
        """Append to _ctl (caller holds _ctl_lock), dropping the oldest when full."""
        if len(self._ctl) >= self._cap:
            try:
                old = self._ctl.popleft()
            except IndexError:
                pass
            else:
                if isinstance(old, Outgoing):
                    self.dropped[old.stream] += 1
                else:
                    self.replies_dropped += 1  # that ground station's get() times out instead
        self._ctl.append(item)

    def _ring(self) -> None:
        """Wake the publisher thread (a no-op if it is awake already)."""
        self._wake.set()

    # publisher thread

    def _run(self) -> None:
        gap = self.cfg.min_batch_interval_s
        buf, ctl = self._buf, self._ctl
        last_batch = -1e9
        stopping_deadline = None
        while True:
            if gap > 0:
                # one batch per gap, measured from the batch start (a late batch never delays the next); only
                # replies (and close) ring, so the loop's publish() never hands this thread a wake-up
                if not ctl and not self._closed:
                    self._wake.wait(timeout=max(0.0, last_batch + gap - time.monotonic()))
                self._wake.clear()
                if buf or ctl:
                    last_batch = time.monotonic()
                    self._drain()
                elif not self._closed:
                    last_batch = time.monotonic()  # nothing yet: look again one gap later
            else:
                if not buf and not ctl and not self._closed:
                    self._wake.wait(timeout=0.05)  # the timeout keeps desk.expire() going while idle
                # cleared before the drain: a publish() after this point sets it again, so none is missed
                self._wake.clear()
                if buf or ctl:
                    self._drain()
            self.desk.expire()
            if self._closed:
                if stopping_deadline is None:
                    stopping_deadline = time.monotonic() + 0.5
                if (not buf and not ctl) or time.monotonic() > stopping_deadline:
                    break

    def _drain(self) -> int:
        """Send everything buffered, replies first; returns how many items were handled.

        A batch is encoded first and then put back to back: Zenoh's writer
        gathers puts that arrive while it is busy into one frame, so a tight
        burst leaves in fewer network writes (fewer wake-ups here and at every
        receiver) than puts spread out between encodes."""
        n = 0
        ready: list[tuple[str, bytes]] = []
        for dq in (self._ctl, self._buf):
            k = len(dq)
            items = []
            try:
                for _ in range(k):
                    items.append(dq.popleft())
            except IndexError:  # publish() dropped the oldest meanwhile
                pass
            for item in items:
                if isinstance(item, QueryAnswer):  # after the cmd_reply telemetry staged before it, as before
                    for stream, payload in ready:
                        self._send(stream, payload)
                    ready.clear()
                    self._answer(item)
                else:
                    payload = self._encode(item)
                    if payload is not None:
                        ready.append((item.stream, payload))
            n += len(items)
        for stream, payload in ready:
            self._send(stream, payload)
        if n:
            self.batches += 1
        return n

    def _answer(self, item: QueryAnswer) -> None:
        q, key = item.query, item.key
        try:
            q.reply(key, item.reply.encode())
        except Exception as e:
            self.reply_errors += 1
            self.last_error = f"reply on {key}: {e}"
        finally:
            try:
                q.drop()
            except Exception:
                pass

    def _encode(self, item: Outgoing) -> Optional[bytes]:
        stream, msg, seq = item
        try:
            return msg.encode() if seq is None else encode_with_seq(msg, seq)
        except m.MessageError as e:
            self.encode_errors += 1
            if self.encode_errors <= 5:
                log.warning("telemetry %s not published: %s", stream, e.reason)
            self.last_error = e.reason
            return None

    def _send(self, stream: str, payload: bytes) -> None:
        try:
            self._put(stream, payload)
            (self.published if stream in self.published else self.forwarded)[stream] += 1
        except Exception as e:
            self.send_errors += 1
            self.last_error = f"put {stream}: {e}"

    def _put(self, stream: str, payload: bytes) -> None:
        """The one place telemetry meets Zenoh (tests replace it to stall the publisher thread).

        stream is a telemetry stream name or a Forwarder's key (both are keys of _pubs)."""
        self._pubs[stream].put(payload)


class Forwarder:
    """AgentLink.forwarder(key): put(msg) sends msg on key in the link's next batch; `matched` says whether
    anyone subscribes (Zenoh's matching status), so a producer can skip building messages nobody reads."""

    def __init__(self, link: AgentLink, key: str, pub: Any):
        self.key = key
        self._link = link
        self._pub = pub
        self._match = zenoh_rules.Matching(pub)

    @property
    def matched(self) -> bool:
        return self._match.matched

    def put(self, msg: m.Message) -> None:
        self._link._forward(self.key, msg)

    def close(self) -> None:
        """Stop listening for matches; the publisher itself goes with the link."""
        zenoh_rules.undeclare_all([self._match.listener])


# --- the lockstep link -------------------------------------------------------

class LocalLink:
    """The AgentLink interface without a network, for lockstep scenarios.

    publish() stamps seq and decimates exactly like AgentLink, then calls
    on_message(key, msg) synchronously (or, without a callback, keeps the
    last ``keep`` (key, msg) pairs in .messages). submit() injects a
    Command (or raw bytes, to test garbage) as if it had arrived on
    drift/<vid>/cmd/<verb>; the answer arrives in the returned Future (and
    the optional callback) when the loop replies, the desk rejects it, or it
    times out on the link's clock -- checked whenever the loop polls, or by
    expire(). A submitted heartbeat's Future resolves to None at once.
    """

    def __init__(self, cfg: LinkConfig = LinkConfig(), clock_ns: Callable[[], int] = time.monotonic_ns,
                 on_message: Optional[Callable[[str, m.Message], None]] = None, keep: int = 100_000):
        self.cfg = cfg.validated()
        self.vid = cfg.vehicle_id
        self._clock = clock_ns
        self._stamper = _Stamper(cfg.decimation)
        self._on_message = on_message
        self.messages: deque[tuple[str, m.Message]] = deque(maxlen=keep)
        self._keys = {s: keys.telemetry_key(self.vid, s) for s in keys.TELEMETRY_STREAMS}
        self.published: dict[str, int] = {s: 0 for s in keys.TELEMETRY_STREAMS}
        self.dropped: dict[str, int] = {s: 0 for s in keys.TELEMETRY_STREAMS}
        self._closed = False
        self._seq = itertools.count()
        self.desk = CommandDesk(self.vid, clock_ns, cfg.reply_timeout_s, cfg.inbox_size,
                                publish_reply=self._publish_reply, reject=lambda reply, respond: respond(reply))

    def publish(self, msg: m.Message) -> None:
        admitted = _admit(self, msg)
        if admitted is None:
            return
        stream, seq = admitted
        self._emit(stream, msg if msg.seq == seq else msgspec.structs.replace(msg, seq=seq))

    def _emit(self, stream: str, msg: m.Message) -> None:
        self.published[stream] += 1
        if self._on_message is not None:
            self._on_message(self._keys[stream], msg)
        else:
            self.messages.append((self._keys[stream], msg))

    def _publish_reply(self, reply: m.CommandReply, respond: Optional[Callable[[m.CommandReply], None]]) -> None:
        reply = msgspec.structs.replace(reply, seq=self._stamper.stamp("cmd_reply", decimate=False))
        if not self._closed:
            self._emit("cmd_reply", reply)
        if respond is not None:
            respond(reply)

    def submit(self, cmd: Union[m.Command, bytes, str], verb: Optional[str] = None,
               callback: Optional[Callable[[Optional[m.CommandReply]], None]] = None) -> "Future[Optional[m.CommandReply]]":
        """Deliver a command as if from a ground station; verb is the key's verb (default: cmd.verb)."""
        fut: "Future[Optional[m.CommandReply]]" = Future()
        if callback is not None:
            fut.add_done_callback(lambda f: callback(f.result()))
        if isinstance(cmd, m.Command):
            payload: Any = cmd.encode()
            verb = verb or cmd.verb
        else:
            payload = cmd.encode("utf-8") if isinstance(cmd, str) else bytes(cmd)
            if verb is None:
                raise ValueError("submit(raw payload) needs verb= (the key the payload arrives on)")
        if verb == keys.HEARTBEAT_VERB:
            self.desk.on_heartbeat(payload)
            fut.set_result(None)  # heartbeats are not answered
        elif verb not in keys.VERBS:
            fut.set_result(None)  # no queryable on that key: on Zenoh, nobody would answer
        else:
            self.desk.on_query(verb, payload, lambda reply: fut.done() or fut.set_result(reply))
        return fut

    def heartbeat(self, sender: str = "lockstep") -> None:
        """One ground-station heartbeat, stamped with the link clock."""
        self.submit(m.Command(t_ns=self._clock(), seq=next(self._seq), verb=keys.HEARTBEAT_VERB, sender=sender))

    def poll_commands(self) -> list[PendingCommand]:
        return self.desk.poll()

    def expire(self) -> int:
        return self.desk.expire()

    def stats(self) -> dict:
        return _link_stats(self, send_errors=0, encode_errors=0)

    def close(self) -> None:
        if self._closed:
            return
        self.desk.close("link closing")
        self._closed = True

    def __enter__(self) -> "LocalLink":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


__all__ = ["LinkConfig", "LinkError", "PendingCommand", "CommandDesk", "AgentLink", "Forwarder", "LocalLink",
           "COMMAND_VERBS", "TIMEOUT_REASON", "zenoh_config", "encode_with_seq"]
