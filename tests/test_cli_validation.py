"""Bad input on any command line: one line on stderr, exit 2, nothing started and no file left behind.

The table below is what keeps README's promise ("bad flags exit 2 with a
one-line message") true: every subcommand of hil, ground-station and
vehicle-agent (and the equilibrium / eqmap tools), every option that takes a
value, and for each the bad neighbours of its kind (0, negative, nan, inf,
huge, wrong type, bad path, bad id). Cases run in-process (main(argv) with
capsys); a handful of subprocesses prove the real entry points. The agent's
config files stop it with exit 78 before the CAN bus is opened, and runtime
failures that are not the user's fault end with one line and exit 1 while the
log written so far stays readable.
"""
from __future__ import annotations

import errno
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

import ground_station.cli as gs_cli
import hil.cli as hil_cli
import vehicle_agent.cli as va_cli
from protocol import argtypes as at
from protocol import cli as pcli
from protocol.mcap_log import read_messages, summarize
from vehicle_agent import eqmap, equilibrium

MAINS = {"hil": hil_cli.main, "ground-station": gs_cli.main, "vehicle-agent": va_cli.main,
         "equilibrium": equilibrium.main, "eqmap": eqmap.main}

# the bad neighbours of each kind of value ({dir}: an existing folder, {file}: an existing file)
BAD: dict[str, list[str]] = {
    "rate": ["0", "-200", "100000", "7", "1", "2.5", "x", "nan", ""],
    "seed": ["-1", "x", "1.5", "nan", str(2**64)],
    "pos": ["0", "-1", "nan", "inf", "-inf", "1e400", "x", ""],
    "nonneg": ["-3", "-1e-9", "nan", "inf", "x"],
    "posint": ["0", "-1", "1.5", "x", "nan"],
    "finite": ["nan", "inf", "-inf", "1e400", "x"],
    "angle": ["nan", "inf", "90.5", "-91", "x"],
    "latency": ["-3", "nan", "inf", "1e6", "x"],
    "batch_ms": ["-1", "100.5", "nan", "inf", "x", ""],
    "hz": ["0", "-1", "nan", "inf", "1e6", "x"],
    "time_scale": ["0", "-1", "2", "nan", "inf"],
    "vehicle": ["a/b", "*", "", "car 0", "x" * 65, "$x", "car#1", "car?", "@car"],
    "vehicle_or_all": ["a/b", "", "car*", "**"],
    "endpoint": ["bogus", "tcp/", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "carrier-pigeon/x:1", "tcp/h:1 2"],
    "out": ["/nonexistent/dir/x.mcap", "{dir}", ""],
    "out_or_off": ["/nonexistent/dir/x.mcap", "{dir}"],
    "outdir": ["/nonexistent/dir/sub", "{file}"],
    "infile": ["/nonexistent/x.toml", "{dir}"],
    "rerun": ["sometimes", "save:/nonexistent/dir/x.rrd", "save:{dir}"],
    "mu": ["-1", "0", "nan", "inf", "x", "1e9"],
    "calpha": ["nan", "-5", "0", "inf", "x"],
    "assign": ["mu=", "x=1", "mu", "mu=nan", "m=-1", "C_alpha=inf"],
    "profile": ["nope", "/nonexistent/car.toml", "{badprofile}"],
    "range": ["mu=abc", "mu=1:0.5", "grip=0.1:1", "mu", "mu=0.5:nan", "mu=-1:1", "mu=0.5:inf"],
    "name": ["", "a\nb"],
    "free": ["grip", ""],
    "address": ["", "host:99999", "host:", "h:x"],
    "port": ["0", "70000", "65536", "-1", "abc", "1.5", ""],
    "host": ["", "bad host", "999.1.1.1", "a..b", "-x", "x_y", "1.2.3"],
    "fault": ["melt@3", "link-loss@nan", "link-loss@-1", "link-loss@inf", "link-loss@3+0", "motor-error:XX@3", "motor-error:4@3",
              "link-loss"],
}
CAR = {"--plant-mu": "mu", "--plant-calpha": "calpha", "--plant": "assign", "--profile": "profile"}

# (program, argv before the option, {option: kind}): every subcommand and every option that takes a value
SUBCOMMANDS: list[tuple[str, list[str], dict[str, str]]] = [
    ("hil", ["sim", "circle"], {"--seed": "seed", "--out": "out", "--vehicle": "vehicle", "--control-hz": "rate",
                                **CAR}),
    ("hil", ["run", "circle"], {"--seed": "seed", "--out": "out", "--vehicle": "vehicle", "--control-hz": "rate",
                                "--imu-latency-ms": "latency", "--fault": "fault", **CAR}),
    ("hil", ["demo"], {"--duration": "pos", "--out": "outdir", "--seed": "seed", "--hold": "pos", "--foxglove": "port",
                       **CAR}),
    ("hil", ["plant", "--can", "virtual:x"], {"--vehicle": "vehicle", "--seed": "seed", "--time-scale": "time_scale",
                                              "--duration": "pos", "--out": "out", "--zenoh-connect": "endpoint",
                                              "--zenoh-listen": "endpoint", **CAR}),
    ("hil", ["report", "x.mcap"], {"--plot": "out", "--window": "nonneg", "--vehicle": "vehicle"}),
    ("hil", ["replay", "x.mcap"], {"--vehicle": "vehicle", "--controller-file": "infile", "--control-hz": "rate",
                                   "--seed": "seed", "--closed-loop": "out", "--window": "nonneg"}),
    ("hil", ["faults"], {"--at": "pos", "--seed": "seed", "--out-dir": "outdir"}),
    ("hil", ["sweep", "circle", "--samples", "2", "--out", "campaign"],
     {"--samples": "posint", "--seeds": "posint", "--workers": "posint", "--param": "range", "--fault": "fault",
      "--address": "address", "--hold": "pos", "--design-seed": "seed", "--out": "outdir"}),
    ("hil", ["fit", "x.mcap"], {"--out": "out", "--plot": "out", "--vehicle": "vehicle", "--base": "profile",
                                "--name": "name", "--free": "free", "--window": "pos", "--max-rel-std": "pos"}),
    ("ground-station", [], {"--vehicle": "vehicle_or_all", "--record": "out_or_off", "--rerun": "rerun",
                            "--duration": "pos", "--heartbeat-hz": "hz", "--pose-hz": "nonneg", "--queue": "posint",
                            "--status": "nonneg", "--connect": "endpoint", "--listen": "endpoint",
                            "--foxglove": "port", "--foxglove-host": "host"}),
    ("ground-station", ["cmd", "arm"], {"--vehicle": "vehicle", "--timeout": "pos", "--connect": "endpoint",
                                        "--listen": "endpoint"}),
    ("ground-station", ["report", "x.mcap"], {"--window": "nonneg", "--plot": "out", "--vehicle": "vehicle"}),
    ("vehicle-agent", ["--can", "virtual:x"], {"--vehicle": "vehicle", "--profile": "profile", "--control-hz": "rate",
                                               "--time-scale": "time_scale", "--duration": "pos", "--log": "out",
                                               "--listen": "endpoint", "--connect": "endpoint",
                                               "--telemetry-batch-ms": "batch_ms"}),
    ("equilibrium", ["--u", "2", "--beta-deg", "-20", "--r", "2.8"],
     {"--u": "pos", "--beta-deg": "angle", "--r": "finite", "--param": "assign", "--profile": "profile"}),
    ("eqmap", ["build", "--r", "2.8", "--out", "m.npz"],
     {"--r": "pos", "--out": "out", "--profile": "profile", "--u-min": "pos", "--u-step": "pos",
      "--beta-min-deg": "angle", "--beta-step-deg": "pos", "--seed-u": "pos", "--gap-rel": "nonneg",
      "--seam-tol": "pos"}),
    ("eqmap", ["query", "m.npz"], {"--u": "finite", "--beta-deg": "angle"}),
]

CASES = [pytest.param(prog, pre, opt, bad, id=f"{prog} {' '.join(pre[:1])} {opt} {bad!r}")
         for prog, pre, opts in SUBCOMMANDS for opt, kind in opts.items() for bad in BAD[kind]]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """cwd = an empty folder holding the {dir}/{file}/{badprofile} placeholders; output defaults land here."""
    d = tmp_path / "work"
    (d / "folder").mkdir(parents=True)
    (d / "a-file").write_text("x")
    (d / "bad-car.toml").write_text('name = "bad"\nbase = "sim"\n[params]\nmu = -1.0\n')
    monkeypatch.chdir(d)
    monkeypatch.setenv(pcli.CRASH_DIR_ENV, str(tmp_path / "crash"))
    return d


def _fill(value: str, d: Path) -> str:
    return value.format(dir=d / "folder", file=d / "a-file", badprofile=d / "bad-car.toml")


def _listing(d: Path) -> set:
    return {p.relative_to(d) for p in d.rglob("*")}


def _one_usage_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0], err
    return lines[0]


@pytest.mark.parametrize("prog,pre,opt,bad", CASES)
def test_bad_value_is_one_line_and_exit_2(prog, pre, opt, bad, workdir, capsys):
    before = _listing(workdir)
    argv = [*pre, opt, _fill(bad, workdir)]
    with pytest.raises(SystemExit) as e:
        MAINS[prog](argv)
    out, err = capsys.readouterr()
    assert e.value.code == 2, (argv, err)
    line = _one_usage_line(err)
    assert opt in line, line  # names the option (and argparse's "argument --opt: invalid value ...")
    assert out == ""
    assert _listing(workdir) == before, "a file was created by a command that was refused"
    assert not (workdir.parent / "crash").exists()


_GOLDEN = str(Path(__file__).parent / "data" / "circle.mcap")


@pytest.mark.parametrize("prog,argv,needle", [
    ("ground-station", ["cmd", "arm", "--arg", "novalue"], "novalue"),
    ("hil", ["faults", "--only", "bogus"], "bogus"),
    ("hil", ["replay", _GOLDEN, "--mode", "agent", "--plan-override", "hold_s=nan"], "--plan-override"),
    ("hil", ["replay", _GOLDEN, "--mode", "agent", "--tol", "r"], "--tol"),
    ("hil", ["replay", _GOLDEN, "--mode", "agent", "--command", "arm@-1"], "--command"),
])
def test_values_checked_after_parsing_are_exit_2_too(prog, argv, needle, workdir, capsys):
    """Free-form values (K=V lists, row names) are checked by their command, before it does any work."""
    before = _listing(workdir)
    try:
        rc = MAINS[prog](argv)
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert _listing(workdir) == before


def test_every_option_with_a_value_is_in_the_table():
    """A new flag that takes a value must join the table above (or be a choice/flag argparse checks itself)."""
    import argparse

    covered = {(prog, tuple(x for x in pre[:1] if not x.startswith("-"))): set(opts) for prog, pre, opts in SUBCOMMANDS}
    parsers = {"hil": hil_cli.build_parser(), "ground-station": gs_cli.build_parser(),
               "vehicle-agent": va_cli.build_parser()}
    free_text = {"--can", "--arg", "--only", "--set", "--plan-override", "--tol", "--command",
                 "--config", "--controller-params", "--safety-limits"}  # checked by their own parsers / loaders
    missing = []
    for prog, ap in parsers.items():
        subs = {(): ap}
        for act in ap._actions:
            if isinstance(act, argparse._SubParsersAction):
                subs.update({(name,): sp for name, sp in act.choices.items()})
        for key, sp in subs.items():
            for act in sp._actions:
                if not act.option_strings or act.nargs == 0 or act.choices is not None or act.dest == "help":
                    continue
                opt = act.option_strings[-1]
                if opt in free_text:
                    continue
                want = covered.get((prog, key), set())
                if opt not in want and act.type is None:
                    missing.append(f"{prog} {' '.join(key)} {opt}: no type and not in the table")
                elif opt not in want:
                    missing.append(f"{prog} {' '.join(key)} {opt}: has a type but no bad cases in the table")
    assert not missing, missing


# --- config files: one line before the CAN bus is opened ------------------------------------------------------

def _controller_file(d: Path, old: str, new: str) -> str:
    from vehicle_agent.manoeuvres import DEFAULT_PARAMS_FILE

    text = DEFAULT_PARAMS_FILE.read_text()
    assert old in text
    p = d / "controller.toml"
    p.write_text(text.replace(old, new, 1))
    return str(p)


def _safety_file(d: Path, body: str) -> str:
    p = d / "safety.toml"
    p.write_text(f"[safety]\n{body}\n")
    return str(p)


CONFIG_CASES = [
    ("--config", lambda d: "/nonexistent/agent.json5", "Zenoh config"),
    ("--config", lambda d: (d / "z.json5").write_text("{ mode: ") and str(d / "z.json5"), "Zenoh config"),
    ("--controller-params", lambda d: "/nonexistent/c.toml", "cannot read"),
    ("--controller-params", lambda d: str(d / "a-file"), "cannot read"),
    ("--controller-params", lambda d: _controller_file(d, "hold_s = 20.0", "hold_s = -8"), "hold_s = -8"),
    ("--controller-params", lambda d: _controller_file(d, "kp_r = 0.59", 'kp_r = "0.59"'), "kp_r"),
    ("--controller-params", lambda d: _controller_file(d, "slew = 2.8", "slew = nan"), "slew = nan"),
    ("--controller-params", lambda d: _controller_file(d, "w_r = [0.0, 0.0, -1.0, 1.0]", "w_r = [0.0, 1.0]"), "w_r"),
    ("--controller-params", lambda d: _controller_file(d, "u = 2.0", "u = 2.0\nspeed = 3"), "unknown key 'speed'"),
    ("--controller-params", lambda d: _controller_file(d, "beta_deg = -20.0", "beta_deg = -95"), "beta_deg"),
    # (a drift the car cannot hold is no longer a start-up error: the plan flies the nearest feasible drift,
    # or the agent refuses that one manoeuvre with the reason -- tests/test_robust_hold.py, tests/test_fit.py)
    ("--safety-limits", lambda d: "/nonexistent/s.toml", "cannot read"),
    ("--safety-limits", lambda d: _safety_file(d, "rate_max = -1"), "rate_max"),
    ("--safety-limits", lambda d: _safety_file(d, "link_timeout = nan"), "link_timeout"),
    ("--safety-limits", lambda d: _safety_file(d, "checksum_burst = 2.5"), "checksum_burst"),
    ("--safety-limits", lambda d: _safety_file(d, "geofence = 3"), "unknown"),
    ("--safety-limits", lambda d: _safety_file(d, 'speed_max = "fast"'), "speed_max"),
]


@pytest.mark.parametrize("opt,make,why", CONFIG_CASES, ids=[f"{c[0]} {c[2]}" for c in CONFIG_CASES])
def test_agent_config_file_stops_it_before_the_bus_with_exit_78(opt, make, why, workdir, capsys, monkeypatch):
    from vehicle_agent import can_io

    opened = []
    monkeypatch.setattr(can_io, "open_bus", lambda *a, **k: opened.append(a) or pytest.fail("bus opened"))
    path = make(workdir)
    before = _listing(workdir)
    rc = va_cli.main(["--can", "virtual:cfg", opt, path, "--log", str(workdir / "box.mcap")])
    err = capsys.readouterr().err
    assert rc == va_cli.EXIT_CONFIG == 78, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err and why in lines[0], err
    assert not opened and _listing(workdir) == before  # no bus, no black-box file


def test_agent_profile_file_with_a_bad_value_is_a_usage_error(workdir, capsys):
    with pytest.raises(SystemExit) as e:
        va_cli.main(["--can", "virtual:x", "--profile", str(workdir / "bad-car.toml")])
    assert e.value.code == 2 and "mu" in _one_usage_line(capsys.readouterr().err)


def test_shipped_config_files_pass_the_checks():
    from vehicle_agent import config_check, manoeuvres

    assert config_check.problems(manoeuvres.load_params_file()) == []


def test_hil_replay_refuses_a_bad_controller_file_with_exit_2(workdir, capsys):
    bad = _controller_file(workdir, "hold_s = 20.0", "hold_s = -8")
    rc = hil_cli.main(["replay", _GOLDEN, "--mode", "agent", "--controller-file", bad])
    err = capsys.readouterr().err
    assert rc == 2 and "hold_s = -8" in err and len(err.strip().splitlines()) == 1, err


# --- runtime failures: one line, exit 1, the log so far readable -----------------------------------------------

class _FullDisk:
    """A file whose writes fail with ENOSPC once `room` bytes are written (nothing of the failing write lands)."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, b):
        if len(b) > self._room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self._room -= len(b)
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)


def _full_disk_after(monkeypatch, room: int) -> None:
    import builtins

    from protocol import mcap_writer  # where McapLogWriter opens its file

    real_open = builtins.open
    monkeypatch.setattr(mcap_writer, "open", lambda p, mode="r", *a, **k: _FullDisk(real_open(p, mode, *a, **k), room),
                        raising=False)


def _runtime_failure(err: str, prog: str) -> str:
    """The last stderr line is the failure (after the run's own banner); nothing else looks like an error."""
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith((f"{prog}: internal error", f"{prog}: failed")), err
    assert sum(("error" in ln or "failed" in ln) for ln in err.splitlines()) == 1, err
    return last


def _crash_file(line: str) -> Path:
    import re

    p = Path(re.search(r"traceback in (\S+?)[;)]", line).group(1))
    assert "Traceback (most recent call last)" in p.read_text()
    return p


def test_hil_sim_disk_full_is_one_line_exit_1_and_the_log_so_far_is_readable(workdir, capsys, monkeypatch):
    _full_disk_after(monkeypatch, 60_000)
    out = workdir / "full.mcap"
    rc = hil_cli.main(["sim", "circle", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    line = _runtime_failure(err, "hil")
    assert "No space left on device" in line
    _crash_file(line)
    monkeypatch.undo()
    with pytest.warns(Warning):  # a truncated log: the reader says so, and returns what is there
        msgs = list(read_messages(str(out)))
    assert len(msgs) > 100 and any(t.startswith("hil/car0/truth") for t, *_ in msgs)


def test_hil_run_crash_in_the_agent_is_one_line_exit_1_and_the_log_is_finished(workdir, capsys, monkeypatch):
    from vehicle_agent.loop import Agent

    real_step, n = Agent.step, [0]

    def step(self):
        n[0] += 1
        if n[0] == 300:  # 1.5 s in: armed and accelerating
            raise RuntimeError("estimator blew up")
        return real_step(self)

    monkeypatch.setattr(Agent, "step", step)
    out = workdir / "crash.mcap"
    rc = hil_cli.main(["run", "circle", "--quiet", "--estimator", "none", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "RuntimeError: estimator blew up" in _runtime_failure(err, "hil")
    s = summarize(str(out))  # closed by the runner's finally: a complete file up to the crash
    assert s.finished and s.topics["hil/car0/truth"].count >= 299


def test_hil_debug_prints_the_traceback_instead(workdir, capsys, monkeypatch):
    from vehicle_agent.loop import Agent

    monkeypatch.setattr(Agent, "step", lambda self: 1 / 0)
    rc = hil_cli.main(["run", "circle", "--quiet", "--estimator", "none", "--out", "x.mcap", "--debug"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback (most recent call last)" in err and "ZeroDivisionError" in err
    assert err.strip().splitlines()[-1].startswith("hil: internal error: ZeroDivisionError")
    assert not (workdir.parent / "crash").exists()


def test_vehicle_agent_crash_is_one_line_exit_1_and_its_black_box_is_finished(workdir, capsys, monkeypatch):
    from vehicle_agent.loop import Agent

    def boom(self, should_stop):
        raise MemoryError("oh no")

    monkeypatch.setattr(Agent, "run_realtime", boom)
    box = workdir / "box.mcap"
    rc = va_cli.main(["--can", "virtual:crash", "--log", str(box), "--duration", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "MemoryError: oh no" in _runtime_failure(err, "vehicle-agent")
    assert summarize(str(box)).finished


def test_ground_station_crash_is_one_line_exit_1_and_the_recording_is_finished(workdir, capsys, monkeypatch):
    from ground_station import recorder

    class Broken:
        def __init__(self, *a, **k):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recorder, "Recorder", Broken)
    rec = workdir / "rec.mcap"
    rc = gs_cli.main(["--record", str(rec), "--duration", "0.1", "--no-heartbeat"])
    err = capsys.readouterr().err
    assert rc == 1 and "No space left" in _runtime_failure(err, "ground-station")
    assert summarize(str(rec)).finished


def test_ground_station_disk_full_is_one_line_exit_1_and_the_recording_is_readable(workdir, capsys, monkeypatch):
    _full_disk_after(monkeypatch, 3000)  # room for the header and the first records, not for the summary
    rec = workdir / "full.mcap"
    rc = gs_cli.main(["--record", str(rec), "--duration", "0.3", "--no-heartbeat"])
    err = capsys.readouterr().err
    assert rc == 1 and "No space left" in _runtime_failure(err, "ground-station")
    monkeypatch.undo()
    with pytest.warns(Warning, match="no messages lost"):
        msgs = list(read_messages(str(rec)))
    assert msgs  # the recording's own events up to the failure


def test_guarded_worker_thread_crash_and_interrupt(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(pcli.CRASH_DIR_ENV, str(tmp_path))

    def body(argv):
        t = threading.Thread(target=lambda: [][1], name="writer")
        t.start()
        t.join()
        return 0

    assert pcli.guarded("prog", body, []) == 1
    line = _runtime_failure(capsys.readouterr().err, "prog")
    assert "worker thread 'writer'" in line and "IndexError" in line and _crash_file(line).parent == tmp_path

    def interrupted(argv):
        raise KeyboardInterrupt

    assert pcli.guarded("prog", interrupted, []) == 130
    assert capsys.readouterr().err == "prog: interrupted\n"
    assert pcli.guarded("prog", lambda argv: 3, []) == 3  # exit codes pass through


def test_crash_file_unwritable_falls_back_to_stderr(tmp_path, capsys, monkeypatch):
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv(pcli.CRASH_DIR_ENV, str(tmp_path / "a-file"))  # not a folder: no crash file possible
    assert pcli.guarded("prog", lambda argv: {}["k"], []) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("prog: internal error: KeyError")


# --- the real entry points (a subprocess each: ~1 s) -----------------------------------------------------------

def _entry(name: str) -> list[str]:
    exe = Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", {"hil": "hil.cli", "vehicle-agent":
                                                                    "vehicle_agent.cli", "ground-station":
                                                                    "ground_station.cli"}[name]]


@pytest.mark.parametrize("argv,code,needle", [
    (["hil", "run", "circle", "--control-hz", "0"], 2, "--control-hz"),
    (["hil", "sim", "circle", "--out", "/nonexistent/dir/x.mcap"], 2, "/nonexistent/dir"),
    (["hil", "demo", "--duration", "-1"], 2, "--duration"),
    (["ground-station", "--heartbeat-hz", "nan"], 2, "--heartbeat-hz"),
    (["vehicle-agent", "--can", "virtual:x", "--vehicle", "a/b"], 2, "a/b"),
    (["vehicle-agent", "--can", "virtual:x", "--safety-limits", "/nonexistent/s.toml"], 78, "safety limits"),
])
def test_real_entry_points(argv, code, needle, tmp_path):
    r = subprocess.run(_entry(argv[0]) + argv[1:], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == code, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_argtypes_accept_the_good_values():
    assert at.control_hz("200") == 200 and at.control_hz("1000") == 1000 and at.control_hz("10") == 10
    assert at.seed("0") == 0 and at.seed(str(2**63 - 1)) == 2**63 - 1
    assert at.positive_float("1e-3") == 1e-3 and at.nonneg_float("0") == 0.0 and at.positive_int("3") == 3
    assert at.time_scale("1") == 1.0 and at.time_scale("0.05") == 0.05
    assert at.vehicle_id("car-7.b_2") == "car-7.b_2" and at.vehicle_or_all("*") == "*"
    assert at.zenoh_endpoint("tcp/127.0.0.1:7447") and at.zenoh_endpoint("udp/[::1]:7447")
    assert at.output_file_or_off("off") == "off" and at.output_file(os.path.join(os.getcwd(), "new.mcap"))


# --- generated argument lists for hil run / hil sim ------------------------------------------------------------

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_RUNNER_OPTS = {"--seed": "seed", "--out": "out", "--vehicle": "vehicle", "--control-hz": "rate", **CAR}
GOOD = {
    "--seed": st.integers(0, 2**63 - 1).map(str),
    "--control-hz": st.sampled_from([str(d) for d in at.divisors(at.PLANT_HZ) if d >= at.CONTROL_HZ_MIN]),
    "--vehicle": st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,30}", fullmatch=True),
    "--out": st.sampled_from(["x.mcap", "folder/y.mcap", "{dir}/z.mcap"]),
    "--plant-mu": st.floats(1e-6, 3.0).map(repr),
    "--plant-calpha": st.floats(1.0, 1e6).map(repr),
    "--plant": st.sampled_from(["mu=0.8", "m=7.5", "C_alpha=40", "T_m=0.05", "tau_max=1.2"]),
    "--profile": st.sampled_from(["sim", "hardware"]),
    "--imu-latency-ms": st.floats(0.0, 1000.0).map(repr),
}


@st.composite
def runner_argv(draw):
    """(argv, index of the first bad option or None) for hil sim / hil run."""
    sub = draw(st.sampled_from(["sim", "run"]))
    opts = dict(_RUNNER_OPTS, **({"--imu-latency-ms": "latency"} if sub == "run" else {}))
    chosen = draw(st.lists(st.sampled_from(sorted(opts)), unique=True, max_size=len(opts)))
    argv, first_bad = [sub, draw(st.sampled_from(["circle", "figure-eight"]))], None
    for opt in chosen:
        bad = draw(st.booleans())
        value = draw(st.sampled_from(BAD[opts[opt]]) if bad else GOOD[opt])
        if bad and first_bad is None:
            first_bad = opt
        argv += [opt, value]
    if draw(st.booleans()):
        argv.append("--quiet")
    return argv, first_bad


def _must_not_run(a):
    pytest.fail(f"a bad argument list got past validation: {a}")


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=runner_argv())
def test_generated_runner_arguments(case, workdir, capsys, monkeypatch):
    """A list with a bad value: exit 2, one line naming the first bad option, nothing written. A good one: the
    parsed values are what the runners can use (not run: a full manoeuvre per example is minutes)."""
    from vehicle_agent.params import FIELDS

    monkeypatch.setattr(hil_cli, "cmd_sim", _must_not_run)
    monkeypatch.setattr(hil_cli, "cmd_run", _must_not_run)
    argv, first_bad = case
    argv = [_fill(v, workdir) for v in argv]
    capsys.readouterr()
    before = _listing(workdir)
    if first_bad is not None:
        with pytest.raises(SystemExit) as e:
            hil_cli.main(argv)
        out, err = capsys.readouterr()
        assert e.value.code == 2 and out == ""
        assert f"argument {first_bad}:" in _one_usage_line(err), (argv, err)
    else:
        a = hil_cli.build_parser().parse_args(argv)
        assert at.PLANT_HZ % a.control_hz == 0 and at.CONTROL_HZ_MIN <= a.control_hz <= at.PLANT_HZ
        assert isinstance(a.seed, int) and a.seed >= 0
        assert at.vehicle_id(a.vehicle) == a.vehicle
        assert os.path.isdir(os.path.dirname(os.path.abspath(a.out)))
        for k, v in hil_cli.plant_overrides(a).items():
            assert FIELDS[k].check(k, v) == v
        if a.cmd == "run":
            assert 0.0 <= a.imu_latency_ms <= hil_cli.IMU_LATENCY_MAX_MS
        assert capsys.readouterr().err == ""
    assert _listing(workdir) == before
