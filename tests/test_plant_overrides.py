"""--plant NAME=VALUE and profile files: one checked syntax for the virtual car, carried in the log for replay."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil import replay as R
from hil.can_lockstep import LockstepRun, RunConfig
from vehicle_agent.params import FIELDS, SIM, ParamError, parse_assignment, with_overrides
from vehicle_agent.profiles import ProfileError, load_profile, resolve, write_profile


def hil(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("text,why", [("mu=abc", "not a number"), ("grip=0.9", "valid: m, Iz, lf"),
                                      ("mu=-1", "out of range"), ("mu=inf", "finite"), ("C_alpha=nan", "finite"),
                                      ("m=0", "out of range"), ("mu", "NAME=VALUE")])
def test_bad_assignment_is_a_param_error(text, why):
    with pytest.raises(ParamError, match=why):
        parse_assignment(text)


def test_every_physical_field_is_settable():
    names = set(FIELDS)
    assert names == {"m", "Iz", "lf", "lr", "b", "Rw", "C_alpha", "mu", "eta", "v_eps", "T_m", "taudot_max",
                     "tau_max"}
    for n in names:
        k, v = parse_assignment(f"{n}={getattr(SIM, n) * 0.95}")
        assert k == n and v == pytest.approx(getattr(SIM, n) * 0.95)


@pytest.mark.parametrize("cmd", ["sim", "run", "demo", "plant"])
@pytest.mark.parametrize("flag", [["--plant", "mux=1"], ["--plant", "mu=abc"], ["--plant-mu", "-1"],
                                  ["--plant-calpha", "nan"], ["--profile", "nope"]])
def test_hil_bad_plant_flag_exits_2_with_one_line(cmd, flag):
    pos = {"sim": ["circle"], "run": ["circle"], "demo": [], "plant": ["--can", "virtual:x"]}[cmd]
    out = hil(cmd, *pos, *flag, "--out", "/nonexistent-dir/x.mcap")
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert flag[0] in out.stderr


def test_plant_overrides_go_to_metadata_and_replay_rebuilds_the_car(tmp_path):
    over = {"mu": 0.9, "m": 7.4, "T_m": 0.05}
    plant = with_overrides(SIM, over)
    out = tmp_path / "p.mcap"
    LockstepRun(RunConfig(scenario="circle", seed=2, plant_params=plant, plan_overrides={"hold_s": 0.5}),
                out=str(out)).run()
    log = R.open_log(str(out))
    assert json.loads(log.meta["plant"]) == over
    assert log.meta["profile"] == "sim"
    cc = R.plant_config(log)
    assert cc.params == plant  # the same virtual car, every field
    r = R.plant_replay(log)  # and it reproduces the logged truth exactly (a nominal car would not)
    assert r.passed and all(e == 0.0 for e, _ in r.errors.values()), r.format()


def test_profile_file_round_trip_and_errors(tmp_path):
    car = SIM.with_(mu=0.78, C_alpha=41.5, name="car7")
    f = write_profile(tmp_path / "car7.toml", car, provenance={"logs": ["sysid.mcap"], "note": "test"})
    prof = load_profile(str(f))
    assert prof.params == car and prof.overrides == {"mu": 0.78, "C_alpha": 41.5}
    assert prof.provenance["logs"] == ["sysid.mcap"]
    for body, why in [('name = "x"\n[params]\ngrip = 1.0\n', "unknown vehicle parameter"),
                      ('name = "x"\n[params]\nm = -7.0\n', "out of range"),
                      ('name = "x"\ncolour = "red"\n', "unknown keys colour"),
                      ('name = "x"\nbase = "racecar"\n', "not a built-in"),
                      ('name = "x"\n[params]\nmu = "high"\n', "not a number"),
                      ('name = [', "profile file")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(body)
        with pytest.raises(ProfileError, match=why):
            resolve(str(bad))
    with pytest.raises(ProfileError, match="does not exist"):
        resolve(str(tmp_path / "missing.toml"))


def test_profile_file_reaches_the_run_metadata_and_replay(tmp_path):
    car = SIM.with_(mu=0.95, Iz=0.2, name="car8")
    f = write_profile(tmp_path / "car8.toml", car)
    out = tmp_path / "r.mcap"
    r = hil("run", "figure-eight", "--profile", str(f), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    log = R.open_log(str(out))
    assert log.meta["profile"] == "car8"
    assert json.loads(log.meta["profile_params"])["Iz"] == 0.2
    f.unlink()  # the file may be gone: replay rebuilds the car from the metadata
    assert R._profile(log) == car
