"""The import structure DESIGN.md fixes, read from the source with ast (nothing is imported or run).

Layers: protocol/ at the ground, vehicle_agent/ on it, hil/ above, and
ground_station/ beside hil on protocol alone (it owns log analysis, which
hil's own commands re-export). Each package may import only what this table
says; and no module may be part of a circle of imports.

How an import statement becomes an arrow between two project modules:

- ``import a.b.c`` -> ``a.b.c``; ``from a.b import n`` -> ``a.b.n`` when that
  is a module, else ``a.b`` (n is a name defined there); relative imports
  are resolved against the importing module's package first.
- Every import statement counts, wherever it stands: at module level, inside
  a function, under an ``if``. A function-local import does not remove a
  circle, it only postpones it to the first call (the numba warm-up in
  vehicle_agent/jit.py was such a circle: jit imported the kernels that
  import jit), so deferred imports are not excluded.
- The packages a dotted import passes through (``a`` and ``a.b`` for
  ``import a.b.c``) are not arrows: Python runs their ``__init__`` but the
  module does not take anything from them. Counting them would call every
  ``from . import x`` in a package whose ``__init__`` imports x a circle.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "vehicle_agent", "hil", "ground_station")

MAY_IMPORT = {
    "protocol": set(),
    "vehicle_agent": {"protocol"},
    "hil": {"protocol", "vehicle_agent", "ground_station"},
    "ground_station": {"protocol"},
}
"""Package -> the other project packages it may import (DESIGN.md's package table)."""


@dataclass(frozen=True)
class Arrow:
    src: str
    dst: str
    path: str
    line: int
    local: bool  # inside a function

    def __str__(self) -> str:
        where = "function-local " if self.local else ""
        return f"{self.src} -> {self.dst} ({where}import at {self.path}:{self.line})"


def modules(root: Path, packages=PACKAGES) -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package's __init__) for every .py file of the packages."""
    out = {}
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts.pop()
            out[".".join(parts)] = (f, is_pkg)
    return out


def _function_local(tree: ast.AST) -> set[int]:
    inner = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            inner.update(id(n) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return inner


def arrows(root: Path, packages=PACKAGES) -> list[Arrow]:
    """Every import of one project module by another (see the module docstring for the rules)."""
    mods = modules(root, packages)
    out = []
    for name, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        local = _function_local(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[:len(base) - (node.level - 1)]
                    frm = ".".join(base + ([node.module] if node.module else []))
                else:
                    frm = node.module or ""
                targets = [f"{frm}.{a.name}" if f"{frm}.{a.name}" in mods else frm for a in node.names]
            else:
                continue
            rel = path.relative_to(root).as_posix()
            for t in dict.fromkeys(targets):
                if t in mods and t != name:
                    out.append(Arrow(name, t, rel, node.lineno, id(node) in local))
    return out


def layer_violations(arrs: list[Arrow]) -> list[str]:
    bad = []
    for a in arrs:
        s, d = a.src.split(".")[0], a.dst.split(".")[0]
        if s != d and d not in MAY_IMPORT[s]:
            bad.append(f"{s}/ may import only {sorted(MAY_IMPORT[s]) or 'nothing of the project'}: {a}")
    return bad


def circles(arrs: list[Arrow]) -> list[list[Arrow]]:
    """The arrows that tie each group of modules importing each other in a loop (Tarjan's strongly
    connected components, iterative), so a failure names every import to look at."""
    graph: dict[str, dict[str, Arrow]] = {}
    for a in arrs:
        graph.setdefault(a.src, {}).setdefault(a.dst, a)
        graph.setdefault(a.dst, {})
    index, low, on, stack, groups = {}, {}, set(), [], []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(graph[w])))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                group = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    group.append(w)
                    if w == v:
                        break
                if len(group) > 1:
                    groups.append(set(group))
    return [sorted((a for a in arrs if a.src in g and a.dst in g), key=lambda a: (a.src, a.dst, a.line))
            for g in groups]


# ---------------------------------------------------------------- the project

@pytest.fixture(scope="module")
def project_arrows():
    return arrows(ROOT)


def test_the_walk_sees_every_kind_of_import(project_arrows):
    """Guards the walker itself: absolute, relative, package-relative and function-local imports all land."""
    found = {(a.src, a.dst): a for a in project_arrows}
    assert len(modules(ROOT)) > 60
    assert ("vehicle_agent.estimation.ukf_kernel", "vehicle_agent.jit") in found  # from ..jit import njit
    assert ("vehicle_agent.estimation", "vehicle_agent.estimation.ukf") in found  # from .ukf import (...)
    assert ("hil.runlog", "protocol.keys") in found                            # from protocol import keys
    local = found[("ground_station.cli", "ground_station.report")]              # inside cmd_report
    assert local.local
    assert len(project_arrows) > 200


def test_each_package_imports_only_the_layers_below_it(project_arrows):
    bad = layer_violations(project_arrows)
    assert not bad, "imports against DESIGN.md's package table:\n" + "\n".join(bad)


def test_no_module_is_in_an_import_circle(project_arrows):
    found = circles(project_arrows)
    assert not found, "import circles:\n" + "\n".join(
        "  " + "\n  ".join(map(str, c)) + "\n" for c in found)


# ---------------------------------------------------------------- the checks can fail

def _tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_checks_find_a_layer_violation_and_a_deferred_circle(tmp_path):
    _tree(tmp_path, {
        "protocol/__init__.py": "",
        "protocol/wire.py": "def f():\n    from vehicle_agent import jit\n",       # protocol -> above: no
        "vehicle_agent/__init__.py": "",
        "vehicle_agent/jit.py": "def warm_up():\n    from .sub import kern\n",     # deferred, still a circle
        "vehicle_agent/sub/__init__.py": "from . import kern\n",
        "vehicle_agent/sub/kern.py": "from ..jit import njit\nfrom .. import clock\n",
        "vehicle_agent/clock.py": "import vehicle_agent.sub\n",                   # a package's __init__
        "hil/__init__.py": "",
        "ground_station/__init__.py": "",
        "ground_station/cli.py": "import hil.report\nfrom hil import x\n",
        "hil/report.py": "from ground_station import cli\n",                      # hil -> gs: allowed
    })
    arrs = arrows(tmp_path)
    bad = layer_violations(arrs)
    assert len(bad) == 3 and sum("protocol/ may import only nothing" in b for b in bad) == 1
    assert sum(b.startswith("ground_station/") for b in bad) == 2  # hil.report and the package hil
    found = circles(arrs)
    groups = sorted(sorted({a.src for a in c}) for c in found)
    assert groups == [["ground_station.cli", "hil.report"],
                      ["vehicle_agent.clock", "vehicle_agent.jit", "vehicle_agent.sub", "vehicle_agent.sub.kern"]]
    circle = next(c for c in found if any(a.src == "vehicle_agent.jit" for a in c))
    assert [(a.src, a.dst, a.line, a.local) for a in circle if a.local] == [
        ("vehicle_agent.jit", "vehicle_agent.sub.kern", 2, True)]                # found through warm_up
    assert len(circle) == 5  # jit -> kern -> jit, sub -> kern -> clock -> sub
