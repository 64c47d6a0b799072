"""The agent's own flight recorder: its CAN traffic and telemetry into a local MCAP file.

On the car the Wi-Fi link can drop exactly when a log matters most, so the
agent can keep its own copy (`vehicle-agent --log PATH`). The writer bounds
its open chunk in time (0.5 s), so a SIGKILL or power cut loses under a
second; protocol.mcap_log.read_messages reads the unfinished file.
"""
from __future__ import annotations

from typing import Any

from protocol import keys
from protocol import messages as msg
from protocol.mcap_log import McapLogWriter
from protocol.timebase import to_ns


class BlackBox:
    def __init__(self, path: str, vehicle_id: str):
        self.vid = keys.validate_vehicle_id(vehicle_id)
        self.w = McapLogWriter(path, max_chunk_interval_s=0.5, profile="drift-hil-agent")
        self.k_frames = keys.can_frames_key(self.vid)
        self._frame_seq = 0

    def frame(self, t: float, aid: int, data: bytes, direction: str, err: bool) -> None:
        t_ns = to_ns(t)
        s = self._frame_seq
        self._frame_seq += 1
        self.w.write(self.k_frames, "drift.CanFrame", None, msg.can_frame_json(t_ns, s, aid, data, direction, err),
                     t_ns, sequence=s)

    def telemetry(self, m: msg.Message) -> None:
        self.w.write_message(keys.telemetry_key(self.vid, m.stream), m, m.t_ns)

    def close(self) -> None:
        self.w.close()


class TeeLink:
    """Wraps the agent's link so every published message also goes to the black box."""

    def __init__(self, link: Any, box: BlackBox):
        self._link = link
        self._box = box

    def publish(self, m: msg.Message) -> None:
        self._box.telemetry(m)
        self._link.publish(m)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._link, name)
