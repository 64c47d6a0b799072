"""The two sources of a replay: an MCAP run log (hil run / LockstepRun) and a raw CAN capture.

A capture (anything python-can's `can.LogReader` reads: candump `-L` .log,
.asc, .blf, ...) has no truth, no commands and no step times: steps are
inferred from the agent's transmit bursts on a control-rate grid, commands
from the frames (or given), and what cannot be checked is said so.
"""
from __future__ import annotations

import math
import os
import struct
from typing import Optional, Sequence

from protocol.timebase import to_ns

from .log import (
    _CLOSED_LOOP, _IDLE, _SET_AXIS_STATE, _SET_INPUT_TORQUE, LoggedFrame, ReplayError, ReplayLog, agent_sent,
)
from .period import infer_control_hz


def open_log(path: str, vehicle_id: Optional[str] = None, *, control_hz: Optional[int] = None,
             commands: Optional[Sequence[tuple[str, float]]] = None, scenario: Optional[str] = None,
             heartbeat_hz: float = 10.0) -> ReplayLog:
    """Read an MCAP run log or a python-can capture into a ReplayLog.

    The capture-only options (control_hz, commands, scenario) say what a
    capture cannot: the agent's rate, and which commands it got when."""
    if not os.path.exists(path):
        raise ReplayError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise ReplayError(f"{path}: cannot read: {e}") from None
    from protocol.mcap_log import MCAP_MAGIC

    if MCAP_MAGIC.startswith(head) and (head or path.endswith(".mcap")):
        return read_mcap(path, vehicle_id)
    if path.endswith(".mcap"):
        raise ReplayError(f"{path}: not an MCAP file (bad magic {head!r})")
    return read_capture(path, control_hz=control_hz, commands=commands, scenario=scenario,
                        vehicle_id=vehicle_id or "car0", heartbeat_hz=heartbeat_hz)


# ------------------------------------------------------------------ MCAP --

def read_metadata(path: str) -> dict[str, dict[str, str]]:
    """Every metadata record of an MCAP file by name (later records of one name update earlier ones).

    Walks records without decompressing chunks and stops quietly where a cut
    file ends."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    out: dict[str, dict[str, str]] = {}
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True, record_size_limit=max(size, 1)).records:
                if isinstance(rec, Metadata):
                    out.setdefault(rec.name, {}).update(rec.metadata)
        except Exception:  # a cut or damaged file: what was read is what there is
            pass
    return out


def read_mcap(path: str, vehicle_id: Optional[str] = None) -> ReplayLog:
    from protocol.mcap_log import McapLogError, read_messages

    md = read_metadata(path)
    meta: dict[str, str] = {}
    meta.update(md.get("run", {}))
    try:
        it = read_messages(path, warn=False)
        rows = list(it)
    except McapLogError as e:
        raise ReplayError(str(e)) from None
    except OSError as e:
        raise ReplayError(f"{path}: cannot read: {e}") from None
    trunc = it.truncation
    vids = sorted({t.split("/")[1] for t, *_ in rows if t.startswith("can/") and t.endswith("/frames")})
    if vehicle_id is None:
        if len(vids) > 1:
            raise ReplayError(f"{path}: frames of several vehicles ({', '.join(vids)}): choose one with --vehicle")
        vehicle_id = vids[0] if vids else "car0"
    vid = vehicle_id
    k_frames, k_truth = f"can/{vid}/frames", f"hil/{vid}/truth"
    k_state, k_cmd = f"drift/{vid}/telemetry/state", f"drift/{vid}/cmd/"
    frames, truth, states, cmds = [], [], [], []
    for topic, schema, _t, d in rows:
        if topic == k_frames:
            frames.append(LoggedFrame(int(d["t_ns"]), int(d["id"]), bytes.fromhex(d["data"]), d["dir"],
                                      bool(d.get("err", False)), bool(d.get("ext", False)), bool(d.get("rtr", False))))
        elif topic == k_state:
            states.append(d)
        elif topic == k_truth:
            truth.append(d)
        elif topic.startswith(k_cmd):
            cmds.append((int(d["t_ns"]), d["verb"], dict(d.get("args") or {})))
    cut = None
    if trunc is not None:
        cut = str(trunc)
    notes = list(it.problems)
    if not states:
        why = f" ({cut})" if cut else ""
        raise ReplayError(f"{path}: no complete control step of vehicle {vid!r} in the log "
                          f"(no {k_state} messages){why}")
    if not frames:
        raise ReplayError(f"{path}: no {k_frames} channel: the run was logged without CAN frames "
                          f"(RunConfig.log_frames=False?), nothing to replay")
    times = [int(s["t_ns"]) for s in states]
    if "control_hz" not in meta:  # e.g. a ground-station recording of a real car: the State stream's spacing
        hz, how = infer_control_hz([t / 1e9 for t in times])
        if hz is not None:
            meta["control_hz"] = str(hz)
            notes.append(f"metadata has no 'control_hz': {hz} Hz inferred from the State stream ({how})")
    steps = sorted(set(times))
    shutdown = steps[-1] if times.count(steps[-1]) >= 2 else None  # shutdown publishes a second State
    if cut is not None and not trunc.data_complete:
        # The cut may fall inside the last step (its tx frames before its State): keep only steps known whole.
        last = steps[-1]
        steps = steps[:-1]
        shutdown = None
        if not steps:
            raise ReplayError(f"{path}: {cut}; no complete control step before the cut")
        frames = [f for f in frames if f.t_ns < last]
        cmds = [c for c in cmds if c[0] < last]
        truth = [d for d in truth if int(d["t_ns"]) < last]
        states = [s for s in states if int(s["t_ns"]) < last]
        notes.append(f"log truncated: replaying the {len(steps)} complete steps up to t = {steps[-1] / 1e9:.3f} s")
    return ReplayLog(path, "mcap", vid, meta, frames, steps, shutdown, cmds, truth, states, cut, notes)


# --------------------------------------------------------------- capture --


def read_capture(path: str, control_hz: Optional[int] = None, commands: Optional[Sequence[tuple[str, float]]] = None,
                 scenario: Optional[str] = None, vehicle_id: str = "car0", heartbeat_hz: float = 10.0) -> ReplayLog:
    """A python-can log (candump -L .log, .asc, .blf, ...) as a ReplayLog.

    Directions come from the protocol (the agent sends only motor-controller
    commands), not from the capture's R/T flags, which say where the capture
    was taken. control_hz None: inferred from the agent's send bursts (hil.replay.period), else 200.
    Steps: a control_hz grid through the earliest agent frame; a
    received frame is fed at the first step at or after its timestamp, a
    sent frame belongs to the nearest step. Commands: as given, else
    inferred (arm at the first closed-loop request, the manoeuvre at the
    first non-zero torque), with a heartbeat every 1/heartbeat_hz as a
    capture cannot show the link."""
    import can

    try:
        reader = can.LogReader(path)
    except (ValueError, OSError, ImportError) as e:
        raise ReplayError(f"{path}: not a CAN log python-can can read ({e}); "
                          f"give an MCAP run log or a candump -L .log capture") from None
    raw = []
    cut = None
    n = 0
    try:
        for m in reader:
            n += 1
            raw.append(m)
    except Exception as e:  # a cut or damaged line: python-can raises ValueError/IndexError
        cut = f"{path}: unreadable after frame {n} ({type(e).__name__}: {e}); replaying the {n} frames before it"
    finally:
        try:
            reader.stop()
        except Exception:
            pass
    raw = [m for m in raw if not getattr(m, "is_fd", False)]
    if not raw:
        raise ReplayError(f"{path}: no CAN frames in the capture" + (f" ({cut})" if cut else ""))
    tx_t = [m.timestamp for m in raw if not m.is_error_frame and agent_sent(m.arbitration_id, m.is_extended_id)]
    hz_note = ""
    if control_hz is None:
        inferred, how = infer_control_hz(tx_t)
        hz = inferred or 200
        hz_note = (f"; control rate {hz} Hz inferred from the agent's send bursts ({how})" if inferred else
                   f"; control rate not inferable ({how}): assumed 200 Hz, give --control-hz")
    else:
        hz = int(control_hz)
    phase = 0.0
    if tx_t:
        # the agent polls at the start of its period and sends at the end: the grid goes through the
        # earliest send relative to the first one's period (over the first bursts; jitter only delays)
        ref = tx_t[0]
        res = [(t - ref) * hz - round((t - ref) * hz) for t in tx_t[:400]]
        phase = ((ref * hz + min(res)) % 1.0) / hz
        if phase * hz < 1e-3 or phase * hz > 1 - 1e-3:  # on the grid (a lockstep capture): keep k/hz exact
            phase = 0.0

    def t_of(k: int) -> float:
        return k / hz + phase

    def ns(k: int) -> int:
        return to_ns(t_of(k))

    frames: list[LoggedFrame] = []
    k_seen = []
    for m in raw:
        data = bytes(m.data or b"")
        tx = not m.is_error_frame and agent_sent(m.arbitration_id, m.is_extended_id)
        x = (m.timestamp - phase) * hz
        k = int(round(x)) if tx else int(math.ceil(x - 1e-6))
        k_seen.append(k)
        frames.append(LoggedFrame(ns(k), int(m.arbitration_id), data, "tx" if tx else "rx", bool(m.is_error_frame),
                                  bool(m.is_extended_id), bool(m.is_remote_frame), to_ns(m.timestamp)))
    # the agent stepped once before the first frame it saw (in lockstep: at t = 0, before the car spoke)
    ks = list(range(min(k_seen) - 1, max(k_seen) + 1))
    notes = [f"capture: {len(frames)} frames, steps inferred on a {hz} Hz grid"
             + (f" (phase {phase * 1e3:.3f} ms)" if phase else "") + hz_note]
    # shutdown: the capture ends with every axis asked to IDLE (Agent.shutdown's disarm frames)
    shutdown = None
    txs = [f for f in frames if f.dir == "tx"]
    if txs:
        last = txs[-1].t_ns
        burst = [f for f in txs if f.t_ns == last]
        idle = [f for f in burst if f.id & 0x1F == _SET_AXIS_STATE and f.data[:4] == struct.pack("<I", _IDLE)]
        if len(idle) == 4 and burst[-1].id & 0x1F == _SET_AXIS_STATE:
            shutdown = last
            if len(burst) == 8:  # only the disarm frames: shutdown ran between steps
                ks = [k for k in ks if ns(k) != last]
            notes.append(f"capture ends with a disarm of all axes at t = {last / 1e9:.3f} s: "
                         f"taken as the agent's shutdown")
    steps = [ns(k) for k in ks]
    hb_every = max(1, int(round(hz / heartbeat_hz)))
    cmds: list[tuple[int, str, dict]] = [(ns(k), "heartbeat", {}) for k in ks if k % hb_every == 0]
    if commands:
        extra = [(to_ns(t_of(int(round((t - phase) * hz)))), v, {}) for v, t in commands]
        notes.append("commands as given: " + ", ".join(f"{v}@{t / 1e9:.3f}" for t, v, _ in extra))
    else:
        extra = _infer_commands(txs, scenario or "circle")
        if extra:
            notes.append("commands inferred from the frames (heuristic; give --command VERB@SECONDS to override): "
                         + ", ".join(f"{v}@{t / 1e9:.3f}" for t, v, _ in extra)
                         + ("" if scenario else " (manoeuvre assumed: circle; give --scenario)"))
    notes.append(f"heartbeats assumed every {1 / heartbeat_hz:g} s (a capture cannot show the ground-station link)")
    # heartbeats first within a step, as the lockstep runner submits them
    order = {v: i for i, v in enumerate(("heartbeat", "arm"))}
    cmds = sorted(cmds + extra, key=lambda c: (c[0], order.get(c[1], 2)))
    return ReplayLog(path, "capture", vehicle_id, {"control_hz": str(hz)}, frames, steps, shutdown, cmds,
                     truncation=cut, notes=notes)


def _infer_commands(txs: list[LoggedFrame], scenario: str) -> list[tuple[int, str, dict]]:
    out = []
    arm = next((f.t_ns for f in txs if f.id & 0x1F == _SET_AXIS_STATE
                and f.data[:4] == struct.pack("<I", _CLOSED_LOOP)), None)
    if arm is not None:
        out.append((arm, "arm", {}))
        go = next((f.t_ns for f in txs if f.t_ns >= arm and f.id & 0x1F == _SET_INPUT_TORQUE
                   and struct.unpack("<f", f.data[:4])[0] != 0.0), None)
        if go is not None:
            out.append((go, scenario, {}))
    return out
