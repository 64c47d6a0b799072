"""The README's two commands work as written on a fresh clone in an empty virtual environment.

The clone is of the committed HEAD (what CI and a new user get). The main
command runs exactly as the README prints it; for the test command, the
install part runs as printed and pytest runs one test file (the whole suite
here would recurse into this test).
"""
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```\n(python3 -m venv .venv[^\n]*)\n```", text)
    assert len(blocks) == 2, blocks
    return blocks


def test_ci_runs_exactly_the_readme_test_command():
    main, tests = _readme_commands()
    ci = (ROOT / ".ci" / "run").read_text()
    assert tests in ci
    assert "hil demo" in main and "pytest" in tests


@pytest.mark.slow
def test_readme_commands_on_a_fresh_clone(tmp_path):
    if shutil.which("git") is None:
        pytest.fail("git is needed to clone the repository")
    clone = tmp_path / "drift-hil"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=120)
    main, tests = _readme_commands()
    r = subprocess.run(main, shell=True, cwd=clone, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + "\n--- stderr (tail) ---\n" + r.stderr[-1500:]
    assert "yaw rate [rad/s]" in r.stdout
    runs = list((clone / "runs").glob("demo-*/run.mcap"))
    assert runs and runs[0].stat().st_size > 100_000
    assert list((clone / "runs").glob("demo-*/run.rrd"))
    install = tests.split("&& .venv/bin/python -m pytest")[0]
    r = subprocess.run(install + " && .venv/bin/python -m pytest -q tests/test_model.py", shell=True, cwd=clone,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "passed" in r.stdout, (r.stdout + r.stderr)[-3000:]
