"""Zenoh key expressions (which are also the MCAP topics, DESIGN.md "Logs").

Layout (one vehicle id in every key, so many cars and many ground stations
share one Zenoh network):

    drift/<vid>/telemetry/<stream>   agent -> anyone (state, torque_cmd, ...)
    drift/<vid>/cmd/<verb>           ground station -> agent (Command)
    drift/<vid>/cmd/heartbeat        ground station -> agent, a Command with verb
                                     "heartbeat"; the agent does NOT reply to it
    drift/<vid>/telemetry/cmd_reply  agent -> ground station (CommandReply), a
                                     telemetry stream so every recorder logs it
    drift/<vid>/alive/<role>         liveliness token per process
    hil/<vid>/truth                  HIL plant truth (never exists on the car)
    can/<vid>/frames                 raw CAN frames (bus sniffer / HIL)

The heartbeat lives under cmd/ rather than a separate gs/ prefix so the agent
declares a single subscriber ``drift/<vid>/cmd/*`` and a ground station that
can command can, by construction, also keep the car alive.

Derived topics that exist only in MCAP files (Foxglove well-known schemas
built from telemetry) live under ``drift/<vid>/foxglove/<name>`` and
``hil/<vid>/foxglove/<name>``; they are never published on Zenoh.

Chunks are validated strictly: a vehicle id or name containing a Zenoh
wildcard or separator (``/ * $ ? #``) would silently widen a subscription
to other cars, which is exactly the failure a multi-vehicle network cannot
afford.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Optional

TELEMETRY_STREAMS: tuple[str, ...] = (
    "state",
    "torque_cmd",
    "feedback",
    "safety",
    "can_stats",
    "event",
    "cmd_reply",
)
# The command verbs, defined here only: messages.Verb, the agent's command desk, the supervisor's mapping
# (a manoeuvre is the supervisor's "start") and the CLIs' choices are all derived from these tuples.
MANOEUVRE_VERBS: tuple[str, ...] = ("circle", "figure-eight", "sysid")
HEARTBEAT_VERB = "heartbeat"
VERBS: tuple[str, ...] = ("arm", "disarm", *MANOEUVRE_VERBS, "stop", "estop", "reset", "set-params", HEARTBEAT_VERB)
ROLES_KNOWN: tuple[str, ...] = ("agent", "ground-station", "hil", "recorder")

# Vehicle ids, roles, stream names: one Zenoh chunk made of a conservative
# character set (no wildcards, no separators, no whitespace, no '@' which
# Zenoh reserves for admin space) and of bounded length.
_CHUNK_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}")


class KeyExprError(ValueError):
    """A key expression or one of its chunks is malformed or unknown."""


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key names.

    kind: "telemetry" | "cmd" | "alive" | "truth" | "can" | "foxglove" |
    "hil_foxglove"; name: the stream, verb, role or derived-topic name
    ("truth" / "frames" for the HIL and CAN keys).
    """

    kind: str
    vehicle_id: str
    name: str


def validate_chunk(value: str, what: str = "chunk") -> str:
    """Return value if it is a safe single key chunk, else raise KeyExprError."""
    if not isinstance(value, str):
        raise KeyExprError(f"{what} must be a str, got {type(value).__name__}")
    if not _CHUNK_RE.fullmatch(value):
        raise KeyExprError(
            f"invalid {what} {value!r}: 1-64 chars of [A-Za-z0-9_.-], not starting with '.' or '-'"
            " (no '/', '*', '$', '?', '#', '@', spaces)"
        )
    return value


def validate_vehicle_id(vehicle_id: str) -> str:
    return validate_chunk(vehicle_id, "vehicle id")


def _vid_or_wild(vehicle_id: Optional[str]) -> str:
    return "*" if vehicle_id is None else validate_vehicle_id(vehicle_id)


# --- builders -------------------------------------------------------------

def telemetry_key(vehicle_id: str, stream: str) -> str:
    if stream not in TELEMETRY_STREAMS:
        raise KeyExprError(f"unknown telemetry stream {stream!r}; known: {', '.join(TELEMETRY_STREAMS)}")
    return f"drift/{validate_vehicle_id(vehicle_id)}/telemetry/{stream}"


def cmd_key(vehicle_id: str, verb: str) -> str:
    if verb not in VERBS:
        raise KeyExprError(f"unknown command verb {verb!r}; known: {', '.join(VERBS)}")
    return f"drift/{validate_vehicle_id(vehicle_id)}/cmd/{verb}"


def heartbeat_key(vehicle_id: str) -> str:
    """Ground-station heartbeat: a Command(verb="heartbeat") on cmd/heartbeat."""
    return cmd_key(vehicle_id, HEARTBEAT_VERB)


def cmd_reply_key(vehicle_id: str) -> str:
    return telemetry_key(vehicle_id, "cmd_reply")


def alive_key(vehicle_id: str, role: str) -> str:
    """Liveliness token key. role is one chunk, e.g. "agent" or "ground-station.laptop1"."""
    return f"drift/{validate_vehicle_id(vehicle_id)}/alive/{validate_chunk(role, 'role')}"


def hil_truth_key(vehicle_id: str) -> str:
    return f"hil/{validate_vehicle_id(vehicle_id)}/truth"


def can_frames_key(vehicle_id: str) -> str:
    return f"can/{validate_vehicle_id(vehicle_id)}/frames"


def foxglove_topic(vehicle_id: str, name: str) -> str:
    """MCAP-only topic for a Foxglove well-known message derived from telemetry."""
    return f"drift/{validate_vehicle_id(vehicle_id)}/foxglove/{validate_chunk(name, 'topic name')}"


def hil_foxglove_topic(vehicle_id: str, name: str) -> str:
    """MCAP-only topic for a Foxglove well-known message derived from HIL truth."""
    return f"hil/{validate_vehicle_id(vehicle_id)}/foxglove/{validate_chunk(name, 'topic name')}"


# --- wildcards (vehicle_id=None means every vehicle) ----------------------

def telemetry_wildcard(vehicle_id: Optional[str] = None) -> str:
    return f"drift/{_vid_or_wild(vehicle_id)}/telemetry/**"


def cmd_wildcard(vehicle_id: Optional[str] = None) -> str:
    return f"drift/{_vid_or_wild(vehicle_id)}/cmd/*"


def alive_wildcard(vehicle_id: Optional[str] = None) -> str:
    return f"drift/{_vid_or_wild(vehicle_id)}/alive/*"


def hil_truth_wildcard(vehicle_id: Optional[str] = None) -> str:
    return f"hil/{_vid_or_wild(vehicle_id)}/truth"


def can_frames_wildcard(vehicle_id: Optional[str] = None) -> str:
    return f"can/{_vid_or_wild(vehicle_id)}/frames"


def vehicle_wildcard(vehicle_id: Optional[str] = None) -> str:
    """Everything under drift/<vid>/ (telemetry, commands, liveliness)."""
    return f"drift/{_vid_or_wild(vehicle_id)}/**"


# --- parser ---------------------------------------------------------------

def parse_key(key: str, strict: bool = True) -> ParsedKey:
    """Parse a concrete (wildcard-free) key back into kind, vehicle id and name.

    strict=True rejects stream names and verbs this version does not know;
    a recorder that wants to keep unknown streams passes strict=False (the
    chunks are still validated).
    """
    if not isinstance(key, str):
        raise KeyExprError(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    try:
        if len(parts) == 4 and parts[0] == "drift":
            _, vid, section, name = parts
            validate_vehicle_id(vid)
            if section == "telemetry":
                validate_chunk(name, "stream")
                if strict and name not in TELEMETRY_STREAMS:
                    raise KeyExprError(f"unknown telemetry stream {name!r} in key {key!r}")
                return ParsedKey("telemetry", vid, name)
            if section == "cmd":
                validate_chunk(name, "verb")
                if strict and name not in VERBS:
                    raise KeyExprError(f"unknown command verb {name!r} in key {key!r}")
                return ParsedKey("cmd", vid, name)
            if section == "alive":
                return ParsedKey("alive", vid, validate_chunk(name, "role"))
            if section == "foxglove":
                return ParsedKey("foxglove", vid, validate_chunk(name, "topic name"))
        elif len(parts) == 3 and parts[0] == "hil" and parts[2] == "truth":
            return ParsedKey("truth", validate_vehicle_id(parts[1]), "truth")
        elif len(parts) == 4 and parts[0] == "hil" and parts[2] == "foxglove":
            return ParsedKey("hil_foxglove", validate_vehicle_id(parts[1]), validate_chunk(parts[3], "topic name"))
        elif len(parts) == 3 and parts[0] == "can" and parts[2] == "frames":
            return ParsedKey("can", validate_vehicle_id(parts[1]), "frames")
    except KeyExprError as e:
        raise KeyExprError(f"bad key {key!r}: {e}") from None
    raise KeyExprError(
        f"unrecognised key {key!r}; expected drift/<vid>/(telemetry|cmd|alive)/<name>, "
        "hil/<vid>/truth or can/<vid>/frames"
    )


__all__ = [
    "TELEMETRY_STREAMS", "VERBS", "MANOEUVRE_VERBS", "HEARTBEAT_VERB", "ROLES_KNOWN", "KeyExprError", "ParsedKey",
    "validate_chunk", "validate_vehicle_id", "telemetry_key", "cmd_key", "heartbeat_key",
    "cmd_reply_key", "alive_key", "hil_truth_key", "can_frames_key", "foxglove_topic",
    "hil_foxglove_topic", "telemetry_wildcard", "cmd_wildcard", "alive_wildcard",
    "hil_truth_wildcard", "can_frames_wildcard", "vehicle_wildcard", "parse_key",
]
