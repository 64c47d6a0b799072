"""The rows of the matrix: which faults, when, and the operator script that follows them."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


def ns_of(t: float) -> int:
    return int(round(t * 1e9))


@dataclass(frozen=True)
class Case:
    """One row: the faults, an operator script [(t, verb)], and what the truth must show."""

    name: str
    faults: tuple[str, ...]
    script: tuple[tuple[float, str], ...] = ()
    expect: tuple[bool, ...] = ()  # accepted? for each scripted command, in order
    latched: Optional[str] = "faulted"  # agent state from the limit until the first accepted reset/arm
    final_state: Optional[str] = "armed"  # None: the agent is dead at the end
    final_closed_loop: bool = True  # every emulated axis back in closed loop at the end
    end_s: float = 8.2  # s into the run: the run is cut here (fault rows)
    hold_until: Optional[float] = None  # s into the run the circle's hold ends (None: after end_s)
    fuzz: bool = False  # the can-fuzz row: a full (shortened) circle with metrics


_Case = Case


def default_cases(t: float = 6.0) -> list[Case]:
    """The matrix: every kind once (estop-can in both variants, agent-stall as stall and as death)."""
    s = lambda *xs: tuple((t + dt, v) for dt, v in xs)  # noqa: E731

    def Case(name, faults, script=(), expect=(), **kw):  # noqa: N802 - every row ends 2.2 s after the fault
        kw.setdefault("end_s", t + 2.2)
        return _Case(name, faults, script, expect, **kw)

    reset_arm = s((1.2, "reset"), (1.5, "arm"))
    estop_script = s((0.5, "reset"), (1.0, "reset"), (1.3, "arm"))  # first reset: e-stop quiet < 0.5 s
    return [
        # the controlled stop takes ~2.1 s from the cause (t + 0.5 s): re-armed once it is over
        Case("link-loss", (f"link-loss@{t:g}+1",), s((4.0, "arm")), (True,), latched="disarmed", end_s=t + 4.7),
        Case("imu-stale", (f"imu-stale@{t:g}+0.5",), reset_arm, (True, True)),
        Case("imu-garbage", (f"imu-garbage@{t:g}+0.5",), reset_arm, (True, True)),
        # reset while the fault persists is accepted (it disarms and sends Clear_Errors), but the error
        # comes straight back, so arm is refused until the controller is healthy again
        Case("motor-error:RL", (f"motor-error:RL@{t:g}+0.5",), s((0.3, "reset"), (0.4, "arm"), (1.2, "reset"),
                                                                    (1.5, "arm")), (True, False, True, True)),
        Case("motor-heartbeat-loss:FR", (f"motor-heartbeat-loss:FR@{t:g}+0.5",), reset_arm, (True, True)),
        Case("agent-stall", (f"agent-stall@{t:g}+1",), s((1.5, "reset"), (1.7, "arm")), (True, True)),
        Case("agent-death", (f"agent-stall@{t:g}",), latched=None, final_state=None, final_closed_loop=False,
             end_s=t + 1.0),
        Case("estop-zenoh", (f"estop-zenoh@{t:g}+0.3",), estop_script, (False, True, True)),
        Case("estop-can", (f"estop-can@{t:g}+0.3",), estop_script, (False, True, True)),
        Case("estop-can:RR", (f"estop-can:RR@{t:g}+0.3",), estop_script, (False, True, True)),
        # 5 s of fuzz inside the hold, and the hold 0.8 s longer, so the metrics window covers it
        Case("can-fuzz", (f"can-fuzz@{t:g}+5",), latched=None, hold_until=t + 5.8, fuzz=True),
    ]
