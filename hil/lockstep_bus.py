"""A python-can interface for lockstep runs: in-process, no threads, no copies.

python-can's `virtual` bus deep-copies every frame into a thread-safe queue
per receiver (~7.5 us a frame here, and a lock per call). In lockstep both
ends run on one thread and one simulated clock, so a plain deque per member
is enough: `send` appends the same Message object to every other member's
deque, `recv` pops. Receivers must treat messages as read-only (the agent and
the emulators only read them). Like python-can's virtual bus, `send` stamps the
frame with `time.time()`: the agent tells frames queued before a link loss
from new ones by that stamp (vehicle_agent/can_io.py), as it does with the
kernel's receive timestamps on SocketCAN.

Registered as python-can interface "lockstep" (pyproject entry point), so it
is opened like any other: `can.Bus(interface="lockstep", channel="x")`, or
`--can lockstep:x`. The agent's code does not change. Tests of concurrency
keep python-can's `virtual` bus.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Optional

import can


class LockstepBus(can.BusABC):
    _channels: dict[str, list["LockstepBus"]] = {}

    def __init__(self, channel: str = "lockstep", can_filters=None, receive_own_messages: bool = False, **kwargs):
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_info = f"lockstep:{channel}"
        self._chan = str(channel)
        self._q: deque = deque()
        self._own = receive_own_messages
        self._members = LockstepBus._channels.setdefault(self._chan, [])
        self._members.append(self)
        self._open = True
        self._targets: list = []
        self._retarget()

    def _retarget(self) -> None:
        """Every member's list of the queues its send appends to (recomputed when members come and go)."""
        for m in self._members:
            m._targets = [o._q.append for o in m._members if o is not m or m._own]

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if not self._open:
            raise can.CanOperationError("lockstep bus is shut down")
        msg.timestamp = time.time()
        for append in self._targets:
            append(msg)

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        if self._filters:
            return super().recv(timeout)
        q = self._q
        return q.popleft() if q else None

    def _recv_internal(self, timeout: Optional[float]):
        q = self._q
        return (q.popleft(), False) if q else (None, False)

    def pending(self) -> int:
        return len(self._q)

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            try:
                self._members.remove(self)
            except ValueError:
                pass
            self._targets = []
            self._retarget()
            if not self._members:
                LockstepBus._channels.pop(self._chan, None)
        super().shutdown()
