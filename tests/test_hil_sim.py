"""Issue 2's acceptance: the lockstep sim meets the paper's table on several seeds, deterministically."""
import json
import subprocess
import sys

import pytest

from hil import metrics
from hil.report import report
from hil.sim_run import run_sim

SEEDS = [0, 1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["circle", "figure-eight"])
@pytest.mark.parametrize("seed", SEEDS)
def test_sim_meets_paper_table(tmp_path, scenario, seed):
    out = tmp_path / "run.mcap"
    run_sim(scenario, str(out), seed=seed)
    _, tab = report(str(out))
    assert metrics.meets_paper(tab, scenario) == []
    # the sideslip must be the right drift, not a wrong attractor with small yaw error
    assert tab["beta_max_deg"] < 3.0


def test_same_seed_byte_identical_log(tmp_path):
    a, b, c = (tmp_path / f"{n}.mcap" for n in "abc")
    for p, seed in ((a, 5), (b, 5), (c, 6)):
        run_sim("circle", str(p), seed=seed, hold_s=3.0)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_cli_sim_and_report_json(tmp_path):
    out = tmp_path / "f8.mcap"
    subprocess.run([sys.executable, "-m", "hil.cli", "sim", "figure-eight", "--seed", "4", "--out", str(out),
                    "--quiet"], check=True, capture_output=True)
    r = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out), "--json", "--plot",
                        str(tmp_path / "p.png")], check=True, capture_output=True, text=True)
    d = json.loads(r.stdout)
    for k in ("yaw_rate_max", "yaw_rate_rmse", "beta_max_deg", "beta_rmse_deg", "u_max", "u_rmse",
              "torque_max", "torque_rmse", "window_s"):
        assert k in d
    assert len(d["torque_max"]) == 4 and d["window_s"] == 1.0
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_report_rejects_non_hil_log(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr and r.stderr.strip()


def test_hold_mask_excludes_settling_window():
    import numpy as np
    t = np.arange(0, 3, 0.5)
    m = metrics.hold_mask(t, ["pulse", "hold", "hold", "hold", "pulse", "hold"], 1.0)
    assert m.tolist() == [False, False, False, True, False, False]


class _PlainRunLog:
    """RunLog as it was before the encoders and the frame batching: one checked write per record."""

    def __init__(self, path, vid):
        from protocol import keys
        from protocol.mcap_log import McapLogWriter

        self.t_s = 0.0
        self.w = McapLogWriter(path, chunk_size_bytes=128 * 1024, max_chunk_interval_s=0.5,
                               background_flush=False, clock=lambda: self.t_s, profile="drift-hil")
        self.w.add_metadata("run", {"seed": "1"})
        self.seqs = {}
        self.vid = vid
        self.k_truth, self.k_pose = keys.hil_truth_key(vid), keys.hil_foxglove_topic(vid, "pose")
        self.k_frames = keys.can_frames_key(vid)

    def seq(self, k):
        s = self.seqs.get(k, 0)
        self.seqs[k] = s + 1
        return s

    def telemetry(self, m):
        from protocol import keys

        self.w.write_message(keys.telemetry_key(self.vid, m.stream), m, m.t_ns)

    def truth(self, t_ns, x, tau_cmd):
        import math

        from protocol import messages as msg

        self.t_s = t_ns * 1e-9
        m = msg.HilTruth(t_ns=t_ns, seq=self.seq(self.k_truth), X=x[0], Y=x[1], psi=x[2], u=x[3], v=x[4], r=x[5],
                         beta=math.atan2(x[4], x[3]), tau=list(x[6:10]), tau_cmd=list(tau_cmd))
        self.w.write(self.k_truth, m.schema_name, type(m).schema_json, m.to_dict(), t_ns, sequence=m.seq)
        self.w.write(self.k_pose, "foxglove.PoseInFrame", None, msg.pose_in_frame(t_ns, x[0], x[1], x[2]), t_ns)

    def can_frame(self, t_ns, aid, data, direction, err=False):
        from protocol import messages as msg

        s = self.seq(self.k_frames)
        f = msg.CanFrame(t_ns=t_ns, seq=s, id=aid, dlc=len(data), data=data, dir=direction, err=err)
        self.w.write(self.k_frames, "drift.CanFrame", None, f.to_dict(), t_ns, sequence=s)

    def close(self):
        self.w.close()


def test_runlog_batched_fast_records_are_the_plain_records(tmp_path):
    """RunLog's pre-encoded truth/pose/telemetry and batched frames vs one dict-encoded write per record:
    the same file, byte for byte (frame bursts beyond the batch cap and chunk ends by size and time)."""
    import random

    import numpy as np

    from hil.runlog import RunLog
    from protocol import messages as msg

    rng = random.Random(3)
    ops, t = [], 0
    for k in range(1500):
        t += 5_000_000
        x = [rng.uniform(-50, 50) for _ in range(10)]
        if k % 3 == 0:
            x = [np.float64(v) for v in x]  # the plant hands out numpy floats
        ops.append(("truth", t, x, tuple(rng.uniform(-1, 1) for _ in range(4))))
        period = [("state", t, rng.choice([None, rng.uniform(0, 3)]))]
        for j in range(rng.choice([0, 1, 2, 4, 300 if k % 97 == 0 else 3])):
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            period.append(("frame", t + 1000 * j, rng.randrange(0x800), data, rng.choice(["rx", "tx"]),
                           rng.random() < 0.05))
        if rng.random() < 0.5:  # frames last: they wait for the next truth (and its clock step)
            period = period[1:] + period[:1]
        ops += period
        if k % 10 == 0:
            ops.append(("event", t, f"event {k}"))
    logs = []
    for cls, path in ((_PlainRunLog, tmp_path / "plain.mcap"), (RunLog, tmp_path / "fast.mcap")):
        log = cls(str(path), "car7") if cls is _PlainRunLog else cls(str(path), "car7", metadata={"seed": 1})
        for op in ops:
            if op[0] == "truth":
                log.truth(op[1], op[2], op[3])
            elif op[0] == "frame":
                log.can_frame(*op[1:])
            elif op[0] == "state":
                log.telemetry(msg.State(t_ns=op[1], seq=log.seq("state"), phase="hold", ref=msg.Ref(1.0, -0.3, 2.0),
                                        u=op[2], r=1.5, beta_est=None, beta_std=op[2], beta_int=None, u_est=None,
                                        v_est=None, r_est=None, X=None, Y=None, psi=None, safety_state="running"))
            else:
                log.telemetry(msg.Event(t_ns=op[1], seq=log.seq("event"), level="info", source="test", text=op[2]))
        log.close()
        logs.append(path.read_bytes())
    assert len(logs[0]) > 500_000 and logs[0] == logs[1]
