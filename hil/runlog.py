"""Writing a HIL run into MCAP, and reading it back as a RunSeries for the report.

Topics follow DESIGN.md: `hil/<vid>/truth` (the plant's own view, the only
trustworthy one), `drift/<vid>/telemetry/<stream>` (what the agent says) and
`can/<vid>/frames`. Everything written here is a function of the seed: the
clock is the simulated one, so the same seed gives a byte-identical file.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from protocol import keys, messages as msg
from protocol.mcap_log import McapLogWriter, read_messages

from .metrics import RunSeries


class RunLog:
    """Thin writer for one run; `now_s` is the simulated clock."""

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

    def seq(self, topic: str) -> int:
        s = self._seq.get(topic, 0)
        self._seq[topic] = s + 1
        return s

    def put(self, topic: str, m: msg.Message) -> None:
        self.w.write_message(topic, m, m.t_ns)

    def telemetry(self, m: msg.Message) -> None:
        self.put(keys.telemetry_key(self.vid, m.stream), m)

    def truth(self, t_ns: int, x, tau_cmd) -> None:
        self.t_s = t_ns * 1e-9
        m = msg.HilTruth(t_ns=t_ns, seq=self.seq(self.k_truth), X=x[0], Y=x[1], psi=x[2], u=x[3], v=x[4], r=x[5],
                         beta=math.atan2(x[4], x[3]), tau=list(x[6:10]), tau_cmd=list(tau_cmd))
        self.put(self.k_truth, m)
        self.w.write(self.k_pose, "foxglove.PoseInFrame", None, msg.pose_in_frame(t_ns, x[0], x[1], x[2]), t_ns)

    def can_frame(self, t_ns: int, aid: int, data: bytes, direction: str, err: bool = False) -> None:
        """One raw frame on `can/<vid>/frames` (pre-encoded: this is the log's hot path)."""
        seq = self.seq(self.k_frames)
        self.w.write(self.k_frames, "drift.CanFrame", None, msg.can_frame_json(t_ns, seq, aid, data, direction, err),
                     t_ns, sequence=seq)

    def close(self) -> None:
        self.w.close()


def load_series(path: str, vehicle_id: Optional[str] = None) -> RunSeries:
    """Truth samples joined with the agent's phase/reference (latest state at or before each truth sample)."""
    truth, states = [], []
    it = read_messages(path)
    for topic, schema, t, d in it:
        if schema == "drift.HilTruth" and (vehicle_id is None or topic == keys.hil_truth_key(vehicle_id)):
            truth.append(d)
        elif schema == "drift.State" and (vehicle_id is None or topic == keys.telemetry_key(vehicle_id, "state")):
            states.append(d)
    if not truth:
        raise ValueError(f"{path}: no hil/<vehicle>/truth channel (not a HIL log?)")
    if not states:
        raise ValueError(f"{path}: no drift/<vehicle>/telemetry/state channel")
    ts = np.array([s["t_ns"] for s in states])
    tt = np.array([d["t_ns"] for d in truth])
    idx = np.searchsorted(ts, tt, side="right") - 1
    ok = idx >= 0
    idx = np.maximum(idx, 0)
    phase = [states[i]["phase"] if o else "idle" for i, o in zip(idx, ok)]
    ref = np.array([[states[i]["ref"]["u"], states[i]["ref"]["beta"], states[i]["ref"]["r"]] for i in idx])
    arr = lambda k: np.array([d[k] for d in truth], float)
    return RunSeries(
        t=(tt - tt[0]) * 1e-9, phase=phase, ref_u=ref[:, 0], ref_beta=ref[:, 1], ref_r=ref[:, 2],
        u=arr("u"), beta=arr("beta"), r=arr("r"),
        tau=np.array([d["tau"] for d in truth], float), tau_cmd=np.array([d["tau_cmd"] for d in truth], float),
        X=arr("X"), Y=arr("Y"), v=arr("v"),
        beta_est=_state_field(states, idx, ok, "beta_est"), beta_std=_state_field(states, idx, ok, "beta_std"),
        beta_int=_state_field(states, idx, ok, "beta_int"),
    )


def _state_field(states, idx, ok, key):
    """A nullable State field sampled at the truth times; None when the agent never sent it."""
    vals = np.array([states[i].get(key) if o else None for i, o in zip(idx, ok)], dtype=object)
    if all(v is None for v in vals):
        return None
    return np.array([np.nan if v is None else v for v in vals], float)
