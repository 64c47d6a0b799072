"""What the car itself logged, as arrays on the control-period grid: the only input of `hil fit`.

Read (DESIGN.md, "What the agent may know"):

- drift/<vid>/telemetry/feedback: measured wheel torques and wheel speeds, axis states;
- drift/<vid>/telemetry/torque_cmd: the torques the agent sent;
- drift/<vid>/telemetry/state: the bias-corrected gyro rate, the phase and the supervisor state;
- can/<vid>/frames: the IMU node's frames (gyro and accelerometers), decoded with protocol.imu_node's
  checked assembler. A log without raw frames (a ground-station recording) has no accelerometer;
  the fit then uses the state stream's gyro rate.

Never read: the `hil/*` truth channels and the plant parameters in the metadata (`plant`, `plant_mu`,
`plant_C_alpha`). The only metadata used is `profile_params`, the agent's own belief about the car,
which is where the fit starts and which fixes the fields it does not fit.
"""
from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from protocol import imu_node
from protocol.mcap_log import McapLogError, read_messages
from protocol.wire import FrameError

_TELEMETRY = re.compile(r"drift/([^/]+)/telemetry/(feedback|torque_cmd|state)$")
_FRAMES = re.compile(r"can/([^/]+)/frames$")
_IMU_ID_TEXT = tuple(b'"id":%d,' % i for i in imu_node.IMU_IDS)
assert all(t.startswith(b'"id":14') for t in _IMU_ID_TEXT)  # _is_imu_frame's quick test


def _is_imu_frame(data: bytes) -> bool:
    """A CAN frame record (JSON bytes) of the IMU node, told from its id text without decoding it."""
    i = data.find(b'"id":14')
    return i >= 0 and data[i + 7] in b"456" and data[i + 8] == 44  # 0x090..0x092 = 144..146, then a comma
CLOSED_LOOP = 8  # protocol.odrive.AxisState.CLOSED_LOOP_CONTROL
LIVE_STATES = ("running", "stopping")
# metadata the fit may read; everything else (the virtual car's parameters above all) is never looked at
ALLOWED_META = ("profile", "profile_params", "scenario", "control_hz", "vehicle_id")


class LogError(ValueError):
    """A log the fit cannot use (not MCAP, no telemetry of the car, several cars and none chosen)."""


@dataclass
class CarLog:
    """One log's measurements at the control periods (index k), SI units, NaN where absent.

    t: seconds from the first feedback sample; tau_cmd: what was sent at t[k] (held until t[k+1]);
    tau_meas, omega: motor controllers' torque and wheel speed at t[k]; gyro_z, ax, ay: the IMU sample
    received by t[k] (raw, biased) -- or gyro_z from the state stream (bias-corrected) when the log has
    no CAN frames; live: the axes were in closed loop and the supervisor running or stopping.
    """

    path: str
    vehicle_id: str
    t: np.ndarray
    tau_cmd: np.ndarray
    tau_meas: np.ndarray
    omega: np.ndarray
    gyro_z: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    live: np.ndarray
    phase: list
    has_accel: bool
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.n > 1 else 0.0


def _metadata(path: str) -> dict:
    """The run metadata the fit is allowed to see (ALLOWED_META only).

    A finished file's summary indexes its metadata (a seek, ~10 ms); an unfinished one is walked."""
    run: dict = {}
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            for rec in make_reader(f).iter_metadata():
                if rec.name == "run":
                    run.update(rec.metadata)
    except Exception:  # no summary (a cut file): walk the records
        from hil.replay import read_metadata

        run = read_metadata(path).get("run", {})
    return {k: run[k] for k in ALLOWED_META if k in run}


_CHUNK = struct.Struct("<BQQQQI")  # opcode, record length, message start/end time, uncompressed size, crc
_U32, _U64, _U16 = struct.Struct("<I"), struct.Struct("<Q"), struct.Struct("<H")
_OP_CHUNK, _OP_MESSAGE = 0x06, 0x05
_MSG_HEAD = 22  # channel id u16, sequence u32, log time u64, publish time u64


def _fast_messages(path: str, wanted) -> Optional[list]:
    """[(topic, data)] of the messages `wanted(topic)` accepts, in file order, for a finished file.

    wanted(topic) is False (skip the topic), True (every message) or a predicate on the message bytes.
    Reads the summary's chunk index, decompresses each chunk once and cuts its message records with
    struct: ~10x faster than walking every record through the mcap library, which is most of `hil fit`'s
    time on a 3-minute log (~600k CAN frames). None when the file has no summary (a cut or unfinished
    file) or an unknown layout: the caller then takes protocol.mcap_log.read_messages, which reads anything.
    """
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summ = make_reader(f).get_summary()
            if summ is None or not summ.chunk_indexes:
                return None
            keep = {cid: (ch.topic, w) for cid, ch in summ.channels.items() for w in (wanted(ch.topic),) if w}
            dctx = None
            out = []
            for ci in summ.chunk_indexes:
                f.seek(ci.chunk_start_offset)
                raw = f.read(ci.chunk_length)
                op, _ln, _t0, _t1, usize, _crc = _CHUNK.unpack_from(raw, 0)
                if op != _OP_CHUNK:
                    return None
                off = _CHUNK.size
                (n,) = _U32.unpack_from(raw, off)
                comp = raw[off + 4:off + 4 + n].decode()
                off += 4 + n
                (n,) = _U64.unpack_from(raw, off)
                body = raw[off + 8:off + 8 + n]
                if comp == "zstd":
                    if dctx is None:
                        import zstandard

                        dctx = zstandard.ZstdDecompressor()
                    data = dctx.decompress(body, max_output_size=usize)
                elif comp == "":
                    data = body
                else:
                    return None
                p, end = 0, len(data)
                while p < end:
                    op = data[p]
                    (ln,) = _U64.unpack_from(data, p + 1)
                    p += 9
                    if op == _OP_MESSAGE:
                        k = keep.get(_U16.unpack_from(data, p)[0])
                        if k is not None:
                            d = data[p + _MSG_HEAD:p + ln]
                            if k[1] is True or k[1](d):
                                out.append((k[0], d))
                    p += ln
            return out
    except Exception:  # anything unexpected in the layout: the careful reader decides
        return None


def _wanted(topic: str):
    """True for the telemetry streams the fit reads, the IMU-frame test for raw CAN frames, else False."""
    if _TELEMETRY.match(topic):
        return True
    return _is_imu_frame if _FRAMES.match(topic) else False


def _messages(path: str):
    """(topic, data) of the telemetry the fit reads and of the IMU's CAN frames."""
    fast = _fast_messages(path, _wanted)
    if fast is not None:
        return fast
    kinds: dict = {}

    def slow():
        for topic, _schema, _t, data in read_messages(path, decode=False, warn=False):
            w = kinds.get(topic)
            if w is None:
                w = kinds[topic] = _wanted(topic)
            if w is True or (w and data.__class__ is bytes and w(data)):
                yield topic, data
    return slow()


def read_log(path: str, vehicle_id: Optional[str] = None) -> CarLog:
    """Read one MCAP log into a CarLog (LogError if it holds no usable telemetry)."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{path}: no such file")
    streams: dict[str, dict[str, list]] = {}
    imu_frames: dict[str, list] = {}
    try:
        where: dict[str, list] = {}
        for topic, data in _messages(path):
            lst = where.get(topic)
            if lst is None:
                m = _TELEMETRY.match(topic)
                if m:
                    lst = streams.setdefault(m.group(1), {}).setdefault(m.group(2), [])
                else:
                    lst = imu_frames.setdefault(_FRAMES.match(topic).group(1), [])
                where[topic] = lst
            lst.append(data)
    except McapLogError as e:
        raise LogError(f"{path}: {e}") from None
    except OSError as e:
        raise LogError(f"{path}: {e}") from None
    cars = sorted(v for v, s in streams.items() if "feedback" in s and "torque_cmd" in s)
    if vehicle_id is None:
        if not cars:
            raise LogError(f"{path}: no drift/<vehicle>/telemetry/feedback and torque_cmd streams (not a car's log?)")
        if len(cars) > 1:
            raise LogError(f"{path}: several vehicles ({', '.join(cars)}); choose one with --vehicle")
        vehicle_id = cars[0]
    elif vehicle_id not in cars:
        raise LogError(f"{path}: no feedback and torque_cmd telemetry of vehicle {vehicle_id!r}"
                       + (f" (found {', '.join(cars)})" if cars else ""))
    s = streams[vehicle_id]
    return _assemble(path, vehicle_id, s, imu_frames.get(vehicle_id, []), _metadata(path))


def _by_t(raw: list) -> dict[int, dict]:
    out = {}
    for b in raw:
        d = json.loads(b)
        out[d["t_ns"]] = d
    return out


def _imu_samples(frames: list) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, [gz, ax, ay]) of every good IMU sample, stamped with its status frame's log time."""
    asm = imu_node.ImuAssembler()
    ts, vals = [], []
    for b in frames:
        d = json.loads(b)
        if d.get("dir") != "rx" or d.get("err") or d["dlc"] != 8:
            continue
        try:
            smp = asm.push_frame(d["id"], bytes.fromhex(d["data"]))
        except FrameError:
            continue  # a corrupt sample is skipped, as the agent skips it
        if smp is not None:
            ts.append(d["t_ns"])
            vals.append((smp.gyro[2], smp.accel[0], smp.accel[1]))
    return np.array(ts, np.int64), np.array(vals, float).reshape(-1, 3)


def _assemble(path: str, vid: str, s: dict, frames: list, meta: dict) -> CarLog:
    fb = _by_t(s["feedback"])
    tc = _by_t(s["torque_cmd"])
    st = _by_t(s.get("state", []))
    t_ns = np.array(sorted(set(fb) & set(tc)), np.int64)
    if len(t_ns) < 2:
        raise LogError(f"{path}: fewer than two control periods with both feedback and torque_cmd")
    n = len(t_ns)
    tau_cmd = np.array([tc[t]["tau"] for t in t_ns], float)
    tau_meas = np.array([fb[t]["tau_meas"] for t in t_ns], float)
    omega = np.array([fb[t]["wheel_speed"] for t in t_ns], float)
    closed = np.array([all(a == CLOSED_LOOP for a in fb[t]["axis_state"]) and not any(fb[t]["axis_error"])
                       for t in t_ns])
    nan = math.nan
    phase = [st[t]["phase"] if t in st else "idle" for t in t_ns]
    sup = np.array([st[t]["safety_state"] in LIVE_STATES if t in st else False for t in t_ns])
    ts_imu, imu = _imu_samples(frames)
    has_accel = len(ts_imu) > 0
    if has_accel:
        # the latest IMU sample received at or before each control period; stale ones (> 2 periods) are NaN
        j = np.searchsorted(ts_imu, t_ns, side="right") - 1
        ok = j >= 0
        jj = np.maximum(j, 0)
        dt_ns = np.median(np.diff(t_ns))
        fresh = ok & (t_ns - ts_imu[jj] <= 2 * dt_ns)
        g = np.where(fresh[:, None], imu[jj], nan)
        gyro, ax, ay = g[:, 0], g[:, 1], g[:, 2]
    else:
        r = [st[t].get("r") if t in st else None for t in t_ns]
        gyro = np.array([nan if v is None else v for v in r], float)
        ax = np.full(n, nan)
        ay = np.full(n, nan)
    return CarLog(path=str(path), vehicle_id=vid, t=(t_ns - t_ns[0]) * 1e-9, tau_cmd=tau_cmd, tau_meas=tau_meas,
                  omega=omega, gyro_z=gyro, ax=ax, ay=ay, live=closed & sup, phase=phase, has_accel=has_accel,
                  meta=meta)


def agent_profile(log: CarLog):
    """The agent's profile as logged (`profile_params`): where the fit starts, never the plant's."""
    from vehicle_agent.params import PROFILES, SIM, with_overrides

    name = log.meta.get("profile", "sim")
    base = PROFILES.get(name, SIM)
    raw = log.meta.get("profile_params")
    if not raw:
        return base
    try:
        return with_overrides(base.with_(name=name), json.loads(raw))
    except ValueError as e:
        raise LogError(f"{log.path}: metadata profile_params: {e}") from None
