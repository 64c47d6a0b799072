"""`hil run`: the agent's real loop and the virtual car exchanging CAN frames, in lockstep.

Both sides share one simulated clock and a python-can bus (`virtual` by
default). The plant steps at 1 kHz; every control period the agent's
`step()` runs exactly as it does on the car. Commands and ground-station
heartbeats go through the agent's link interface (a local link: the same
handler a Zenoh query reaches), so a missing heartbeat is a real link loss.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import can

from protocol import messages as msg
from vehicle_agent.can_io import CanIO
from vehicle_agent.clock import SimClock
from vehicle_agent.loop import Agent, AgentConfig
from vehicle_agent.odrive_driver import ODriveDriver
from vehicle_agent.params import SIM, VehicleParams

from .imu_emu import ImuEmuConfig
from .runlog import RunLog, car_metadata
from .virtual_car import CarConfig, VirtualCar


class LockstepLink:
    """The agent's link in lockstep: the scenario's commands go through the agent's real command desk.

    A thin layer over vehicle_agent.telemetry.LocalLink -- the same
    validation, queueing and reply path a Zenoh query takes -- on the
    simulated clock, so a missing heartbeat is a real link loss and a bad
    command is refused exactly as on the car. Telemetry (and the desk's
    cmd_reply messages) go to on_publish; every submitted command is also
    handed to on_command (the run log writes it on drift/<vid>/cmd/<verb>),
    so a replay can feed the agent the same commands at the same times.
    `replies` collects (verb, accepted, reason) in answer order; `inbox`
    holds what was submitted since the loop last polled.
    """

    def __init__(self, on_publish: Callable[[msg.Message], None],
                 on_command: Optional[Callable[[msg.Command], None]] = None,
                 clock_ns: Optional[Callable[[], int]] = None, vehicle_id: str = "car0"):
        from vehicle_agent.telemetry import LinkConfig, LocalLink

        self.on_publish = on_publish
        self.on_command = on_command
        self._now_ns = clock_ns or (lambda: 0)
        self.local = LocalLink(LinkConfig(vehicle_id=vehicle_id), clock_ns=self._now_ns,
                               on_message=lambda key, m: on_publish(m))
        self.inbox: list[msg.Command] = []
        self.replies: list[tuple[str, bool, str]] = []
        self._seq = 0

    def submit(self, verb: str, t: float, args: Optional[dict] = None) -> None:
        c = msg.Command(t_ns=int(round(t * 1e9)), seq=self._seq, verb=verb, args=args or {}, sender="hil-scenario")
        self._seq += 1
        self.inbox.append(c)
        if self.on_command:
            self.on_command(c)

        def answered(reply, verb=verb):
            if reply is not None:
                self.replies.append((verb, reply.accepted, reply.reason))

        self.local.submit(c, callback=answered)

    def poll_commands(self):
        self.inbox = []
        return self.local.poll_commands()

    def publish(self, m: msg.Message) -> None:
        self.local.publish(m)

    def close(self) -> None:
        self.local.close()


@dataclass
class RunConfig:
    scenario: str = "circle"
    seed: int = 0
    vehicle_id: str = "car0"
    control_hz: int = 200
    plant_hz: int = 1000
    imu: str = "default"
    imu_latency_s: float = 0.0
    params: VehicleParams = SIM  # agent's model
    plant_params: Optional[VehicleParams] = None
    estimator: str = "ukf"
    controller: str = "robust"  # "robust" | "paper" (vehicle_agent/robust_hold.py)
    heartbeat_hz: float = 10.0
    arm_at: float = 0.6  # s: after the gyro calibration window
    start_at: float = 0.8
    tail_s: float = 0.5  # keep logging after the manoeuvre ends
    end_when_over: bool = True  # end tail_s after the manoeuvre is over (its stop phase ends itself at rest)
    bus_channel: Optional[str] = None
    bus_interface: str = "lockstep"  # or "virtual" (python-can's threaded in-process bus)
    log_frames: bool = True
    faults: list = field(default_factory=list)  # hil.faults.Fault list
    plan_overrides: dict = field(default_factory=dict)  # e.g. {"hold_s": 4.0}: shorter manoeuvres
    controller_file: Optional[str] = None  # default: vehicle_agent/controller_params.toml
    safety_file: Optional[str] = None  # default: vehicle_agent/safety_limits.toml


class LockstepRun:
    def __init__(self, rc: RunConfig, out: Optional[str] = None, progress=None):
        self.rc = rc
        self.clock = SimClock(0.0)
        import hashlib
        import json as _json

        from vehicle_agent import manoeuvres, safety

        def _file_meta(path, default):
            """(name, sha256): 'default' for the shipped file, so logs do not depend on the checkout's path."""
            p = path or str(default)
            try:
                sha = hashlib.sha256(open(p, "rb").read()).hexdigest()
            except OSError:
                sha = ""
            return (path or "default"), sha

        cfile, csha = _file_meta(rc.controller_file, manoeuvres.DEFAULT_PARAMS_FILE)
        sfile, ssha = _file_meta(rc.safety_file, safety.DEFAULT_LIMITS_PATH)
        self.log = RunLog(out, rc.vehicle_id, metadata={
            "controller_file": cfile, "controller_sha256": csha, "safety_file": sfile, "safety_sha256": ssha,
            "scenario": rc.scenario, "seed": rc.seed, "runner": "hil run (lockstep over CAN)", "imu": rc.imu,
            "imu_latency_s": rc.imu_latency_s, "estimator": rc.estimator, "controller": rc.controller, "control_hz": rc.control_hz,
            "plant_hz": rc.plant_hz, "profile": rc.params.name, "plan_overrides": _json.dumps(rc.plan_overrides),
            "faults": " ".join(str(f) for f in rc.faults),
            "plant_mu": (rc.plant_params or rc.params).mu, "plant_C_alpha": (rc.plant_params or rc.params).C_alpha,
            **car_metadata(rc.params, rc.plant_params),
        }) if out else None
        # buses after the log: a log that cannot be opened must not leak two bus members
        chan = rc.bus_channel or f"lockstep-{id(self)}"
        self.agent_bus = can.Bus(interface=rc.bus_interface, channel=chan, receive_own_messages=False)
        self.car_bus = can.Bus(interface=rc.bus_interface, channel=chan, receive_own_messages=False)
        plant_p = rc.plant_params or rc.params
        self.car = VirtualCar(CarConfig(params=plant_p, plant_hz=rc.plant_hz, seed=rc.seed,
                                        imu=ImuEmuConfig.mode(rc.imu, rc.imu_latency_s)), self.car_bus)
        p = rc.params
        driver = ODriveDriver(gear_ratio=p.gear_ratio, wheel_dir=p.wheel_dir, wheel_tau_max=p.tau_max)
        self._tap_t, self._tap_ns = math.nan, 0
        self.io = CanIO(self.agent_bus, driver, tap=self._tap if (self.log and rc.log_frames) else None)
        self.link = LockstepLink(self._on_publish, self._on_command,
                                 clock_ns=lambda: int(round(self.clock.now() * 1e9)), vehicle_id=rc.vehicle_id)
        self.agent = Agent(AgentConfig(vehicle_id=rc.vehicle_id, control_hz=rc.control_hz, params=p,
                                       estimator=rc.estimator, controller=rc.controller,
                                       plan_overrides=tuple(rc.plan_overrides.items()),
                                       controller_file=rc.controller_file, safety_file=rc.safety_file),
                           self.io, self.link, self.clock)
        self.progress = progress
        self.heartbeat = True  # the scenario's ground-station heartbeat (link-loss turns it off)
        self.agent_alive = True  # agent-stall: the agent process stops stepping (hung, or killed)
        from .faults import FaultInjector

        self.injector = FaultInjector(self, rc.faults)

    def _tap(self, t: float, aid: int, data: bytes, d: str, err: bool) -> None:
        if t != self._tap_t:  # every frame of a poll or a send shares its t: convert once
            self._tap_t, self._tap_ns = t, int(round(t * 1e9))
        self.log.can_frame(self._tap_ns, aid, data, d, err)

    def _on_command(self, c: msg.Command) -> None:
        if self.log:
            from protocol import keys

            self.log.put(keys.cmd_key(self.rc.vehicle_id, c.verb), c)

    def _on_publish(self, m: msg.Message) -> None:
        if self.log:
            self.log.telemetry(m)

    def run(self) -> list[tuple[str, bool, str]]:
        rc = self.rc
        plan = self.agent.plans.get(rc.scenario)
        # a car without this drift (no equilibrium on its profile) flies nothing: the agent refuses the start
        total = rc.start_at + (sum(s.duration for s in plan.segments) if plan else 0.0) + rc.tail_s
        n_sub = rc.plant_hz // rc.control_hz
        dt_p = 1.0 / rc.plant_hz
        n_ctl = int(round(total * rc.control_hz))
        hb_every = max(1, int(round(rc.control_hz / rc.heartbeat_hz)))
        started = False
        over_at: Optional[float] = None  # when the agent dropped the plan (the supervisor left running/stopping)
        next_tick = 0.0
        try:
            for k in range(n_ctl):  # the plan's durations bound the run; its stop phase usually ends it sooner
                t = k / rc.control_hz
                if over_at is not None and t >= over_at + rc.tail_s - 1e-9:
                    break
                self.clock.advance_to(t)
                if self.heartbeat and k % hb_every == 0:
                    self.link.submit("heartbeat", t)
                if not started and t >= rc.arm_at - 1e-9 and k == int(round(rc.arm_at * rc.control_hz)):
                    self.link.submit("arm", t)
                if not started and k == int(round(rc.start_at * rc.control_hz)):
                    self.link.submit(rc.scenario, t)
                    started = True
                self.injector.on_control(t)
                if self.agent_alive:
                    self.agent.step()
                    if rc.end_when_over and started and over_at is None and self.agent.plan is None:
                        over_at = t
                if self.log:
                    x = self.car.plant.x
                    self.log.truth(int(round(t * 1e9)), x, self.car.tau_cmd)
                for j in range(n_sub):
                    self.injector.on_plant(t + j * dt_p)
                    self.car.step()
                if self.progress and t >= next_tick:
                    self.progress(t, total)
                    next_tick += 5.0
        finally:
            self.injector.close()
            if self.agent_alive:
                self.agent.shutdown()
            if self.log:
                self.log.close()
            self.agent_bus.shutdown()
            self.car_bus.shutdown()
        return self.link.replies
