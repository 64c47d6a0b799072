"""`hil replay` infers the agent's control rate from the log's timestamps when the log does not say it.

A 100 Hz lockstep run (not the 200 Hz default) is the source: as a candump capture (no metadata at all,
real-time-like jitter and a host clock offset) and as an MCAP log whose run metadata lost its control_hz.
Both replay with the agent bit for bit at the inferred rate; an explicit --control-hz still wins, and a log
whose spacing fits no runnable rate falls back to 200 Hz and says so.
"""
from __future__ import annotations

import random

import can
import pytest

from hil import replay as R
from hil.replay.period import infer_control_hz


@pytest.fixture(scope="module")
def run100(tmp_path_factory):
    from hil.can_lockstep import LockstepRun, RunConfig

    d = tmp_path_factory.mktemp("hz100")
    path = d / "run.mcap"
    LockstepRun(RunConfig(scenario="circle", control_hz=100, estimator="none", plan_overrides={"hold_s": 1.0}),
                out=str(path)).run()
    return d, R.open_log(str(path))


def test_infer_from_bursts_jitter_stalls_and_gaps():
    rng = random.Random(1)
    t, times = 100.0, []
    for k in range(400):
        if 150 <= k < 250:  # disarmed: nothing sent for a second
            t += 0.004
            continue
        period = 0.004 * (6 if k == 300 else 1)  # one stalled period
        times += [t + 1e-5 * i + rng.uniform(0, 2e-4) for i in range(4)]  # a 4-frame burst
        t += period + rng.uniform(-3e-4, 3e-4)
    hz, how = infer_control_hz(times)
    assert hz == 250 and float(how.split()[2]) == pytest.approx(4.0, abs=0.05) and "over 29" in how
    assert infer_control_hz([0.0, 0.005, 0.010])[0] is None  # too few periods
    hz, why = infer_control_hz([k * 0.0071 for k in range(50)])  # 141 Hz: no runnable rate within 10 %
    assert hz is None and "not within 10%" in why


def test_capture_of_a_100_hz_run_replays_at_the_inferred_rate(run100, tmp_path):
    _, log = run100
    rng = random.Random(5)
    cap = tmp_path / "hz100.log"
    with can.Logger(str(cap)) as w:
        for f in log.frames:
            if f.t_ns > 2_000_000_000:
                break
            t = f.t_ns / 1e9 + 4321.0007 + (0.0003 + rng.uniform(0, 2e-4) if f.dir == "tx" else -rng.uniform(2e-4, 4e-3))
            w.on_message_received(can.Message(timestamp=t, arbitration_id=f.id, data=f.data, is_extended_id=False,
                                              channel="vcan0"))
    c = R.open_log(str(cap))
    assert c.meta["control_hz"] == "100"
    assert any("100 Hz grid" in n and "inferred from the agent's send bursts" in n for n in c.notes), c.notes
    a = R.agent_replay(c)
    assert a.identical, a.format()
    forced = R.open_log(str(cap), control_hz=200)  # the option wins over the inference
    assert forced.meta["control_hz"] == "200"


def test_mcap_without_control_hz_metadata_infers_it_from_the_state_stream(run100, tmp_path):
    from protocol.mcap_log import McapLogWriter, read_messages
    from hil.replay.readers import read_metadata

    src_dir, _ = run100
    src = src_dir / "run.mcap"
    dst = tmp_path / "no-hz.mcap"
    meta = read_metadata(str(src))
    with McapLogWriter(dst, profile="drift-hil") as w:
        for name, d in meta.items():
            w.add_metadata(name, {k: v for k, v in d.items() if k != "control_hz"})
        for topic, schema, t, raw in read_messages(src, decode=False):
            w.write(topic, schema, None, raw, t)
    assert "control_hz" not in read_metadata(str(dst)).get("run", {})
    log = R.open_log(str(dst))
    assert log.meta["control_hz"] == "100"
    assert any("100 Hz inferred from the State stream" in n for n in log.notes), log.notes
    a = R.agent_replay(log)
    assert a.identical, a.format()
