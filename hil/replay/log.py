"""What every replay works on: a run's CAN frames, control steps and commands, whatever the source.

`ReplayLog` is the one interface the replays read (made by
hil.replay.readers.open_log from an MCAP run log or a CAN capture);
`LoggedFrame` one frame as the agent saw it; `ReplayError` the one error
for input that cannot be replayed (a message, never a traceback).
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Optional

from protocol.odrive_defs import AxisState, Cmd
from protocol.timebase import to_ns


# ODrive CANSimple command ids the agent (not the controller) sends; with the
# project's DRIFT_ESTOP these tell a capture's directions apart.
_AGENT_CMDS = frozenset({Cmd.ESTOP, Cmd.SET_AXIS_STATE, Cmd.SET_CONTROLLER_MODE, Cmd.SET_INPUT_TORQUE,
                         Cmd.CLEAR_ERRORS})
_SET_INPUT_TORQUE = Cmd.SET_INPUT_TORQUE
_SET_AXIS_STATE = Cmd.SET_AXIS_STATE
_CLOSED_LOOP = AxisState.CLOSED_LOOP_CONTROL
_IDLE = AxisState.IDLE
STATE_KEYS = ("X", "Y", "psi", "u", "v", "r")


class ReplayError(Exception):
    """The input cannot be replayed (not a log, cut before any complete step, missing channels, bad option)."""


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


def agent_sent(aid: int, ext: bool = False) -> bool:
    """True for frames only the agent sends (commands to the motor controllers), by id."""
    return not ext and aid <= 0x7FF and (aid >> 5) < 0x04 and (aid & 0x1F) in _AGENT_CMDS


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


def _step_time(t_ns: int, hz: int) -> float:
    """The float the lockstep runner used for this step (k / control_hz), so the agent sees the same times."""
    k = round(t_ns * hz / 1e9)
    t = k / hz
    return t if to_ns(t) == t_ns else t_ns / 1e9
