"""hil sweep: the design, the table, the summary, and campaigns on a real Ray (local and a two-node cluster).

No mocks: every Ray here is real, started by the test (a local Ray inside `hil sweep`, or `ray start`
subprocesses on loopback with a per-test auth token) and stopped by the test, by pid. Runs are short
(`--runner sim`, 1.5 s holds) so a campaign of a few runs costs about one Ray start-up.
"""
from __future__ import annotations

import csv
import json
import os
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from hil.metrics import RunSeries
from hil.sweep import capture, spec, summary, table
from hil.sweep.spec import ParamRange, SpecError, SweepSpec, parse_range
from vehicle_agent.params import ParamError

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data"
RAY = str(Path(sys.executable).with_name("ray"))
LOOPBACK = "127.0.0.2"  # hil.sweep.runner.LOOPBACK_IP: Ray rewrites 127.0.0.1 to the host's outward address
SWEEP = ["circle", "--samples", "3", "--param", "mu=0.72:1.0", "--param", "C_alpha=38:56", "--runner", "sim",
         "--hold", "1.5"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_env(tmp_path_factory):
    """Environment for everything Ray in this module: own temp dir (short: Ray's unix socket paths), own
    token (nothing written to ~/.ray), token auth on, no usage statistics, immediate teardown."""
    tmp = tempfile.mkdtemp(prefix="rs", dir="/tmp")
    env = dict(os.environ, RAY_TMPDIR=tmp, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32),
               RAY_USAGE_STATS_ENABLED="0", RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0")
    env.pop("RAY_ADDRESS", None)
    yield env
    shutil.rmtree(tmp, ignore_errors=True)


def hil_sweep(env, *args, timeout=240):
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "hil.cli", "sweep", *args], capture_output=True, text=True,
                         timeout=timeout, env=env, cwd=ROOT)
    out.wall_s = time.monotonic() - t0
    return out


def sweep_main(capsys, *args) -> tuple[int, str]:
    """`hil sweep ARGS` in this process (bad input never gets as far as Ray): (exit status, stderr)."""
    from hil.cli import main

    capsys.readouterr()
    try:
        rc = main(["sweep", *args])
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


def read_rows(d: Path) -> list[dict]:
    with open(d / "runs.csv", newline="") as f:
        return list(csv.DictReader(f))


def stable(rows: list[dict]) -> list[dict]:
    """Rows without what may differ between two runs of one spec (node, wall time), in key order."""
    return sorted(({k: v for k, v in r.items() if k not in table.VOLATILE} for r in rows), key=lambda r: r["key"])


# ------------------------------------------------------------------ bad input: one line, exit 2 / 1

@pytest.mark.parametrize("text,why", [("mu=abc", "not a number"), ("mu=1:0.5", "LO must be below HI"),
                                      ("mu=a:1", "not a number"), ("grip=0.7:1", "unknown vehicle parameter"),
                                      ("mu=0.8", "NAME=LO:HI"), ("mu=-1:1", "out of range"), ("mu", "NAME=LO:HI"),
                                      ("mu=0.7:inf", "finite")])
def test_bad_range_is_a_param_error(text, why):
    with pytest.raises(ParamError, match=why):
        parse_range(text)


@pytest.mark.parametrize("args", [["--param", "mu=abc"], ["--param", "mu=1:0.5"], ["--param", "grip=0.7:1"],
                                  ["--param", "mu=0.7:1", "--samples", "0"], [],
                                  ["--param", "mu=0.7:1", "--param", "mu=0.8:0.9"],
                                  ["--param", "mu=0.7:1", "--hold", "0.5"],
                                  ["--param", "mu=0.7:1", "--fault", "nope@1"],
                                  ["--param", "mu=0.7:1", "--runner", "sim", "--imu", "realistic"],
                                  ["--param", "mu=0.7:1", "--address", "nohost"]])
def test_bad_sweep_input_exits_2_with_one_line(tmp_path, capsys, args):
    if "--samples" not in args:
        args = [*args, "--samples", "2"]
    rc, err = sweep_main(capsys, "circle", *args, "--out", str(tmp_path / "d"))
    assert rc == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert not (tmp_path / "d").exists()


def test_controller_choice_needs_runconfig_support(tmp_path, capsys):
    """--controller goes to RunConfig only when this checkout's RunConfig has the field (issue 12)."""
    from hil.sweep.worker import controller_supported

    base = dict(scenario="circle", params=(ParamRange("mu", 0.7, 1.0),), samples=2)
    with_ctl = SweepSpec(**base, controller="paper").runs()
    assert [r.key for r in with_ctl] != [r.key for r in SweepSpec(**base).runs()]  # the choice names the runs
    assert all(r.to_dict()["controller"] == "paper" for r in with_ctl)
    if not controller_supported("run"):
        rc, err = sweep_main(capsys, "circle", "--samples", "2", "--param", "mu=0.7:1", "--controller", "paper",
                             "--out", str(tmp_path / "d"))
        assert rc == 2 and err.count("\n") == 1 and "controller" in err, err


def test_unreachable_cluster_exits_1_fast_and_names_it(tmp_path, capsys):
    addr = f"127.0.0.1:{free_port()}"  # nothing listens there
    t0 = time.monotonic()
    rc, err = sweep_main(capsys, *SWEEP, "--address", addr, "--out", str(tmp_path / "d"))
    assert rc == 1 and err.count("\n") == 1 and addr in err, err
    assert time.monotonic() - t0 < 10  # the probe, not ray.init's minute of retries
    assert not (tmp_path / "d").exists()  # nothing written for a campaign that never started


# ------------------------------------------------------------------ the design (pure)

def test_design_is_seeded_order_free_and_prefix_stable():
    a = SweepSpec("figure-eight", (parse_range("mu=0.68:1.02"), parse_range("C_alpha=35:58")), samples=8, seeds=2)
    b = SweepSpec("figure-eight", (parse_range("C_alpha=35:58"), parse_range("mu=0.68:1.02")), samples=8, seeds=2)
    ra, rb = a.runs(), b.runs()
    assert [r.key for r in ra] == [r.key for r in rb]  # the order of the --param flags does not matter
    assert len({r.key for r in ra}) == 16 and [r.seed for r in ra[:4]] == [0, 1, 0, 1]
    for r in ra:
        p = dict(r.plant)
        assert 0.68 <= p["mu"] < 1.02 and 35 <= p["C_alpha"] < 58
    more = SweepSpec("figure-eight", a.params, samples=16, seeds=2).runs()
    assert [r.key for r in more[:16]] == [r.key for r in ra]  # Sobol: a longer campaign extends this one
    other = SweepSpec("figure-eight", a.params, samples=8, seeds=2, design_seed=1).runs()
    assert not {r.key for r in other} & {r.key for r in ra}
    lhs = SweepSpec("figure-eight", a.params, samples=8, design="lhs").runs()
    mu = sorted(dict(r.plant)["mu"] for r in lhs)  # one point per eighth of the range
    assert [int((m - 0.68) / 0.34 * 8) for m in mu] == list(range(8))


def test_run_key_hashes_the_whole_spec():
    r = SweepSpec("circle", (parse_range("mu=0.7:1"),), samples=1).runs()[0]
    keys = {r.key}
    for change in (dict(seed=1), dict(hold_s=2.0), dict(imu="realistic"), dict(faults=("link-loss@5",)),
                   dict(runner="sim"), dict(controller="robust"), dict(plant=(("mu", 0.9),)),
                   dict(scenario="figure-eight")):
        keys.add(spec.RunSpec(**{**r.__dict__, **change}).key)
    assert len(keys) == 9
    assert spec.RunSpec(**{**r.__dict__, "sample": 99}).key == r.key  # the design index is not the run


def test_bad_spec_combinations():
    mu = (parse_range("mu=0.7:1"),)
    for kw, why in ((dict(params=()), "at least one"), (dict(samples=0), "samples"), (dict(seeds=0), "seeds"),
                    (dict(runner="sim", faults=("link-loss@1",)), "runner run"),
                    (dict(params=mu * 2), "twice")):
        with pytest.raises(SpecError, match=why):
            SweepSpec(**{"scenario": "circle", "params": mu, "samples": 2, **kw})


# ------------------------------------------------------------------ summary and capture (pure)

def test_wilson_interval_matches_known_values():
    assert summary.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert summary.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert summary.wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert summary.wilson(0, 0) == (0.0, 1.0)
    lo, hi = summary.wilson(150, 200)
    assert lo < 0.75 < hi and hi - lo == pytest.approx(0.12, abs=0.005)


def test_sensitivity_ranks_the_influential_field_first():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(40):
        mu, m = rng.uniform(0.7, 1.0), rng.uniform(6.3, 7.7)
        rows.append({"mu": repr(mu), "m": repr(m), "beta_rmse_deg": repr(5.0 - 4 * mu + 0.05 * rng.normal())})
    rows.append({"mu": "0.8", "m": "7.0", "beta_rmse_deg": ""})  # an unscored run is left out
    s = summary.sensitivity(rows, ["m", "mu"])
    assert s["mu"]["rho"] < -0.9 and abs(s["m"]["rho"]) < 0.4 and s["mu"]["n"] == 40
    assert summary.influential(s) == ["mu", "m"]


def _series(beta_deg, ref_deg, u=2.0, hold=(0.0, 3.0)):
    t = np.arange(0, 4.0, 0.01)
    phase = ["hold" if hold[0] <= x < hold[1] else "stop" for x in t]
    n = len(t)
    z = np.zeros(n)
    return RunSeries(t=t, phase=phase, ref_u=z + u, ref_beta=np.radians(np.full(n, ref_deg)), ref_r=z + 2.8,
                     u=z + u, beta=np.radians(np.asarray(beta_deg, float) + z), r=z + 2.8, tau=np.zeros((n, 4)),
                     tau_cmd=np.zeros((n, 4)), v=z)


@pytest.mark.parametrize("beta,ref,want", [(-29.0, -30.0, "right"), (-43.0, -30.0, "wrong"),
                                           (30.0, -30.0, "wrong"), (-1.0, -30.0, "none"),
                                           (-120.0, -30.0, "spin"), (-24.5, -20.0, "right")])
def test_capture_classes(beta, ref, want):
    assert capture.classify(_series(beta, ref)) == want


def test_capture_takes_the_worse_hold_and_a_run_without_hold_is_none():
    t = np.arange(0, 4.0, 0.01)
    beta = np.where(t < 2.0, -30.0, -44.0)  # the second hold falls into the wrong attractor
    s = _series(beta, -30.0, hold=(0.0, 4.0))
    s.phase = ["hold" if x < 1.9 else ("pulse" if x < 2.1 else "hold") for x in t]
    assert capture.classify(s) == "wrong"
    s.phase = ["stop"] * len(t)
    assert capture.classify(s) == "none"


# ------------------------------------------------------------------ the table (pure I/O)

def test_table_appends_whole_rows_drops_a_torn_line_and_keeps_each_key_once(tmp_path):
    cols = table.columns(["mu"])
    p = str(tmp_path / "runs.csv")
    t = table.RunsTable(p, cols)
    t.append({"key": "a", "sample": 0, "seed": 0, "mu": 0.8, "pass": True, "wall_s": 1.5})
    t.append({"key": "a", "sample": 0, "seed": 0, "mu": 0.8, "pass": False})  # known key: ignored
    with open(p, "a") as f:
        f.write(",".join(["a", "0", "0", "0.8", "0"] + [""] * (len(cols) - 5)) + "\n")  # same key again
        f.write("b,1,0,0.9,1,ri")  # a torn last line
    t2 = table.RunsTable(p, cols)
    assert list(t2.rows) == ["a"] and t2.duplicates == 1  # the first row of a key wins
    assert t2.rows["a"]["mu"] == "0.8" and t2.rows["a"]["pass"] == "1"
    assert open(p).read().endswith("\n")  # the torn line is gone, the next append starts clean
    t2.append({"key": "b", "sample": 1, "seed": 0, "mu": 0.9, "pass": False})
    assert list(table.RunsTable(p, cols).rows) == ["a", "b"]
    with pytest.raises(table.TableError, match="other columns"):
        table.RunsTable(p, table.columns(["m"]))


def test_every_report_key_has_a_column():
    from hil.report import report

    for name in ("circle.mcap", "figure-eight.mcap"):
        _, tab = report(str(GOLDEN / name), window_s=0.1, as_json=True)  # the golden logs' holds are short
        flat = table.flatten_report(tab)
        assert set(flat) <= set(table.report_columns())
        assert set(flat) == set(table.report_columns())  # a hil run log with the UKF has every key


def test_in_process_run_matches_its_row_and_its_kept_log_replays(tmp_path):
    """worker.execute in this process (what a Ray task runs), written as the driver writes it; the kept log
    is named under DIR/logs and `hil replay` reruns it bit for bit."""
    from hil.cli import main as hil_main
    from hil.sweep.cli import make_row
    from hil.sweep.worker import execute

    r = SweepSpec("circle", (parse_range("mu=0.95:1.0"),), samples=1, hold_s=1.5).runs()[0].to_dict()
    res = execute(r, keep="all")
    assert res["node"] == "local" and res["error"] == "" and res["capture"] == "right"
    row = make_row(r, res, str(tmp_path))
    assert row["log"] == f"logs/circle-0000-seed0-{r['key']}.mcap"
    assert row["beta_rmse_deg"] == res["report"]["beta_rmse_deg"] and row["torque_max_RR"] > 0
    assert hil_main(["replay", str(tmp_path / row["log"])]) == 0


# ------------------------------------------------------------------ real Ray: a local campaign

@pytest.fixture(scope="module")
def local_campaign(ray_env, tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep") / "a"
    out = hil_sweep(ray_env, *SWEEP, "--workers", "2", "--out", str(d))
    assert out.returncode == 0, out.stderr
    return d, out


@pytest.mark.slow
def test_local_sweep_writes_table_summary_plot_and_failing_logs(local_campaign):
    d, out = local_campaign
    rows = read_rows(d)
    assert len(rows) == 3 and len({r["key"] for r in rows}) == 3
    want = ["key", "sample", "seed", "C_alpha", "mu", "pass", "capture"]
    assert list(rows[0])[:7] == want and {"beta_rmse_deg", "torque_max_FL", "node", "wall_s"} <= set(rows[0])
    for r in rows:
        assert 0.72 <= float(r["mu"]) < 1.0 and r["capture"] in capture.ORDER and r["error"] == ""
        assert len(r["node"]) > 20 and float(r["wall_s"]) > 0
        assert bool(r["log"]) == (r["pass"] == "0")  # --keep fail
        if r["log"]:
            assert (d / r["log"]).stat().st_size > 10_000
    s = json.loads((d / "summary.json").read_text())
    k = sum(r["pass"] == "1" for r in rows)
    assert s["runs"] == 3 and s["passed"] == k and s["missing"] == 0
    assert s["pass_rate_wilson95"] == pytest.approx(list(summary.wilson(k, 3)))
    assert set(s["sensitivity"]) == {"mu", "C_alpha"} and len(s["worst"]) == 3
    assert s["campaign"]["params"] == {"C_alpha": [38.0, 56.0], "mu": [0.72, 1.0]}
    assert (d / "sweep.png").stat().st_size > 5_000
    assert "pass " in out.stdout and "Wilson" in out.stdout


@pytest.mark.slow
def test_resume_does_no_work_twice_after_ctrl_c_and_a_killed_worker_is_retried(ray_env, local_campaign, tmp_path):
    d, _ = local_campaign
    before = (d / "runs.csv").read_bytes()
    cmd = json.loads((d / "summary.json").read_text())["command"]  # the campaign's canonical command
    assert cmd.startswith("hil sweep circle --samples 3 --param C_alpha=38.0:56.0 --param mu=0.72:1.0")
    out = hil_sweep(ray_env, *shlex.split(cmd)[2:])  # all done: no Ray, no run
    assert out.returncode == 0 and "(3 done, 0 to run)" in out.stderr and "Ray:" not in out.stderr, out.stderr
    assert (d / "runs.csv").read_bytes() == before
    # a longer campaign over the same ranges (Sobol: its first 3 runs are the 3 above), Ctrl-C after its first row
    longer = [*SWEEP[:2], "8", *SWEEP[3:], "--workers", "1", "--out", str(tmp_path / "c")]
    csv_path = tmp_path / "c" / "runs.csv"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "sweep", *longer], env=ray_env, cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # a shell's & ignores it
    try:
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end and p.poll() is None:
            if csv_path.exists() and csv_path.read_text().count("\n") >= 2:  # header + one finished run
                break
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130 and "interrupted" in err, err
    cut = read_rows(tmp_path / "c")
    assert 1 <= len(cut) < 8 and len({r["key"] for r in cut}) == len(cut)  # whole rows, each run once
    assert csv_path.read_text().endswith("\n")
    # resumed while the first task's worker process is killed: Ray retries it
    marker = tmp_path / "killed"
    out = hil_sweep(dict(ray_env, HIL_SWEEP_TEST_KILL_ONCE=str(marker)), *longer)
    assert out.returncode == 0, out.stderr
    assert f"({len(cut)} done, {8 - len(cut)} to run)" in out.stderr
    assert marker.exists() and int(marker.read_text()) > 0  # a worker process really died mid-task
    rows = read_rows(tmp_path / "c")
    assert len(rows) == 8 and len({r["key"] for r in rows}) == 8  # each run exactly once
    first = read_rows(d)
    keys = {r["key"] for r in first}
    assert stable([r for r in rows if r["key"] in keys]) == stable(first)  # the first campaign's runs, bit for bit


# ------------------------------------------------------------------ real Ray: a two-node cluster here

class RayNode:
    """One `ray start --block` in its own session; stopped by its pid (SIGTERM: Ray's own cleanup of its
    processes), then its process group (SIGKILL) if it lingers. Never `ray stop`: that would stop every
    Ray on the machine."""

    def __init__(self, env, args, log: Path):
        self.log = log
        self.f = open(log, "w")
        self.p = subprocess.Popen([RAY, "start", "--block", "--num-cpus", "1", "--node-ip-address", LOOPBACK,
                                   "--disable-usage-stats", *args], env=env, stdout=self.f,
                                  stderr=subprocess.STDOUT, start_new_session=True)

    def wait_started(self, timeout=90.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if "Ray runtime started" in self.log.read_text():
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.5)
        raise AssertionError(f"ray start did not come up:\n{self.log.read_text()[-2000:]}")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(20)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.p.wait(10)
        self.f.close()


@pytest.mark.slow
def test_two_node_cluster_runs_tasks_on_both_nodes_gives_the_same_rows_and_wants_the_token(ray_env, local_campaign,
                                                                                           tmp_path):
    """The local campaign's command again, on a two-node cluster: both nodes work, and every row is the
    local campaign's row (node and wall time aside) -- the same spec gives the same runs wherever it runs."""
    port = free_port()
    addr = f"{LOOPBACK}:{port}"
    nodes = []
    try:
        head = RayNode(ray_env, ["--head", "--port", str(port), "--include-dashboard=false",
                                 "--dashboard-agent-listen-port", str(free_port())], tmp_path / "head.log")
        nodes.append(head)
        head.wait_started()
        worker = RayNode(ray_env, ["--address", addr, "--dashboard-agent-listen-port", str(free_port())],
                         tmp_path / "worker.log")
        nodes.append(worker)
        worker.wait_started()
        bad = hil_sweep(dict(ray_env, RAY_AUTH_TOKEN="0" * 64), *SWEEP, "--address", addr,
                        "--out", str(tmp_path / "bad"), timeout=90)
        assert bad.returncode == 1 and addr in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
        out = hil_sweep(ray_env, *SWEEP, "--address", addr, "--out", str(tmp_path / "d"))
        assert out.returncode == 0, out.stderr
        assert "2 node(s), 2 CPU(s)" in out.stderr
        rows = read_rows(tmp_path / "d")
        assert len(rows) == 3 and len({r["node"] for r in rows}) == 2, [r["node"] for r in rows]
        assert stable(rows) == stable(read_rows(local_campaign[0]))
    finally:
        for n in reversed(nodes):
            n.stop()
    assert all(n.p.returncode is not None for n in nodes)
