"""A project module as of another git revision, imported beside the current one, for side-by-side benches."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[1]


def module_at(rev: str, path: str) -> ModuleType:
    """`path` (e.g. "vehicle_agent/model.py") at git revision `rev`, inside its package so relative imports work.

    It is registered in sys.modules under a private name (dataclasses look their module up there) and
    imports the *current* versions of whatever it imports.
    """
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"],
                         capture_output=True, text=True, check=True).stdout
    package = ".".join(Path(path).parent.parts)
    spec = importlib.util.spec_from_loader(f"{package}._{Path(path).stem}_baseline", loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = package
    sys.modules[spec.name] = mod
    exec(compile(src, f"{rev}:{path}", "exec"), mod.__dict__)
    return mod
