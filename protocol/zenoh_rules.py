"""The project's rules for every Zenoh session, as data (no zenoh import here).

DESIGN.md: explicit endpoints only, multicast scouting and gossip off. Without
a config file no endpoint is implicit (a peer would otherwise listen on
tcp/[::]:0, on every interface). The agent, the ground station and the HIL
all apply these overrides to their zenoh.Config with insert_json5, so the
rule lives in one place.
"""
from __future__ import annotations

import json
from typing import Any, Iterable, Optional, Sequence


def session_overrides(has_config_file: bool, mode: Optional[str] = None, listen: Sequence[str] = (),
                      connect: Sequence[str] = ()) -> list[tuple[str, str]]:
    """(key, json5 value) pairs for zenoh.Config.insert_json5, in order.

    mode: set when given; without a config file it defaults to "peer".
    listen/connect: override the file's endpoints when non-empty; without a
    file they are always set (possibly to []).
    """
    out: list[tuple[str, str]] = []
    if mode is not None:
        out.append(("mode", json.dumps(mode)))
    elif not has_config_file:
        out.append(("mode", json.dumps("peer")))
    if listen or not has_config_file:
        out.append(("listen/endpoints", json.dumps(list(listen))))
    if connect or not has_config_file:
        out.append(("connect/endpoints", json.dumps(list(connect))))
    out.append(("scouting/multicast/enabled", "false"))
    out.append(("scouting/gossip/enabled", "false"))
    return out


def apply(zc, overrides: list[tuple[str, str]]):
    """Apply session_overrides to a zenoh.Config (returned for chaining)."""
    for k, v in overrides:
        zc.insert_json5(k, v)
    return zc


def undeclare_all(entities: Iterable[Any]) -> None:
    """Undeclare Zenoh entities (tokens, publishers, subscribers, queryables) at close, in the given order,
    each on its own: one that fails (its session already closing) must not leave the others declared."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:  # noqa: BLE001 -- best effort at close
            pass


class Matching:
    """Whether a Zenoh publisher has a subscriber now, kept current by Zenoh's matching listener: a producer
    reads `matched` to skip building and encoding messages nobody receives. Undeclare `listener` at close."""

    def __init__(self, pub: Any):
        self.matched = bool(pub.matching_status.matching)
        self.listener = pub.declare_matching_listener(self._on_matching)

    def _on_matching(self, status: Any) -> None:
        self.matched = bool(status.matching)
