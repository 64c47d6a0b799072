"""DIR/runs.csv: one row per finished run, appended atomically, read back for resume and the summary.

Why this shape:

- Rows are written only by the driver, one `os.write` of a whole line on an
  O_APPEND descriptor each, after the run's log (if kept) is in place. A
  Ctrl-C or a kill therefore leaves whole rows only; a torn last line (a full
  disk, a power cut) is cut off when the table is opened again.
- Each row carries its run's key (a hash of its spec). Resume skips keys that
  are already in the table, and reading keeps the first row of a key, so the
  table holds each run once even if it was ever written twice. A key names a
  run's inputs, not the code that flew it: after changing the controller or
  the plant, start a new DIR (a `--controller` choice is in the key).
- Columns: `key`, `sample` (design index), `seed`, the swept fields under
  their VehicleParams names, `pass`, `capture`, every key of
  `hil report --json` (the per-wheel lists as `<key>_FL` .. `<key>_RR`),
  `error`, `node` (Ray node id), `wall_s`, `log` (kept MCAP, relative to DIR).
  Floats are written with repr, so a value read back is the value written.
"""
from __future__ import annotations

import csv
import io
import math
import os
from typing import Iterable, Optional

WHEELS = ("FL", "FR", "RL", "RR")
REPORT_SCALARS = ("yaw_rate_max", "yaw_rate_rmse", "beta_max_deg", "beta_rmse_deg", "u_max", "u_rmse")
REPORT_WHEELED = ("torque_max", "torque_rmse")
REPORT_TAIL = ("window_s", "hold_samples", "beta_est_rmse_deg", "beta_est_hold_rmse_deg", "beta_int_rmse_deg",
               "beta_int_hold_rmse_deg")
VOLATILE = ("node", "wall_s")  # differ between two runs of the same spec; everything else must not


class TableError(ValueError):
    """DIR/runs.csv cannot be continued by this campaign (other columns)."""


def report_columns() -> list[str]:
    return [*REPORT_SCALARS, *(f"{k}_{w}" for k in REPORT_WHEELED for w in WHEELS), *REPORT_TAIL]


def columns(param_names: Iterable[str]) -> list[str]:
    return ["key", "sample", "seed", *param_names, "pass", "capture", *report_columns(), "error", *VOLATILE,
            "log"]


def flatten_report(tab: dict) -> dict:
    """hil report --json -> flat columns; a key the table does not know is an error (keep them in step)."""
    out = {}
    for k, v in tab.items():
        if k in REPORT_WHEELED:
            out.update({f"{k}_{w}": x for w, x in zip(WHEELS, v)})
        elif k in REPORT_SCALARS or k in REPORT_TAIL:
            out[k] = v
        else:
            raise KeyError(f"hil report key {k!r} has no runs.csv column (add it to hil/sweep/table.py)")
    return out


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    return str(v)


class RunsTable:
    """runs.csv of one campaign directory."""

    def __init__(self, path: str, cols: list[str]):
        self.path = path
        self.cols = cols
        self.rows: dict[str, dict] = {}
        self.duplicates = 0
        if os.path.exists(path) and os.path.getsize(path) > 0:
            self._load()
        else:
            self._write_line(cols, create=True)

    def _load(self) -> None:
        with open(self.path, "rb") as f:
            data = f.read()
        if not data.endswith(b"\n"):  # a torn last line: drop it, so the next append starts clean
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        rd = csv.reader(io.StringIO(data.decode()))
        header = next(rd, None)
        if header != self.cols:
            raise TableError(f"{self.path} belongs to a campaign with other columns ({', '.join(header or [])[:120]}"
                             f"...); use another --out")
        for vals in rd:
            if len(vals) != len(self.cols):
                continue
            row = dict(zip(self.cols, vals))
            if row["key"] in self.rows:
                self.duplicates += 1
                continue
            self.rows[row["key"]] = row

    def _write_line(self, vals: list, create: bool = False) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([_cell(v) for v in vals])
        flags = os.O_WRONLY | os.O_APPEND | (os.O_CREAT | os.O_TRUNC if create else 0)
        fd = os.open(self.path, flags, 0o644)
        try:
            os.write(fd, buf.getvalue().encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def append(self, row: dict) -> None:
        """Write one finished run (a dict over self.cols; missing cells are empty). A known key is ignored."""
        if row["key"] in self.rows:
            return
        self._write_line([row.get(c) for c in self.cols])
        self.rows[row["key"]] = {c: _cell(row.get(c)) for c in self.cols}


def number(text: str) -> Optional[float]:
    """A numeric cell back as float (None when empty or not finite)."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
