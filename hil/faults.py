"""Fault injection for lockstep HIL runs: `hil run <scenario> --fault KIND[:WHEEL]@SECONDS[+DURATION]`.

Each fault acts through what it models, never by reaching into the agent:

=========================  ======================================================================
kind                       what happens (and through what)
=========================  ======================================================================
link-loss                  the scenario's ground-station heartbeat stops (the same command
                           handler a Zenoh query reaches), so the agent sees a real missing
                           heartbeat; it comes back when the fault ends
imu-stale                  the IMU node stops sending
imu-garbage                the IMU node sends samples with a flipped payload bit (sample CRC
                           fails) and jumping counters, as a failing node would
motor-error:<W>            (W: FL, FR, RL, RR or the index 0..3) the ODrive emulator of wheel W latches DRV_FAULT and disarms; while
                           the fault lasts the error comes back after every Clear_Errors (a
                           broken gate driver stays broken); after it, the latched error clears
                           only with Clear_Errors (a reset), as on the real controller
motor-heartbeat-loss:<W>   wheel W's controller stops sending heartbeats (it still obeys commands)
can-fuzz                   a third bus member floods the bus with frames every correct receiver
                           must reject (:class:`CanFuzzer`), 2000 frames/s by default
agent-stall                the agent process stops stepping (hung or killed); with a duration it
                           resumes afterwards, without one it is dead for the rest of the run
estop-zenoh                an e-stop command arrives over the link
estop-can                  a third bus member sends the project e-stop frame (0x080, DriftEstop)
estop-can:<W>              ... or ODrive's own Estop frame to wheel W's axis
=========================  ======================================================================

Timing. ``@SECONDS`` is when the fault begins; ``+DURATION`` (optional) how long it
lasts. Without a duration a fault lasts to the end of the run, except the two
e-stops, where ``@T`` alone is one press (a single command or frame) and
``@T+D`` a button held for D seconds: re-sent every 100 ms while held, as
protocol.estop prescribes for a held e-stop. Agent- and link-side faults
(link-loss, agent-stall, estop-zenoh) act at the first control tick at or
after their time (before the agent's step); plant- and bus-side faults act at
the first plant step at or after it (before the car's step), i.e. possibly
between two agent periods, as an unsynchronised node on a real bus would.
"""
from __future__ import annotations

import math
import random
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence, Union

import can

from protocol import can_frames, imu_node
from protocol import estop as estop_frames
from protocol import odrive as od
from protocol.wire import FrameError, crc8

WHEELS = ("FL", "FR", "RL", "RR")
KINDS = ("link-loss", "imu-stale", "imu-garbage", "motor-error", "motor-heartbeat-loss", "can-fuzz",
         "agent-stall", "estop-zenoh", "estop-can")
_WHEELED = ("motor-error", "motor-heartbeat-loss")  # a wheel is required
_WHEEL_OPTIONAL = ("estop-can",)  # no wheel: the project frame; a wheel: ODrive Estop to that axis
AGENT_SIDE = frozenset({"link-loss", "agent-stall", "estop-zenoh"})  # act at control ticks
BUS_SIDE = frozenset({"can-fuzz", "estop-can"})  # need a third member on the bus
ESTOP_REPEAT_S = 0.1  # a held e-stop is re-sent this often (protocol.estop: "asserted = repeated")
DEFAULT_FUZZ_RATE = 2000.0  # frames/s
_EPS = 1e-9


class FaultSpecError(ValueError):
    """A --fault spec that cannot be parsed; the message says what is expected."""


@dataclass(frozen=True)
class Fault:
    kind: str
    t: float
    wheel: Optional[int] = None
    duration: Optional[float] = None  # None: to the end of the run (e-stops: a single press)

    @property
    def end(self) -> float:
        return math.inf if self.duration is None else self.t + self.duration

    def __str__(self) -> str:
        w = f":{WHEELS[self.wheel]}" if self.wheel is not None else ""
        d = f"+{self.duration:g}" if self.duration is not None else ""
        return f"{self.kind}{w}@{self.t:g}{d}"


def _seconds(spec: str, what: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {spec!r}: {what} {text!r} is not a number of seconds") from None
    if not math.isfinite(v):
        raise FaultSpecError(f"fault {spec!r}: {what} must be finite, got {text!r}")
    return v


def parse_fault(spec: str) -> Fault:
    """'motor-error:RL@12.5' -> Fault('motor-error', 12.5, 2); 'link-loss@6+1.5' lasts 1.5 s.

    Raises FaultSpecError (a ValueError) with the reason on a bad spec.
    """
    if not isinstance(spec, str):
        raise FaultSpecError(f"fault spec must be a string like link-loss@10, got {spec!r}")
    s = spec.strip()
    if "@" not in s:
        raise FaultSpecError(f"fault {spec!r}: expected KIND[:WHEEL]@SECONDS[+DURATION], e.g. link-loss@10")
    head, _, at = s.rpartition("@")
    at, plus, dur = at.partition("+")
    t = _seconds(spec, "time", at)
    if t < 0:
        raise FaultSpecError(f"fault {spec!r}: time must be >= 0")
    duration = None
    if plus:
        duration = _seconds(spec, "duration", dur)
        if duration <= 0:
            raise FaultSpecError(f"fault {spec!r}: duration must be > 0")
    kind, colon, wheel = head.partition(":")
    if kind not in KINDS:
        raise FaultSpecError(f"fault {spec!r}: unknown kind {kind!r}; known: {', '.join(KINDS)}")
    w = wheel.strip().upper()
    if kind in _WHEELED or (kind in _WHEEL_OPTIONAL and colon):
        if w in ("0", "1", "2", "3"):  # DESIGN.md's wheel index (0 = FL ... 3 = RR)
            return Fault(kind, t, int(w), duration)
        if w not in WHEELS:
            need = "needs" if kind in _WHEELED else "takes"
            raise FaultSpecError(f"fault {spec!r}: {kind} {need} a wheel, one of {', '.join(WHEELS)} or its "
                                 f"index 0..3 (e.g. {kind}:RL@{at} or {kind}:2@{at})")
        return Fault(kind, t, WHEELS.index(w), duration)
    if colon:
        raise FaultSpecError(f"fault {spec!r}: {kind} takes no wheel")
    return Fault(kind, t, None, duration)


# ------------------------------------------------------------------------- fuzz

#: The cmd ids an ODrive *sends* (its feedback). Anything else addressed to a
#: configured node is a command the real firmware may act on (it knows many more
#: commands than this bus uses, e.g. Reboot 0x16, Set_Axis_Node_ID 0x06, and reads a
#: payload without checking its DLC), so the fuzzer never sends anything there.
FEEDBACK_CMDS = frozenset({od.Cmd.HEARTBEAT, od.Cmd.GET_ERROR, od.Cmd.GET_ENCODER_ESTIMATES,
                           od.Cmd.GET_BUS_VOLTAGE_CURRENT, od.Cmd.GET_TORQUES})


class CanFuzzer:
    """Random and spoofed CAN frames that every correct receiver on this bus must reject.

    Categories (drawn uniformly; ``counts`` says how many of each went out):

    * ``random``: random 11-bit id, DLC and payload;
    * ``bad_dlc``: the bus' real feedback ids (ODrive heartbeat, encoder,
      torques, bus V/I, Get_Error; the project e-stop) with a DLC they do not allow;
    * ``nan``: ODrive encoder/torque/bus frames with NaN or +-inf floats;
    * ``range``: ODrive frames with out-of-range values (Get_Torques target or
      estimate beyond every torque limit, encoder velocity, bus voltage/current);
    * ``imu_bad_dlc``: IMU frames (0x090-0x092) with DLC 0..7;
    * ``unknown_node``: CANSimple ids of nodes that are not configured;
    * ``project_unassigned``: ids of the project block (0x080-0x09F) nobody uses;
    * ``estop_bad``: 0x080 frames with a wrong CRC or a wrong magic;
    * ``extended``: 29-bit frames (their low 11 bits often a real id);
    * ``remote``: RTR frames on real and unknown ids.

    What it never sends, and why:

    * Well-formed plausible frames, sensor values in particular (a heartbeat, an
      encoder estimate, an IMU frame with the right DLC): without
      authentication no receiver can tell a spoofed well-formed frame from the
      real node's, so such a frame tests nothing but "the bus has no
      authentication" (IMU frames are only checked per sample: a spoofed
      well-formed one spoils the real sample's CRC, a denial of service by
      construction). Every data frame is checked against the protocol decoder
      with each receiver's limits before it goes out: any frame some receiver
      would accept is redrawn (``accepted_by_a_receiver``).
    * Anything at an ODrive command id of a configured node (Set_Input_Torque,
      Set_Axis_State, Estop, Clear_Errors, and every other cmd id the real
      firmware may know): the real firmware may act on a malformed command (or
      answer an RTR on a command id with stale data), so no garbage there.

    Frames addressed to an axis (a configured node's feedback ids, RTR polls)
    *do* feed that axis' watchdog, as on the real firmware: that is harmless
    while the agent is alive, and it is the documented reason a babbling node
    could keep a dead agent's axes armed (DESIGN.md).

    Deterministic for a given seed (``random.Random``).
    """

    CATEGORIES = ("random", "bad_dlc", "nan", "range", "imu_bad_dlc", "unknown_node", "project_unassigned",
                  "estop_bad", "extended", "remote")

    def __init__(self, seed: int, node_ids: Sequence[int] = od.DEFAULT_NODE_IDS,
                 limits: Iterable[od.Limits] = (od.DEFAULT_LIMITS,)):
        self.rng = random.Random(seed)
        self.node_ids = od.validate_node_ids(tuple(node_ids))
        self.limits = tuple(limits) or (od.DEFAULT_LIMITS,)
        self.counts: Counter = Counter()
        self.redrawn = 0
        nodes = set(self.node_ids)
        self._feedback_ids = [n << 5 | int(c) for n in self.node_ids for c in sorted(FEEDBACK_CMDS)]
        self._real_ids = self._feedback_ids + list(imu_node.IMU_IDS) + [estop_frames.ESTOP_ID]
        self._unknown_nodes = [n for n in range(od.NODE_ID_MAX + 1) if n not in nodes and n not in od.RESERVED_NODE_IDS]
        self._unassigned = [i for i in can_frames.PROJECT_BLOCK if i not in can_frames.PROJECT_IDS]
        self._ext_low = self._real_ids + [n << 5 | int(c) for n in self.node_ids for c in od.Cmd]
        self._dlc_ids = self._feedback_ids + [estop_frames.ESTOP_ID]
        self._tau_max = max(lim.torque_abs_max for lim in self.limits)
        self._est_max = max(lim.torque_estimate_abs_max for lim in self.limits)
        self._vel_max = max(lim.vel_abs_max for lim in self.limits)
        self._v_max = max(lim.bus_voltage_max for lim in self.limits)

    # ------------------------------------------------------------ the rules
    def is_command_id(self, arbitration_id: int) -> bool:
        """An id a configured ODrive node would treat as a command to it."""
        node, cmd = od.split_id(arbitration_id)
        return node in self.node_ids and cmd not in FEEDBACK_CMDS

    def accepted_by_a_receiver(self, arbitration_id: int, data: bytes) -> bool:
        """True if the protocol decoder with any receiver's limits accepts this data frame."""
        for lim in self.limits:
            try:
                can_frames.decode(arbitration_id, data, self.node_ids, lim)
                return True
            except FrameError:
                pass
        return False

    def allowed(self, m: can.Message) -> bool:
        """The fuzzer's contract for one frame (tests check every frame against it)."""
        if m.is_error_frame:
            return False
        if m.is_extended_id:
            return True  # nothing on this bus takes 29-bit ids
        aid = m.arbitration_id
        if not 0 <= aid <= 0x7FF or self.is_command_id(aid):
            return False
        if m.is_remote_frame:
            return True
        return not self.accepted_by_a_receiver(aid, bytes(m.data))

    # ------------------------------------------------------------ drawing
    def next(self) -> can.Message:
        for _ in range(64):
            cat = self.rng.choice(self.CATEGORIES)
            m = getattr(self, f"_{cat}")()
            if self.allowed(m):
                self.counts[cat] += 1
                return m
            self.redrawn += 1
        raise RuntimeError("CanFuzzer: 64 draws in a row were frames a receiver accepts (bug in a category)")

    def _bytes(self, n: int) -> bytes:
        return self.rng.randbytes(n)

    @staticmethod
    def _msg(aid: int, data: bytes = b"", *, ext: bool = False, rtr: bool = False, dlc: Optional[int] = None):
        if rtr:
            return can.Message(arbitration_id=aid, is_extended_id=ext, is_remote_frame=True,
                               dlc=len(data) if dlc is None else dlc)
        return can.Message(arbitration_id=aid, data=data, is_extended_id=ext)

    def _random(self):
        aid = self.rng.randrange(0x800)
        return self._msg(aid, self._bytes(self.rng.randint(0, 8)))

    def _bad_dlc(self):
        aid = self.rng.choice(self._dlc_ids)
        if aid == estop_frames.ESTOP_ID:
            ok = (estop_frames.DriftEstop.DLC,)
        else:
            ok = od.MESSAGE_TYPES[od.split_id(aid)[1]].ACCEPT_DLC
        dlc = self.rng.choice([n for n in range(9) if n not in ok])
        return self._msg(aid, self._bytes(dlc))

    def _f32_pair(self, a: float, b: float) -> bytes:
        return struct.pack("<ff", a, b)

    def _nan(self):
        node = self.rng.choice(self.node_ids)
        cmd = self.rng.choice((od.Cmd.GET_ENCODER_ESTIMATES, od.Cmd.GET_TORQUES, od.Cmd.GET_BUS_VOLTAGE_CURRENT))
        bad = self.rng.choice((math.nan, math.inf, -math.inf))
        vals = [bad, self.rng.uniform(-0.1, 0.1)]
        if self.rng.random() < 0.5:
            vals.reverse()
        if self.rng.random() < 0.2:
            vals = [bad, bad]
        return self._msg(node << 5 | int(cmd), self._f32_pair(*vals))

    def _range(self):
        node = self.rng.choice(self.node_ids)
        k = 10 ** self.rng.uniform(0.2, 4.0) * self.rng.choice((-1.0, 1.0))  # 1.6x .. 10^4 x the limit
        which = self.rng.randrange(5)
        if which == 0:
            cmd, data = od.Cmd.GET_TORQUES, self._f32_pair(k * self._tau_max, 0.0)
        elif which == 1:
            cmd, data = od.Cmd.GET_TORQUES, self._f32_pair(0.0, k * self._est_max)
        elif which == 2:
            cmd, data = od.Cmd.GET_ENCODER_ESTIMATES, self._f32_pair(self.rng.uniform(-1e3, 1e3), k * self._vel_max)
        elif which == 3:
            cmd, data = od.Cmd.GET_BUS_VOLTAGE_CURRENT, self._f32_pair(abs(k) * self._v_max, 0.0)
        else:
            cmd, data = od.Cmd.GET_BUS_VOLTAGE_CURRENT, self._f32_pair(-abs(k), 0.0)
        return self._msg(node << 5 | int(cmd), data)

    def _imu_bad_dlc(self):
        return self._msg(self.rng.choice(imu_node.IMU_IDS), self._bytes(self.rng.randint(0, 7)))

    def _unknown_node(self):
        aid = self.rng.choice(self._unknown_nodes) << 5 | self.rng.randrange(32)
        return self._msg(aid, self._bytes(self.rng.randint(0, 8)))

    def _project_unassigned(self):
        return self._msg(self.rng.choice(self._unassigned), self._bytes(self.rng.randint(0, 8)))

    def _estop_bad(self):
        if self.rng.random() < 0.5:  # right magic, wrong CRC
            body = estop_frames.ESTOP_MAGIC + self._bytes(3)
            crc = crc8(body) ^ self.rng.randint(1, 255)
        else:  # wrong magic, CRC right for the bytes as sent
            magic = self._bytes(4)
            if magic == estop_frames.ESTOP_MAGIC:
                magic = b"ESTQ"
            body = magic + self._bytes(3)
            crc = crc8(body)
        return self._msg(estop_frames.ESTOP_ID, body + bytes([crc]))

    def _extended(self):
        low = self.rng.choice(self._ext_low)
        aid = self.rng.randrange(1, 1 << 18) << 11 | low
        return self._msg(aid, self._bytes(self.rng.randint(0, 8)), ext=True)

    def _remote(self):
        pool = self._real_ids + [n << 5 | self.rng.randrange(32) for n in self._unknown_nodes[:4]]
        return self._msg(self.rng.choice(pool), rtr=True, dlc=self.rng.randint(0, 8))


# --------------------------------------------------------------------- injector


@dataclass
class ActiveFault:
    fault: Fault
    t0: float  # the step at which it started
    next_repeat: float = math.inf
    sent: int = 0  # frames / commands this fault put out
    dropped: int = 0
    fuzzer: Optional[CanFuzzer] = None
    t_end: Optional[float] = None  # the step at which it ended
    extra: dict = field(default_factory=dict)


class FaultInjector:
    """Applies faults to a LockstepRun at their times (hooks called by the runner).

    ``on_control(t)`` runs before each agent period, ``on_plant(t)`` before each
    plant step; ``close()`` takes the injector's own bus member off the bus
    (the runner should call it when the run ends). See the module docstring
    for what each kind does.

    The third bus member (for can-fuzz and estop-can) is opened on the run's
    channel when such a fault starts and closed when the last one ends; while
    open it drains what it receives every control period, so it never holds
    frames (python-can's virtual bus queues a copy of every frame per member).
    """

    def __init__(self, run, faults: Iterable[Union[Fault, str]], fuzz_rate: float = DEFAULT_FUZZ_RATE):
        self.run = run
        fs = [parse_fault(f) if isinstance(f, str) else f for f in faults]
        for f in fs:
            if not isinstance(f, Fault):
                raise TypeError(f"faults must be Fault or spec strings, got {f!r}")
        if not (math.isfinite(fuzz_rate) and fuzz_rate > 0):
            raise ValueError(f"fuzz_rate must be > 0 frames/s, got {fuzz_rate!r}")
        self.faults = sorted(fs, key=lambda f: f.t)
        self._pending_ctl = [f for f in self.faults if f.kind in AGENT_SIDE]
        self._pending_plant = [f for f in self.faults if f.kind not in AGENT_SIDE]
        self._active_ctl: list[ActiveFault] = []
        self._active_plant: list[ActiveFault] = []
        self.history: list[ActiveFault] = []  # every fault that started, in start order
        self.fuzz_rate = float(fuzz_rate)
        self.fuzz_counts: Counter = Counter()
        self._bus: Optional[can.BusABC] = None
        self._estop_counter = 0
        self.bus_rx = 0  # frames the third member drained (everybody else's traffic)

    @property
    def pending(self) -> list[Fault]:
        return sorted(self._pending_ctl + self._pending_plant, key=lambda f: f.t)

    @property
    def active(self) -> list[Fault]:
        return [a.fault for a in self._active_ctl + self._active_plant]

    @property
    def fuzz_sent(self) -> int:
        return sum(a.sent for a in self.history if a.fault.kind == "can-fuzz")

    # ---------------------------------------------------------------- hooks
    def on_control(self, t: float) -> None:
        while self._pending_ctl and self._pending_ctl[0].t <= t + _EPS:
            self._start(self._pending_ctl.pop(0), t, self._active_ctl)
        for a in list(self._active_ctl):
            if t >= a.fault.end - _EPS:
                self._stop(a, t, self._active_ctl)
            elif a.fault.kind == "estop-zenoh" and t >= a.next_repeat - _EPS:
                self._estop_zenoh(a, t)
        if self._bus is not None:
            self._drain()

    def on_plant(self, t: float) -> None:
        if not (self._active_plant or (self._pending_plant and self._pending_plant[0].t <= t + _EPS)):
            return
        while self._pending_plant and self._pending_plant[0].t <= t + _EPS:
            self._start(self._pending_plant.pop(0), t, self._active_plant)
        for a in list(self._active_plant):
            k = a.fault.kind
            if t >= a.fault.end - _EPS:
                self._stop(a, t, self._active_plant)
            elif k == "can-fuzz":
                self._fuzz(a, t)
            elif k == "estop-can" and t >= a.next_repeat - _EPS:
                self._estop_can(a, t)
            elif k == "motor-error":
                ax = self.run.car.axes[a.fault.wheel]
                if not ax.axis_error & od.ODriveError.DRV_FAULT:  # the fault persists: a Clear_Errors does not fix it
                    ax.inject_error()
                    a.extra["reasserted"] = a.extra.get("reasserted", 0) + 1

    def close(self) -> None:
        if self._bus is not None:
            try:
                self._drain()
                self._bus.shutdown()
            finally:
                self._bus = None

    # ------------------------------------------------------------ start/stop
    def _start(self, f: Fault, t: float, active: list) -> None:
        r = self.run
        a = ActiveFault(f, t)
        active.append(a)
        self.history.append(a)
        k = f.kind
        if k == "link-loss":
            r.heartbeat = False
        elif k == "imu-stale":
            r.car.imu.stale = True
        elif k == "imu-garbage":
            r.car.imu.garbage = True
        elif k == "motor-error":
            r.car.axes[f.wheel].inject_error()
        elif k == "motor-heartbeat-loss":
            r.car.axes[f.wheel].heartbeat_on = False
        elif k == "agent-stall":
            r.agent_alive = False
        elif k == "estop-zenoh":
            self._estop_zenoh(a, t)
        elif k == "estop-can":
            self._estop_can(a, t)
        elif k == "can-fuzz":
            self._need_bus(f)
            seed = (int(getattr(r.rc, "seed", 0)) * 1_000_003 + int(round(f.t * 1000)) + 0xF022) & 0xFFFFFFFF
            a.fuzzer = CanFuzzer(seed, self._node_ids(), self._limits())
            self._fuzz(a, t)
        else:  # pragma: no cover - parse_fault only yields known kinds
            raise NotImplementedError(f"fault kind {k} is not implemented")
        if k in ("estop-zenoh", "estop-can") and f.duration is None:
            self._stop(a, t, active)  # a single press: released at once (the latch is the receiver's)

    def _stop(self, a: ActiveFault, t: float, active: list) -> None:
        r = self.run
        active.remove(a)
        a.t_end = t
        f = a.fault
        same = [b for b in self._active_ctl + self._active_plant if b.fault.kind == f.kind
                and b.fault.wheel == f.wheel]
        if not same:  # another fault of the same kind keeps the condition up
            if f.kind == "link-loss":
                r.heartbeat = True
            elif f.kind == "imu-stale":
                r.car.imu.stale = False
            elif f.kind == "imu-garbage":
                r.car.imu.garbage = False
            elif f.kind == "motor-heartbeat-loss":
                r.car.axes[f.wheel].heartbeat_on = True
            elif f.kind == "agent-stall":
                r.agent_alive = True
        if f.kind == "can-fuzz" and a.fuzzer is not None:
            self.fuzz_counts.update(a.fuzzer.counts)
        if f.kind in BUS_SIDE and not any(b.fault.kind in BUS_SIDE for b in self._active_plant):
            self.close()

    # -------------------------------------------------------------- actions
    def _estop_zenoh(self, a: ActiveFault, t: float) -> None:
        self.run.link.submit("estop", t)
        a.sent += 1
        a.next_repeat = t + ESTOP_REPEAT_S if a.fault.duration is not None else math.inf

    def _estop_can(self, a: ActiveFault, t: float) -> None:
        f = a.fault
        self._need_bus(f)
        if f.wheel is None:
            aid, data = estop_frames.DriftEstop(estop_frames.EstopSource.HIL, estop_frames.EstopReason.TEST,
                                                self._estop_counter & 0xFF).encode()
            self._estop_counter += 1
        else:
            aid, data = od.Estop(self._node_ids()[f.wheel]).encode()
        self._send(a, can.Message(arbitration_id=aid, data=data, is_extended_id=False))
        a.next_repeat = t + ESTOP_REPEAT_S if f.duration is not None else math.inf

    def _fuzz(self, a: ActiveFault, t: float) -> None:
        dt_p = 1.0 / self.run.rc.plant_hz
        due = int(math.floor((t - a.t0 + dt_p) * self.fuzz_rate + 1e-6))
        while a.sent + a.dropped < due:
            self._send(a, a.fuzzer.next())

    # ------------------------------------------------------------------ bus
    def _need_bus(self, f: Fault) -> None:
        if getattr(self.run, "agent_bus", None) is None or getattr(self.run, "rc", None) is None:
            raise NotImplementedError(f"{f} needs the run's CAN bus (a third member sends its frames); "
                                      f"a replay has those frames in its log already")

    def _node_ids(self) -> tuple[int, ...]:
        return tuple(self.run.car.cfg.node_ids)

    def _limits(self) -> tuple:
        lims = [od.DEFAULT_LIMITS]
        drv = getattr(getattr(self.run, "io", None), "driver", None)
        if drv is not None and getattr(drv, "limits", None) is not None:
            lims.append(drv.limits)
        return tuple(lims)

    def channel(self) -> str:
        """The run's CAN channel name (what a third member opens)."""
        r = self.run
        for obj, attr in ((r.agent_bus, "_chan"), (r.agent_bus, "channel_id"), (r.rc, "bus_channel")):
            v = getattr(obj, attr, None)
            if v:
                return str(v)
        raise RuntimeError("cannot tell the run's CAN channel (set RunConfig.bus_channel)")

    def bus(self) -> can.BusABC:
        if self._bus is None:
            self._bus = can.Bus(interface=self.run.rc.bus_interface, channel=self.channel(),
                                receive_own_messages=False)
        return self._bus

    def _send(self, a: ActiveFault, m: can.Message) -> None:
        try:
            self.bus().send(m, timeout=0.0)
            a.sent += 1
        except can.CanError:
            a.dropped += 1

    def _drain(self) -> None:
        b = self._bus
        for _ in range(100_000):
            if b.recv(timeout=0.0) is None:
                return
            self.bus_rx += 1
