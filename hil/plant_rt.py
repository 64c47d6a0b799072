"""`hil plant`: only the virtual car (plant + emulators), in real time, on a CAN channel.

On a machine with SocketCAN, `hil plant --can vcan0` in one process and
`vehicle-agent --can vcan0` in another fly the car exactly as on the road.
The plant catches up in fixed 1 ms steps to the (optionally slowed) clock,
so its dynamics stay the deterministic fixed-step integration whatever the
host's scheduling; frames that arrived meanwhile are handled at the step
where they are read. Truth goes to a local MCAP (`--out`) and, with a Zenoh
endpoint, onto `hil/<vid>/truth` so a ground station records it beside the
agent's telemetry (both processes share the host's monotonic time base).
"""
from __future__ import annotations

import math
import threading
from typing import Callable, Optional

from protocol import keys, messages as msg
from protocol import zenoh_rules
from vehicle_agent.clock import MonotonicClock
from vehicle_agent.params import SIM

from .runlog import RunLog, car_metadata
from .virtual_car import CarConfig, VirtualCar
from protocol.timebase import to_ns


class TruthPublisher:
    """Publishes truth on Zenoh (loopback endpoints, scouting off), only while someone subscribes.

    `matched` follows Zenoh's matching status: with no subscriber the caller
    skips building and encoding the message (`hil plant` with nobody
    recording). `hil demo` uses the agent link's Forwarder instead (same
    interface: matched, put, close), so truth leaves in the agent's batches."""

    def __init__(self, vehicle_id: str, connect: list[str], listen: list[str]):
        import zenoh

        zc = zenoh_rules.apply(zenoh.Config(), zenoh_rules.session_overrides(False, "peer", listen, connect))
        self.session = zenoh.open(zc)
        self.pub = self.session.declare_publisher(keys.hil_truth_key(vehicle_id))
        self._match = zenoh_rules.Matching(self.pub)

    @property
    def matched(self) -> bool:
        return self._match.matched

    def put(self, m: msg.Message) -> None:
        self.pub.put(m.encode())

    def close(self) -> None:
        try:
            zenoh_rules.undeclare_all([self._match.listener, self.pub])
        finally:
            self.session.close()


class RealtimeCar:
    def __init__(self, car: VirtualCar, clock: MonotonicClock, truth_hz: float = 200.0,
                 on_truth: Optional[Callable[[int, list, list], None]] = None):
        self.car = car
        self.clock = clock
        self.on_truth = on_truth
        self.truth_every = max(1, int(round(car.cfg.plant_hz / truth_hz)))
        self.steps = 0
        self.max_lag_s = 0.0
        self.car.t = clock.now()
        self.t0 = self.car.t

    def catch_up(self, now: float) -> None:
        """Integrate in fixed steps up to `now` (one call may do many steps)."""
        car, dt = self.car, self.car.dt
        lag = now - car.t
        self.max_lag_s = max(self.max_lag_s, lag)
        if lag > 0.5:  # the host stalled: do not try to integrate half a second in a burst
            car.t = now - dt
        while car.t + dt <= now:
            if self.on_truth and self.steps % self.truth_every == 0:
                self.on_truth(to_ns(car.t), list(car.plant.x), list(car.tau_cmd))
            car.step()
            self.steps += 1

    def run(self, should_stop: Callable[[], bool]) -> None:
        while not should_stop():
            self.catch_up(self.clock.now())
            self.clock.sleep_until(self.car.t + self.car.dt)


class PlantSession:
    """A RealtimeCar with its bus, truth log and truth publisher; close() releases them."""

    def __init__(self, channel: str, vehicle_id: str = "car0", seed: int = 0, imu: str = "default",
                 time_scale: float = 1.0, out: Optional[str] = None, zenoh_connect: tuple = (),
                 zenoh_listen: tuple = (), plant_params=None, clock: Optional[MonotonicClock] = None,
                 truth_pub=None):
        from vehicle_agent.can_io import open_bus

        from .imu_emu import ImuEmuConfig

        self.bus = open_bus(channel)
        self.clock = clock or MonotonicClock(time_scale)
        car = VirtualCar(CarConfig(params=plant_params or SIM, seed=seed, imu=ImuEmuConfig.mode(imu)), self.bus,
                         t0=self.clock.now())
        self.log = RunLog(out, vehicle_id, metadata={"runner": "hil plant (real time)", "channel": channel,
                                                     **car_metadata(SIM, plant_params)}) if out else None
        # truth_pub: an AgentLink.forwarder (hil demo), else our own session when given endpoints
        self.pub = truth_pub if truth_pub is not None else (
            TruthPublisher(vehicle_id, list(zenoh_connect), list(zenoh_listen)) if (zenoh_connect or zenoh_listen)
            else None)
        self._seq = 0
        self.rt = RealtimeCar(car, self.clock, on_truth=self._on_truth)

    def _on_truth(self, t_ns, x, tau_cmd):
        if self.log:
            self.log.truth(t_ns, x, tau_cmd)
        pub = self.pub
        if pub is not None:
            if pub.matched:  # seq counts every truth sample, sent or not: a subscriber's gaps are real gaps
                pub.put(msg.HilTruth(t_ns=t_ns, seq=self._seq, X=x[0], Y=x[1], psi=x[2], u=x[3], v=x[4], r=x[5],
                                     beta=math.atan2(x[4], x[3]), tau=x[6:10], tau_cmd=tau_cmd))
            self._seq += 1

    def close(self) -> None:
        if self.log:
            self.log.close()
        if self.pub:
            self.pub.close()
        self.bus.shutdown()


def run_plant(channel: str, vehicle_id: str = "car0", seed: int = 0, imu: str = "default",
              time_scale: float = 1.0, duration: Optional[float] = None, out: Optional[str] = None,
              zenoh_connect: tuple = (), zenoh_listen: tuple = (), plant_params=None,
              stop_event: Optional[threading.Event] = None) -> RealtimeCar:
    ps = PlantSession(channel, vehicle_id, seed, imu, time_scale, out, zenoh_connect, zenoh_listen, plant_params)
    t_end = None if duration is None else ps.clock.now() + duration
    stop = stop_event or threading.Event()
    try:
        ps.rt.run(lambda: stop.is_set() or (t_end is not None and ps.clock.now() >= t_end))
    finally:
        ps.close()
    return ps.rt
