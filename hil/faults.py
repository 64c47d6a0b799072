"""Fault specifications for `hil run --fault KIND@SECONDS` (injection lives in the runner)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

WHEELS = ("FL", "FR", "RL", "RR")
KINDS = ("link-loss", "imu-stale", "imu-garbage", "motor-error", "motor-heartbeat-loss", "can-fuzz",
         "agent-stall", "estop-zenoh", "estop-can")
_WHEELED = ("motor-error", "motor-heartbeat-loss")


@dataclass(frozen=True)
class Fault:
    kind: str
    t: float
    wheel: Optional[int] = None

    def __str__(self) -> str:
        w = f":{WHEELS[self.wheel]}" if self.wheel is not None else ""
        return f"{self.kind}{w}@{self.t:g}"


def parse_fault(spec: str) -> Fault:
    """'motor-error:RL@12.5' -> Fault('motor-error', 12.5, 2)."""
    if "@" not in spec:
        raise ValueError(f"fault {spec!r}: expected KIND@SECONDS, e.g. link-loss@10")
    head, _, at = spec.rpartition("@")
    try:
        t = float(at)
    except ValueError:
        raise ValueError(f"fault {spec!r}: {at!r} is not a time in seconds") from None
    if not t >= 0:
        raise ValueError(f"fault {spec!r}: time must be >= 0")
    kind, _, wheel = head.partition(":")
    if kind not in KINDS:
        raise ValueError(f"fault {spec!r}: unknown kind {kind!r}; known: {', '.join(KINDS)}")
    if kind in _WHEELED:
        w = wheel.upper() or "FL"
        if w not in WHEELS:
            raise ValueError(f"fault {spec!r}: wheel must be one of {', '.join(WHEELS)}")
        return Fault(kind, t, WHEELS.index(w))
    if wheel:
        raise ValueError(f"fault {spec!r}: {kind} takes no wheel")
    return Fault(kind, t)


class FaultInjector:
    """Applies faults to a LockstepRun at their times (hooks called by the runner).

    on_control(t) runs before each agent period, on_plant(t) before each
    plant step. Each fault acts through what it models: the scenario's
    heartbeat stops, the IMU emulator stops or corrupts, an ODrive emulator
    errors or goes silent, a third node floods the bus, the agent stops
    stepping, or an e-stop arrives over the link or on the bus.
    """

    def __init__(self, run, faults):
        self.run = run
        self.pending = sorted(faults, key=lambda f: f.t)
        self.active: list[Fault] = []

    def on_control(self, t: float) -> None:
        while self.pending and self.pending[0].t <= t + 1e-9:
            f = self.pending.pop(0)
            self.active.append(f)
            self._start(f, t)

    def on_plant(self, t: float) -> None:
        pass

    def _start(self, f: Fault, t: float) -> None:
        r = self.run
        if f.kind == "link-loss":
            r.heartbeat = False
        elif f.kind == "imu-stale":
            r.car.imu.stale = True
        elif f.kind == "imu-garbage":
            r.car.imu.garbage = True
        elif f.kind == "motor-error":
            r.car.axes[f.wheel].inject_error()
        elif f.kind == "motor-heartbeat-loss":
            r.car.axes[f.wheel].heartbeat_on = False
        elif f.kind == "agent-stall":
            r.agent_alive = False
        elif f.kind == "estop-zenoh":
            r.link.submit("estop", t)
        else:
            raise NotImplementedError(f"fault kind {f.kind} is not implemented yet")
