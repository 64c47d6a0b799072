"""Live Rerun view of one or more cars: trajectory, heading, wheel torques, r / beta / u.

High-rate messages are queued per vehicle and stream as they arrive and
turned into numpy columns for ``send_columns`` every ``flush_interval_s``
(DESIGN.md "Logs": never one ``log`` call per sample, and no per-sample
Python work beyond the queue append); only the trajectory polylines (at
most once per ``trail_interval_s``) and rare text events use ``log``. A blueprint is sent at start and again when a new
vehicle shows up, so the layout is useful on first open.

Entity layout, per vehicle ``<v>`` (SI units, as in the logs):

    /<v>/world/path        LineStrips3D   HIL truth trajectory (when a HIL sends it)
    /<v>/world/path_est    LineStrips3D   the agent's dead-reckoned X, Y
    /<v>/world/car         Transform3D    pose (truth if present, else dead-reckoned), static body box
    /<v>/world/car/heading Arrows3D       static arrow along the body x axis
    /<v>/world/car/torque  Arrows3D       wheel torques, one arrow per wheel (columns)
    /<v>/r/agent, /<v>/r/truth            yaw rate [rad/s]: agent (meas, est, ref), HIL truth
    /<v>/beta/agent, /<v>/beta/truth      sideslip [rad]: agent (UKF est, integrator, ref), HIL truth
    /<v>/u/agent, /<v>/u/truth            speed [m/s]: agent (meas, est, ref), HIL truth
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
_BATCHED = frozenset(("state", "truth", "torque_cmd", "feedback"))
# the agent's series of each quantity, one entity each: the State fields, in the column order flush() builds
_AGENT_SERIES = (("r", ("meas", "est", "ref")), ("beta", ("est", "int", "ref")), ("u", ("meas", "est", "ref")))
_COLORS = [(230, 80, 60), (60, 140, 230), (80, 190, 90), (200, 160, 40), (160, 90, 200)]


class RerunError(Exception):
    """The Rerun sink could not be started (bad mode, viewer not reachable...)."""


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
                 flush_interval_s: float = 0.5, trail_points: int = 5000, trail_interval_s: float = 1.0):
        import rerun as rr

        self.rr = rr
        self.kind, self.arg = parse_mode(spec)
        if self.kind == "off":
            raise RerunError("RerunView needs a mode other than off")
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self.trail_points = trail_points
        self.vehicles: list[str] = []
        self._queued: dict[tuple[str, str], list[tuple[int, Any]]] = {}
        self.trail_interval_ns = int(trail_interval_s * 1e9)
        self._last_trail_ns = 0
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
        for q, kinds in _AGENT_SERIES:
            rec.log(f"/{vid}/{q}/agent", rr.SeriesLines(names=[f"{vid} {q} {k}" for k in kinds]), static=True)
            rec.log(f"/{vid}/{q}/truth", rr.SeriesLines(names=[f"{vid} {q} truth"]), static=True)
        try:
            rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        except Exception:
            pass

    # input

    def add(self, vid: str, kind: str, msg: m.Message, rx_ns: int) -> None:
        """kind: the telemetry stream name, 'truth' or 'frames' (ignored).

        The high-rate streams are only queued here, as they came; flush()
        turns each queue into numpy columns at once (one pass per stream and
        flush, not per sample and series)."""
        if vid not in self.vehicles:
            self._add_vehicle(vid)
        self.samples += 1
        if kind in _BATCHED:
            q = self._queued.get((vid, kind))
            if q is None:
                q = self._queued[(vid, kind)] = []
                if kind == "truth":
                    self._has_truth.add(vid)  # the car's pose is the truth's from now on
            q.append((rx_ns, msg))
        elif kind == "event":
            ev: m.Event = msg  # type: ignore[assignment]
            self.text(f"/{vid}/events", f"[{ev.source}] {ev.text}", ev.level, rx_ns)
        elif kind == "cmd_reply":
            cr: m.CommandReply = msg  # type: ignore[assignment]
            self.text(f"/{vid}/events", f"cmd {cr.verb}: {'accepted' if cr.accepted else 'REJECTED'} ({cr.reason})",
                      "info" if cr.accepted else "warn", rx_ns)
        # safety: state changes arrive as text via text() from the recorder

    def _trail(self, name: str, xy: np.ndarray) -> None:
        """Append points (n x 2) to a trail, skipping those closer than 2 cm to the last kept one."""
        p = self._path.get(name)
        if p is None:
            p = self._path[name] = []
        n0 = len(p)
        for x, y in xy.tolist():
            if p and abs(p[-1][0] - x) < 0.02 and abs(p[-1][1] - y) < 0.02:
                continue
            p.append((x, y))
        if len(p) > self.trail_points:
            del p[: len(p) - self.trail_points]
        if len(p) != n0 or n0 >= self.trail_points:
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
        self._last_flush_ns = now_ns
        self.flushes += 1
        queued, self._queued = self._queued, {}
        for (vid, kind), rows in queued.items():
            rx = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            ag = np.fromiter((r[1].t_ns for r in rows), dtype=np.int64, count=len(rows))
            msgs = [r[1] for r in rows]
            if kind == "state":
                # None -> NaN: each series sends only its rows with a value
                a = np.array([(s.r, s.r_est, s.ref.r, s.beta_est, s.beta_int, s.ref.beta, s.u, s.u_est, s.ref.u,
                               s.X, s.Y, s.psi) for s in msgs], dtype=float)
                for j, (q, _) in enumerate(_AGENT_SERIES):
                    self._multi(f"/{vid}/{q}/agent", rx, ag, a[:, 3 * j:3 * j + 3])
                pose = a[:, 9:12]
                ok = ~np.isnan(pose).any(axis=1)
                if ok.any():
                    self._trail(f"{vid}/est", pose[ok, :2])
                    if vid not in self._has_truth:
                        self._pose(f"/{vid}/world/car", rx[ok], ag[ok], pose[ok])
            elif kind == "truth":
                self._has_truth.add(vid)
                a = np.array([(t.r, t.beta, t.u, t.X, t.Y, t.psi) for t in msgs], dtype=float)
                for j, q in enumerate(("r", "beta", "u")):
                    self._scalars(f"/{vid}/{q}/truth", rx, ag, a[:, j])
                self._multi(f"/{vid}/torque/truth", rx, ag, np.array([t.tau for t in msgs], dtype=float))
                self._pose(f"/{vid}/world/car", rx, ag, a[:, 3:6])
                self._trail(f"{vid}/truth", a[:, 3:5])
            elif kind == "torque_cmd":
                tau = np.array([t.tau for t in msgs], dtype=float)
                self._multi(f"/{vid}/torque/cmd", rx, ag, tau)
                self._arrows(f"/{vid}/world/car/torque", rx, ag, tau)
            elif kind == "feedback":
                self._multi(f"/{vid}/torque/meas", rx, ag, np.array([f.tau_meas for f in msgs], dtype=float))
        if self._path_dirty and (now_ns == 0 or now_ns - self._last_trail_ns >= self.trail_interval_ns):
            self._send_trails(now_ns)

    def _index(self, rx: np.ndarray, ag: np.ndarray) -> list:
        rr = self.rr
        return [rr.TimeColumn("rx_time", timestamp=rx.astype("datetime64[ns]")),
                rr.TimeColumn("agent_time", duration=ag.astype("timedelta64[ns]"))]

    def _scalars(self, path: str, rx: np.ndarray, ag: np.ndarray, v: np.ndarray) -> None:
        ok = ~np.isnan(v)
        if not ok.all():
            if not ok.any():
                return
            rx, ag, v = rx[ok], ag[ok], v[ok]
        self.rec.send_columns(path, indexes=self._index(rx, ag), columns=self.rr.Scalars.columns(scalars=v))

    def _multi(self, path: str, rx: np.ndarray, ag: np.ndarray, arr: np.ndarray) -> None:
        """n x k values as k series of one entity (NaN: no value, a gap in that series)."""
        ok = ~np.isnan(arr).all(axis=1)
        if not ok.all():
            if not ok.any():
                return
            rx, ag, arr = rx[ok], ag[ok], arr[ok]
        n, k = arr.shape
        cols = self.rr.Scalars.columns(scalars=arr.ravel()).partition([k] * n)
        self.rec.send_columns(path, indexes=self._index(rx, ag), columns=cols)

    def _pose(self, path: str, rx: np.ndarray, ag: np.ndarray, xypsi: np.ndarray) -> None:
        n = len(xypsi)
        half = 0.5 * xypsi[:, 2]
        quat = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)  # xyzw
        trans = np.stack([xypsi[:, 0], xypsi[:, 1], np.zeros(n)], axis=1)
        self.rec.send_columns(path, indexes=self._index(rx, ag),
                              columns=self.rr.Transform3D.columns(translation=trans, quaternion=quat))

    def _arrows(self, path: str, rx: np.ndarray, ag: np.ndarray, tau: np.ndarray) -> None:
        n = len(tau)
        vec = np.zeros((n * 4, 3))
        vec[:, 0] = tau.ravel() * _TORQUE_ARROW_M_PER_NM
        org = np.tile(np.asarray(_WHEEL_XYZ), (n, 1))
        cols = self.rr.Arrows3D.columns(vectors=vec, origins=org).partition([4] * n)
        self.rec.send_columns(path, indexes=self._index(rx, ag), columns=cols)

    def _send_trails(self, now_ns: int) -> None:
        rr, rec = self.rr, self.rec
        self._last_trail_ns = now_ns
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

