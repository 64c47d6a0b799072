"""pyflakes over the packages, the tests and the benches: no unused imports, no undefined or redefined names
(issue 18). A redefined test function is a test that never runs: one was found this way."""
from __future__ import annotations

from pathlib import Path

from pyflakes.api import checkRecursive
from pyflakes.reporter import Reporter

ROOT = Path(__file__).resolve().parents[1]


class _Collect:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def write(self, text: str) -> None:
        if text.strip():
            self.lines.append(text.strip())


def test_pyflakes_is_clean_on_the_packages_tests_and_benches():
    out, err = _Collect(), _Collect()
    n = checkRecursive([str(ROOT / p) for p in ("protocol", "vehicle_agent", "hil", "ground_station", "tests", "bench")],
                       Reporter(out, err))
    assert err.lines == []
    assert n == 0 and out.lines == [], "\n".join(out.lines)
