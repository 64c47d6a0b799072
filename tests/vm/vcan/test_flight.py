"""Two processes as on the car: `hil plant --can vcan0` and `vehicle-agent --can vcan0`, over real SocketCAN.

Runs inside the VM tier (one boot, see tests/vm/README.md); on a host without
vcan0 tests/vm/conftest.py skips it. One module fixture flies the whole
session once, because every Python process start costs seconds to minutes
under emulation; the tests then check its parts:

    plant process  <-- vcan0 (SocketCAN) -->  agent process
         |  Zenoh (truth)                        |  Zenoh (telemetry, commands)
         +---------->  ground-station  <---------+        this pytest process:
                       (process, records MCAP)             capture of vcan0 (can.Logger -> candump .log),
                                                           commands as `ground-station cmd` sends them
                                                           (ground_station.commands.send_command),
                                                           a Zenoh watcher on the agent's telemetry

Timeline, on the slowed clock (--time-scale, default 0.05: software
emulation runs Python 10-40x slower than the host and at 0.1 the agent,
plant, ground station and capture together need more than the guest's two
CPUs; protocol, processes and timing logic are unchanged, only the pace).
Times below are the agent's (scaled) seconds:

1. arm, inject three CAN error frames, `circle` with a shortened plan
   (vehicle_agent/controller_params.toml copied with [circle] accel_s,
   hold_s, stop_s = SHORT_CIRCLE; pulse and gains untouched), wait for the
   manoeuvre to end (phase idle, supervisor armed), disarm. The capture of
   this first circle is also written to its own file, for `hil replay`.
2. arm, `circle` again; LINK_DOWN_AFTER_S into the pulse (the drift entry,
   rear torques ~0.45 N m apart) `ip link set vcan0 down` for LINK_DOWN_FOR_S, then up.
   The supervisor must fault (zero torque, axes idle) within its motor
   heartbeat timeout, the event must be in the log, the emulated motor
   controllers idle on their watchdog, the car coasts.
3. reset, arm, then stop the ground station: with no heartbeat the agent
   must disarm after its link timeout *on its scaled clock* (the ground
   station's heartbeat is 10 Hz of wall clock, i.e. 10/SCALE Hz of the
   agent's).
4. SIGINT agent and plant; both must exit cleanly.

The second circle's hold, if it starts at all, ends inside the table's 1 s
settling window, so the paper's table (hold phases only) is the first
circle's. A circle counts only if the emulation kept real time (the virtual
car's lag over its hold, PLANT_LAG_MAX_S); a circle that lagged or that
faulted because the virtual car went silent is flown once more, and says so.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Optional

import pytest

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
VID = "car0"
SCALE = float(os.environ.get("DRIFT_HIL_VCAN_TIME_SCALE", "0.05"))
ESTIMATOR = os.environ.get("DRIFT_HIL_VCAN_ESTIMATOR", "none")  # as the lockstep table tests; ukf: +1 min of imports
# Scaled seconds. The car is at 2 m/s ~0.5 s into the accelerate phase; the table skips the first 1.0 s
# of a hold. Lockstep runs of this plan meet the table with a 3x margin (seeds 0-3: yaw-rate RMSE
# <= 0.0075 rad/s against the paper's 0.0254).
SHORT_CIRCLE = {"accel_s": 1.5, "hold_s": 2.0, "stop_s": 0.5}
HOLD_S = SHORT_CIRCLE["hold_s"]
PULSE_S = 1.5  # controller_params.toml [circle] pulse_s (unchanged; a longest time: it ends at |r| = 1.8 rad/s)
# Scaled s into the second circle's pulse: the pulse lasts ~0.2 s, so this lands at its end or at the start
# of the hold, with the rear torques ~0.45 N m apart, and inside the hold's 1 s settling window, so the
# second circle adds nothing to the table. (Its accelerate phase needs almost no torque: the car is still
# rolling at ~1.9 m/s from the first circle.)
LINK_DOWN_AFTER_S = 0.15
LINK_DOWN_FOR_S = 0.3  # scaled s: past the motor heartbeat timeout (0.1) and the ODrive watchdog (0.2)
COAST_S = 0.2  # scaled s of truth recorded after the link is back
ATTEMPTS = 2  # a circle is flown again only if the emulation failed (see retry_if_the_plant_stalled)
STALL_S = 0.5 * 0.1 / SCALE  # wall s of bus silence = half the agent's motor heartbeat timeout
PLANT_LAG_MAX_S = 0.010  # scaled s: the virtual car's worst lag behind the clock over the hold (2 periods)
IMU_STATUS_ID, IMU_HZ = 0x092, 200.0  # protocol/drift.dbc IMU_STATUS; hil.imu_emu.ImuEmuConfig.rate_hz
ERROR_FRAMES = 3
CONTROL_HZ = 200
# The agent runs at Nice=-10 on the car (deploy/systemd/vehicle-agent.service); so does the plant here, which
# stands for the physics and the motor/IMU controllers' own MCUs (they never wait for a laptop). The ground
# station and this process stay at 0, so that their bursts (Zenoh session start, MCAP writes) yield.
NICE = -10
NICE_PLANT = -15  # the physics never waits: when the guest is short of CPU, the agent should be late, not the car
STARTUP_S = 300.0  # wall s for the three processes to import and come up (emulated Python)
CMD_TIMEOUT_S = 10.0  # wall s per `ground-station cmd` attempt
EXIT_S = 60.0  # wall s for a process to exit after SIGINT
REPO = Path(__file__).resolve().parents[3]


def wall(scaled_s: float) -> float:
    """Wall seconds for a span of the agent's scaled clock."""
    return scaled_s / SCALE


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entry(name: str, module: str) -> list[str]:
    """The console script from the venv (what a user runs), else `python -m module`."""
    exe = shutil.which(name, path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    return [exe] if exe else [sys.executable, "-m", module]


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", CHANNEL, *args], check=True, timeout=10)


def _log(msg: str) -> None:
    # sys.__stdout__: the monitor thread logs while a test may have redirected sys.stdout
    print(f"[flight +{time.monotonic() - _T0:6.1f}s] {msg}", file=sys.__stdout__, flush=True)


_T0 = time.monotonic()


# ------------------------------------------------------------------ pieces


class Proc:
    """A child process with stdout+stderr in a file (never a pipe that could fill and block it)."""

    def __init__(self, name: str, argv: list[str], out: Path, nice: int = 0):
        self.name, self.argv, self.path = name, argv, out
        self._fh = open(out, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen((["nice", "-n", str(nice)] if nice else []) + argv, stdout=self._fh,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=REPO)
        self.rc: Optional[int] = None

    def text(self) -> str:
        try:
            return self.path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 25) -> str:
        return "\n".join(f"  [{self.name}] {ln}" for ln in self.text().splitlines()[-n:])

    def alive(self) -> bool:
        return self.p.poll() is None

    def cpu_s(self) -> float:
        """CPU seconds (user + system) the process has used so far; NaN once it is gone."""
        try:
            fields = Path(f"/proc/{self.p.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            return math.nan
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self, timeout: float = EXIT_S) -> Optional[int]:
        """SIGINT, wait (bounded), SIGKILL if it hangs; returns the exit code (None: had to kill)."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.rc = self.p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=30)
                self.rc = None
        else:
            self.rc = self.p.returncode
        self._fh.close()
        return self.rc


class Capture(threading.Thread):
    """Everything on vcan0 into candump -L files (python-can's can.Logger), as `candump -L vcan0` would.

    A socket of its own with error frames on and no filters; its receive
    buffer is raised (root: SO_RCVBUFFORCE) so that a slow moment of this
    thread cannot cost frames. The first file gets every frame; the second
    only until close_circle() (the first circle, for `hil replay`).
    """

    SO_RCVBUFFORCE = 33

    def __init__(self, path_all: Path, path_circle: Path):
        super().__init__(name="capture", daemon=True)
        import can

        self.can = can
        self.bus = can.Bus(interface="socketcan", channel=CHANNEL)
        self.bus.socket.setsockopt(socket.SOL_SOCKET, self.SO_RCVBUFFORCE, 8 << 20)
        self.w_all = can.Logger(str(path_all))
        self.w_circle = can.Logger(str(path_circle))
        self.paths = (path_all, path_circle)
        self.circle_open = True
        self._close_circle = threading.Event()
        self._halt = threading.Event()
        self.ids: Counter = Counter()
        self.gaps: list[tuple[float, float]] = []  # (monotonic time, wall s) of silences >= 0.25 s
        self.imu_ts: list[float] = []  # kernel stamps of the IMU's status frames: one per sample, 200 Hz plant time
        self._mono_off = time.time() - time.monotonic()  # kernel frame stamps are CLOCK_REALTIME
        self._last_ts: Optional[float] = None
        self.error_frames = 0
        self.bus_errors: list[str] = []
        self.frames = 0

    def silences(self, since: float) -> list[tuple[float, float]]:
        """Bus silences (start on this process' monotonic clock, length in wall s) that began after since."""
        return [(round(t, 2), round(g, 2)) for t, g in list(self.gaps) if t >= since - 1.0]

    def plant_lag(self, t0: float, t1: float) -> float:
        """Worst lag (scaled s) of the virtual car behind the clock between two agent-clock times.

        The IMU emits one sample per 1/IMU_HZ of *plant* time, and the kernel stamps each frame in real
        time; (real - plant) can only grow when the plant falls behind (it is never ahead), so its rise
        above its running minimum is the lag. A lagging plant applies the agent's frames at the wrong
        moment of its own timeline: the run then measures the emulation, not the controller."""
        ts = list(self.imu_ts)
        if len(ts) < 2:
            return math.inf
        worst, lo = 0.0, math.inf
        for k, t in enumerate(ts):
            x = (t - ts[0]) * SCALE - k / IMU_HZ
            lo = min(lo, x)
            t_agent = (t - self._mono_off) * SCALE
            if t_agent > t1:
                break
            if t_agent >= t0:
                worst = max(worst, x - lo)
        return worst

    def close_circle(self) -> None:
        self._close_circle.set()

    def run(self) -> None:
        can = self.can
        while not self._halt.is_set():
            if self.circle_open and self._close_circle.is_set():
                self.w_circle.stop()
                self.circle_open = False
            try:
                m = self.bus.recv(timeout=0.2)
            except can.CanOperationError as e:  # the link went down: the kernel flags the socket once
                self.bus_errors.append(str(e))
                continue
            if m is None:
                continue
            self.frames += 1
            if self._last_ts is not None and m.timestamp - self._last_ts >= 0.25:
                self.gaps.append((self._last_ts - self._mono_off, m.timestamp - self._last_ts))
            self._last_ts = m.timestamp
            if m.is_error_frame:
                self.error_frames += 1
            else:
                self.ids[m.arbitration_id] += 1
                if m.arbitration_id == IMU_STATUS_ID:
                    self.imu_ts.append(m.timestamp)
            self.w_all.on_message_received(m)
            if self.circle_open:
                self.w_circle.on_message_received(m)

    def finish(self) -> None:
        self._halt.set()
        self.join(timeout=10)
        if self.circle_open:
            self.w_circle.stop()
            self.circle_open = False
        self.w_all.stop()
        self.bus.shutdown()


class Watcher:
    """The agent's telemetry as it arrives (own Zenoh session on loopback), for deciding when to act."""

    STREAMS = ("state", "safety", "event")

    def __init__(self, endpoint: str):
        from ground_station.zconf import open_session
        from protocol import keys

        self.session = open_session(None, [endpoint], [], "peer")
        self.lock = threading.Lock()
        self.msgs: dict[str, list[tuple[float, dict]]] = {s: [] for s in self.STREAMS}
        self.subs = [self.session.declare_subscriber(keys.telemetry_key(VID, s), self._cb(s)) for s in self.STREAMS]

    def _cb(self, stream: str) -> Callable:
        def on(sample) -> None:
            try:
                d = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            with self.lock:
                self.msgs[stream].append((time.monotonic(), d))
        return on

    def last(self, stream: str) -> Optional[dict]:
        with self.lock:
            return self.msgs[stream][-1][1] if self.msgs[stream] else None

    def since(self, stream: str, t_wall: float) -> list[dict]:
        with self.lock:
            return [d for tw, d in self.msgs[stream] if tw >= t_wall]

    def close(self) -> None:
        for s in self.subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def wait_for(pred: Callable[[], object], timeout_s: float, what: str, context: Callable[[], str] = lambda: "",
             every_s: float = 0.1):
    """Poll pred until truthy (returned) or fail naming what did not happen; always bounded."""
    end = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{context()}")
        time.sleep(every_s)


def gs_cmd(session, verb: str) -> tuple[int, str]:
    """What `ground-station cmd VERB` does (ground_station.commands.send_command, same exit codes), on
    one Zenoh session kept open for the whole flight. The CLI opens a session per command, and here a
    session start costs both guest CPUs for seconds: often enough to starve the plant past the agent's
    motor heartbeat timeout. Returns (exit code, reply text)."""
    from ground_station import commands as gc

    res = gc.send_command(session, VID, verb, None, CMD_TIMEOUT_S, sender="ground-station.vcan-tier")
    return res.code, res.text


def guest_load() -> str:
    """Load, free memory and pressure stall info of the guest, for the progress lines."""
    out = []
    with contextlib.suppress(OSError):
        out.append("load " + Path("/proc/loadavg").read_text().split()[0])
    with contextlib.suppress(OSError, StopIteration, ValueError):
        mem = Path("/proc/meminfo").read_text().splitlines()
        out.append("avail " + next(ln.split()[1] for ln in mem if ln.startswith("MemAvailable")) + " kB")
    for what in ("cpu", "memory", "io"):
        with contextlib.suppress(OSError, IndexError):
            out.append(f"psi {what} " + Path(f"/proc/pressure/{what}").read_text().split()[1])
    return ", ".join(out)


def rcvlist(name: str) -> str:
    try:
        return Path(f"/proc/net/can/{name}").read_text()
    except OSError as e:
        return f"({e})"


@dataclasses.dataclass
class Flight:
    dir: Path
    mcap: Path
    capture_all: Path
    capture_circle: Path
    controller_file: Path
    replies: list = dataclasses.field(default_factory=list)  # (verb, rc, text, wall time)
    # wall times are time.monotonic() of this process; the agent's clock is that * SCALE
    circle_attempts: list = dataclasses.field(default_factory=list)  # (t0, t1, outcome, reason, plant lag)
    stalls: list = dataclasses.field(default_factory=list)  # (t, silence s) bus silences behind retries
    t_down: tuple = (math.nan, math.nan)  # before / after `ip link set vcan0 down`
    t_up: tuple = (math.nan, math.nan)
    t_gs_stop: float = math.nan
    faulted_seen_wall: float = math.nan
    link_events: list = dataclasses.field(default_factory=list)  # event messages after the ground station stopped
    rcvlist_fil: str = ""
    rcvlist_err: str = ""
    capture_ids: Counter = dataclasses.field(default_factory=Counter)
    capture_error_frames: int = 0
    capture_bus_errors: list = dataclasses.field(default_factory=list)
    capture_frames: int = 0
    capture_mono_off: float = math.nan  # capture timestamp - this value = time.monotonic()
    rc: dict = dataclasses.field(default_factory=dict)
    cpu: dict = dataclasses.field(default_factory=dict)  # name -> (CPU s used, wall s since the start)
    outputs: dict = dataclasses.field(default_factory=dict)
    wall_s: float = 0.0
    _topics: Optional[dict] = None

    def log(self, stream: str) -> list[dict]:
        """Messages of a telemetry stream (or a full topic) from the recorded MCAP; the file is read once."""
        from protocol import keys
        from protocol.mcap_log import read_messages

        if self._topics is None:
            self._topics = {}
            for topic, _, _, d in read_messages(str(self.mcap), warn=False):
                self._topics.setdefault(topic, []).append(d)
        return self._topics.get(stream if "/" in stream else keys.telemetry_key(VID, stream), [])


def shortened_controller_file(dst: Path) -> Path:
    """vehicle_agent/controller_params.toml with [circle]'s SHORT_CIRCLE keys replaced, all else unchanged."""
    src = (REPO / "vehicle_agent" / "controller_params.toml").read_text()
    head, sep, rest = src.partition("[circle]")
    assert sep, "controller_params.toml has no [circle] table"
    for key, value in SHORT_CIRCLE.items():  # the first occurrence after [circle] is [circle]'s own
        rest, n = re.subn(rf"(?m)^{key}\s*=\s*[0-9.]+", f"{key} = {value}", rest, count=1)
        assert n == 1, f"no {key} in [circle]"
    dst.write_text(head + sep + rest)
    return dst


def fly(d: Path) -> Flight:
    import can

    f = Flight(d, d / "run.mcap", d / "capture.log", d / "capture-circle.log",
               shortened_controller_file(d / "controller_params.toml"))
    t_start = time.monotonic()
    ep_agent = f"tcp/127.0.0.1:{free_port()}"
    ep_plant = f"tcp/127.0.0.1:{free_port()}"
    bound_s = f"{600.0 * SCALE:g}"  # --duration is in scaled s: a last bound on each process, 10 min wall
    _ip("up")
    cap = Capture(f.capture_all, f.capture_circle)
    cap.start()
    plant = Proc("plant", _entry("hil", "hil.cli") + [
        "plant", "--can", CHANNEL, "--vehicle", VID, "--time-scale", str(SCALE), "--seed", "0",
        "--zenoh-listen", ep_plant, "--duration", bound_s], d / "plant.out", nice=NICE_PLANT)
    agent = Proc("agent", _entry("vehicle-agent", "vehicle_agent.cli") + [
        "--can", CHANNEL, "--vehicle", VID, "--listen", ep_agent, "--time-scale", str(SCALE),
        "--estimator", ESTIMATOR, "--controller-params", str(f.controller_file), "--duration", bound_s],
        d / "agent.out", nice=NICE)
    gs = Proc("ground-station", _entry("ground-station", "ground_station.cli") + [
        "--connect", ep_agent, "--connect", ep_plant, "--vehicle", VID, "--record", str(f.mcap),
        "--duration", "900"], d / "gs.out")
    procs = (plant, agent, gs)
    watcher: Optional[Watcher] = None
    tx = None

    def ctx() -> str:
        out = "\n".join(p.tail() for p in procs) + f"\n  replies so far: {f.replies}"
        if watcher is not None:
            out += (f"\n  last state: {watcher.last('state')}\n  last safety: {watcher.last('safety')}"
                    f"\n  events: {[d.get('text') for d in watcher.since('event', 0.0)][-8:]}")
        return out

    def alive_check() -> None:
        must = [plant, agent] + ([gs] if math.isnan(f.t_gs_stop) else [])
        dead = [p for p in must if not p.alive()]
        if dead:
            raise AssertionError(f"{', '.join(p.name for p in dead)} exited early (rc "
                                 f"{[p.p.returncode for p in dead]})\n{ctx()}")

    def command(verb: str, attempts: int = 20, pause_s: float = 1.0) -> str:
        """Send until accepted (a refusal, e.g. 'heartbeat never received' at start-up, is retried)."""
        for _ in range(attempts):
            alive_check()
            rc, text = gs_cmd(watcher.session, verb)
            f.replies.append((verb, rc, text, time.monotonic()))
            _log(f"ground-station cmd {verb}: rc {rc}: {text}")
            if rc == 0:
                return text
            if rc not in (1, 3):
                raise AssertionError(f"ground-station cmd {verb} exited {rc}: {text}\n{ctx()}")
            time.sleep(pause_s)
        raise AssertionError(f"{verb} never accepted after {attempts} attempts\n{ctx()}")

    def state() -> dict:
        return watcher.last("state") or {}

    def retry_if_the_plant_stalled(what: str, since: float, attempt: int) -> None:
        """A fault is retried only when the virtual car itself went silent (the capture's kernel timestamps
        show no frame for >= STALL_S wall): then the emulation failed, not the agent. Anything else fails."""
        why = (watcher.last("safety") or {}).get("reason", "")
        gaps = cap.silences(since)
        f.stalls.extend(gaps)
        stalled = [g for g in gaps if g[1] >= STALL_S]
        if attempt >= ATTEMPTS or not stalled or "heartbeat" not in why:
            raise AssertionError(f"{what}: {why}\n  bus silences since the attempt began (wall s): {gaps}\n{ctx()}")
        _log(f"{what}: {why}; the virtual car sent nothing for {max(g[1] for g in stalled):.1f} s wall "
             f"(a guest-wide stall: host contention); retrying (attempt {attempt + 1} of {ATTEMPTS})")

    try:
        wait_for(lambda: (alive_check(), "disarmed" in agent.text())[1], STARTUP_S,
                 "vehicle-agent to come up (its 'disarmed' banner)", ctx, every_s=0.5)
        _log("agent up")
        watcher = Watcher(ep_agent)
        monitor_stop = threading.Event()

        def monitor() -> None:  # a line every 10 s wall, so a slow or stuck run shows where it is
            while not monitor_stop.wait(10.0):
                st = watcher.last("state") or {}
                _log(f"  agent t={st.get('t_ns', 0) / 1e9:.2f} phase {st.get('phase')} {st.get('safety_state')} "
                     f"u={st.get('u') or 0:.2f} r={st.get('r') or 0:.2f} | {guest_load()}")

        threading.Thread(target=monitor, daemon=True).start()
        wait_for(lambda: (alive_check(), "recording" in gs.text())[1], STARTUP_S,
                 "the ground station to record", ctx, every_s=0.5)
        wait_for(lambda: (alive_check(), state().get("u") is not None and state().get("r") is not None)[1],
                 STARTUP_S, "the agent to hear the plant (u and r in its state)", ctx, every_s=0.5)
        t_heard = state()["t_ns"]
        _log("plant heard; the agent averages its gyro for 0.5 s (scaled) before arming")
        wait_for(lambda: state().get("t_ns", 0) >= t_heard + 0.55e9, wall(0.55) + 30, "0.5 s of gyro calibration",
                 ctx, every_s=0.1)

        # 1. the first circle
        command("arm")
        f.rcvlist_fil, f.rcvlist_err = rcvlist("rcvlist_fil"), rcvlist("rcvlist_err")
        tx = can.Bus(interface="socketcan", channel=CHANNEL)
        for _ in range(ERROR_FRAMES):  # error frames must be counted and survived, not fatal
            tx.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False),
                    timeout=1.0)
        manoeuvre_s = SHORT_CIRCLE["accel_s"] + PULSE_S + HOLD_S + SHORT_CIRCLE["stop_s"]
        for attempt in range(1, ATTEMPTS + 1):
            time.sleep(wall(0.1))  # the axes report closed loop with their next heartbeat
            command("circle")
            t0 = time.monotonic()
            seen_hold = [False]

            def over() -> bool:
                alive_check()
                st = state()
                seen_hold[0] |= st.get("phase") == "hold"
                return st.get("safety_state") in ("faulted", "disarmed") or (
                    seen_hold[0] and st.get("phase") == "idle" and st.get("safety_state") == "armed")

            wait_for(over, wall(manoeuvre_s) + 60, "the first circle to end", ctx, every_s=0.2)
            t1 = time.monotonic()
            outcome = state().get("safety_state")
            holds = [d["t_ns"] / 1e9 for d in watcher.since("state", t0) if d["phase"] == "hold"]
            lag = cap.plant_lag(holds[0], holds[-1]) if holds else math.nan
            f.circle_attempts.append((t0, t1, outcome, (watcher.last("safety") or {}).get("reason", ""), lag))
            if outcome == "armed" and lag <= PLANT_LAG_MAX_S:
                _log(f"first circle done (attempt {attempt}; the virtual car's worst lag over the hold "
                     f"{lag * 1e3:.1f} ms scaled)")
                break
            if outcome == "armed":
                if attempt >= ATTEMPTS:
                    raise AssertionError(f"the virtual car lagged {lag * 1e3:.0f} ms (scaled) behind the clock in "
                                         f"every attempt's hold (limit {PLANT_LAG_MAX_S * 1e3:.0f} ms): the guest "
                                         f"cannot keep real time at --time-scale {SCALE}; the host is too busy "
                                         f"(see the tier's host line) or set DRIFT_HIL_VCAN_TIME_SCALE lower\n{ctx()}")
                _log(f"the virtual car lagged {lag * 1e3:.0f} ms (scaled) behind the clock during the hold: the "
                     f"emulation did not keep real time (host contention); flying the circle again")
                command("disarm")
                time.sleep(wall(0.1))
                command("arm")
                continue
            retry_if_the_plant_stalled(f"the first circle ended {outcome}", t0, attempt)
            command("reset")
            time.sleep(wall(0.1))
            command("arm")
        command("disarm")
        cap.close_circle()

        # 2. the second circle, and the link goes down at the drift entry
        for attempt in range(1, ATTEMPTS + 1):
            time.sleep(wall(0.1))
            command("arm")
            time.sleep(wall(0.1))
            command("circle")
            t0 = time.monotonic()
            t_pulse = wait_for(lambda: (alive_check(), state().get("phase") == "pulse" and state()["t_ns"]
                                        or state().get("safety_state") not in ("armed", "running"))[1],
                               wall(SHORT_CIRCLE["accel_s"]) + 60, "the second circle's pulse", ctx, every_s=0.05)
            wait_for(lambda: state().get("t_ns", 0) >= t_pulse + LINK_DOWN_AFTER_S * 1e9 or
                     state().get("safety_state") != "running", wall(LINK_DOWN_AFTER_S) + 30,
                     f"{LINK_DOWN_AFTER_S} s (scaled) into the pulse", ctx, every_s=0.02)
            if state().get("safety_state") == "running":
                break
            retry_if_the_plant_stalled(f"the second circle ended {state().get('safety_state')} before the link "
                                       "went down", t0, attempt)
            command("reset")
        t0 = time.monotonic()
        _ip("down")
        f.t_down = (t0, time.monotonic())
        _log(f"vcan0 down (phase {state().get('phase')}, supervisor {state().get('safety_state')})")
        wait_for(lambda: state().get("safety_state") == "faulted", wall(1.0) + 30,
                 "the supervisor to fault after the link went down", ctx, every_s=0.02)
        f.faulted_seen_wall = time.monotonic()
        _log(f"supervisor faulted {f.faulted_seen_wall - f.t_down[1]:.2f} s (wall) after the link went down")
        time.sleep(max(0.0, f.t_down[1] + wall(LINK_DOWN_FOR_S) - time.monotonic()))
        t0 = time.monotonic()
        _ip("up")
        f.t_up = (t0, time.monotonic())
        _log("vcan0 up")
        time.sleep(wall(COAST_S))
        alive_check()

        # 3. reset, arm, then the ground station goes away: link timeout on the scaled clock
        command("reset")
        time.sleep(wall(0.1))
        command("arm")  # refused until the controllers' heartbeats show the cleared errors
        time.sleep(wall(0.2))
        f.t_gs_stop = time.monotonic()
        f.cpu["ground-station"] = (gs.cpu_s(), f.t_gs_stop - t_start)
        f.rc["ground-station"] = gs.stop()
        _log(f"ground station stopped (rc {f.rc['ground-station']})")
        wait_for(lambda: any("link lost" in d.get("text", "") for d in watcher.since("event", f.t_gs_stop)),
                 wall(1.5) + 30, "the agent to disarm on link loss after the ground station stopped", ctx,
                 every_s=0.05)
        f.link_events = watcher.since("event", f.t_gs_stop)
    finally:
        # 4. shut everything down, bounded, whatever happened above
        with contextlib.suppress(Exception):
            _ip("up")
        for p in (gs, agent, plant):
            if p.name not in f.rc:
                f.cpu[p.name] = (p.cpu_s(), time.monotonic() - t_start)
                f.rc[p.name] = p.stop()
        if watcher is not None:
            monitor_stop.set()
            watcher.close()
        if tx is not None:
            tx.shutdown()
        cap.finish()
        f.capture_ids, f.capture_error_frames = cap.ids, cap.error_frames
        f.capture_bus_errors, f.capture_frames = cap.bus_errors, cap.frames
        f.capture_mono_off = cap._mono_off
        f.outputs = {p.name: p.text() for p in procs}
        with contextlib.suppress(OSError, TypeError, ValueError):
            (d / "flight.json").write_text(json.dumps({
                "scale": SCALE, "circle_attempts": f.circle_attempts, "stalls": f.stalls, "t_down": f.t_down,
                "t_up": f.t_up, "t_gs_stop": f.t_gs_stop, "replies": f.replies, "rc": f.rc, "cpu": f.cpu,
                "wall_s": time.monotonic() - t_start, "link_events": f.link_events, "rcvlist_fil": f.rcvlist_fil,
                "rcvlist_err": f.rcvlist_err, "capture_ids": f.capture_ids, "capture_frames": f.capture_frames,
                "capture_error_frames": f.capture_error_frames, "capture_bus_errors": f.capture_bus_errors,
                "faulted_seen_wall": f.faulted_seen_wall}, indent=1, default=str))
        keep = os.environ.get("DRIFT_HIL_VM_RWDIR")
        if keep:  # the guest's /tmp is gone after the boot: leave the run's files where the host finds them
            with contextlib.suppress(OSError):
                shutil.copytree(d, Path(keep) / "flight", dirs_exist_ok=True)
        f.wall_s = time.monotonic() - t_start
        _log(f"flight over after {f.wall_s:.0f} s wall; exit codes {f.rc}; capture {cap.frames} frames; CPU "
             + ", ".join(f"{k} {c:.0f} s of {w:.0f} s" for k, (c, w) in f.cpu.items()))
        for p in procs:
            print(p.tail(8), flush=True)
    return f


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    return fly(tmp_path_factory.mktemp("flight"))


def agent_t(t_wall: float) -> float:
    """A wall time.monotonic() of this process on the agent's clock (MonotonicClock: monotonic * scale)."""
    return t_wall * SCALE


# ------------------------------------------------------------------ tests


def test_processes_came_up_and_exited_cleanly(flight: Flight) -> None:
    print(f"flight: {flight.wall_s:.0f} s wall at time scale {SCALE}; exit codes {flight.rc}")
    assert flight.rc == {"ground-station": 0, "agent": 0, "plant": 0}, \
        "\n".join(f"--- {k}\n{v[-3000:]}" for k, v in flight.outputs.items())
    assert "stopped, axes idle" in flight.outputs["agent"]
    assert "plant steps" in flight.outputs["plant"]
    assert "wrote" in flight.outputs["ground-station"]


def test_running_agent_has_its_driver_filters_in_the_kernel(flight: Flight) -> None:
    """/proc/net/can/rcvlist_fil while the agent ran: only the agent's socket uses id filters."""
    from vehicle_agent.odrive_driver import ODriveDriver

    print(flight.rcvlist_fil)
    # as vehicle_agent/cli.py builds them: one per motor controller node, plus the e-stop/IMU range
    filters = ODriveDriver().can_filters() + [{"can_id": 0x080, "can_mask": 0x7E0, "extended": False}]
    rows = [ln.split() for ln in flight.rcvlist_fil.splitlines()]
    got = sorted((int(r[1], 16), int(r[2], 16)) for r in rows if len(r) >= 6 and r[0] == CHANNEL)
    want = sorted((f["can_id"], f["can_mask"] | 0x80000000) for f in filters)
    assert got == want
    matches = [int(r[5]) for r in rows if len(r) >= 6 and r[0] == CHANNEL]
    assert all(m > 0 for m in matches)  # every filter had let frames through by the time the agent armed


def test_error_frames_are_counted_by_the_agent_and_do_not_stop_it(flight: Flight) -> None:
    stats = flight.log("can_stats")
    assert stats, "no can_stats in the log"
    last = stats[-1]
    print(f"agent can_stats at the end: rx {last['rx_frames']} tx {last['tx_frames']} error_frames "
          f"{last['error_frames']} rx_errors {last['rx_errors']}; capture saw {flight.capture_error_frames} error frames")
    assert last["error_frames"] == ERROR_FRAMES
    assert flight.capture_error_frames == ERROR_FRAMES


def window_table(flight: Flight, t0: float, t1: float) -> dict:
    """The paper's table (hil.metrics.table) over the truth samples between two agent-clock times."""
    from hil import metrics
    from hil.runlog import load_series

    s = load_series(str(flight.mcap))
    t_abs = flight.log("hil/car0/truth")[0]["t_ns"] / 1e9 + s.t
    keep = (t_abs >= t0) & (t_abs <= t1)
    cut = {}
    for fld in dataclasses.fields(s):
        v = getattr(s, fld.name)
        cut[fld.name] = [p for p, k in zip(v, keep) if k] if isinstance(v, list) else (None if v is None else v[keep])
    return metrics.table(type(s)(**cut))


def test_circle_over_vcan_meets_the_papers_table(flight: Flight) -> None:
    from hil import metrics
    from hil.report import report

    good = [a for a in flight.circle_attempts if a[2] == "armed" and a[4] <= PLANT_LAG_MAX_S]
    assert len(good) == 1, flight.circle_attempts
    print(f"the virtual car's worst lag behind the clock over the hold: {good[0][4] * 1e3:.1f} ms (scaled)")
    if len(flight.circle_attempts) > 1:
        print(f"first circle flown {len(flight.circle_attempts)} times: {flight.circle_attempts}; "
              f"bus silences behind the retry: {flight.stalls}")
    t0, t1 = agent_t(good[0][0]), agent_t(good[0][1])
    tab = window_table(flight, t0, t1)
    text, whole = report(str(flight.mcap))
    print(text)
    if len(flight.circle_attempts) == 1:  # then `hil report` on the recorded file gives the same table
        for k in ("yaw_rate_rmse", "beta_rmse_deg", "u_rmse", "hold_samples"):
            assert math.isclose(whole[k], tab[k], rel_tol=1e-12), (k, whole[k], tab[k])
    assert metrics.meets_paper(tab, "circle") == [], tab
    # one hold, minus the settling window, at the 200 Hz truth rate
    assert 0.8 * (HOLD_S - 1.0) * 200 <= tab["hold_samples"] <= 1.2 * (HOLD_S - 1.0) * 200
    phases = {d["phase"] for d in flight.log("state") if t0 <= d["t_ns"] / 1e9 <= t1}
    assert {"accelerate", "pulse", "hold", "stop"} <= phases


def test_capture_decodes_with_the_projects_dbc(flight: Flight) -> None:
    import can
    import cantools

    from protocol import can_frames

    db = cantools.database.load_file(str(can_frames.DBC_PATH))
    names: Counter = Counter()
    n_err = 0
    undecodable = []
    with can.LogReader(str(flight.capture_all)) as reader:
        for m in reader:
            if m.is_error_frame:
                n_err += 1
                continue
            try:
                msg = db.get_message_by_frame_id(m.arbitration_id)
                msg.decode(bytes(m.data))
                names[msg.name] += 1
            except Exception as e:  # noqa: BLE001 - report every failure, not the first
                undecodable.append(f"0x{m.arbitration_id:03X} {bytes(m.data).hex()}: {e}")
    total = sum(names.values())
    print(f"capture {flight.capture_all.name}: {total} frames decoded with {can_frames.DBC_PATH.name}, "
          f"{n_err} error frames, {len(undecodable)} undecodable; by message: {dict(sorted(names.items()))}; "
          f"link-down errors seen by the capture socket: {flight.capture_bus_errors}")
    assert undecodable == []
    assert total == flight.capture_frames - flight.capture_error_frames > 10_000
    assert n_err == ERROR_FRAMES
    # both directions: the agent's commands and the controllers'/IMU's cyclic frames
    for axis in range(4):
        for kind in ("Set_Input_Torque", "Set_Axis_State", "Set_Controller_Mode", "Clear_Errors",
                     "Heartbeat", "Get_Encoder_Estimates", "Get_Torques"):
            assert names[f"Axis{axis}_{kind}"] > 0, f"Axis{axis}_{kind}"
    for name in ("IMU_GYRO", "IMU_ACCEL", "IMU_STATUS"):
        assert names[name] > 0, name


def _rescaled_capture(src: Path, dst: Path) -> int:
    """The capture on the agent's clock: timestamps * SCALE (so the 200 Hz step grid is 5 ms apart again)."""
    import can

    n = 0
    with can.LogReader(str(src)) as reader, can.Logger(str(dst)) as w:
        for m in reader:
            m.timestamp = m.timestamp * SCALE
            w.on_message_received(m)
            n += 1
    return n


def test_hil_replay_accepts_the_capture(flight: Flight) -> None:
    import hil.replay as replay_mod

    src = flight.capture_circle
    dst = flight.dir / "capture-circle-agent-clock.log"
    n = _rescaled_capture(src, dst)
    argv = [str(dst), "--estimator", ESTIMATOR, "--controller-file", str(flight.controller_file),
            "--scenario", "circle", "--json"]
    import argparse

    from hil import cli as hil_cli

    # `hil replay` once hil/cli.py registers it; until then the module's own main (same parser)
    has_sub = any(isinstance(a, argparse._SubParsersAction) and "replay" in a.choices  # noqa: SLF001
                  for a in hil_cli.build_parser()._actions)  # noqa: SLF001
    buf = io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stdout(buf):
        rc = hil_cli.main(["replay", *argv]) if has_sub else replay_mod.main(argv)
    out = buf.getvalue()
    print(f"hil replay ({'hil replay' if has_sub else 'python -m hil.replay'}) of {n} frames took "
          f"{time.monotonic() - t0:.0f} s, rc {rc}:\n{out}")
    summary = json.loads(out.strip().splitlines()[-1])
    assert rc == 0, out
    assert summary["kind"] == "capture" and summary["decode_ok"] and not summary["truncated"]
    assert "agent" in summary, "the agent replay did not run"
    assert "plant" in summary and not summary["plant"]["has_truth"]
    fb_same, fb_n = summary["plant"]["feedback_identical"]
    assert fb_n > 1000


def test_link_down_mid_run_faults_the_supervisor_and_stops_the_car(flight: Flight) -> None:
    from vehicle_agent.safety import load_limits

    lim = load_limits()
    dt = 1.0 / CONTROL_HZ
    t_down, t_down_late = agent_t(flight.t_down[0]), agent_t(flight.t_down[1])
    t_up = agent_t(flight.t_up[1])
    torque = [(d["t_ns"] / 1e9, d["tau"]) for d in flight.log("torque_cmd")]
    events = [(d["t_ns"] / 1e9, d["level"], d["text"]) for d in flight.log("event")]
    truth = [(d["t_ns"] / 1e9, d) for d in flight.log("hil/car0/truth")]
    stats = [(d["t_ns"] / 1e9, d) for d in flight.log("can_stats")]

    before = [tau for t, tau in torque if t <= t_down]
    assert before and max(abs(x) for x in before[-1]) > 0.2, f"not driving when the link went down: {before[-1:]}"
    after = [(t, tau) for t, tau in torque if t > t_down_late]
    t_zero = next((t for t, tau in after if all(x == 0.0 for x in tau)), None)
    assert t_zero is not None, "the agent never commanded zero torque after the link went down"
    around = [(t, lvl, txt) for t, lvl, txt in events if t_down - 0.1 <= t <= t_up + 0.5]
    print(f"link down at agent t = {t_down:.3f}..{t_down_late:.3f} s, up at {t_up:.3f} s; torque zero at "
          f"{t_zero:.3f} s ({(t_zero - t_down) * 1e3:.0f} ms after; limit: motor heartbeat timeout "
          f"{lim.motor_hb_timeout * 1e3:.0f} ms + periods)\n  events: " + "\n          ".join(
              f"t={t:.3f} {lvl}: {txt}" for t, lvl, txt in around))
    # zero torque at the agent's next step: its poll or send meets ENETDOWN and the supervisor faults on the
    # link itself (it no longer waits 50 ms for the IMU or 100 ms for the motor heartbeats to go stale), plus
    # the ip command's own duration on the early side and a period of loop lateness
    assert t_zero - t_down <= 2 * dt + (t_down_late - t_down)
    faults = [txt for t, lvl, txt in around if lvl == "error" and "-> faulted" in txt]
    assert faults and "CAN link down" in faults[0] and "[bus]" in faults[0], around
    # the link back: the agent says so once and re-sent every axis its idle state; no torque by itself
    back = [(t, txt) for t, lvl, txt in events if "CAN link back: idle state re-sent" in txt]
    assert len(back) == 1 and agent_t(flight.t_up[0]) - dt <= back[0][0] <= t_up + 0.5, (back, t_up)
    assert "faulted" in back[0][1]
    t_fault = next(t for t, lvl, txt in around if lvl == "error" and "-> faulted" in txt)
    assert t_fault <= t_zero + 1e-9
    # from the first stop decision on, no wheel's torque grows (ramp or cut, never a kick)
    t_stop = min(t for t, lvl, txt in around if "-> stopping" in txt or "-> faulted" in txt)
    seg = [tau for t, tau in torque if t_stop <= t <= t_zero]
    for a, b in zip(seg, seg[1:]):
        assert all(abs(y) <= abs(x) + 1e-9 for x, y in zip(a, b)), (a, b)
    # nothing but zero afterwards: the supervisor latched (then reset and armed: still zero)
    assert all(all(x == 0.0 for x in tau) for t, tau in torque if t >= t_zero)
    # What the agent's socket reported: ENETDOWN surfaces once, on the next recv (counted as rx_errors
    # "bus") or, if a send came first, on that send (counted in CanIO.stats.tx_errors, not published).
    print(f"  agent can_stats after the link loss: rx_errors {stats[-1][1]['rx_errors'] if stats else None}, "
          f"tx_errors {stats[-1][1].get('tx_errors') if stats else None}, "
          f"rx_dropped {stats[-1][1].get('rx_dropped') if stats else None}")
    # the refused sends are counted in telemetry; the kernel's drop counter is readable on vcan0 and zero
    # (the agent's socket holds a second of the bus)
    assert stats[-1][1].get("tx_errors", 0) >= 8  # at least the fault step's disarm frames (2 per axis)
    assert all(d.get("tx_errors", 0) == 0 for t, d in stats if t < t_down)
    assert all(d.get("rx_dropped") == 0 for t, d in stats)
    # the capture: after the silence of the downed link the agent's first frames are the idle state
    import can as _can

    from protocol import can_frames, odrive as od

    with _can.LogReader(str(flight.capture_all)) as reader:
        sent = [(m.timestamp - flight.capture_mono_off, m) for m in reader
                if not m.is_error_frame and m.arbitration_id >> 5 < 4
                and m.arbitration_id & 0x1F in (od.Cmd.SET_AXIS_STATE, od.Cmd.SET_INPUT_TORQUE)]
    after_up = [can_frames.decode(m.arbitration_id, bytes(m.data)) for t, m in sent if t >= flight.t_up[0]][:8]
    print(f"  capture: first agent frames after the link came back: {after_up}")
    assert sorted((type(x).__name__, x.node_id) for x in after_up) == sorted(
        [("SetInputTorque", n) for n in range(4)] + [("SetAxisState", n) for n in range(4)])
    assert all(x.torque_nm == 0.0 for x in after_up if isinstance(x, od.SetInputTorque))
    assert all(x.requested_state == od.AxisState.IDLE for x in after_up if isinstance(x, od.SetAxisState))

    # the car (truth): the emulated controllers never heard the zero commands, so their watchdog idles
    # the axes; the plant kept running through the link loss
    assert truth and truth[-1][0] > t_up + 0.2, "no truth after the link came back: did the plant die?"
    cmd_after = [(t, d["tau_cmd"]) for t, d in truth if t > t_down_late]
    t_idle = next((t for t, c in cmd_after if all(x == 0.0 for x in c)), None)
    assert t_idle is not None
    watchdog_s = 0.2  # hil.virtual_car.CarConfig.watchdog_s (the ODrive axis watchdog)
    print(f"  truth: motor torque commands zero at t = {t_idle:.3f} s ({(t_idle - t_down) * 1e3:.0f} ms after "
          f"the link went down; ODrive watchdog {watchdog_s * 1e3:.0f} ms)")
    assert t_idle - t_down <= watchdog_s + 4 * dt + (t_down_late - t_down)
    assert all(all(x == 0.0 for x in c) for t, c in cmd_after if t >= t_idle)
    u_down = min(truth, key=lambda s: abs(s[0] - t_down))[1]["u"]
    u_end = truth[-1][1]["u"]
    print(f"  truth: u {u_down:.2f} m/s at the link loss, {u_end:.2f} m/s at the end (coasting)")
    assert u_end < u_down


def test_link_timeout_runs_on_the_agents_scaled_clock(flight: Flight) -> None:
    """Heartbeats are 10 Hz wall clock; the agent judges them on its clock (wall * SCALE)."""
    from vehicle_agent.safety import load_limits

    lim = load_limits()
    lost = [d for d in flight.link_events if "link lost" in d["text"]]
    print(f"after the ground station stopped at agent t = {agent_t(flight.t_gs_stop):.3f} s: "
          + "; ".join(f"t={d['t_ns'] / 1e9:.3f} {d['text']}" for d in flight.link_events))
    assert lost, flight.link_events
    delay = lost[0]["t_ns"] / 1e9 - agent_t(flight.t_gs_stop)
    assert "armed -> disarmed" in lost[0]["text"] and "[link]" in lost[0]["text"]
    # The last heartbeat left at most one wall period (0.1 s, i.e. 0.1 * SCALE scaled) before the SIGINT and
    # at most ~1 s wall after it (the recorder stops its heartbeat thread first thing); the agent notices at
    # its next step. A timeout on the wall clock would have fired after only 0.5 * SCALE scaled seconds.
    assert lim.link_timeout - 0.1 * SCALE - 0.01 <= delay <= lim.link_timeout + 1.0 * SCALE + 0.02, delay
