"""The robust hold's designs kept on disk between processes.

Designing every hold of a plan (robust_hold.design_plan: an LQ gain, the grip table and a ladder of
equilibria at smaller |r|) costs 0.3-1.2 s of CPU per manoeuvre and imports scipy's optimiser, at every
start of the agent, `hil run`, `hil sim` and each test or sweep process. The design is a pure function
of the car's profile, the plan, [robust], the control period, and of the code and the numerical
libraries that compute it. So the result is kept in a JSON file named by a hash of all of those, and
a later process with the same inputs reads it back in a few milliseconds. JSON floats round-trip
exactly (repr), so a design read back equals the one computed, bit for bit.

A missing, unreadable, or malformed file is a miss: the design runs and the file is rewritten. A
directory that cannot be written (a read-only root on the car) only means there is no cache. The
file is written to a temporary name and renamed, so concurrent processes (a sweep's workers) never
read half a file.

DRIFT_HIL_DESIGN_CACHE=off turns it off; =DIR puts it in DIR (default
$XDG_CACHE_HOME/drift-hil/designs, else ~/.cache/drift-hil/designs). Each write keeps the newest KEEP
files: a changed source file renames every design, so old ones would otherwise pile up.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any, Optional

from . import controller as ctl
from . import robust_hold
from .params import VehicleParams

ENV = "DRIFT_HIL_DESIGN_CACHE"
FORMAT = 1  # bump when the file's layout changes
KEEP = 256  # files kept; every code change makes new names, so the oldest go (a few KB each)


def cache_dir() -> Optional[Path]:
    """Where design files live, or None when the cache is off."""
    v = os.environ.get(ENV, "")
    if v.lower() in ("off", "0", "no", "false"):
        return None
    if v:
        return Path(v)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "drift-hil" / "designs"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of what computes a design: this package's sources and the numerical libraries' versions."""
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parent
    for f in sorted(pkg.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    for dist in ("numpy", "scipy"):
        try:
            h.update(f"{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:  # pragma: no cover - both are dependencies
            h.update(f"{dist}=?".encode())
    return h.hexdigest()


def key(plan: ctl.Plan, p: VehicleParams, rp: robust_hold.RobustParams, dt: float) -> str:
    """The file name's hash: every input of design_plan, and the code version."""
    inputs = {"format": FORMAT, "code": code_version(), "plan": dataclasses.asdict(plan),
              "params": dataclasses.asdict(p), "robust": dataclasses.asdict(rp), "dt": float(dt)}
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=repr).encode()).hexdigest()


def _tuples(v: Any) -> Any:
    """JSON's lists back into the tuples HoldDesign holds."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _decode(text: str) -> tuple[Optional[robust_hold.HoldDesign], ...]:
    doc = json.loads(text)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("designs"), list):
        raise ValueError("not a design file of this format")
    names = {f.name for f in dataclasses.fields(robust_hold.HoldDesign)}
    out = []
    for d in doc["designs"]:
        if d is None:
            out.append(None)
            continue
        if not isinstance(d, dict) or set(d) != names:
            raise ValueError("a design with other fields")
        out.append(robust_hold.HoldDesign(**{k: _tuples(v) for k, v in d.items()}))
    return tuple(out)


def _encode(designs: tuple[Optional[robust_hold.HoldDesign], ...]) -> str:
    return json.dumps({"format": FORMAT, "designs": [None if d is None else dataclasses.asdict(d)
                                                     for d in designs]}, allow_nan=False)


def _prune(d: Path, keep: int = KEEP) -> None:
    """Remove all but the `keep` most recently written design files (best effort: another process may
    be pruning too)."""
    files = list(d.glob("*.json"))
    if len(files) <= keep:
        return
    def mtime(f: Path) -> float:
        try:
            return f.stat().st_mtime
        except OSError:
            return 0.0
    for f in sorted(files, key=mtime)[:len(files) - keep]:
        try:
            f.unlink()
        except OSError:
            pass


def design_plan(plan: ctl.Plan, p: VehicleParams, rp: robust_hold.RobustParams,
                dt: float) -> tuple[Optional[robust_hold.HoldDesign], ...]:
    """robust_hold.design_plan, read from the cache when this exact design was made before."""
    d = cache_dir()
    if d is None:
        return robust_hold.design_plan(plan, p, rp, dt)
    path = d / f"{key(plan, p, rp, dt)}.json"
    try:
        return _decode(path.read_text())
    except (OSError, ValueError, TypeError):  # absent, unreadable or malformed: design again
        pass
    designs = robust_hold.design_plan(plan, p, rp, dt)
    try:
        text = _encode(designs)
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".design-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        _prune(d)
    except (OSError, ValueError):  # a read-only disk, or a design JSON cannot hold (NaN): no cache
        pass
    return designs
