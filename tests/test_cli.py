"""Every CLI explains its flags and refuses bad ones with one line and exit 2."""
import subprocess
import sys

import pytest

HIL_SUBS = ["sim", "run", "plant", "demo", "report", "replay", "faults"]


def _run(*args):
    return subprocess.run(list(args), capture_output=True, text=True, timeout=60)


def _module(name):
    return [sys.executable, "-m", name]


def _all_parsers(ap):
    import argparse
    yield ap
    for act in ap._actions:
        if isinstance(act, argparse._SubParsersAction):
            for sub in act.choices.values():
                yield from _all_parsers(sub)


@pytest.mark.parametrize("modname", ["hil.cli", "vehicle_agent.cli", "ground_station.cli"])
def test_every_flag_of_every_subcommand_has_help(modname):
    import importlib
    mod = importlib.import_module(modname)
    n = 0
    for p in _all_parsers(mod.build_parser()):
        for act in p._actions:
            if act.option_strings or act.dest not in ("help",):
                assert act.help and act.help.strip(), f"{p.prog}: {act.option_strings or act.dest} has no help"
                n += 1
    assert n > 10


@pytest.mark.parametrize("argv", [
    _module("hil.cli"), *[_module("hil.cli") + [s] for s in HIL_SUBS],
    _module("vehicle_agent.cli"), _module("ground_station.cli"), _module("ground_station.cli") + ["cmd"],
    _module("ground_station.cli") + ["report"],
    [sys.executable, "-m", "vehicle_agent.equilibrium"],
])
def test_help_exits_0(argv):
    r = _run(*argv, "--help")
    assert r.returncode == 0 and "usage:" in r.stdout, r.stderr


@pytest.mark.parametrize("argv", [
    _module("hil.cli") + ["sim", "circle", "--bogus"],
    _module("hil.cli") + ["run", "circle", "--seed", "x"],
    _module("hil.cli") + ["nope"],
    _module("vehicle_agent.cli") + ["--can"],
    _module("vehicle_agent.cli") + ["--can", "virtual:x", "--profile", "nope"],
    _module("ground_station.cli") + ["--bogus"],
])
def test_bad_flags_exit_2_with_one_line(argv):
    r = _run(*argv)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "error" in lines[0]


def test_vehicle_agent_without_can0_says_how_to_bring_it_up():
    r = _run(*_module("vehicle_agent.cli"), "--can", "can0")
    assert r.returncode == 1
    assert "ip link set can0" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_hil_run_bad_fault_spec_is_one_line():
    r = _run(*_module("hil.cli"), "run", "circle", "--fault", "melt@3")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "unknown kind" in r.stderr


def test_vehicle_agent_telemetry_batches_reach_its_link_config():
    import vehicle_agent.cli as va_cli

    ap = va_cli.build_parser()
    assert va_cli.link_config(ap.parse_args(["--can", "virtual:x"])).min_batch_interval_s == 0.0  # off by default
    cfg = va_cli.link_config(ap.parse_args(["--can", "virtual:x", "--telemetry-batch-ms", "20", "--vehicle", "car3"]))
    assert cfg.min_batch_interval_s == pytest.approx(0.020) and cfg.vehicle_id == "car3"
    cfg.validated()  # within LinkConfig's own bounds
