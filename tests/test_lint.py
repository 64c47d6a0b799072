"""pyflakes over the packages: no unused imports, no undefined or redefined names (issue 18)."""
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


def test_pyflakes_is_clean_on_the_packages():
    out, err = _Collect(), _Collect()
    n = checkRecursive([str(ROOT / p) for p in ("protocol", "vehicle_agent", "hil", "ground_station")],
                       Reporter(out, err))
    assert err.lines == []
    assert n == 0 and out.lines == [], "\n".join(out.lines)
