"""Decode check of a capture: every data frame through protocol/drift.dbc (cantools) and the project's codec."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

from .log import ReplayLog


@dataclass
class DecodeCheck:
    frames: int
    dbc_decoded: int
    codec_decoded: int
    unknown_ids: dict[int, int]
    failures: list[str]
    has_both_directions: bool

    @property
    def ok(self) -> bool:
        return self.dbc_decoded == self.frames and self.codec_decoded == self.frames

    def format(self) -> str:
        L = [f"decode check: {self.frames} frames, {self.dbc_decoded} decode with protocol/drift.dbc (cantools), "
             f"{self.codec_decoded} with protocol.can_frames"]
        if self.unknown_ids:
            top = sorted(self.unknown_ids.items())[:10]
            L.append("  ids not in the DBC: " + ", ".join(f"0x{i:03X} x{n}" for i, n in top))
        L += [f"  {f}" for f in self.failures[:5]]
        if len(self.failures) > 5:
            L.append(f"  ... {len(self.failures) - 5} more")
        L.append("  both directions present (agent commands and controller/IMU feedback): "
                 + ("yes" if self.has_both_directions else "no"))
        return "\n".join(L)


def decode_check(log: ReplayLog) -> DecodeCheck:
    """Every data frame through the DBC (cantools) and the project's codec."""
    import cantools

    from protocol import can_frames

    db = cantools.database.load_file(str(can_frames.DBC_PATH))
    ids = {m.frame_id: m for m in db.messages}
    n = dbc = codec = 0
    unknown: dict[int, int] = defaultdict(int)
    fails: list[str] = []
    for f in log.frames:
        if f.err or f.rtr:
            continue
        n += 1
        if f.ext:  # this bus is 11-bit only: a 29-bit frame is nobody's here
            unknown[f.id] += 1
            fails.append(f"t={f.t_ns / 1e9:.3f} 0x{f.id:08X}: 29-bit extended id (this bus uses 11-bit ids only)")
            continue
        m = ids.get(f.id)
        if m is None:
            unknown[f.id] += 1
        else:
            try:
                m.decode(f.data)
                dbc += 1
            except Exception as e:
                fails.append(f"t={f.t_ns / 1e9:.3f} 0x{f.id:03X}: DBC: {e}")
        try:
            can_frames.decode(f.id, f.data)
            codec += 1
        except Exception as e:
            fails.append(f"t={f.t_ns / 1e9:.3f} 0x{f.id:03X}: codec: {e}")
    dirs = {f.dir for f in log.frames if not f.err}
    return DecodeCheck(n, dbc, codec, dict(unknown), fails, dirs == {"rx", "tx"})
