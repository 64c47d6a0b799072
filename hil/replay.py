"""`hil replay`: a logged run replayed against a fresh agent, and against the plant.

Two replays, both deterministic, so CI can demand identity:

- agent replay: the CAN frames the agent received are fed, step by step on a
  simulated clock, to a fresh `vehicle_agent.loop.Agent` built as the lockstep
  runner builds it, with the logged ground-station commands at their steps;
  the frames it sends are compared with the logged ones. Same code and
  parameters -> byte-identical; a changed controller -> the first diverging
  frame and the torque deltas.
- plant replay: the virtual car (plant + ODrive and IMU emulators) is driven
  by the logged transmitted frames from the logged initial state and its
  trajectory compared with the logged truth within stated tolerances; the
  emulators' own output is compared with the frames the agent received.
- optionally (`--closed-loop`), the run is flown again from its metadata
  with the replay's agent, and the report table's deltas are printed.

Sources sit behind one small interface (`ReplayLog`, made by `open_log`): an
MCAP run log (hil run / LockstepRun), or a raw CAN capture that python-can's
`can.LogReader` reads (candump `-L` `.log`, and its other formats). A capture
has no truth, no commands and no step times: steps are inferred from the
agent's transmit bursts on a control-rate grid, commands from the frames (or
given), and what cannot be checked is said so.

Bad input (not a log, truncated, missing channels) is a `ReplayError` with a
message, never a traceback.
"""
from __future__ import annotations

import argparse
import ast
import json
import math
import os
import struct
import sys
import tempfile
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional, Sequence

REGENERATE_HINT = "if this change is intended, run python tests/data/regenerate.py (and commit the new golden logs)"

# ODrive CANSimple command ids the agent (not the controller) sends; with the
# project's DRIFT_ESTOP these tell a capture's directions apart.
# Estop, Set_Axis_State, Set_Controller_Mode, Set_Input_Torque, Clear_Errors
_AGENT_CMDS = frozenset({0x02, 0x07, 0x0B, 0x0E, 0x18})
_SET_INPUT_TORQUE = 0x0E
_SET_AXIS_STATE = 0x07
_CLOSED_LOOP = 8
_IDLE = 1
STATE_KEYS = ("X", "Y", "psi", "u", "v", "r")


class ReplayError(Exception):
    """The input cannot be replayed (not a log, cut before any complete step, missing channels, bad option)."""


# ============================================================== sources ==

@dataclass(frozen=True)
class LoggedFrame:
    """One CAN frame as the agent saw it: dir 'rx' (received) or 'tx' (sent), at a control step's t_ns."""

    t_ns: int
    id: int
    data: bytes
    dir: str
    err: bool = False
    ext: bool = False
    rtr: bool = False
    t_raw_ns: Optional[int] = None  # a capture's own timestamp, when the step time was inferred

    @property
    def key(self) -> tuple:
        return (self.id, self.data, self.err, self.ext, self.rtr)


@dataclass
class ReplayLog:
    """What a replay needs from any source; every time is the agent's step time in ns.

    steps: times at which the agent ran a control period (in order);
    shutdown_ns: the time Agent.shutdown() ran (None: it never did, e.g. a
    stalled agent or a cut log); commands: (t_ns, verb, args) in submission
    order; truth: hil/<vid>/truth samples (empty for a capture)."""

    path: str
    kind: str  # "mcap" | "capture"
    vehicle_id: str
    meta: dict[str, str]
    frames: list[LoggedFrame]
    steps: list[int]
    shutdown_ns: Optional[int]
    commands: list[tuple[int, str, dict]]
    truth: list[dict] = field(default_factory=list)
    states: list[dict] = field(default_factory=list)
    truncation: Optional[str] = None
    notes: list[str] = field(default_factory=list)

    def frames_by_step(self, direction: str) -> dict[int, list[LoggedFrame]]:
        out: dict[int, list[LoggedFrame]] = defaultdict(list)
        for f in self.frames:
            if f.dir == direction:
                out[f.t_ns].append(f)
        return out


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
    return read_capture(path, control_hz=control_hz or 200, commands=commands, scenario=scenario,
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

def agent_sent(aid: int, ext: bool = False) -> bool:
    """True for frames only the agent sends (commands to the motor controllers), by id."""
    return not ext and aid <= 0x7FF and (aid >> 5) < 0x04 and (aid & 0x1F) in _AGENT_CMDS


def read_capture(path: str, control_hz: int = 200, commands: Optional[Sequence[tuple[str, float]]] = None,
                 scenario: Optional[str] = None, vehicle_id: str = "car0", heartbeat_hz: float = 10.0) -> ReplayLog:
    """A python-can log (candump -L .log, .asc, .blf, ...) as a ReplayLog.

    Directions come from the protocol (the agent sends only motor-controller
    commands), not from the capture's R/T flags, which say where the capture
    was taken. Steps: a control_hz grid through the earliest agent frame; a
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
    hz = int(control_hz)
    tx_t = [m.timestamp for m in raw if not m.is_error_frame and agent_sent(m.arbitration_id, m.is_extended_id)]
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
        return int(round(t_of(k) * 1e9))

    frames: list[LoggedFrame] = []
    k_seen = []
    for m in raw:
        data = bytes(m.data or b"")
        tx = not m.is_error_frame and agent_sent(m.arbitration_id, m.is_extended_id)
        x = (m.timestamp - phase) * hz
        k = int(round(x)) if tx else int(math.ceil(x - 1e-6))
        k_seen.append(k)
        frames.append(LoggedFrame(ns(k), int(m.arbitration_id), data, "tx" if tx else "rx", bool(m.is_error_frame),
                                  bool(m.is_extended_id), bool(m.is_remote_frame), int(round(m.timestamp * 1e9))))
    # the agent stepped once before the first frame it saw (in lockstep: at t = 0, before the car spoke)
    ks = list(range(min(k_seen) - 1, max(k_seen) + 1))
    notes = [f"capture: {len(frames)} frames, steps inferred on a {hz} Hz grid"
             + (f" (phase {phase * 1e3:.3f} ms)" if phase else "")]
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
        extra = [(int(round(t_of(int(round((t - phase) * hz))) * 1e9)), v, {}) for v, t in commands]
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


# ========================================================= agent replay ==

@dataclass
class ReplayOptions:
    """What the agent is built with; None means: from the log's metadata (else the lockstep default).

    controller_file / controller_overrides are the hook for replaying a
    changed controller: overrides are deep-merged into the parameter file,
    e.g. {"circle": {"gains": {"kp_r": 0.7}}} or {"controller": {"slew": 2.0}}."""

    controller_file: Optional[str] = None
    controller_overrides: Optional[dict] = None
    estimator: Optional[str] = None
    control_hz: Optional[int] = None
    plan_overrides: Optional[dict] = None
    safety_file: Optional[str] = None
    controller: Optional[str] = None  # "robust" | "paper"


@dataclass
class FrameDiff:
    t_ns: int
    index: int  # position among the step's sent frames
    logged: Optional[LoggedFrame]
    replayed: Optional[LoggedFrame]


@dataclass
class AgentReplayResult:
    path: str
    steps: int
    logged_frames: int
    replayed_frames: int
    differing_frames: int
    first: Optional[FrameDiff]
    torque_rms_diff: list[float]  # per wheel FL..RR, motor N m, over steps where both sent a torque
    torque_max_diff: list[float]
    torque_steps_missing: int  # steps with a torque frame on one side only
    state_diff: dict  # first step where phase / safety state differ, max |beta_est| difference
    config: dict
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return self.differing_frames == 0 and self.logged_frames == self.replayed_frames

    def format(self) -> str:
        L = [f"agent replay of {self.path}: {self.steps} control steps, "
             f"{self.logged_frames} logged / {self.replayed_frames} replayed sent frames"]
        L.append("  agent: " + ", ".join(f"{k}={v}" for k, v in self.config.items()))
        L += [f"  note: {n}" for n in self.notes]
        if self.identical:
            L.append("  PASS: every sent frame identical")
            return "\n".join(L)
        L.append(f"  FAIL: {self.differing_frames} sent frames differ")
        f = self.first
        if f is not None:
            L.append(f"  first diverging frame: t = {f.t_ns / 1e9:.3f} s, frame #{f.index} of the step")
            for side, fr in (("logged  ", f.logged), ("replayed", f.replayed)):
                L.append(f"    {side}: {describe_frame(fr)}")
        w = ("FL", "FR", "RL", "RR")
        L.append("  torque command difference (motor N m):  " + "  ".join(
            f"{w[i]} rms {self.torque_rms_diff[i]:.4f} max {self.torque_max_diff[i]:.4f}" for i in range(4)))
        if self.torque_steps_missing:
            L.append(f"  steps with a torque frame on one side only: {self.torque_steps_missing}")
        sd = self.state_diff
        for k in ("phase", "safety_state"):
            if sd.get(k):
                t, a, b = sd[k]
                L.append(f"  {k} first differs at t = {t / 1e9:.3f} s: logged {a!r}, replayed {b!r}")
        if sd.get("beta_est_max_diff") is not None:
            L.append(f"  max |beta_est difference|: {math.degrees(sd['beta_est_max_diff']):.4f} deg")
        return "\n".join(L)


def describe_frame(f: Optional[LoggedFrame]) -> str:
    """'0x00E Axis0_Set_Input_Torque [8] 0000803e00000000 SetInputTorque(node_id=0, torque_nm=0.25)'."""
    if f is None:
        return "(none)"
    from protocol import can_frames

    if f.err:
        return "error frame"
    name = can_frames.id_map().get(f.id, "unknown id")
    try:
        dec = repr(can_frames.decode(f.id, f.data))
    except Exception as e:  # FrameError or a bad node config: say why
        dec = f"undecodable ({e})"
    return f"0x{f.id:03X} {name} [{len(f.data)}] {f.data.hex()} {dec}"


def _meta_int(meta: dict, key: str, default: int) -> int:
    try:
        return int(float(meta[key]))
    except (KeyError, ValueError):
        return default


def _meta_literal(meta: dict, key: str):
    """A metadata value written as JSON or as str() of a Python literal (RunLog writes str(v))."""
    s = meta.get(key)
    if s is None:
        return None
    for parse in (json.loads, ast.literal_eval):
        try:
            return parse(s)
        except (ValueError, SyntaxError, TypeError):
            continue
    raise ReplayError(f"metadata {key!r}: cannot parse {s!r}")


def _deep_merge(base: dict, over: dict, where: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict):
            b = out.get(k, {})
            if not isinstance(b, dict):
                raise ReplayError(f"controller override {where}{k}: not a table in the parameter file")
            out[k] = _deep_merge(b, v, f"{where}{k}.")
        else:
            out[k] = v
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ReplayError(f"controller override value {v!r}: not a TOML scalar or array")


def dump_toml(d: dict) -> str:
    """A parameter-file dict as TOML (tables of scalars and arrays: all controller_params.toml holds)."""
    lines: list[str] = []

    def table(prefix: str, t: dict) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{json.dumps(k) if not k.replace('_', '').replace('-', '').isalnum() else k} = "
                         f"{_toml_value(v)}")
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", d)
    return "\n".join(lines) + "\n"


def _controller_file(opts: ReplayOptions) -> tuple[Optional[str], Optional[str]]:
    """(path for AgentConfig.controller_file, temp file to delete afterwards)."""
    if not opts.controller_overrides:
        return opts.controller_file, None
    from vehicle_agent import manoeuvres

    try:
        base = manoeuvres.load_params_file(opts.controller_file)
    except manoeuvres.ParamsError as e:
        raise ReplayError(str(e)) from None
    merged = _deep_merge(base, opts.controller_overrides)
    fd, tmp = tempfile.mkstemp(prefix="replay-controller-", suffix=".toml")
    with os.fdopen(fd, "w") as f:
        f.write(dump_toml(merged))
    return tmp, tmp


def agent_config(log: ReplayLog, opts: ReplayOptions) -> tuple[dict, list[str]]:
    """The agent's settings: options, else the log's metadata, else the lockstep defaults (noted)."""
    meta, notes = log.meta, []

    def pick(key, opt, default, conv):
        if opt is not None:
            return opt
        if key in meta:
            return conv(meta[key])
        if log.kind == "mcap":
            notes.append(f"metadata has no {key!r}: assumed {default!r}")
        return default

    cfg = {
        "control_hz": pick("control_hz", opts.control_hz, 200, lambda s: int(float(s))),
        "estimator": pick("estimator", opts.estimator, "ukf", str),
        # logs older than issue 12 have no "controller" key: they were flown with the paper's law; a CAN
        # capture has no metadata at all and comes from the agent's default
        "controller": pick("controller", opts.controller, "paper" if log.kind == "mcap" else "robust", str),
        "plan_overrides": opts.plan_overrides if opts.plan_overrides is not None else (
            _meta_literal(meta, "plan_overrides") or {}),
    }
    if opts.plan_overrides is None and "plan_overrides" not in meta and log.kind == "mcap":
        notes.append("metadata has no 'plan_overrides': assumed none")
    if not isinstance(cfg["plan_overrides"], dict):
        raise ReplayError(f"plan_overrides must be a table, got {cfg['plan_overrides']!r}")
    if opts.controller_file:
        cfg["controller_file"] = opts.controller_file
    if opts.controller_overrides:
        cfg["controller_overrides"] = json.dumps(opts.controller_overrides, separators=(",", ":"))
    return cfg, notes


def _profile(log: ReplayLog):
    """The agent's vehicle profile named in the metadata (LockstepRun writes RunConfig.params.name)."""
    from vehicle_agent.params import SIM, profile

    name = log.meta.get("profile")
    if name is None:
        return SIM
    if "profile_params" in log.meta:  # a profile file's car: rebuilt from its fields, the file may be gone
        from vehicle_agent.params import PROFILES, with_overrides

        try:
            fields = json.loads(log.meta["profile_params"])
            base = PROFILES.get(name, SIM)
            return with_overrides(base.with_(name=name), fields)
        except ValueError as e:
            raise ReplayError(f"metadata profile_params: {e}") from None
    try:
        return profile(name)
    except ValueError as e:
        raise ReplayError(f"metadata profile: {e}") from None


def agent_replay(log: ReplayLog, opts: Optional[ReplayOptions] = None) -> AgentReplayResult:
    """Feed the logged received frames and commands to a fresh agent; compare what it sends."""
    import can

    from hil.can_lockstep import LockstepLink
    from vehicle_agent.can_io import CanIO
    from vehicle_agent.clock import SimClock
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.manoeuvres import ParamsError
    from vehicle_agent.odrive_driver import ODriveDriver

    opts = opts or ReplayOptions()
    cfg, notes = agent_config(log, opts)
    notes = list(log.notes) + notes
    if log.truncation:
        notes.insert(0, log.truncation)
    p = _profile(log)
    hz = cfg["control_hz"]
    chan = f"replay-agent-{id(log)}-{os.getpid()}"
    agent_bus = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    feeder = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    sent: dict[int, list[LoggedFrame]] = defaultdict(list)

    def tap(t: float, aid: int, data: bytes, d: str, err: bool) -> None:
        if d == "tx":
            sent[int(round(t * 1e9))].append(LoggedFrame(int(round(t * 1e9)), aid, bytes(data), "tx", err))

    published: list = []
    cfile, tmp = _controller_file(opts)
    try:
        driver = ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir, wheel_tau_max=p.tau_max)
        io = CanIO(agent_bus, driver, tap=tap)
        link = LockstepLink(published.append)
        step_set = set(log.steps)
        times = sorted(step_set | ({log.shutdown_ns} if log.shutdown_ns is not None else set()))
        clock = SimClock(min(0.0, times[0] / 1e9))  # the lockstep runner's clock starts at 0
        try:
            agent = Agent(AgentConfig(vehicle_id=log.vehicle_id, control_hz=hz, params=p, estimator=cfg["estimator"],
                                      controller=cfg["controller"],
                                      plan_overrides=tuple(cfg["plan_overrides"].items()), controller_file=cfile,
                                      safety_file=opts.safety_file), io, link, clock)
        except (ParamsError, ValueError, TypeError, KeyError) as e:
            raise ReplayError(f"cannot build the agent with these parameters: {e}") from None
        rx = log.frames_by_step("rx")
        cmds: dict[int, list[tuple[str, dict]]] = defaultdict(list)
        for t_ns, verb, args in log.commands:
            cmds[t_ns].append((verb, args))
        for t_ns in times:
            t = _step_time(t_ns, hz)
            clock.advance_to(max(t, clock.t))
            for f in rx.get(t_ns, ()):
                feeder.send(can.Message(arbitration_id=f.id, data=f.data, is_extended_id=f.ext,
                                        is_error_frame=f.err, is_remote_frame=f.rtr,
                                        dlc=len(f.data) if not f.rtr else 0))
            for verb, args in cmds.get(t_ns, ()):
                link.submit(verb, t, args)
            if t_ns in step_set:
                agent.step()
            if t_ns == log.shutdown_ns:
                agent.shutdown()
            while feeder.recv(timeout=0.0) is not None:  # the agent's frames also land here: drop them
                pass
    finally:
        if tmp:
            os.unlink(tmp)
        agent_bus.shutdown()
        feeder.shutdown()
    replayed_states = [m for m in published if type(m).__name__ == "State"]
    refused = [f"{v}: {why}" for v, ok, why in link.replies if not ok]
    if refused:
        notes.append(f"the replayed agent refused {len(refused)} command(s): " + "; ".join(refused[:3]))
    return _compare_agent(log, sent, replayed_states, cfg, notes)


def _step_time(t_ns: int, hz: int) -> float:
    """The float the lockstep runner used for this step (k / control_hz), so the agent sees the same times."""
    k = round(t_ns * hz / 1e9)
    t = k / hz
    return t if int(round(t * 1e9)) == t_ns else t_ns / 1e9


def _torques(frames: dict[int, list[LoggedFrame]], times: list[int]) -> "Any":
    import numpy as np

    out = np.full((len(times), 4), np.nan)
    for i, t in enumerate(times):
        for f in frames.get(t, ()):
            if not f.err and f.id & 0x1F == _SET_INPUT_TORQUE and (f.id >> 5) < 4 and len(f.data) >= 4:
                out[i, f.id >> 5] = struct.unpack("<f", f.data[:4])[0]
    return out


def _compare_agent(log: ReplayLog, sent: dict, replayed_states: list, cfg: dict, notes: list) -> AgentReplayResult:
    import numpy as np

    logged = log.frames_by_step("tx")
    times = sorted(set(log.steps) | set(logged) | set(sent))
    n_diff = 0
    first = None
    for t in times:
        a, b = logged.get(t, []), sent.get(t, [])
        for i in range(max(len(a), len(b))):
            fa = a[i] if i < len(a) else None
            fb = b[i] if i < len(b) else None
            if fa is None or fb is None or fa.key != fb.key:
                n_diff += 1
                if first is None:
                    first = FrameDiff(t, i, fa, fb)
    ta, tb = _torques(logged, times), _torques(sent, times)
    both = np.isfinite(ta) & np.isfinite(tb)
    d = np.where(both, ta - tb, 0.0)
    cnt = np.maximum(both.sum(axis=0), 1)
    rms = np.sqrt((d ** 2).sum(axis=0) / cnt).tolist()
    mx = np.abs(d).max(axis=0).tolist() if len(times) else [0.0] * 4
    missing = int((np.isfinite(ta) != np.isfinite(tb)).any(axis=1).sum())
    return AgentReplayResult(log.path, len(log.steps), sum(map(len, logged.values())),
                             sum(map(len, sent.values())), n_diff, first, rms, mx, missing,
                             _compare_states(log.states, replayed_states), cfg, notes)


def _compare_states(logged: list[dict], replayed: list) -> dict:
    out: dict = {"phase": None, "safety_state": None, "beta_est_max_diff": None}
    if not logged:
        return out
    bmax = None
    for a, b in zip(logged, replayed):
        for k in ("phase", "safety_state"):
            if out[k] is None and a.get(k) != getattr(b, k):
                out[k] = (int(a["t_ns"]), a.get(k), getattr(b, k))
        x, y = a.get("beta_est"), b.beta_est
        if x is not None and y is not None:
            bmax = max(bmax or 0.0, abs(x - y))
    out["beta_est_max_diff"] = bmax
    return out


# ========================================================= plant replay ==

# Why these: the replay runs the same double-precision code on the same
# frames, so a healthy replay is exactly 0. The open-loop plant (a drift is
# unstable without its controller) amplifies differences: over the
# figure-eight golden log a relative change of mu of 1e-12 moves X by 9e-9 m,
# 1e-9 by 9e-6 m, 1e-6 by 9e-3 m (gain ~1e4). So 1e-3 sits ~8 orders above
# what last-bit differences of another libm/numpy build can do, and still
# flags a model change of ~1e-7 relative. Torques follow the (replayed,
# identical) commands through the motor lag alone, so they get tighter bounds.
DEFAULT_TOLERANCES = {"X": 1e-3, "Y": 1e-3, "psi": 1e-3, "u": 1e-3, "v": 1e-3, "r": 1e-3, "tau": 1e-4,
                      "tau_cmd": 1e-6}
_UNITS = {"X": "m", "Y": "m", "psi": "rad", "u": "m/s", "v": "m/s", "r": "rad/s", "tau": "N m", "tau_cmd": "N m"}


@dataclass
class PlantReplayResult:
    path: str
    samples: int
    errors: dict[str, tuple[float, int]]  # quantity -> (max abs error, t_ns where it occurs)
    tolerances: dict[str, float]
    feedback_compared: int
    feedback_identical: int
    first_feedback_diff: Optional[tuple[int, LoggedFrame, LoggedFrame]]  # (t_ns, logged, replayed)
    encoder_vel_rms_diff: Optional[float]  # turns/s, logged vs replayed encoder estimates
    final_state: dict[str, float]
    has_truth: bool
    faults: list[str]
    notes: list[str] = field(default_factory=list)

    @property
    def within_tolerance(self) -> bool:
        return all(e <= self.tolerances[k] for k, (e, _) in self.errors.items())

    @property
    def passed(self) -> bool:
        return self.has_truth and self.within_tolerance

    def format(self) -> str:
        L = [f"plant replay of {self.path}: {self.samples} control steps"
             + (f", faults replayed on the plant: {', '.join(self.faults)}" if self.faults else "")]
        L += [f"  note: {n}" for n in self.notes]
        if self.has_truth:
            L.append(f"  {'quantity':<10}{'max |error|':>14}{'tolerance':>12}  at t [s]")
            for k, (e, t) in self.errors.items():
                flag = "" if e <= self.tolerances[k] else "   <-- exceeds"
                at = f"{t / 1e9:8.3f}" if e > 0 else "       -"
                L.append(f"  {k + ' [' + _UNITS[k] + ']':<14}{e:>10.3g}{self.tolerances[k]:>12.3g}  {at}{flag}")
        else:
            L.append("  no truth in this source: the trajectory cannot be checked; final plant state "
                     + ", ".join(f"{k}={v:.3f}" for k, v in self.final_state.items()))
        if self.feedback_compared:
            L.append(f"  received frames reproduced (emulators, and third nodes of replayed faults): "
                     f"{self.feedback_identical}/{self.feedback_compared}"
                     + (f"; encoder velocity rms difference {self.encoder_vel_rms_diff:.3g} turns/s"
                        if self.encoder_vel_rms_diff is not None else ""))
            if self.first_feedback_diff:
                t, a, b = self.first_feedback_diff
                L.append(f"    first difference at t = {t / 1e9:.3f} s:")
                L.append(f"      logged  : {describe_frame(a)}")
                L.append(f"      replayed: {describe_frame(b)}")
        if self.has_truth:
            L.append("  PASS: trajectory within tolerances" if self.within_tolerance
                     else "  FAIL: trajectory outside tolerances")
        return "\n".join(L)


class _FaultShim:
    """The parts of a LockstepRun that hil.faults.FaultInjector touches, for a plant replay.

    Plant-side faults act on the replayed car; bus-side ones (a third node's
    e-stop or fuzz frames) get a real third member on the replay's channel,
    so they reach the car at the plant steps they did in the run (the log has
    them only at the agent's next poll); agent- and link-side ones change
    nothing here (their effect is in the logged commands and frames)."""

    def __init__(self, car, bus, cc, log: ReplayLog):
        from types import SimpleNamespace

        from vehicle_agent.odrive_driver import ODriveDriver

        p = _profile(log)
        self.car = car
        self.agent_bus = bus  # the channel a third member joins
        self.rc = SimpleNamespace(bus_interface="lockstep", bus_channel=getattr(bus, "_chan", None),
                                  plant_hz=cc.plant_hz, seed=cc.seed)
        self.io = SimpleNamespace(driver=ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir,
                                                      wheel_tau_max=p.tau_max))
        self.heartbeat = True
        self.agent_alive = True
        self.link = SimpleNamespace(submit=lambda *a, **k: None)


def _parse_faults(meta: dict) -> list:
    """Faults from metadata 'faults': 'link-loss@6 motor-error:RL@7' (LockstepRun writes str(Fault)s)."""
    from hil.faults import parse_fault

    s = meta.get("faults") or ""
    try:
        return [parse_fault(x) for x in s.replace(",", " ").split()]
    except ValueError as e:
        raise ReplayError(f"metadata 'faults' {s!r}: {e}") from None


def plant_config(log: ReplayLog, seed: Optional[int] = None):
    from .imu_emu import ImuEmuConfig
    from .virtual_car import CarConfig

    from vehicle_agent.params import with_overrides

    meta = log.meta
    kw = {}
    if "plant" in meta:  # the --plant overrides (JSON), which include the old plant_mu / plant_C_alpha
        try:
            kw = json.loads(meta["plant"])
        except ValueError as e:
            raise ReplayError(f"metadata plant: {e}") from None
    else:
        for key, attr in (("plant_mu", "mu"), ("plant_C_alpha", "C_alpha")):
            if key in meta:
                kw[attr] = float(meta[key])
    base = _profile(log)
    try:
        params = with_overrides(base, kw)
    except ValueError as e:
        raise ReplayError(f"metadata plant: {e}") from None
    try:
        imu = ImuEmuConfig.mode(meta.get("imu", "default"), float(meta.get("imu_latency_s", 0.0)))
    except ValueError as e:
        raise ReplayError(f"metadata imu: {e}") from None
    return CarConfig(params=params, plant_hz=_meta_int(meta, "plant_hz", 1000),
                     seed=seed if seed is not None else _meta_int(meta, "seed", 0), imu=imu)


def plant_replay(log: ReplayLog, tolerances: Optional[dict] = None, seed: Optional[int] = None,
                 car_config=None) -> PlantReplayResult:
    """Drive the virtual car with the logged sent frames from the logged initial state; compare with truth."""
    import can
    import numpy as np

    from vehicle_agent import model

    from .faults import FaultInjector
    from .virtual_car import VirtualCar

    tol = dict(DEFAULT_TOLERANCES)
    if tolerances:
        unknown = set(tolerances) - set(tol)
        if unknown:
            raise ReplayError(f"unknown tolerance keys {sorted(unknown)}; known: {', '.join(tol)}")
        tol.update(tolerances)
    notes = []
    if log.truncation:
        notes.append(log.truncation)
    cc = car_config or plant_config(log, seed)
    hz = _meta_int(log.meta, "control_hz", 200)
    if cc.plant_hz % hz:
        raise ReplayError(f"plant rate {cc.plant_hz} Hz is not a multiple of the control rate {hz} Hz")
    n_sub = cc.plant_hz // hz
    truth = {int(d["t_ns"]): d for d in log.truth}
    if log.truth:
        times = sorted(truth)
    else:
        times = list(log.steps)
        if log.shutdown_ns is not None and log.shutdown_ns not in times:
            times.append(log.shutdown_ns)
        times.sort()
    if not times:
        raise ReplayError(f"{log.path}: no control steps to replay")
    chan = f"replay-plant-{id(log)}-{os.getpid()}"
    car_bus = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    feeder = can.Bus(interface="lockstep", channel=chan, receive_own_messages=False)
    t0 = times[0] / 1e9
    inj = None
    try:
        car = VirtualCar(cc, car_bus, t0=t0)
        if log.truth:
            d = truth[times[0]]
            x0 = [float(d[k]) for k in STATE_KEYS] + [float(v) for v in d["tau"]]
            if len(x0) != model.N_STATE:
                raise ReplayError(f"truth has {len(x0)} states, the plant {model.N_STATE}")
            car.plant.x = x0
            car.plant.t = t0
        faults = _parse_faults(log.meta)
        inj = FaultInjector(_FaultShim(car, feeder, cc, log), faults)
        # what reaches the car: the agent's frames (a third node's come from the fault injector, on time)
        to_car = log.frames_by_step("tx")
        err = {k: (0.0, times[0]) for k in tol}
        produced: list[LoggedFrame] = []
        dt_p = 1.0 / cc.plant_hz
        for i, t_ns in enumerate(times):
            t = _step_time(t_ns, hz)
            try:
                inj.on_control(t)
            except (NotImplementedError, AttributeError, RuntimeError) as e:
                raise ReplayError(f"a logged fault cannot be replayed on the plant: {e}") from None
            for f in to_car.get(t_ns, ()):
                feeder.send(can.Message(arbitration_id=f.id, data=f.data, is_extended_id=f.ext,
                                        is_remote_frame=f.rtr, dlc=len(f.data) if not f.rtr else 0))
            d = truth.get(t_ns)
            if d is not None:
                x = car.plant.x
                vals = {k: abs(x[j] - float(d[k])) for j, k in enumerate(STATE_KEYS)}
                vals["psi"] = abs(math.remainder(x[2] - float(d["psi"]), 2 * math.pi))
                vals["tau"] = max(abs(x[6 + w] - float(d["tau"][w])) for w in range(4))
                vals["tau_cmd"] = max(abs(car.tau_cmd[w] - float(d["tau_cmd"][w])) for w in range(4))
                for k, v in vals.items():
                    if not v <= err[k][0]:  # NaN counts as an error
                        err[k] = (v if math.isfinite(v) else math.inf, t_ns)
            if i == len(times) - 1:
                break  # the last logged sample is before the plant's last steps
            for j in range(n_sub):
                try:
                    inj.on_plant(t + j * dt_p)
                except (NotImplementedError, AttributeError, RuntimeError) as e:
                    raise ReplayError(f"a logged fault cannot be replayed on the plant: {e}") from None
                car.step()
            nxt = times[i + 1]
            while True:
                m = feeder.recv(timeout=0.0)
                if m is None:
                    break
                produced.append(LoggedFrame(nxt, m.arbitration_id, bytes(m.data), "rx", bool(m.is_error_frame),
                                            bool(m.is_extended_id), bool(m.is_remote_frame)))
        x = car.plant.x
        final = {k: x[j] for j, k in enumerate(STATE_KEYS)}
    finally:
        if inj is not None and hasattr(inj, "close"):
            inj.close()
        car_bus.shutdown()
        feeder.shutdown()
    fb = _compare_feedback(log, produced)
    return PlantReplayResult(log.path, len(times), err if log.truth else {}, tol, *fb, final_state=final,
                             has_truth=bool(log.truth), faults=[str(f) for f in faults], notes=notes)


def _compare_feedback(log: ReplayLog, produced: list[LoggedFrame]):
    """Pair the k-th logged and replayed frame of each id (frames the car sends); count identical payloads."""
    logged = [f for f in log.frames if f.dir == "rx" and not f.err and not agent_sent(f.id, f.ext)]
    if not logged:
        return 0, 0, None, None
    last = max(f.t_ns for f in logged)
    by_id_a: dict[int, list[LoggedFrame]] = defaultdict(list)
    by_id_b: dict[int, list[LoggedFrame]] = defaultdict(list)
    for f in logged:
        by_id_a[f.id].append(f)
    for f in produced:
        if f.t_ns <= last:
            by_id_b[f.id].append(f)
    n = same = 0
    first = None
    dv = []
    for aid, a in by_id_a.items():
        b = by_id_b.get(aid, [])
        for i, fa in enumerate(a):
            fb = b[i] if i < len(b) else None
            n += 1
            if fb is not None and fa.data == fb.data:
                same += 1
            elif first is None or fa.t_ns < first[0]:
                first = (fa.t_ns, fa, fb)
            if fb is not None and aid & 0x1F == 0x09 and len(fa.data) == 8 and len(fb.data) == 8:
                d = struct.unpack("<f", fa.data[4:])[0] - struct.unpack("<f", fb.data[4:])[0]
                if math.isfinite(d):  # a fuzzing node's frames may carry NaN
                    dv.append(d)
    rms = math.sqrt(sum(x * x for x in dv) / len(dv)) if dv else None
    return n, same, first, rms


# ==================================================== closed-loop rerun ==

@dataclass
class ClosedLoopResult:
    """The logged run flown again with the replay's agent options (same seed, faults, commands' times)."""

    path: str
    out: str
    logged: dict  # hil.report tables (metrics.table + estimator errors)
    rerun: dict
    truth_first_diff_ns: Optional[int]  # first truth sample that differs from the log (None: identical)
    window_s: float

    def format(self) -> str:
        L = [f"closed-loop rerun of {self.path} (same seed and faults, the replay's agent) -> {self.out}"]
        t = self.truth_first_diff_ns
        L.append("  truth identical to the log" if t is None else f"  truth first differs at t = {t / 1e9:.3f} s")
        L.append(f"  hold phases after a {self.window_s:g} s settling window:")
        L.append(f"  {'metric':<22}{'logged':>10}{'rerun':>10}{'delta':>10}")
        rows = [("yaw rate rmse [rad/s]", "yaw_rate_rmse"), ("yaw rate max [rad/s]", "yaw_rate_max"),
                ("sideslip rmse [deg]", "beta_rmse_deg"), ("sideslip max [deg]", "beta_max_deg"),
                ("velocity rmse [m/s]", "u_rmse"), ("velocity max [m/s]", "u_max")]
        for name, k in rows:
            a, b = self.logged.get(k), self.rerun.get(k)
            if a is not None and b is not None:
                L.append(f"  {name:<22}{a:>10.4f}{b:>10.4f}{b - a:>+10.4f}")
        for i, w in enumerate(("FL", "FR", "RL", "RR")):
            a, b = self.logged["torque_rmse"][i], self.rerun["torque_rmse"][i]
            L.append(f"  {'torque rmse ' + w + ' [N m]':<22}{a:>10.4f}{b:>10.4f}{b - a:>+10.4f}")
        return "\n".join(L)


def run_config_from_log(log: ReplayLog, opts: Optional[ReplayOptions] = None):
    """The RunConfig that made an MCAP log, from its metadata and its commands' times."""
    from .can_lockstep import RunConfig

    if log.kind != "mcap" or not log.truth:
        raise ReplayError("a closed-loop rerun needs an MCAP run log with truth (hil run / LockstepRun)")
    meta = log.meta
    missing = [k for k in ("scenario", "seed") if k not in meta]
    if missing:
        raise ReplayError(f"a closed-loop rerun needs the metadata keys {missing}")
    cfg, _ = agent_config(log, opts or ReplayOptions())
    cc = plant_config(log)
    p = _profile(log)
    first = {}
    hb = []
    for t, v, _ in log.commands:
        first.setdefault(v, t)
        if v == "heartbeat":
            hb.append(t)
    scen = meta["scenario"]
    if "arm" not in first or scen not in first:
        raise ReplayError(f"the log has no arm / {scen} command: cannot tell when the run armed and started")
    hb_hz = 1e9 / (hb[1] - hb[0]) if len(hb) > 1 else 10.0
    return RunConfig(scenario=scen, seed=int(meta["seed"]), vehicle_id=log.vehicle_id,
                     control_hz=cfg["control_hz"], plant_hz=cc.plant_hz, imu=meta.get("imu", "default"),
                     imu_latency_s=float(meta.get("imu_latency_s", 0.0)), params=p,
                     plant_params=cc.params if cc.params != p else None, estimator=cfg["estimator"],
                     controller=cfg["controller"],
                     heartbeat_hz=hb_hz, arm_at=first["arm"] / 1e9, start_at=first[scen] / 1e9,
                     faults=_parse_faults(meta), plan_overrides=dict(cfg["plan_overrides"]))


def closed_loop_rerun(log: ReplayLog, opts: Optional[ReplayOptions] = None, out: Optional[str] = None,
                      window_s: float = 1.0) -> ClosedLoopResult:
    """Fly the logged run again, closed loop, with the replay's agent (e.g. a changed controller).

    RunConfig has no controller file, so the runner's agent is swapped for
    one built with the replay's options before the run starts."""
    from vehicle_agent.loop import Agent, AgentConfig
    from vehicle_agent.manoeuvres import ParamsError

    from . import report as rep
    from .can_lockstep import LockstepRun

    opts = opts or ReplayOptions()
    rc = run_config_from_log(log, opts)
    cfg, _ = agent_config(log, opts)
    if not out:
        fd, out = tempfile.mkstemp(prefix="replay-rerun-", suffix=".mcap")
        os.close(fd)
    cfile, tmp = _controller_file(opts)
    try:
        run = LockstepRun(rc, out=out)
        try:
            run.agent = Agent(AgentConfig(vehicle_id=rc.vehicle_id, control_hz=rc.control_hz, params=rc.params,
                                          estimator=rc.estimator, controller=rc.controller,
                                          plan_overrides=tuple(rc.plan_overrides.items()),
                                          controller_file=cfile, safety_file=opts.safety_file),
                              run.io, run.link, run.clock)
        except (ParamsError, ValueError, TypeError, KeyError) as e:
            run.log.close()
            raise ReplayError(f"cannot build the agent with these parameters: {e}") from None
        # same length as the logged run: the tail absorbs any change of the plan's duration
        plan = run.agent.plans[rc.scenario]
        n_log = len(log.truth)
        run.rc = rc.__class__(**{**rc.__dict__, "tail_s": n_log / rc.control_hz - rc.start_at
                                 - sum(sg.duration for sg in plan.segments)})
        run.run()
    finally:
        if tmp:
            os.unlink(tmp)
    new = read_mcap(out, log.vehicle_id)
    diff = next((int(a["t_ns"]) for a, b in zip(log.truth, new.truth)
                 if any(a[k] != b[k] for k in (*STATE_KEYS, "tau"))), None)
    try:
        tabs = [rep.report(pth, window_s=window_s, vehicle_id=log.vehicle_id)[1] for pth in (log.path, out)]
    except ValueError as e:
        raise ReplayError(f"closed-loop rerun written to {out}, but no table: {e} (try a shorter --window)") from None
    return ClosedLoopResult(log.path, out, tabs[0], tabs[1], diff, window_s)


# ===================================================== capture checks ==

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


# ================================================================= CLI ==

def _parse_set(items: Iterable[str]) -> dict:
    """['circle.gains.kp_r=0.7'] -> {'circle': {'gains': {'kp_r': 0.7}}} (values are TOML values)."""
    import tomllib

    out: dict = {}
    for s in items:
        key, sep, val = s.partition("=")
        if not sep or not key.strip():
            raise ReplayError(f"--set {s!r}: expected TABLE.KEY=VALUE, e.g. circle.gains.kp_r=0.7")
        try:
            v = tomllib.loads(f"v = {val.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            v = val.strip()
        d = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def _parse_kv(items: Iterable[str], what: str) -> dict:
    out = {}
    for s in items:
        k, sep, v = s.partition("=")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ReplayError(f"{what} {s!r}: expected KEY=NUMBER") from None
        if not sep:
            raise ReplayError(f"{what} {s!r}: expected KEY=NUMBER")
    return out


def _parse_commands(items: Iterable[str]) -> list[tuple[str, float]]:
    out = []
    for s in items:
        v, sep, t = s.rpartition("@")
        try:
            out.append((v, float(t)))
        except ValueError:
            raise ReplayError(f"--command {s!r}: expected VERB@SECONDS, e.g. arm@0.6") from None
        if not sep or not v:
            raise ReplayError(f"--command {s!r}: expected VERB@SECONDS, e.g. arm@0.6")
    return out


def add_replay_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "replay", help="replay a log against a fresh agent and against the plant (CI regression check)",
        description="Agent replay: feed the logged received CAN frames and commands to a fresh agent on a "
        "simulated clock and compare the frames it sends with the logged ones (identical, or the first "
        "diverging frame and the torque deltas). Plant replay: drive the virtual car with the logged sent "
        "frames from the logged initial state and compare its trajectory with the logged truth. Accepts an "
        "MCAP run log or a CAN capture (candump -L .log or any python-can log format). Exit status: 0 pass, "
        "1 regression, 2 unusable input.")
    p.add_argument("log", help="MCAP run log (hil run) or CAN capture (.log candump -L, .asc, .blf, ...)")
    p.add_argument("--mode", choices=["auto", "agent", "plant"], default="auto",
                   help="auto: every replay the source allows (default)")
    p.add_argument("--vehicle", default=None, help="vehicle id (default: the only one in the log)")
    p.add_argument("--controller-file", default=None, metavar="TOML",
                   help="agent replay with this controller parameter file instead of the built-in one")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override a controller parameter for the agent replay (repeatable), "
                   "e.g. circle.gains.kp_r=0.7")
    p.add_argument("--estimator", choices=["ukf", "none"], default=None,
                   help="agent's estimator (default: the log's metadata, else ukf)")
    p.add_argument("--control-hz", type=int, default=None, help="agent rate (default: metadata, else 200)")
    p.add_argument("--controller", choices=["robust", "paper"], default=None,
                   help="agent's drift hold law (default: the log's metadata; a log without it: paper)")
    p.add_argument("--plan-override", action="append", default=[], metavar="KEY=NUMBER",
                   help="manoeuvre table override the run used, e.g. hold_s=2 (default: metadata)")
    p.add_argument("--tol", action="append", default=[], metavar="KEY=NUMBER",
                   help=f"plant replay tolerance override ({', '.join(DEFAULT_TOLERANCES)})")
    p.add_argument("--seed", type=int, default=None, help="plant/sensor seed (default: metadata, else 0)")
    p.add_argument("--command", action="append", default=[], metavar="VERB@SECONDS",
                   help="capture only: a command the agent got (repeatable; default: inferred from the frames)")
    p.add_argument("--scenario", choices=["circle", "figure-eight"], default=None,
                   help="capture only: the manoeuvre started (default circle)")
    p.add_argument("--closed-loop", metavar="OUT.mcap", nargs="?", const="", default=None,
                   help="also fly the logged run again, closed loop, with the replay's agent (same seed, faults "
                   "and command times) and print the report table deltas; the rerun is written to OUT.mcap")
    p.add_argument("--window", type=float, default=1.0, help="--closed-loop: settling window of the table [s]")
    p.add_argument("--strict", action="store_true",
                   help="capture only: count a non-identical agent replay as a failure (for lockstep captures)")
    p.add_argument("--json", action="store_true", help="one JSON summary line after the report")
    p.set_defaults(func=cmd_replay)
    return p


def cmd_replay(a) -> int:
    try:
        return _cmd_replay(a)
    except ReplayError as e:
        print(f"hil replay: {e}", file=sys.stderr)
        return 2


def _cmd_replay(a) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = open_log(a.log, a.vehicle, control_hz=a.control_hz, commands=_parse_commands(a.command) or None,
                       scenario=a.scenario)
    plan_over = _parse_kv(a.plan_override, "--plan-override") or None
    opts = ReplayOptions(controller_file=a.controller_file, controller_overrides=_parse_set(a.set) or None,
                         estimator=a.estimator, control_hz=a.control_hz, plan_overrides=plan_over,
                         controller=a.controller)
    tol = _parse_kv(a.tol, "--tol")
    ok = True
    summary: dict[str, Any] = {"log": a.log, "kind": log.kind, "truncated": log.truncation is not None}
    if log.truncation:
        print(f"hil replay: WARNING: {log.truncation}", file=sys.stderr)
    if log.kind == "capture":
        dc = decode_check(log)
        print(dc.format())
        ok &= dc.ok
        summary["decode_ok"] = dc.ok
    want_agent = a.mode in ("auto", "agent")
    want_plant = a.mode in ("auto", "plant")
    if want_agent:
        has_tx = any(f.dir == "tx" for f in log.frames)
        has_rx = any(f.dir == "rx" for f in log.frames)
        if log.kind == "capture" and not (has_tx and has_rx):
            msg = "agent replay needs both directions (agent commands and feedback) in the capture"
            if a.mode == "agent":
                raise ReplayError(msg)
            print(f"agent replay: skipped: {msg}")
        else:
            r = agent_replay(log, opts)
            print(r.format())
            if log.kind == "mcap" or a.strict:
                ok &= r.identical
            elif not r.identical:
                print("  (a capture's steps and commands are inferred, so a real-time capture need not replay "
                      "identically: not counted in the verdict; --strict counts it)")
            summary["agent"] = {"identical": r.identical, "differing_frames": r.differing_frames,
                                "torque_rms_diff": r.torque_rms_diff,
                                "first_t": r.first.t_ns / 1e9 if r.first else None}
    if want_plant:
        if not any(f.dir == "tx" for f in log.frames):
            msg = "plant replay needs the agent's sent frames; the source has none"
            if a.mode == "plant":
                raise ReplayError(msg)
            print(f"plant replay: skipped: {msg}")
        else:
            pr = plant_replay(log, tol or None, seed=a.seed)
            print(pr.format())
            if pr.has_truth:
                ok &= pr.within_tolerance
            summary["plant"] = {"has_truth": pr.has_truth, "within_tolerance": pr.within_tolerance,
                                "max_error": {k: e for k, (e, _) in pr.errors.items()},
                                "feedback_identical": [pr.feedback_identical, pr.feedback_compared]}
    if a.closed_loop is not None:
        cl = closed_loop_rerun(log, opts, out=a.closed_loop or None, window_s=a.window)
        print(cl.format())
        summary["closed_loop"] = {"out": cl.out, "truth_first_diff_s": (
            None if cl.truth_first_diff_ns is None else cl.truth_first_diff_ns / 1e9),
            "yaw_rate_rmse_delta": cl.rerun["yaw_rate_rmse"] - cl.logged["yaw_rate_rmse"],
            "beta_rmse_deg_delta": cl.rerun["beta_rmse_deg"] - cl.logged["beta_rmse_deg"]}
    if not ok:
        hint = f"; {REGENERATE_HINT}" if log.kind == "mcap" else ""
        print(f"hil replay: REGRESSION against {a.log}{hint}", file=sys.stderr)
    summary["pass"] = bool(ok)
    if a.json:
        print(json.dumps(summary))
    return 0 if ok else 1


def main(argv: Optional[list[str]] = None) -> int:
    """`python -m hil.replay LOG ...` until hil/cli.py registers the subcommand."""
    ap = argparse.ArgumentParser(prog="hil")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_replay_parser(sub)
    a = ap.parse_args(["replay", *(sys.argv[1:] if argv is None else argv)])
    return a.func(a)


if __name__ == "__main__":
    sys.exit(main())
