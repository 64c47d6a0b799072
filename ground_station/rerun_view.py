"""Live Rerun view of one or more cars: trajectory, heading, wheel torques, r / beta / u.

High-rate values are buffered per series and sent with ``send_columns``
every ``flush_interval_s`` (DESIGN.md "Logs": never one ``log`` call per
sample); only the trajectory polyline (one call per flush) and rare text
events use ``log``. A blueprint is sent at start and again when a new
vehicle shows up, so the layout is useful on first open.

Entity layout, per vehicle ``<v>`` (SI units, as in the logs):

    /<v>/world/path        LineStrips3D   HIL truth trajectory (when a HIL sends it)
    /<v>/world/path_est    LineStrips3D   the agent's dead-reckoned X, Y
    /<v>/world/car         Transform3D    pose (truth if present, else dead-reckoned), static body box
    /<v>/world/car/heading Arrows3D       static arrow along the body x axis
    /<v>/world/car/torque  Arrows3D       wheel torques, one arrow per wheel (columns)
    /<v>/r/{meas,est,ref,truth}            yaw rate [rad/s]
    /<v>/beta/{est,int,ref,truth}          sideslip [rad] (UKF, integrator, reference, HIL truth)
    /<v>/u/{meas,est,ref,truth}            speed [m/s]
    /<v>/torque/{cmd,meas,truth}           4 series each, FL FR RL RR [N m]
    /<v>/events                            TextLog

Two timelines: ``rx_time`` (the ground station's receive clock, shared by
every car) and ``agent_time`` (each sender's own monotonic clock).
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from protocol import messages as m

WHEELS = ("FL", "FR", "RL", "RR")
# Drawing geometry only (the paper's car: lf = lr = 0.175 m, track 0.31 m);
# the ground station does not import vehicle_agent.
_LF, _LR, _HB = 0.175, 0.175, 0.155
_WHEEL_XYZ = [[_LF, _HB, 0.0], [_LF, -_HB, 0.0], [-_LR, _HB, 0.0], [-_LR, -_HB, 0.0]]
_TORQUE_ARROW_M_PER_NM = 0.25
_COLORS = [(230, 80, 60), (60, 140, 230), (80, 190, 90), (200, 160, 40), (160, 90, 200)]


class RerunError(Exception):
    """The Rerun sink could not be started (bad mode, viewer not reachable...)."""


class _Series:
    """One entity's pending samples: receive times, sender times, values."""

    __slots__ = ("rx", "ag", "vals")

    def __init__(self) -> None:
        self.rx: list[int] = []
        self.ag: list[int] = []
        self.vals: list[Any] = []

    def add(self, rx_ns: int, t_ns: int, v: Any) -> None:
        self.rx.append(rx_ns)
        self.ag.append(t_ns)
        self.vals.append(v)

    def take(self) -> tuple[list[int], list[int], list[Any]]:
        out = (self.rx, self.ag, self.vals)
        self.rx, self.ag, self.vals = [], [], []
        return out


def parse_mode(spec: str) -> tuple[str, Optional[str]]:
    """'spawn' | 'connect' | 'connect:URL' | 'save:PATH' | 'off' -> (kind, argument)."""
    if spec in ("off", "spawn", "connect"):
        return spec, None
    kind, sep, arg = spec.partition(":")
    if sep and kind in ("save", "connect") and arg:
        return kind, arg
    raise RerunError(f"--rerun must be spawn, connect[:URL], save:PATH or off, got {spec!r}")


class RerunView:
    def __init__(self, spec: str, application_id: str = "drift-hil-ground-station",
                 flush_interval_s: float = 0.2, trail_points: int = 5000):
        import rerun as rr

        self.rr = rr
        self.kind, self.arg = parse_mode(spec)
        if self.kind == "off":
            raise RerunError("RerunView needs a mode other than off")
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self.trail_points = trail_points
        self.vehicles: list[str] = []
        self._series: dict[str, _Series] = {}
        self._path: dict[str, list[tuple[float, float]]] = {}
        self._path_dirty: set[str] = set()
        self._last_flush_ns = 0
        self._has_truth: set[str] = set()
        self.samples = 0
        self.flushes = 0
        self.rec = rr.RecordingStream(application_id)
        bp = self.blueprint()
        try:
            if self.kind == "save":
                self.rec.save(self.arg, default_blueprint=bp)
            elif self.kind == "spawn":
                self.rec.spawn(default_blueprint=bp)
            else:
                self.rec.connect_grpc(self.arg, default_blueprint=bp)
        except Exception as e:
            raise RerunError(f"rerun {spec}: {e}") from None

    # layout

    def blueprint(self):
        import rerun.blueprint as rrb

        vs = self.vehicles or ["*"]
        if self.vehicles:
            cont = lambda sub: [f"/{v}/{sub}/**" for v in self.vehicles]  # noqa: E731
        else:
            cont = lambda sub: [f"/{sub}/**"]  # noqa: E731  (placeholder until a car shows up)
        title = ", ".join(vs)
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name="yaw rate r [rad/s]", origin="/", contents=cont("r")),
            rrb.TimeSeriesView(name="sideslip beta [rad]: truth, UKF, integrator", origin="/", contents=cont("beta")),
            rrb.TimeSeriesView(name="speed u [m/s]", origin="/", contents=cont("u")),
            rrb.TimeSeriesView(name="wheel torque [N m]", origin="/", contents=cont("torque")),
        )
        left = rrb.Vertical(
            rrb.Spatial3DView(name=f"trajectory ({title})", origin="/", contents=cont("world")),
            rrb.TextLogView(name="events", origin="/",
                            contents=[f"/{v}/events" for v in self.vehicles] + ["/ground_station/**"]),
            row_shares=[3, 1],
        )
        return rrb.Blueprint(rrb.Horizontal(left, plots, column_shares=[1, 1]),
                             rrb.TimePanel(timeline="rx_time"), collapse_panels=True)

    def _add_vehicle(self, vid: str) -> None:
        rr = self.rr
        self.vehicles.append(vid)
        color = _COLORS[(len(self.vehicles) - 1) % len(_COLORS)]
        rec = self.rec
        rec.log(f"/{vid}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(f"/{vid}/world/car/body", rr.Boxes3D(centers=[[0.0, 0.0, 0.03]],
                half_sizes=[[(_LF + _LR) / 2 + 0.05, _HB + 0.02, 0.03]], colors=[color],
                labels=[vid]), static=True)
        rec.log(f"/{vid}/world/car/heading", rr.Arrows3D(vectors=[[0.45, 0.0, 0.0]], origins=[[0.0, 0.0, 0.07]],
                colors=[color]), static=True)
        for series, names in (("torque/cmd", [f"{w} cmd" for w in WHEELS]),
                              ("torque/meas", [f"{w} meas" for w in WHEELS]),
                              ("torque/truth", [f"{w} truth" for w in WHEELS])):
            rec.log(f"/{vid}/{series}", rr.SeriesLines(names=names), static=True)
        for q, kinds in (("r", ("meas", "est", "ref", "truth")), ("beta", ("est", "int", "ref", "truth")),
                         ("u", ("meas", "est", "ref", "truth"))):
            for s in kinds:
                rec.log(f"/{vid}/{q}/{s}", rr.SeriesLines(names=[f"{vid} {q} {s}"]), static=True)
        try:
            rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        except Exception:
            pass

    # input

    def _s(self, path: str) -> _Series:
        s = self._series.get(path)
        if s is None:
            s = self._series[path] = _Series()
        return s

    def add(self, vid: str, kind: str, msg: m.Message, rx_ns: int) -> None:
        """kind: the telemetry stream name, 'truth' or 'frames' (ignored)."""
        if vid not in self.vehicles:
            self._add_vehicle(vid)
        t = msg.t_ns
        self.samples += 1
        if kind == "state":
            st: m.State = msg  # type: ignore[assignment]
            for path, val in ((f"/{vid}/r/meas", st.r), (f"/{vid}/r/est", st.r_est), (f"/{vid}/r/ref", st.ref.r),
                              (f"/{vid}/beta/est", st.beta_est), (f"/{vid}/beta/int", st.beta_int),
                              (f"/{vid}/beta/ref", st.ref.beta), (f"/{vid}/u/meas", st.u),
                              (f"/{vid}/u/est", st.u_est), (f"/{vid}/u/ref", st.ref.u)):
                if val is not None:
                    self._s(path).add(rx_ns, t, val)
            if st.X is not None and st.Y is not None and st.psi is not None:
                self._trail(f"{vid}/est", st.X, st.Y)
                if vid not in self._has_truth:
                    self._s(f"/{vid}/world/car").add(rx_ns, t, (st.X, st.Y, st.psi))
        elif kind == "truth":
            tr: m.HilTruth = msg  # type: ignore[assignment]
            self._has_truth.add(vid)
            self._s(f"/{vid}/r/truth").add(rx_ns, t, tr.r)
            self._s(f"/{vid}/beta/truth").add(rx_ns, t, tr.beta)
            self._s(f"/{vid}/u/truth").add(rx_ns, t, tr.u)
            self._s(f"/{vid}/torque/truth").add(rx_ns, t, tr.tau)
            self._s(f"/{vid}/world/car").add(rx_ns, t, (tr.X, tr.Y, tr.psi))
            self._trail(f"{vid}/truth", tr.X, tr.Y)
        elif kind == "torque_cmd":
            self._s(f"/{vid}/torque/cmd").add(rx_ns, t, msg.tau)  # type: ignore[attr-defined]
            self._s(f"/{vid}/world/car/torque").add(rx_ns, t, msg.tau)  # type: ignore[attr-defined]
        elif kind == "feedback":
            self._s(f"/{vid}/torque/meas").add(rx_ns, t, msg.tau_meas)  # type: ignore[attr-defined]
        elif kind == "event":
            ev: m.Event = msg  # type: ignore[assignment]
            self.text(f"/{vid}/events", f"[{ev.source}] {ev.text}", ev.level, rx_ns)
        elif kind == "safety":
            pass  # state changes arrive as text via text() from the recorder
        elif kind == "cmd_reply":
            cr: m.CommandReply = msg  # type: ignore[assignment]
            self.text(f"/{vid}/events", f"cmd {cr.verb}: {'accepted' if cr.accepted else 'REJECTED'} ({cr.reason})",
                      "info" if cr.accepted else "warn", rx_ns)

    def _trail(self, name: str, x: float, y: float) -> None:
        p = self._path.get(name)
        if p is None:
            p = self._path[name] = []
        # Keep the polyline light: skip points closer than 2 cm to the last one.
        if p and abs(p[-1][0] - x) < 0.02 and abs(p[-1][1] - y) < 0.02:
            return
        p.append((x, y))
        if len(p) > self.trail_points:
            del p[: len(p) - self.trail_points]
        self._path_dirty.add(name)

    def text(self, path: str, text: str, level: str, rx_ns: int) -> None:
        rr = self.rr
        lvl = {"info": "INFO", "warn": "WARN", "error": "ERROR"}.get(level, "INFO")
        self.rec.set_time("rx_time", timestamp=np.datetime64(rx_ns, "ns"))
        self.rec.log(path, rr.TextLog(text, level=lvl))

    # output

    def maybe_flush(self, now_ns: int) -> None:
        if now_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush(now_ns)

    def flush(self, now_ns: int = 0) -> None:
        rr = self.rr
        rec = self.rec
        self._last_flush_ns = now_ns
        self.flushes += 1
        for path, s in self._series.items():
            if not s.rx:
                continue
            rx, ag, vals = s.take()
            idx = [rr.TimeColumn("rx_time", timestamp=np.array(rx, dtype="datetime64[ns]")),
                   rr.TimeColumn("agent_time", duration=np.array(ag, dtype="timedelta64[ns]"))]
            n = len(vals)
            if path.endswith("/world/car"):
                a = np.asarray(vals, dtype=float)
                half = 0.5 * a[:, 2]
                quat = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)  # xyzw
                trans = np.stack([a[:, 0], a[:, 1], np.zeros(n)], axis=1)
                rec.send_columns(path, indexes=idx, columns=rr.Transform3D.columns(translation=trans, quaternion=quat))
            elif path.endswith("/world/car/torque"):
                tau = np.asarray(vals, dtype=float)  # n x 4
                vec = np.zeros((n * 4, 3))
                vec[:, 0] = tau.ravel() * _TORQUE_ARROW_M_PER_NM
                org = np.tile(np.asarray(_WHEEL_XYZ), (n, 1))
                cols = rr.Arrows3D.columns(vectors=vec, origins=org).partition([4] * n)
                rec.send_columns(path, indexes=idx, columns=cols)
            elif isinstance(vals[0], list):
                arr = np.asarray(vals, dtype=float)
                k = arr.shape[1]
                rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=arr.ravel()).partition([k] * n))
            else:
                rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(vals, dtype=float)))
        if self._path_dirty:
            if now_ns:
                rec.set_time("rx_time", timestamp=np.datetime64(now_ns, "ns"))
            for name in sorted(self._path_dirty):
                vid, _, src = name.partition("/")
                pts = np.asarray(self._path[name], dtype=float)
                pts3 = np.c_[pts, np.zeros(len(pts))]
                ent = f"/{vid}/world/path" if src == "truth" else f"/{vid}/world/path_est"
                rec.log(ent, rr.LineStrips3D([pts3], radii=0.01))
            self._path_dirty.clear()

    def close(self) -> None:
        try:
            self.flush()
            self.rec.flush(timeout_sec=10.0)
        except Exception:
            pass
        try:
            self.rec.disconnect()
        except Exception:
            pass

