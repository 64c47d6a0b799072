"""The onboard control loop: read bus -> measurements -> estimator -> controller -> safety -> bus.

One `Agent.step()` is one control period at `clock.now()`. The loop is the
only code that sends to an axis (DESIGN.md: any frame feeds an ODrive's
watchdog, so a poller elsewhere could keep a dead loop's axes armed): while
the supervisor says the axes are idle nothing periodic is sent at all, and
the motor controllers' own watchdog idles them if this process stalls.

The same class runs on the car (MonotonicClock, socketcan, Zenoh link) and in
lockstep HIL (SimClock, a python-can bus shared with the emulators, LocalLink).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Optional, Protocol

from protocol import keys
from protocol import messages as msg
from protocol.timebase import to_ns

from . import controller as ctl
from . import design_cache
from . import manoeuvres
from . import robust_hold
from . import safety
from .can_io import CanIO
from .equilibrium import InfeasibleEquilibrium
from .params import SIM, VehicleParams


class Clock(Protocol):
    def now(self) -> float: ...
    def sleep_until(self, t: float) -> None: ...


@dataclass(frozen=True)
class AgentConfig:
    vehicle_id: str = "car0"
    control_hz: int = 200
    params: VehicleParams = SIM
    estimator: str = "ukf"  # "ukf" | "none": what feeds beta_est and the supervisor's envelope
    safety_beta: str = "ukf"  # "ukf" | "integrator": which beta estimate the supervisor checks
    beta_feedback: bool = False  # the paper's controller is open-beta
    controller: str = "robust"  # "robust" (vehicle_agent/robust_hold.py) | "paper" (the paper's open-beta law)
    gyro_calib_s: float = 0.5  # average the gyro this long at standstill before arming
    feedback_fresh_s: float = 0.02
    can_stats_every: int = 20  # publish CAN statistics every N periods
    controller_file: Optional[str] = None
    safety_file: Optional[str] = None
    plan_overrides: tuple = ()  # ((key, value), ...) applied to every manoeuvre's table, e.g. (("hold_s", 4.0),)


@dataclass
class Measurements:
    u: float = math.nan
    r: float = math.nan
    ax: float = math.nan
    ay: float = math.nan
    gyro_z: float = math.nan
    omega: tuple = (math.nan,) * 4
    tau_meas: tuple = (math.nan,) * 4


class Agent:
    def __init__(self, cfg: AgentConfig, can_io: CanIO, link: Any, clock: Clock,
                 limits: Optional[safety.SafetyLimits] = None):
        self.cfg = cfg
        self.io = can_io
        self.link = link
        self.clock = clock
        self.dt = 1.0 / cfg.control_hz
        p = cfg.params
        pfile = manoeuvres.load_params_file(cfg.controller_file)
        self.controller_params = replace(manoeuvres.controller_params(pfile, p), beta_feedback=cfg.beta_feedback)
        self.plans: dict[str, ctl.Plan] = {}
        self.plan_errors: dict[str, str] = {}  # manoeuvres this car cannot fly (no drift equilibrium on its profile)
        for name in keys.MANOEUVRE_VERBS:
            try:
                self.plans[name] = manoeuvres.plan(name, pfile, p, **dict(cfg.plan_overrides))
            except (InfeasibleEquilibrium, manoeuvres.NoSysidTable) as e:  # no nearby drift either, or an
                self.plan_errors[name] = str(e)  # older file without [sysid]: refuse that verb, fly the rest
        if cfg.controller not in robust_hold.CONTROLLERS:
            raise ValueError(f"controller {cfg.controller!r}: must be one of {', '.join(robust_hold.CONTROLLERS)}")
        # the robust hold's gains, designed now for every hold (never inside a control period)
        self.rp = robust_hold.robust_params(pfile)
        self.designs = {k: design_cache.design_plan(pl, p, self.rp, self.dt) for k, pl in self.plans.items()}
        self.rs: Optional[robust_hold.RobustState] = None
        self.limits = limits or safety.load_limits(cfg.safety_file, p)
        self.supervisor = safety.initial()
        self.plan: Optional[ctl.Plan] = None
        self.controller_state = ctl.ControllerState()
        self.link_t: Optional[float] = None
        self.axes_live = False
        self.meas = Measurements()
        self.gyro_bias = 0.0
        self._calib: list[float] = []
        self.seq: dict[str, int] = {}
        self.step_count = 0
        self.pose = [0.0, 0.0, 0.0]
        self.est = None
        self.estimate = None
        self.beta_int = math.nan
        self._integrator = None
        if cfg.estimator == "ukf":
            from .estimation.integrator import BetaIntegrator
            from .estimation.ukf import SideslipUKF

            self.est = SideslipUKF(p, dt=self.dt)
            self._integrator = BetaIntegrator()
        self.last_out: Optional[safety.SafetyOutput] = None
        self._ctl_events: list[tuple[str, str]] = []  # (level, text) from the controller, published this period
        self.stopped = False
        self._t_prev: Optional[float] = None
        self.step_dt = self.dt

    # ------------------------------------------------------------ helpers
    def _next_seq(self, stream: str) -> int:
        s = self.seq.get(stream, 0)
        self.seq[stream] = s + 1
        return s

    def _measure(self, t: float) -> Measurements:
        st = self.io.driver.status
        fresh_s, isfinite, nan = self.cfg.feedback_fresh_s, math.isfinite, math.nan
        omega = tuple([s.omega if (s.fb_t is not None and t - s.fb_t <= fresh_s and isfinite(s.omega)) else nan
                       for s in st])
        p = self.cfg.params
        # u = R_w * mean wheel speed: the y_i r terms cancel over a symmetric car
        good = [w for w in omega if isfinite(w)]
        u = p.Rw * sum(good) / len(good) if len(good) == 4 else self.meas.u
        imu = self.io.imu
        if imu.sample is not None and imu.t is not None and t - imu.t <= self.limits.imu_timeout:
            gz = imu.sample.gyro[2]
            ax, ay = imu.sample.accel[0], imu.sample.accel[1]
        else:
            gz = ax = ay = nan
        tau = tuple([s.tau_meas if s.tau_t is not None and t - s.tau_t <= fresh_s else nan for s in st])
        return Measurements(u=u, r=gz - self.gyro_bias if math.isfinite(gz) else self.meas.r,
                            ax=ax, ay=ay, gyro_z=gz, omega=omega, tau_meas=tau)

    def _calibrate(self, m: Measurements) -> None:
        """Average the gyro while disarmed and still: the controller wants a bias-corrected r."""
        if self.supervisor.state != safety.State.DISARMED or not math.isfinite(m.gyro_z):
            return
        if math.isfinite(m.u) and abs(m.u) > 0.02:
            self._calib.clear()
            return
        self._calib.append(m.gyro_z)
        n = int(self.cfg.gyro_calib_s * self.cfg.control_hz)
        if len(self._calib) > n:
            self._calib = self._calib[-n:]
        self.gyro_bias = sum(self._calib) / len(self._calib)

    def _estimate(self, m: Measurements) -> None:
        if self.est is None:
            return
        tau = [x if math.isfinite(x) else 0.0 for x in m.tau_meas]
        self.est.predict(tau, self.step_dt)
        self.est.update_vector((m.gyro_z, m.ax, m.ay, *m.omega))  # NaN = absent
        self.estimate = self.est.estimate()
        if math.isfinite(m.ax) and math.isfinite(m.ay) and math.isfinite(m.r) and math.isfinite(m.u):
            self.beta_int = self._integrator.step(m.ax, m.ay, m.r, m.u, self.step_dt)
        e = self.estimate
        c, s = math.cos(self.pose[2]), math.sin(self.pose[2])
        self.pose[0] += (e.u * c - e.v * s) * self.step_dt
        self.pose[1] += (e.u * s + e.v * c) * self.step_dt
        self.pose[2] += e.r * self.step_dt

    # --------------------------------------------------------------- step
    def _period(self, t: float) -> float:
        """This period's length: nominal unless the loop really ran late.

        On a host that delays the loop, the controller, the estimator and the
        dead reckoning integrate the time that actually passed (at most 4
        periods, beyond which the supervisor's timeouts decide), so a
        manoeuvre follows the car's real time. In lockstep the clock steps
        exactly one period and this is always the nominal dt (bit-identical
        logs)."""
        prev, self._t_prev = self._t_prev, t
        if prev is None:
            return self.dt
        el = t - prev
        if abs(el - self.dt) < 1e-6:
            return self.dt
        return min(max(el, 0.25 * self.dt), 4.0 * self.dt)

    def step(self) -> safety.SafetyOutput:
        t = self.clock.now()
        self.step_dt = self._period(t)
        io = self.io
        io.poll(t)
        jump, cks, estop_can, estop_src = io.take_flags()
        verbs: list[str] = []
        pending = []
        estop_now = estop_can
        for pc in self.link.poll_commands():
            v = pc.cmd.verb
            if v == "heartbeat":
                self.link_t = t
                continue
            if v == "set-params":
                ok, why = self._set_params(pc.cmd.args)
                pc.reply(ok, why)
                continue
            sv = safety.supervisor_verb(v)
            if sv is None:
                pc.reply(False, f"unknown verb {v!r}")
                continue
            ok, why = safety.accepted(sv, self.supervisor.state)
            if ok and sv == "start" and v not in self.plans:
                ok, why = False, f"{v}: {self.plan_errors.get(v, 'no plan')}"
            if not ok:
                pc.reply(False, why)
                continue
            if sv == "stop" and self.plan is not None and self.supervisor.state == safety.State.RUNNING:
                # the operator's stop is the manoeuvre's own stop phase, under running's limits; the
                # supervisor's ramp comes when the controller is done (notes/stopping.md)
                pc.reply(True, self._enter_stop(t, "operator stop"))
                continue
            pending.append((pc, v, sv))
            verbs.append(sv)
            if v == "estop":
                estop_now = True
                estop_src = "zenoh"
            if sv == "start":
                self.plan, self.controller_state = self.plans[v], ctl.ControllerState()
                self.rs = robust_hold.start(self.plan) if self.cfg.controller == "robust" else None
                self._ctl_events = [("warn", n) for n in self.plan.notes]
        m = self._measure(t)
        self.meas = m
        self._calibrate(m)
        self._estimate(m)

        # controller
        controlled = self.supervisor.state == safety.State.STOPPING and self.supervisor.stop_controlled
        running = self.supervisor.state in (safety.State.RUNNING,) or "start" in verbs or controlled
        stopped = False
        if self.plan is not None and running:
            if controlled:  # the supervisor's controlled stop (link loss): the plan's stop phase brings the car to rest
                self._enter_stop(t, "supervisor's controlled stop")
            in_stop = ctl.phase(self.plan, self.controller_state) == "stop"
            u_c = m.u if math.isfinite(m.u) else 0.0
            r_c = m.r if math.isfinite(m.r) else 0.0
            sub = self.controller_state.stop.sub if self.controller_state.stop else None
            if self.rs is not None:
                e = self.estimate
                mr = ctl.Measurement(u_c, r_c, e.beta if e else math.nan, e.beta_std if e else math.nan)
                self.rs, tau_req = robust_hold.step(self.rp, self.controller_params, self.designs[self.plan.name], self.rs, mr,
                                                    self.step_dt, e.grip if e else math.nan)
                self.controller_state = self.rs.inner
                self._ctl_events.extend(self.rs.events)
            else:
                beta_m = self.estimate.beta if ((self.controller_params.beta_feedback or in_stop) and self.estimate) else math.nan
                self.controller_state, tau_req = ctl.step(self.controller_params, self.plan, self.controller_state, ctl.Measurement(u_c, r_c, beta_m),
                                            self.step_dt)
            if self.controller_state.stop and self.controller_state.stop.sub != sub and sub is not None:
                self._note(t, f"stop: {sub} -> {self.controller_state.stop.sub} (u {u_c:.2f} m/s, r {r_c:.2f} rad/s)")
            stopped = self.controller_state.done
            if self.controller_state.done and "stop" not in verbs and self.supervisor.state == safety.State.RUNNING:
                verbs.append("stop")  # the manoeuvre is over (the car at rest): zero torque, stay armed
        else:
            tau_req = (0.0, 0.0, 0.0, 0.0)

        st = io.driver.status
        e = self.estimate
        beta_s = e.beta if e is not None else 0.0
        if self.cfg.safety_beta == "integrator" and math.isfinite(self.beta_int):
            beta_s = self.beta_int
        inp = safety.SafetyInputs(
            t=t, tau_request=tau_req, link_alive_t=self.link_t, imu_last_valid_t=io.imu.t,
            imu_counter_jump=jump, imu_checksum_errors=cks,
            motor_error=tuple([s.axis_error for s in st]), motor_hb_t=tuple([s.hb_t for s in st]),
            axis_closed_loop=tuple([s.closed_loop for s in st]),
            r=m.r, beta_est=beta_s,
            speed=(math.hypot(e.u, e.v) if e is not None else (abs(m.u) if math.isfinite(m.u) else 0.0)),
            estop=estop_now, estop_source=estop_src, commands=tuple(verbs), controller_stopped=stopped,
            bus_down=io.bus_down,
        )
        self.supervisor, out = safety.step(self.supervisor, inp, self.limits)
        self._apply(out, t, estop_now)
        self._answer(pending, out)
        if self.supervisor.state not in (safety.State.RUNNING, safety.State.STOPPING):
            self.plan = self.rs = None
        self._publish(t, out, m, tau_req)
        self.last_out = out
        self.step_count += 1
        return out

    def _enter_stop(self, t: float, why: str) -> str:
        """Jump to the plan's stop segment (recover, brake, rest: vehicle_agent/stop_phase.py), once."""
        plan, cs = self.plan, self.controller_state
        if cs.done or ctl.phase(plan, cs) == "stop":
            return "stop: already in the stop phase"
        last = max((i for i, g in enumerate(plan.segments) if g.kind == "stop"), default=None)
        if last is None:  # a plan without a stop phase: done, the supervisor ramps to zero
            self.controller_state = replace(cs, done=True)
            return f"{why}: the plan has no stop phase: ramp to zero torque"
        self.controller_state = replace(cs, seg=last, t_seg=0.0, z_u=0.0, z_r=0.0, u_prev=math.nan, r_prev=math.nan, stop=None)
        if self.rs is not None:  # the robust hold lets go: its inner (paper) controller flies the stop phase
            self.rs = replace(self.rs, inner=self.controller_state, mode="paper")
        text = f"{why}: controlled stop (recover from the drift, brake to rest, hold), then zero torque"
        self._note(t, text)
        return text

    def _note(self, t: float, text: str) -> None:
        self.link.publish(msg.Event(t_ns=to_ns(t), seq=self._next_seq("event"), level="info",
                                    source="controller", text=text))

    def _apply(self, out: safety.SafetyOutput, t: float, estop_now: bool) -> None:
        io, drv = self.io, self.io.driver
        if estop_now:
            io.send(drv.estop_frames(), t)
        if out.clear_errors:
            io.send(drv.clear_errors_frames(), t)
        if out.axes_closed_loop:
            if not self.axes_live:
                io.send(drv.arm_frames(), t)
                self.axes_live = True
            io.send(drv.torque_frames(out.tau), t)
        elif self.axes_live:
            io.send(drv.disarm_frames(), t)
            self.axes_live = False
        if io.take_link_returned() and not out.axes_closed_loop:
            # the CAN link is back: the axes missed whatever was sent while it was down, so they hear their
            # idle state again (zero torque, IDLE); torque needs the operator's arm (the supervisor latched)
            io.send(drv.disarm_frames(), t)
            self.link.publish(msg.Event(t_ns=to_ns(t), seq=self._next_seq("event"), level="warn", source="can",
                                        text=f"CAN link back: idle state re-sent to the axes; supervisor "
                                             f"{out.state.value}, torque only after reset/arm"))

    def _answer(self, pending, out: safety.SafetyOutput) -> None:
        for pc, v, sv in pending:
            ev = next((e for e in out.events if e.verb == sv), None)
            if ev is None:
                pc.reply(True, f"{v}: accepted")
            else:
                pc.reply(ev.kind != safety.Kind.REFUSED, ev.reason)

    def _set_params(self, args: dict) -> tuple[bool, str]:
        allowed = {"beta_feedback": bool, "safety_beta": str, "controller": str}
        if self.supervisor.state in (safety.State.RUNNING, safety.State.STOPPING):
            return False, "set-params refused while running"
        bad = [k for k in args if k not in allowed or not isinstance(args[k], allowed[k])]
        if bad:
            return False, f"set-params: unknown or mistyped keys {bad}; settable: {sorted(allowed)}"
        if "safety_beta" in args and args["safety_beta"] not in ("ukf", "integrator"):
            return False, "set-params: safety_beta must be 'ukf' or 'integrator'"
        if "controller" in args and args["controller"] not in robust_hold.CONTROLLERS:
            return False, f"set-params: controller must be one of {list(robust_hold.CONTROLLERS)}"
        self.cfg = replace(self.cfg, **args)
        if "beta_feedback" in args:
            self.controller_params = replace(self.controller_params, beta_feedback=args["beta_feedback"])
        return True, f"set-params: {args}"

    # ---------------------------------------------------------- telemetry
    def _publish(self, t: float, out: safety.SafetyOutput, m: Measurements, tau_req) -> None:
        link = self.link
        t_ns = to_ns(t)
        plan, cs = self.plan, self.controller_state
        ph = ctl.phase(plan, cs) if plan is not None else "idle"
        if self.rs is not None:  # the reference actually flown (moved where the commanded drift is not feasible)
            ref = robust_hold.reference(self.rs)
        else:
            ref = ctl.reference(plan, cs) if plan is not None else (0.0, 0.0, 0.0)
        e = self.estimate
        fin = lambda x: x if (x is not None and math.isfinite(x)) else None
        link.publish(msg.State(
            t_ns=t_ns, seq=self._next_seq("state"), phase=ph, ref=msg.Ref(u=ref[0], beta=ref[1], r=ref[2]),
            u=fin(m.u), r=fin(m.r),
            beta_est=fin(e.beta) if e else None, beta_std=fin(e.beta_std) if e else None,
            beta_int=fin(self.beta_int), u_est=fin(e.u) if e else None, v_est=fin(e.v) if e else None,
            r_est=fin(e.r) if e else None,
            X=self.pose[0] if e else None, Y=self.pose[1] if e else None, psi=self.pose[2] if e else None,
            safety_state=out.state.value))
        link.publish(msg.TorqueCmd(t_ns=t_ns, seq=self._next_seq("torque_cmd"), tau=list(out.tau)))
        st = self.io.driver.status
        link.publish(msg.Feedback(t_ns=t_ns, seq=self._next_seq("feedback"),
                               tau_meas=[s.tau_meas if math.isfinite(s.tau_meas) else 0.0 for s in st],
                               wheel_speed=[s.omega if math.isfinite(s.omega) else 0.0 for s in st],
                               axis_state=[int(s.axis_state) for s in st],
                               axis_error=[int(s.axis_error) for s in st]))
        prev = self.last_out.state if self.last_out else None
        if out.events or out.state != prev or self.step_count % self.cfg.can_stats_every == 0:
            ev = out.events[-1] if out.events else None
            link.publish(msg.Safety(t_ns=t_ns, seq=self._next_seq("safety"), state=out.state.value,
                                 reason=self.supervisor.fault_reason or (ev.reason if ev else out.state.value),
                                 event=ev.kind if ev else None))
        for level, text in self._ctl_events:
            link.publish(msg.Event(t_ns=t_ns, seq=self._next_seq("event"), level=level, source="controller", text=text))
        self._ctl_events = []
        for ev in out.events:
            level = "error" if ev.to_state == safety.State.FAULTED else (
                "warn" if ev.kind in (safety.Kind.REFUSED, safety.Kind.LINK) else "info")
            link.publish(msg.Event(t_ns=t_ns, seq=self._next_seq("event"), level=level, source="safety",
                                text=f"{ev.from_state.value} -> {ev.to_state.value}: {ev.reason} [{ev.kind}]"))
        if self.step_count % self.cfg.can_stats_every == 0:
            s = self.io.stats
            el = max(t, self.dt)
            ages = [None if x.hb_t is None else max(0.0, (t - x.hb_t) * 1e3) for x in st]
            link.publish(msg.CanStats(t_ns=t_ns, seq=self._next_seq("can_stats"), rx_frames=s.rx_frames,
                                   tx_frames=s.tx_frames, rx_errors=dict(s.rx_errors), error_frames=s.error_frames,
                                   bus_load=(s.rx_bits + s.tx_bits) / el / 1e6, age_ms=ages,
                                   tx_errors=s.tx_errors, rx_dropped=self.io.rx_dropped()))

    # ----------------------------------------------------------- lifecycle
    def shutdown(self) -> None:
        """Idle the axes before exit (SIGINT/SIGTERM)."""
        if self.stopped:
            return
        t = self.clock.now()
        self.supervisor, out = safety.step(self.supervisor, safety.SafetyInputs(t=max(t, self.supervisor.t or t), shutdown=True),
                                    self.limits)
        self.io.send(self.io.driver.disarm_frames(), t)
        self.axes_live = False
        self._publish(t, out, self.meas, (0.0,) * 4)
        self.stopped = True

    def run_realtime(self, should_stop, max_periods: Optional[int] = None) -> None:
        """Run periods on the clock until should_stop() (bounded by max_periods)."""
        t_next = self.clock.now()
        n = 0
        try:
            while not should_stop() and (max_periods is None or n < max_periods):
                self.step()
                n += 1
                t_next += self.dt
                now = self.clock.now()
                if now > t_next + 5 * self.dt:  # overran badly: resynchronise rather than burst
                    t_next = now
                self.clock.sleep_until(t_next)
        finally:
            self.shutdown()
