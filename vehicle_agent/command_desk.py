"""The agent's command intake: validation of every command and heartbeat, and tracking until answered.

Shared by both links of vehicle_agent.telemetry (the Zenoh `AgentLink` and
the lockstep `LocalLink`), so a command injected in a lockstep run passes the
very checks a ground station's query does. Nothing here touches the network:
a link hands the desk payloads and two callbacks for the answers.
"""
from __future__ import annotations

import itertools
import threading
from collections import deque
from typing import Any, Callable, Optional

from protocol import keys
from protocol import messages as m

COMMAND_VERBS: tuple[str, ...] = tuple(v for v in keys.VERBS if v != keys.HEARTBEAT_VERB)
TIMEOUT_REASON = "timeout: control loop did not answer"


class PendingCommand:
    """One command (or heartbeat) received from a ground station, for the loop.

    received_ns is the link clock at arrival (the ground station's t_ns is
    on another clock). reply() answers the query; heartbeats are never
    answered, so reply() on one does nothing.
    """

    __slots__ = ("cmd", "received_ns", "deadline_ns", "_desk", "_respond", "_done", "_polled")

    def __init__(self, cmd: m.Command, received_ns: int, deadline_ns: int, desk: "CommandDesk",
                 respond: Optional[Callable[[m.CommandReply], None]]):
        self.cmd = cmd
        self.received_ns = received_ns
        self.deadline_ns = deadline_ns
        self._desk = desk
        self._respond = respond
        self._done = respond is None
        self._polled = False

    @property
    def is_heartbeat(self) -> bool:
        return self.cmd.verb == keys.HEARTBEAT_VERB

    @property
    def answered(self) -> bool:
        return self._done

    def reply(self, accepted: bool, reason: str) -> None:
        """Answer the ground station (and publish the reply on telemetry/cmd_reply)."""
        if self.is_heartbeat:
            return
        self._desk._finish(self, bool(accepted), str(reason), from_loop=True)

    def __repr__(self) -> str:
        return f"PendingCommand({self.cmd.verb!r} seq={self.cmd.seq} from {self.cmd.sender!r})"


def _rejection_kind(payload: Any, e: m.MessageError) -> str:
    """Tell "unknown verb" apart from other garbage, for the counters."""
    try:
        obj = m.parse_json(payload)
    except m.MessageError:
        return "bad_payload"
    if isinstance(obj, dict) and isinstance(obj.get("verb"), str) and obj["verb"] not in keys.VERBS:
        return "unknown_verb"
    return "bad_payload"


class CommandDesk:
    """Validates incoming command payloads and tracks them until answered.

    Both links feed it: ``on_query`` for a command addressed to
    ``drift/<vid>/cmd/<key_verb>`` with a way to respond, ``on_heartbeat`` for
    a put on the heartbeat key. ``poll`` hands the loop what is waiting,
    ``expire`` answers what is overdue. All methods are thread-safe.

    publish_reply(reply, respond) is how an answer from the loop leaves:
    the link stamps and publishes it, then calls respond with the stamped
    reply. reject(reply, respond) is for the desk's own rejections (not
    published as telemetry).
    """

    def __init__(self, vehicle_id: str, clock_ns: Callable[[], int], reply_timeout_s: float, inbox_size: int,
                 publish_reply: Callable[[m.CommandReply, Callable[[m.CommandReply], None]], None],
                 reject: Callable[[m.CommandReply, Callable[[m.CommandReply], None]], None]):
        self.vehicle_id = vehicle_id
        self._clock = clock_ns
        self._timeout_ns = int(reply_timeout_s * 1e9)
        self._inbox_size = inbox_size
        self._publish_reply = publish_reply
        self._reject = reject
        self._lock = threading.Lock()
        self._inbox: deque[PendingCommand] = deque()
        self._outstanding: list[PendingCommand] = []  # polled by the loop, not answered yet
        self._reject_seq = itertools.count()
        self.rejected: dict[str, int] = {}
        self.commands = 0
        self.heartbeats = 0
        self.heartbeats_dropped = 0
        self.timeouts = 0
        self.late_replies = 0
        self.expired_unpolled = 0
        self.closed = False

    # inputs

    def on_query(self, key_verb: str, payload: Any, respond: Callable[[m.CommandReply], None]) -> Optional[PendingCommand]:
        """A command query arrived; returns the PendingCommand, or None if rejected at once."""
        if key_verb not in COMMAND_VERBS:
            raise ValueError(f"no command queryable for verb {key_verb!r} (heartbeats go to on_heartbeat)")
        if payload is None or len(payload) == 0:
            self._refuse("no_payload", key_verb, "bad command: empty payload (expected a drift.Command)", None, respond)
            return None
        try:
            cmd = m.Command.decode(payload)
        except m.MessageError as e:
            self._refuse(_rejection_kind(payload, e), key_verb, f"bad command: {e.reason}", None, respond)
            return None
        if cmd.verb != key_verb:
            self._refuse("verb_mismatch", key_verb,
                         f"bad command: payload verb {cmd.verb!r} does not match key verb {key_verb!r}", cmd, respond)
            return None
        now = self._clock()
        pc = PendingCommand(cmd, now, now + self._timeout_ns, self, respond)
        with self._lock:
            if self.closed:
                full = "link closing"
            elif len(self._inbox) >= self._inbox_size:
                full = "busy: command queue full (control loop not polling?)"
            else:
                full = ""
                self._inbox.append(pc)
                self.commands += 1
        if full:
            pc._done = True
            self._refuse("closing" if self.closed else "busy", key_verb, full, cmd, respond)
            return None
        return pc

    def on_heartbeat(self, payload: Any) -> Optional[PendingCommand]:
        try:
            cmd = m.Command.decode(payload if payload is not None else b"")
        except m.MessageError:
            self._count("bad_heartbeat")
            return None
        if cmd.verb != keys.HEARTBEAT_VERB:
            self._count("bad_heartbeat")
            return None
        now = self._clock()
        pc = PendingCommand(cmd, now, now + self._timeout_ns, self, None)
        with self._lock:
            if self.closed or len(self._inbox) >= self._inbox_size:
                self.heartbeats_dropped += 1
                return None
            self._inbox.append(pc)
            self.heartbeats += 1
        return pc

    # the loop's side

    def poll(self) -> list[PendingCommand]:
        """Everything waiting for the loop, oldest first; overdue commands are answered, not returned."""
        self.expire()
        with self._lock:
            out = list(self._inbox)
            self._inbox.clear()
            for pc in out:
                pc._polled = True
                if not pc._done:
                    self._outstanding.append(pc)
        return out

    def expire(self) -> int:
        """Answer every command past its deadline with the timeout reason; returns how many."""
        now = self._clock()
        late: list[PendingCommand] = []
        with self._lock:
            if self._inbox and any(not pc._done and now >= pc.deadline_ns for pc in self._inbox):
                keep: deque[PendingCommand] = deque()
                for pc in self._inbox:
                    if not pc._done and now >= pc.deadline_ns:
                        late.append(pc)
                        self.expired_unpolled += 1
                    elif pc.is_heartbeat and now >= pc.deadline_ns and len(self._inbox) >= self._inbox_size:
                        self.heartbeats_dropped += 1  # stale and crowding the inbox
                    else:
                        keep.append(pc)
                self._inbox = keep
            if self._outstanding:
                still = []
                for pc in self._outstanding:
                    if pc._done:
                        continue
                    (late if now >= pc.deadline_ns else still).append(pc)
                self._outstanding = still
        for pc in late:
            self._finish(pc, False, TIMEOUT_REASON, from_loop=False)
        return len(late)

    def close(self, reason: str = "link closing") -> None:
        """Refuse everything still waiting (the link is going away)."""
        with self._lock:
            self.closed = True
            pending = [pc for pc in list(self._inbox) + self._outstanding if not pc._done]
            self._inbox.clear()
            self._outstanding = []
        for pc in pending:
            self._finish(pc, False, reason, from_loop=False)

    def pending_count(self) -> int:
        with self._lock:
            return sum(1 for pc in self._inbox if not pc._done) + sum(1 for pc in self._outstanding if not pc._done)

    # internals

    def _finish(self, pc: PendingCommand, accepted: bool, reason: str, from_loop: bool) -> None:
        with self._lock:
            if pc._done:
                if from_loop:
                    self.late_replies += 1
                return
            pc._done = True
            if not from_loop:
                self.timeouts += reason == TIMEOUT_REASON
        reply = m.CommandReply(t_ns=self._clock(), seq=0, verb=pc.cmd.verb, accepted=accepted, reason=reason,
                               req_seq=pc.cmd.seq, req_sender=pc.cmd.sender or None)
        respond = pc._respond
        pc._respond = None
        self._publish_reply(reply, respond)  # type: ignore[arg-type]

    def _count(self, kind: str) -> None:
        with self._lock:
            self.rejected[kind] = self.rejected.get(kind, 0) + 1

    def _refuse(self, kind: str, verb: str, reason: str, cmd: Optional[m.Command],
                respond: Callable[[m.CommandReply], None]) -> None:
        self._count(kind)
        reply = m.CommandReply(t_ns=self._clock(), seq=next(self._reject_seq), verb=verb, accepted=False,
                               reason=reason, req_seq=cmd.seq if cmd else None,
                               req_sender=(cmd.sender or None) if cmd else None)
        self._reject(reply, respond)

    def stats(self) -> dict:
        with self._lock:
            return {
                "commands_received": self.commands,
                "heartbeats_received": self.heartbeats,
                "heartbeats_dropped": self.heartbeats_dropped,
                "rejected_commands": dict(self.rejected),
                "command_timeouts": self.timeouts,
                "commands_expired_unpolled": self.expired_unpolled,
                "late_replies": self.late_replies,
                "commands_pending": sum(1 for pc in self._inbox if not pc._done)
                + sum(1 for pc in self._outstanding if not pc._done),
            }
