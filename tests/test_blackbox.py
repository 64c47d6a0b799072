"""An agent killed with SIGKILL leaves a log readable up to its last complete chunk."""
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from protocol import messages
from protocol.mcap_log import read_messages, summarize


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_can_frame_fast_encoding_matches_the_codec():
    for err in (False, True):
        m = messages.CanFrame(t_ns=123, seq=7, id=0x0E, dlc=3, data="0a0b0c", dir="tx", err=err)
        assert messages.can_frame_json(123, 7, 0x0E, b"\x0a\x0b\x0c", "tx", err) == m.encode()


@pytest.mark.slow
def test_sigkilled_agent_log_is_readable(tmp_path):
    log = tmp_path / "agent.mcap"
    p = subprocess.Popen([sys.executable, "-m", "vehicle_agent.cli", "--can", "virtual:bb", "--estimator", "none",
                          "--listen", f"tcp/127.0.0.1:{_port()}", "--log", str(log)],
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 20_000):
            time.sleep(0.1)
        time.sleep(2.0)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    it = read_messages(str(log), warn=False)
    states = [d for _, s, _, d in it if s == "drift.State"]
    assert it.truncated and not it.finished  # no summary: killed
    assert len(states) > 200  # > 1 s of 200 Hz state
    ts = [d["t_ns"] for d in states]
    assert ts == sorted(ts)
    seqs = [d["seq"] for d in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # complete up to the last chunk, no holes
    s = summarize(str(log))
    assert s.truncation is not None and s.topics["drift/car0/telemetry/state"].count == len(states)
