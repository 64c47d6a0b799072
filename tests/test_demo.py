"""Issue 5's integration: agent and ground station in separate processes over loopback Zenoh.

`hil demo` runs the virtual car and the agent (CAN between them) in one
process and a `ground-station` process that records; the demo commands the
manoeuvre over Zenoh. The recorded MCAP is checked as a user would.
"""
import subprocess
import sys

import numpy as np
import pytest

from hil import metrics
from hil.demo import free_port, gs_counts
from protocol import keys
from protocol.mcap_log import read_messages, summarize

NOMINAL = {"state": 200, "torque_cmd": 200, "feedback": 200}


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    fox = free_port()
    r = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--manoeuvre", "circle", "--hold", "5",
                        "--headless", "--out", str(d), "--foxglove", str(fox)], capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"foxglove ws://127.0.0.1:{fox}" in r.stdout  # passed through to the ground station, which served it
    return d, r.stdout + r.stderr


def test_gs_counts_keeps_the_table_header():
    out = "\n".join(["ground-station: recording x -> y", "ground-station: car0: agent alive",
                      "ground-station: 12 messages, 12 written, lost 0 (seq gaps), dropped here 0, undecodable 0",
                      "topic                 received    lost restarts   dup gs-drop",
                      *[f"drift/car0/telemetry/s{i}        1       0        0     0       0" for i in range(8)],
                      "ground-station: wrote y"])
    got = gs_counts(out)
    assert got[0].startswith("ground-station: 12 messages") and got[1].startswith("topic ") and len(got) == 11


@pytest.mark.slow
def test_demo_prints_the_per_stream_counts_under_a_header(demo_run):
    _, out = demo_run
    lines = out.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("ground station, per stream"))
    assert "ground-station: " in lines[i + 1] and " messages, " in lines[i + 1]
    assert lines[i + 2].split()[1:3] == ["topic", "received"]
    rows = {ln.split()[1]: int(ln.split()[2]) for ln in lines[i + 3:] if "drift/car0/telemetry/" in ln}
    assert rows[keys.telemetry_key("car0", "state")] > 1000


@pytest.mark.slow
def test_demo_log_has_every_stream_with_schema_and_no_gaps(demo_run):
    d, out = demo_run
    path = str(d / "run.mcap")
    s = summarize(path)
    assert s.finished and s.truncation is None
    for stream in ("state", "torque_cmd", "feedback", "safety", "can_stats", "event", "cmd_reply"):
        t = s.topics[keys.telemetry_key("car0", stream)]
        assert t.count > 0 and t.schema_name.startswith("drift."), stream
    assert s.topics["hil/car0/truth"].count > 1000
    assert any(t.schema_name.startswith("foxglove.") for t in s.topics.values())
    for stream in NOMINAL:
        msgs = [dd for _, _, _, dd in read_messages(path, topics=[keys.telemetry_key("car0", stream)])]
        seq = np.array([m["seq"] for m in msgs])
        t_ns = np.array([m["t_ns"] for m in msgs])
        assert np.all(np.diff(seq) == 1), f"{stream}: seq gaps"
        assert np.all(np.diff(t_ns) > 0), f"{stream}: timestamps not monotonic"
    phases = {m["phase"] for _, _, _, m in read_messages(path, topics=[keys.telemetry_key("car0", "state")])}
    assert {"accelerate", "pulse", "hold", "stop", "idle"} <= phases
    assert (d / "run.rrd").stat().st_size > 10_000


@pytest.mark.slow
def test_demo_drifts_as_the_paper_says(demo_run):
    d, out = demo_run
    from hil.report import report

    _, tab = report(str(d / "run.mcap"))
    assert metrics.meets_paper(tab, "circle") == []
    assert tab["beta_est_rmse_deg"] < 1.0
    assert "yaw rate [rad/s]" in out  # the metrics table is printed


@pytest.mark.slow
def test_demo_ends_at_rest_with_axes_idle(demo_run):
    """Issue 19, judged from the virtual car's truth channel: at rest within STOP_WITHIN_S of the
    last hold, no reversing, no spin, zero torque; the agent idle, the axes idle after the disarm."""
    from test_stop_phase import STOP_WITHIN_S, check_ends_at_rest

    d, out = demo_run
    path = str(d / "run.mcap")
    states = [m for _, _, _, m in read_messages(path, topics=[keys.telemetry_key("car0", "state")])]
    faults = [m for _, _, _, m in read_messages(path, topics=[keys.telemetry_key("car0", "event")])
              if "-> faulted" in m["text"]]
    assert not faults, f"the demo faulted, so the car coasts (a stalled real-time loop?): {faults[0]['text']}"
    t_hold_end = max(m["t_ns"] for m in states if m["phase"] == "hold") / 1e9
    res = check_ends_at_rest(path, t_hold_end, STOP_WITHIN_S)
    assert res["t_rest"] > 1.0  # it braked at 2 m/s^2, it did not stop dead
    after = [m for m in states if m["t_ns"] / 1e9 > t_hold_end]
    phases = [m["phase"] for m in after]
    assert phases[0] == "stop" and phases[-1] == "idle" and "hold" not in phases
    assert "armed" in {m["safety_state"] for m in after}  # the manoeuvre ended armed; the demo then disarmed
    fb = [m for _, _, _, m in read_messages(path, topics=[keys.telemetry_key("car0", "feedback")])]
    assert fb[-1]["axis_state"] == [1, 1, 1, 1]  # ODrive AXIS_STATE_IDLE
