"""ground_station: recorder, commands and report, against fake agents on loopback.

The fake agent is a real vehicle_agent.telemetry.AgentLink in this process,
publishing every telemetry stream at 200 Hz (seq stamped by the link) plus
HIL truth and raw CAN frames, and answering commands from a small loop
thread. The ground station runs as a separate process (python -m
ground_station.cli), as on the laptop.

Checked: every stream recorded with its schema and exactly the published
messages (no seq gap, nothing extra), log times in order, Foxglove
PoseInFrame/Log channels, an undecodable payload counted and not written,
the loss summary event, the .rrd file; `cmd` exit codes 0 / 1 / 3; two cars
and one `--vehicle '*'` recorder with nothing crossed; agent appear/disappear
lines; `report` on the recorded log. Every wait is bounded.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import pytest

from ground_station import cli
from ground_station.recorder import GS_EVENT_TOPIC, LogSink
from ground_station.seqtrack import SeqTracker
from protocol import keys
from protocol import messages as m
from protocol.mcap_log import McapLogWriter, read_messages, summarize
from vehicle_agent.telemetry import AgentLink, LinkConfig
from waiting import wait_until

AGENT_STREAMS = ("state", "torque_cmd", "feedback", "safety", "can_stats", "event")
GS = [sys.executable, "-m", "ground_station.cli"]
DEPLOY_GS = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "ground-station.json5"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def recorded(mcap: Path, agents) -> Callable[[], bool]:
    """True once the open recording holds every period each agent published (the recorder's flusher ends
    a chunk every 0.5 s, so the unfinished file shows them): the event a test waits for before stopping
    the ground station, instead of a fixed sleep."""
    import warnings

    def pred() -> bool:
        if not mcap.exists():
            return False
        want = {k: a.periods for a in agents for k in (*(keys.telemetry_key(a.vid, st) for st in AGENT_STREAMS),
                                                       keys.hil_truth_key(a.vid), keys.can_frames_key(a.vid))}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the file is still being written: its tail is unfinished
            try:
                got = [topic for topic, _s, _t, _d in read_messages(mcap, topics=list(want))]
            except Exception:  # noqa: BLE001 -- a chunk caught half-written: not yet
                return False
        return all(got.count(k) >= n for k, n in want.items())
    return pred


# --- a fake agent ------------------------------------------------------------------

class FakeAgent:
    """AgentLink + a 200 Hz loop; vehicle index k is written into every message to spot crossing."""

    def __init__(self, vid: str, k: int, port: int, reject: tuple[str, ...] = ("circle",)):
        self.vid, self.k = vid, k
        self.link = AgentLink(LinkConfig(vehicle_id=vid, listen=(f"tcp/127.0.0.1:{port}",)))
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.reject = reject
        self.heartbeats = 0
        self.commands: list[str] = []
        self.periods = 0
        self._publish_until = 0.0
        self._stop = threading.Event()
        self._truth_seq = 0
        self._truth_pub = self.link.session.declare_publisher(keys.hil_truth_key(vid))
        self._can_pub = self.link.session.declare_publisher(keys.can_frames_key(vid))
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _messages(self, n: int) -> list[m.Message]:
        k, t = self.k, time.monotonic_ns()
        ph = n * 0.005
        return [
            m.State(t_ns=t, seq=0, phase="hold", ref=m.Ref(2.0, -0.4, 2.3), u=2.0 + k, r=2.3, beta_est=-0.41,
                    beta_std=0.02, beta_int=-0.39, u_est=2.0, v_est=-0.8, r_est=2.3, X=10.0 * k + math.cos(ph),
                    Y=math.sin(ph), psi=ph + math.pi / 2, safety_state=self.vid),
            m.TorqueCmd(t_ns=t, seq=0, tau=[float(k), 0.1, 0.2, 0.3]),
            m.Feedback(t_ns=t, seq=0, tau_meas=[float(k), 0.1, 0.2, 0.3], wheel_speed=[40.0] * 4,
                       axis_state=[8 + k] * 4, axis_error=[0] * 4),
            m.Safety(t_ns=t, seq=0, state="armed", reason=self.vid, event=None),
            m.CanStats(t_ns=t, seq=0, rx_frames=k, tx_frames=n, rx_errors={}, error_frames=0, bus_load=0.3,
                       age_ms=[1.0, 1.0, 1.0, 1.0, None]),
            m.Event(t_ns=t, seq=0, level="info", source="test", text=self.vid),
        ]

    def _loop(self) -> None:
        period, t_next, n = 0.005, time.monotonic(), 0
        while not self._stop.is_set():
            for pc in self.link.poll_commands():
                if pc.is_heartbeat:
                    self.heartbeats += 1
                else:
                    self.commands.append(pc.cmd.verb)
                    ok = pc.cmd.verb not in self.reject
                    pc.reply(ok, "ok" if ok else "not armed")
            if time.monotonic() < self._publish_until:
                for msg in self._messages(n):
                    self.link.publish(msg)
                t = time.monotonic_ns()
                ph = n * 0.005
                self._truth_pub.put(m.HilTruth(t_ns=t, seq=self._truth_seq, X=10.0 * self.k + math.cos(ph),
                                               Y=math.sin(ph), psi=ph + math.pi / 2, u=2.0 + self.k + 0.05, v=-0.8,
                                               r=2.3 + 0.01, beta=-0.4 + 0.002, tau=[float(self.k), 0.1, 0.2, 0.3],
                                               tau_cmd=[float(self.k), 0.1, 0.2, 0.3]).encode())
                self._can_pub.put(m.CanFrame(t_ns=t, seq=self._truth_seq, id=0x0E + self.k, dlc=4,
                                             data="cdcc4c3e", dir="tx").encode())
                self._truth_seq += 1
                n += 1
                self.periods = n
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))

    def publish_for(self, seconds: float) -> None:
        self._publish_until = time.monotonic() + seconds

    @property
    def publishing(self) -> bool:
        return time.monotonic() < self._publish_until

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2)
        self._truth_pub.undeclare()
        self._can_pub.undeclare()
        self.link.close()


class Proc:
    """A subprocess whose output lines are collected by reader threads (no pipe can fill up)."""

    def __init__(self, args: list[str]):
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        self.out: list[str] = []
        self.err: list[str] = []
        self._t = [threading.Thread(target=self._read, args=(self.p.stdout, self.out), daemon=True),
                   threading.Thread(target=self._read, args=(self.p.stderr, self.err), daemon=True)]
        for t in self._t:
            t.start()

    @staticmethod
    def _read(f, sink: list[str]) -> None:
        for line in f:
            sink.append(line.rstrip("\n"))

    def stop(self, timeout: float = 20.0, sig: int = signal.SIGINT) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise
        for t in self._t:
            t.join(2)
        return rc

    def text(self) -> str:
        return "\n".join(self.out + self.err)


def run_cmd(*args: str, timeout: float = 30.0) -> tuple[int, str, str, float]:
    t0 = time.monotonic()
    p = subprocess.run(GS + list(args), capture_output=True, text=True, timeout=timeout, env=ENV)
    return p.returncode, p.stdout, p.stderr, time.monotonic() - t0


def _by_topic(path: Path) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = {}
    for topic, _schema, t, d in read_messages(path):
        out.setdefault(topic, []).append((t, d))
    return out


# --- unit: seq tracking and the sink --------------------------------------------------

def test_seq_tracker_gaps_restarts_duplicates():
    s = SeqTracker()
    assert [s.observe("a", q) for q in (5, 6, 7, 10, 10, 11, 0, 1, 3)] == [0, 0, 0, 2, 0, 0, 0, 0, 1]
    t = s.topics["a"]
    assert (t.received, t.lost, t.restarts, t.duplicates, t.first_seq, t.last_seq) == (9, 3, 1, 1, 5, 3)
    assert s.total_lost == 3
    assert "a" in s.format({"a": 2}) and s.format() != "no messages received"


def test_log_sink_validates_writes_raw_bytes_and_derives_foxglove(tmp_path):
    path = tmp_path / "sink.mcap"
    lines: list[str] = []
    clock = iter(range(10**9, 10**10, 1000))
    sink = LogSink(McapLogWriter(path), None, pose_hz=50.0, out=lines.append, clock=lambda: next(clock))
    ex = m.example_messages()
    st_key = keys.telemetry_key("car3", "state")
    raw = ex["drift.State"].encode()
    for i in range(20):  # 20 states 5 ms apart: poses at 50 Hz -> every 4th
        sink.handle(st_key, raw.replace(b'"seq":41000', b'"seq":%d' % i), 10**9 + i * 5_000_000)
    sink.handle(st_key, b'{"t_ns":1,"seq":99}', 2 * 10**9)  # missing fields: undecodable
    sink.handle(st_key, b"\xff\xfe", 2 * 10**9 + 1)
    sink.handle("drift/car3/telemetry/brand_new", b"{}", 2 * 10**9 + 2)
    sink.handle(keys.telemetry_key("car3", "safety"), ex["drift.Safety"].encode(), 2 * 10**9 + 3)
    sink.handle(keys.telemetry_key("car3", "safety"), ex["drift.Safety"].encode().replace(b'"seq":41000', b'"seq":41001'),
                2 * 10**9 + 4)  # same state: no second log line
    sink.handle(keys.telemetry_key("car3", "event"), ex["drift.Event"].encode(), 2 * 10**9 + 5)
    summary = sink.finish({"gs_dropped": {}})
    assert summary["undecodable"] == {st_key: 2} and summary["unknown_topics"] == {"drift/car3/telemetry/brand_new": 1}
    assert summary["lost_total"] == 0 and summary["written"] == 23
    by = _by_topic(path)
    raw_states = [d for _, d in by[st_key]]
    assert [d["seq"] for d in raw_states] == list(range(20))  # garbage not written
    assert len(by["drift/car3/foxglove/pose"]) == 5
    logs = [d["message"] for _, d in by["drift/car3/foxglove/log"]]
    assert logs == ["safety ? -> armed: heartbeat ok", "hold -> pulse"]
    gs_events = [d["text"] for _, d in by[GS_EVENT_TOPIC]]
    assert sum("undecodable payload" in e for e in gs_events) == 2 and any("unknown topic" in e for e in gs_events)
    assert gs_events[-1].startswith("loss summary: ")
    assert json.loads(gs_events[-1][len("loss summary: "):])["undecodable"] == {st_key: 2}
    times = [t for topic, _s, t, _d in read_messages(path)]
    assert times == sorted(times)
    s = summarize(path)
    assert s.finished and s.statistics_match
    assert s.topics["drift/car3/foxglove/pose"].schema_name == "foxglove.PoseInFrame"


# --- unit: CLI usage ---------------------------------------------------------------

@pytest.mark.parametrize("argv", [["--help"], ["cmd", "--help"], ["report", "--help"]])
def test_cli_help_exits_0(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: ground-station" in out
    if argv[0] == "cmd":
        assert "exit status" in out and "3   cmd: no reply" in out


@pytest.mark.parametrize("argv", [
    ["--bogus"], ["--rerun", "sometimes"], ["--duration", "-1"], ["--vehicle", "car/0"], ["cmd"],
    ["cmd", "launch"], ["cmd", "heartbeat"], ["cmd", "arm", "--vehicle", "*"], ["cmd", "arm", "--timeout", "x"],
    ["report"], ["--queue", "0"],
])
def test_cli_bad_usage_exits_2_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_cli_bad_arg_value_and_missing_report_file(capsys, tmp_path):
    assert cli.main(["cmd", "arm", "--arg", "novalue"]) == 2
    assert "key=value" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path / "nope.mcap")]) == 1
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["--config", str(tmp_path / "missing.json5"), "--record", "off", "--duration", "0.1"]) == 78


# --- integration ---------------------------------------------------------------------

def test_record_commands_and_report_against_a_fake_agent(tmp_path):
    port = free_port()
    agent = FakeAgent("car0", 0, port)
    mcap, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    gs = Proc(GS + ["--connect", agent.endpoint, "--vehicle", "car0", "--record", str(mcap),
                    "--rerun", f"save:{rrd}", "--duration", "60"])
    try:
        # the recorder heartbeats only after its subscriptions are declared: then publishing starts
        assert wait_until(lambda: agent.heartbeats > 0, 25), gs.text()
        tokens = [str(r.ok.key_expr) for r in agent.link.session.liveliness().get("drift/car0/alive/*", timeout=2.0)
                  if r.ok]
        assert "drift/car0/alive/ground-station" in tokens
        hb0 = agent.heartbeats
        agent.publish_for(2.0)
        # a garbled payload on a telemetry key: counted and logged by the recorder, never written
        agent.link.session.put(keys.telemetry_key("car0", "state"), b"\x00garbled")
        rc_arm, out_arm, _, _ = run_cmd("cmd", "arm", "--connect", agent.endpoint, "--timeout", "10")
        # the shipped client config (mode client), endpoint overridden
        rc_circ, out_circ, _, _ = run_cmd("--config", str(DEPLOY_GS), "--connect", agent.endpoint, "cmd", "circle",
                                          "--arg", "u=2.1", "--timeout", "10")
        assert wait_until(lambda: not agent.publishing, 10)
        assert wait_until(recorded(mcap, [agent]), 10)
        hb = agent.heartbeats - hb0
        rc = gs.stop()
    finally:
        agent.close()
    assert rc == 0, gs.text()
    assert rc_arm == 0 and "car0 arm: accepted: ok" in out_arm
    assert rc_circ == 1 and "REJECTED: not armed" in out_circ
    assert agent.commands == ["arm", "circle"]
    assert hb >= 10  # ~10 Hz over >= 2 s
    assert "car0: agent alive" in gs.text()
    n = agent.periods
    assert n >= 300  # ~400 at 200 Hz; a slow machine still gets most periods

    s = summarize(mcap)
    assert s.finished and s.statistics_match, s.format()
    by = _by_topic(mcap)
    for stream in AGENT_STREAMS:
        key = keys.telemetry_key("car0", stream)
        assert s.topics[key].schema_name == m.message_type(stream).schema_name
        msgs = [d for _, d in by[key]]
        assert [d["seq"] for d in msgs] == list(range(n)), stream  # all of them, no gap, nothing extra
        t_ns = [d["t_ns"] for d in msgs]
        assert t_ns == sorted(t_ns)
    for key, schema in ((keys.hil_truth_key("car0"), "drift.HilTruth"), (keys.can_frames_key("car0"), "drift.CanFrame")):
        assert s.topics[key].schema_name == schema and [d["seq"] for _, d in by[key]] == list(range(n))
    replies = [d for _, d in by[keys.cmd_reply_key("car0")]]
    assert [(r["verb"], r["accepted"]) for r in replies] == [("arm", True), ("circle", False)]
    assert s.topics["drift/car0/foxglove/pose"].schema_name == "foxglove.PoseInFrame"
    assert s.topics["hil/car0/foxglove/pose"].schema_name == "foxglove.PoseInFrame"
    assert 0.15 * n <= s.topics["drift/car0/foxglove/pose"].count <= 0.3 * n + 5  # 50 Hz of 200 Hz
    assert s.topics["drift/car0/foxglove/log"].schema_name == "foxglove.Log"
    times = [t for topic, _s, t, _d in read_messages(mcap)]
    assert times == sorted(times)
    final = by[GS_EVENT_TOPIC][-1][1]["text"]
    loss = json.loads(final[len("loss summary: "):])
    assert loss["lost_total"] == 0 and loss["gs_dropped"] == {}
    assert loss["undecodable"] == {keys.telemetry_key("car0", "state"): 1}
    assert "lost 0 (seq gaps)" in gs.text()

    assert rrd.exists() and rrd.stat().st_size > 10_000
    rerun_bin = Path(sys.executable).with_name("rerun")
    printed = subprocess.run([str(rerun_bin), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0
    for entity in ("/car0/r/agent", "/car0/beta/truth", "/car0/beta/agent", "/car0/u/agent", "/car0/u/truth",
                   "/car0/torque/cmd", "/car0/world/car", "/car0/world/car/torque", "/car0/world/path"):
        assert f"- {entity} -" in printed.stdout, entity

    # the metrics table of the recorded run (hil's report): truth r = ref r + 0.01, u = ref u + 0.05
    code = cli.main(["report", str(mcap), "--json", "--window", "0.5"])
    assert code == 0


def test_report_numbers_and_summary(tmp_path, capsys):
    """report on a log the recorder's sink wrote: the yaw-rate and speed errors are the ones injected."""
    path = tmp_path / "hil.mcap"
    sink = LogSink(McapLogWriter(path), None, out=lambda s: None)
    t0 = 10**12
    for i in range(400):
        t = t0 + i * 5_000_000
        st = m.State(t_ns=t, seq=i, phase="hold", ref=m.Ref(2.0, -0.4, 2.3), u=2.0, r=2.3, beta_est=-0.4,
                     beta_std=0.01, beta_int=-0.4, u_est=2.0, v_est=-0.8, r_est=2.3, X=0.0, Y=0.0, psi=0.0,
                     safety_state="running")
        tr = m.HilTruth(t_ns=t, seq=i, X=0.0, Y=0.0, psi=0.0, u=2.05, v=-0.8, r=2.31, beta=-0.4,
                        tau=[0.1] * 4, tau_cmd=[0.1] * 4)
        sink.handle(keys.telemetry_key("car0", "state"), st.encode(), t)
        sink.handle(keys.hil_truth_key("car0"), tr.encode(), t + 1)
    sink.finish({})
    assert cli.main(["report", str(path), "--json", "--window", "0.5"]) == 0
    tab = json.loads(capsys.readouterr().out)
    assert tab["yaw_rate_rmse"] == pytest.approx(0.01, abs=1e-9)
    assert tab["u_rmse"] == pytest.approx(0.05, abs=1e-9)
    assert cli.main(["report", str(path), "--summary"]) == 0
    assert "hil/car0/truth" in capsys.readouterr().out


@pytest.mark.parametrize("config", [None, "client"])
def test_cmd_without_agent_exits_3_within_the_timeout(config):
    # peer mode: the session opens, no agent token appears; client mode (the shipped config says
    # timeout_ms 10000): the connection attempt itself is bounded by --timeout
    pre = ["--config", str(DEPLOY_GS)] if config else []
    rc, out, err, elapsed = run_cmd(*pre, "--connect", f"tcp/127.0.0.1:{free_port()}", "cmd", "arm", "--timeout", "1")
    assert rc == 3, (out, err)
    assert ("cannot open Zenoh session" if config else "no agent") in err
    assert len(err.strip().splitlines()) == 1
    assert elapsed < 1.0 + 8.0  # the timeout plus interpreter start-up on a loaded VM


def test_recorder_with_nothing_to_record_stops_after_duration(tmp_path):
    mcap = tmp_path / "empty.mcap"
    t0 = time.monotonic()
    gs = Proc(GS + ["--connect", f"tcp/127.0.0.1:{free_port()}", "--record", str(mcap), "--duration", "0.5"])
    rc = gs.p.wait(30)
    gs.stop()
    assert rc == 0 and time.monotonic() - t0 < 15
    s = summarize(mcap)
    assert s.finished
    assert set(s.topics) == {GS_EVENT_TOPIC, "ground_station/log"}
    assert "no messages received" in gs.text()


def test_two_agents_one_recorder_for_all_vehicles_nothing_crossed(tmp_path):
    agents = [FakeAgent("car0", 0, free_port()), FakeAgent("car1", 1, free_port())]
    mcap = tmp_path / "fleet.mcap"
    gs = Proc(GS + ["--connect", agents[0].endpoint, "--connect", agents[1].endpoint, "--vehicle", "*",
                    "--record", str(mcap), "--duration", "60"])
    try:
        assert wait_until(lambda: all(a.heartbeats > 0 for a in agents), 25), gs.text()
        for a in agents:
            a.publish_for(1.0)
        assert wait_until(lambda: not any(a.publishing for a in agents), 10)
        assert wait_until(recorded(mcap, agents), 10)
        agents[1].close()  # car1's agent goes away while the recorder runs
        assert wait_until(lambda: "car1: agent GONE" in gs.text(), 10), gs.text()
        rc = gs.stop(sig=signal.SIGTERM)
    finally:
        for a in agents:
            a.close()
    assert rc == 0, gs.text()
    by = _by_topic(mcap)
    for a in agents:
        vid, k = a.vid, a.k
        for stream in AGENT_STREAMS:
            msgs = [d for _, d in by[keys.telemetry_key(vid, stream)]]
            assert [d["seq"] for d in msgs] == list(range(a.periods)), (vid, stream)
        marks = {
            "state": lambda d: d["safety_state"] == vid and abs(d["X"] - 10 * k) <= 1.0,
            "torque_cmd": lambda d: d["tau"][0] == k,
            "feedback": lambda d: d["axis_state"] == [8 + k] * 4,
            "safety": lambda d: d["reason"] == vid,
            "can_stats": lambda d: d["rx_frames"] == k,
            "event": lambda d: d["text"] == vid,
        }
        for stream, ok in marks.items():
            assert all(ok(d) for _, d in by[keys.telemetry_key(vid, stream)]), (vid, stream)
        assert all(d["tau"][0] == k for _, d in by[keys.hil_truth_key(vid)])
        assert all(d["id"] == 0x0E + k for _, d in by[keys.can_frames_key(vid)])
        poses = [d["pose"]["position"]["x"] for _, d in by[keys.foxglove_topic(vid, "pose")]]
        assert poses and all(abs(x - 10 * k) <= 1.0 for x in poses)
    assert "car0: agent alive" in gs.text() and "car1: agent alive" in gs.text()
