"""VM tier plumbing: host-side skip of ``vcan`` tests, and one shared VM boot per session.

Tests marked ``vcan`` (they live in tests/vm/vcan/) need a kernel with a real
vcan0. This machine's kernel has no CAN, so on the host they skip with the
reason; tests/vm/test_vm_tier.py boots a VM once and runs them there with
``-m vcan``, which is where they really run.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

VCAN_SYSFS = Path("/sys/class/net/vcan0")
HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_VCAN_PATHS = ("tests/vm/vcan",)


def _load_vmctl():
    """vmctl.py is a script in a folder without __init__.py; load it by path whatever the import mode."""
    if "vmctl" in sys.modules:
        return sys.modules["vmctl"]
    spec = importlib.util.spec_from_file_location("vmctl", HERE / "vmctl.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["vmctl"] = module
    spec.loader.exec_module(module)
    return module


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is not None and not VCAN_SYSFS.exists():
        pytest.skip(
            "vcan: this kernel has no vcan0 (/sys/class/net/vcan0 missing); "
            "these tests run inside the VM tier, tests/vm/test_vm_tier.py"
        )


@dataclasses.dataclass(frozen=True)
class JunitSummary:
    tests: int
    failures: int
    errors: int
    skipped: int
    cases: tuple[tuple[str, str], ...]  # (test id, outcome)

    @property
    def passed(self) -> int:
        return self.tests - self.failures - self.errors - self.skipped


def parse_junit(path: Path) -> JunitSummary | None:
    if not path.exists():
        return None
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError:
        return None
    cases = []
    for case in root.iter("testcase"):
        outcome = "passed"
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                outcome = child.tag
        cases.append((f"{case.get('classname')}::{case.get('name')}", outcome))
    count = lambda o: sum(1 for _, out in cases if out == o)  # noqa: E731
    return JunitSummary(len(cases), count("failure"), count("error"), count("skipped"), tuple(cases))


@dataclasses.dataclass(frozen=True)
class TierRun:
    result: object | None  # vmctl.VmResult; None when the VM could not be set up or returned nothing
    junit: JunitSummary | None
    command: list[str]
    budget_s: float
    error: str | None = None  # why there is no result, naming what is missing
    setup_s: float = 0.0  # host tools + kernel + virtme-ng (a cold cache downloads the kernel here)
    host: str = ""  # what else the host did meanwhile (load, CPU steal): the guest's timing depends on it


def host_cpu_sample() -> tuple[float, float, float]:
    """(monotonic s, busy CPU s, stolen CPU s) from /proc/stat, summed over CPUs."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return time.monotonic(), float("nan"), float("nan")
    hz = os.sysconf("SC_CLK_TCK")
    busy = sum(f[:3]) + sum(f[5:7])  # user nice system irq softirq
    steal = f[7] if len(f) > 7 else 0
    return time.monotonic(), busy / hz, steal / hz


def host_note(a: tuple[float, float, float], b: tuple[float, float, float]) -> str:
    wall = b[0] - a[0]
    try:
        load = Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        load = ["?"]
    return (f"host during the run: {os.cpu_count()} CPUs busy {(b[1] - a[1]) / max(wall, 1e-9):.2f} of them "
            f"(qemu and everything else), CPU steal {(b[2] - a[2]) / max(wall, 1e-9) * 100:.1f} %, "
            f"load average now {' '.join(load)}")


@pytest.fixture(scope="session")
def vcan_tier() -> TierRun:
    """Boot the VM once per session and run every ``vcan`` test in it.

    Never skips for a missing qemu, kernel or virtme-ng: it records why in
    ``error`` and the test using it fails with that. Only DRIFT_HIL_SKIP_VM=1
    skips, and says so.
    """
    if os.environ.get("DRIFT_HIL_IN_VM") == "1":
        pytest.skip("already inside the VM tier; it does not boot itself again")
    if os.environ.get("DRIFT_HIL_SKIP_VM") == "1":
        pytest.skip("DRIFT_HIL_SKIP_VM=1: the VM tier (vcan tests in tests/vm/vcan) was not run on request")
    vmctl = _load_vmctl()
    budget_s = float(os.environ.get("DRIFT_HIL_VM_BUDGET_S", vmctl.DEFAULT_BUDGET_S))
    paths = os.environ.get("DRIFT_HIL_VM_TESTS", " ".join(DEFAULT_VCAN_PATHS)).split()
    rwdir = vmctl.new_run_dir("tier-")
    junit = rwdir / "junit.xml"
    # The repo is read-only in the guest, hence no cache provider. Hypothesis'
    # pytest plugin made collection take 88 s instead of 16 s under emulation;
    # vcan tests do not use it (keep property tests on the host).
    command = [
        "python", "-m", "pytest", "-m", "vcan", "-p", "no:cacheprovider", "-p", "no:hypothesispytest",
        "-v", "-s", "-rfEs", f"--junitxml={junit}", *paths,
    ]
    t0 = time.monotonic()
    try:
        kernel = vmctl.ensure_kernel()
        vmctl.ensure_virtme()
    except vmctl.VmSetupError as exc:
        return TierRun(None, None, command, budget_s, error=f"VM tier cannot start: {exc}")
    setup_s = time.monotonic() - t0
    before = host_cpu_sample()
    try:
        result = vmctl.run_in_vm(command, budget_s, rwdir, kernel=kernel, cwd=REPO)
    except vmctl.VmError as exc:
        return TierRun(None, None, command, budget_s, error=f"VM tier returned no result: {exc}",
                       setup_s=setup_s, host=host_note(before, host_cpu_sample()))
    return TierRun(result, parse_junit(junit), command, budget_s, setup_s=setup_s,
                   host=host_note(before, host_cpu_sample()))
