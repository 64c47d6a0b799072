"""Sending one command to an agent: a Zenoh get on drift/<vid>/cmd/<verb>.

The agent answers every query it receives: accepted, rejected, or
"timeout: control loop did not answer" after its own reply timeout (0.5 s).
So "no reply" means no agent (or an ACL that dropped the query). Before
querying we wait (within the caller's timeout) for the agent's liveliness
token: a get issued before the session has learnt of the agent's queryable
finishes at once with no reply, which would look like "no agent" even though
one is about to be reachable. A get that ends early with no reply is
retried while time remains; that cannot double a command, because an agent
that received the query always answers it.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any, Optional

from protocol import keys
from protocol import messages as m

EXIT_ACCEPTED = 0
EXIT_REJECTED = 1
EXIT_USAGE = 2
EXIT_NO_REPLY = 3

COMMAND_VERBS: tuple[str, ...] = tuple(v for v in keys.VERBS if v != keys.HEARTBEAT_VERB)


class ArgError(ValueError):
    """A --arg value is malformed."""


def parse_args_kv(items: Optional[list[str]]) -> dict[str, Any]:
    """["u=2.1", "dir=ccw", "on=true"] -> {"u": 2.1, "dir": "ccw", "on": True} (values JSON if they parse)."""
    out: dict[str, Any] = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        k = k.strip()
        if not sep or not k:
            raise ArgError(f"--arg expects key=value, got {it!r}")
        try:
            val = json.loads(v)
        except ValueError:
            val = v
        if isinstance(val, float) and val != val:  # NaN never goes on the wire
            raise ArgError(f"--arg {k}: NaN is not allowed")
        out[k] = val
    return out


@dataclass
class CommandResult:
    code: int
    reply: Optional[m.CommandReply]
    text: str


def wait_for_agent(session: Any, vid: str, deadline: float) -> bool:
    key = keys.alive_key(vid, "agent")
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        try:
            for r in session.liveliness().get(key, timeout=min(0.5, remaining)):
                if r.ok is not None:
                    return True
        except Exception:
            pass
        time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))


def send_command(session: Any, vid: str, verb: str, args: Optional[dict] = None, timeout_s: float = 2.0,
                 sender: str = "ground-station.cli", seq: Optional[int] = None) -> CommandResult:
    keys.validate_vehicle_id(vid)
    if verb not in COMMAND_VERBS:
        return CommandResult(EXIT_USAGE, None, f"unknown verb {verb!r}; known: {', '.join(COMMAND_VERBS)}")
    start = time.monotonic()
    deadline = start + timeout_s
    if seq is None:
        seq = time.time_ns() // 1_000_000 % (2**31)
    cmd = m.Command(t_ns=time.monotonic_ns(), seq=seq, verb=verb, args=args or {}, sender=sender)
    try:
        payload = cmd.encode()
    except m.MessageError as e:
        return CommandResult(EXIT_USAGE, None, f"cannot encode command: {e.reason}")
    if not wait_for_agent(session, vid, deadline):
        return CommandResult(EXIT_NO_REPLY, None,
                             f"{vid} {verb}: no agent (no liveliness token {keys.alive_key(vid, 'agent')} "
                             f"within {timeout_s:g} s)")
    key = keys.cmd_key(vid, verb)
    errors: list[str] = []
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        t0 = time.monotonic()
        replies = list(session.get(key, payload=payload, timeout=remaining))
        for r in replies:
            if r.ok is not None:
                try:
                    rep = m.CommandReply.decode(r.ok.payload.to_bytes())
                except m.MessageError as e:
                    errors.append(f"undecodable reply: {e.reason}")
                    continue
                word = "accepted" if rep.accepted else "REJECTED"
                return CommandResult(EXIT_ACCEPTED if rep.accepted else EXIT_REJECTED, rep,
                                     f"{vid} {verb}: {word}: {rep.reason}")
            if r.err is not None:
                try:
                    errors.append(r.err.payload.to_string())
                except Exception:
                    errors.append("error reply")
        if errors:
            return CommandResult(EXIT_REJECTED, None, f"{vid} {verb}: error reply: {'; '.join(errors)}")
        if time.monotonic() - t0 >= remaining - 0.02:
            break  # the get used the whole budget: a real timeout
        time.sleep(0.05)  # ended early with nothing: queryable not known yet
    return CommandResult(EXIT_NO_REPLY, None, f"{vid} {verb}: no reply within {timeout_s:g} s")
