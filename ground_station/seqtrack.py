"""Lost-message accounting from the per-stream ``seq`` every message carries.

The agent's link stamps seq after decimation, so on a healthy link each
topic's seq goes up by exactly one. A jump counts the skipped numbers as
lost; a step back is a sender restart (new baseline, nothing lost); a repeat
is a duplicate. The first seq seen is only a baseline: a recorder that
starts late has not lost the messages sent before it subscribed.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional


@dataclass
class TopicSeq:
    received: int = 0
    lost: int = 0
    restarts: int = 0
    duplicates: int = 0
    first_seq: Optional[int] = None
    last_seq: Optional[int] = None


class SeqTracker:
    def __init__(self) -> None:
        self.topics: dict[str, TopicSeq] = {}

    def observe(self, topic: str, seq: int) -> int:
        """Record one message; returns how many were lost just before it."""
        t = self.topics.get(topic)
        if t is None:
            t = self.topics[topic] = TopicSeq(received=1, first_seq=seq, last_seq=seq)
            return 0
        t.received += 1
        last = t.last_seq
        if seq == last + 1:  # type: ignore[operator]
            t.last_seq = seq
            return 0
        if seq > last:  # type: ignore[operator]
            gap = seq - last - 1  # type: ignore[operator]
            t.lost += gap
            t.last_seq = seq
            return gap
        if seq == last:
            t.duplicates += 1
            return 0
        t.restarts += 1
        t.last_seq = seq
        return 0

    @property
    def total_lost(self) -> int:
        return sum(t.lost for t in self.topics.values())

    def summary(self) -> dict[str, dict]:
        return {k: asdict(v) for k, v in sorted(self.topics.items())}

    def format(self, local_drops: Optional[dict[str, int]] = None) -> str:
        local_drops = local_drops or {}
        topics = sorted(set(self.topics) | set(local_drops))
        if not topics:
            return "no messages received"
        w = max(len(t) for t in topics)
        lines = [f"{'topic':<{w}}  {'received':>9} {'lost':>7} {'restarts':>8} {'dup':>5} {'gs-drop':>7}"]
        for k in topics:
            t = self.topics.get(k, TopicSeq())
            lines.append(f"{k:<{w}}  {t.received:>9} {t.lost:>7} {t.restarts:>8} {t.duplicates:>5} "
                         f"{local_drops.get(k, 0):>7}")
        return "\n".join(lines)
