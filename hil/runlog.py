"""Writing a HIL run into MCAP (reading it back as a RunSeries: ground_station.series.load_series).

Topics follow DESIGN.md: `hil/<vid>/truth` (the plant's own view, the only
trustworthy one), `drift/<vid>/telemetry/<stream>` (what the agent says) and
`can/<vid>/frames`. Everything written here is a function of the seed: the
clock is the simulated one, so the same seed gives a byte-identical file.
"""
from __future__ import annotations

import math
from typing import Optional

from ground_station import series as _series
from protocol import keys, messages as msg
from protocol.mcap_log import McapLogError, McapLogWriter

load_series = _series.load_series  # importable from here, as before the log analysis moved


_can_frame_json = msg.can_frame_json


def car_metadata(params, plant_params=None) -> dict:
    """The cars of a run as JSON metadata, so a replay rebuilds both (DESIGN.md: cars that differ).

    `profile_params`: the agent's physical fields (a profile file's car is
    rebuilt from these, not from a path that may be gone); `plant`: only the
    fields where the virtual car differs from the agent's profile -- the
    `--plant NAME=VALUE` overrides. Both are for scoring and replay, never
    for the agent.
    """
    import json

    from vehicle_agent.params import physical_dict

    mine = physical_dict(params)
    plant = physical_dict(plant_params) if plant_params is not None else mine
    diff = {k: v for k, v in plant.items() if v != mine[k]}
    return {"profile_params": json.dumps(mine, separators=(",", ":")),
            "plant": json.dumps(diff, separators=(",", ":"))}


class RunLog:
    """Thin writer for one run; `now_s` is the simulated clock.

    The per-period records are encoded straight to bytes (Message.json_bytes,
    pose_in_frame_json, can_frame_json: the same bytes as the messages'
    encode()) and CAN frames are written in batches: held until the
    next other record or clock change (truth), so they land in the file in
    the same order and at the same clock value, hence the same chunks.
    """

    _FRAME_BATCH = 256  # frames held at most (bounds the delay when only frames are logged)

    def __init__(self, path: str, vehicle_id: str = "car0", metadata: Optional[dict] = None):
        self.vid = keys.validate_vehicle_id(vehicle_id)
        self.t_s = 0.0
        self.w = McapLogWriter(path, chunk_size_bytes=128 * 1024, max_chunk_interval_s=0.5,
                               background_flush=False, clock=lambda: self.t_s, profile="drift-hil")
        if metadata:
            self.w.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self._seq: dict[str, int] = {}
        self.k_truth = keys.hil_truth_key(self.vid)
        self.k_pose = keys.hil_foxglove_topic(self.vid, "pose")
        self.k_frames = keys.can_frames_key(self.vid)
        self._k_telemetry: dict[str, str] = {}
        self._frames: list[tuple[bytes, int, int]] = []  # (json, t_ns, seq) not yet written
        self._closed = False

    def seq(self, topic: str) -> int:
        s = self._seq.get(topic, 0)
        self._seq[topic] = s + 1
        return s

    def put(self, topic: str, m: msg.Message) -> None:
        if self._frames:
            self._flush_frames()
        # = self.w.write_message(topic, m, m.t_ns), one call less
        self.w.write_encoded(topic, m.schema_name, m.encode(), m.t_ns, m.seq, type(m).schema_json)

    def telemetry(self, m: msg.Message) -> None:
        self.put(self._telemetry_key(m.stream), m)

    def telemetry_json(self, cls: type[msg.Message], data: bytes, t_ns: int, seq: int) -> None:
        """telemetry(cls(...)) for the bytes cls.json_bytes(...) gave (t_ns and seq: the message's own)."""
        if self._frames:
            self._flush_frames()
        self.w.write_encoded(self._telemetry_key(cls.stream), cls.schema_name, data, t_ns, seq, cls.schema_json)

    def _telemetry_key(self, stream: Optional[str]) -> str:
        k = self._k_telemetry.get(stream)  # type: ignore[arg-type]
        if k is None:
            k = self._k_telemetry[stream] = keys.telemetry_key(self.vid, stream)  # type: ignore[arg-type]
        return k

    def truth(self, t_ns: int, x, tau_cmd) -> None:
        if self._frames:
            self._flush_frames()  # at the clock they were logged at
        self.t_s = t_ns * 1e-9
        seq = self.seq(self.k_truth)
        # the plant's state is a numpy array: one tolist() gives Python floats, which msgspec writes natively
        # (numpy scalars would each go through its enc_hook: ~10 calls a record, a fifth of a hil sim's CPU)
        x = x.tolist() if hasattr(x, "tolist") else list(x)
        if hasattr(tau_cmd, "tolist"):
            tau_cmd = tau_cmd.tolist()
        X, Y, psi, u, v = x[0], x[1], x[2], x[3], x[4]
        data = msg.HilTruth.json_bytes(t_ns, seq, X, Y, psi, u, v, x[5], math.atan2(v, u), x[6:10], tau_cmd)
        w = self.w
        w.write_encoded(self.k_truth, "drift.HilTruth", data, t_ns, seq, msg.HilTruth.schema_json)
        w.write_encoded(self.k_pose, "foxglove.PoseInFrame", msg.pose_in_frame_json(t_ns, X, Y, psi), t_ns)

    def can_frame(self, t_ns: int, aid: int, data: bytes, direction: str, err: bool = False) -> None:
        """One raw frame on `can/<vid>/frames` (pre-encoded and batched: this is the log's hot path)."""
        if self._closed:
            raise McapLogError(f"{self.w.path}: writer is closed")  # as the writer says for any late write
        seqs, k = self._seq, self.k_frames
        seq = seqs.get(k, 0)
        seqs[k] = seq + 1
        fr = self._frames
        fr.append((_can_frame_json(t_ns, seq, aid, data, direction, err), t_ns, seq))
        if len(fr) >= self._FRAME_BATCH:
            self._flush_frames()

    def _flush_frames(self) -> None:
        fr, self._frames = self._frames, []
        self.w.write_batch(self.k_frames, "drift.CanFrame", fr)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._frames:
                self._flush_frames()
        finally:
            self.w.close()
