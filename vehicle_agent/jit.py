"""numba's njit, or a no-op when numba is absent or switched off.

The lockstep targets (issue 2: >= 20x real time with a 1 kHz plant; issue 3:
>= 10x for the whole agent with its UKF) are out of reach for the model
arithmetic in the interpreter, so the plant's RK4 and the UKF's kernel are
compiled with numba. Compiled code is cached on disk (`cache=True`) so that
only the first process after an install pays the compile
(:mod:`vehicle_agent.warmup` compiles them all at install time).

This module imports nothing of the project: every kernel module imports
``njit`` from here, so anything it imported back would close a circle.

DRIFT_NO_JIT=1 in the environment (or numba missing) does without numba: the
plant's kernel runs interpreted (bit for bit the compiled result) and the
UKF defaults to its filterpy backend (equal to the kernel to ~1e-11, not bit
for bit, so same-seed logs of the two modes differ in the last bits of the
estimates). The VM tier uses it: under software emulation importing numba
alone takes ~27 s per process.
"""
from __future__ import annotations

import os

JIT_DISABLED = os.environ.get("DRIFT_NO_JIT", "") not in ("", "0")

try:  # pragma: no cover - which branch runs depends on the install
    if JIT_DISABLED:
        raise ImportError("DRIFT_NO_JIT is set")
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False


def njit(fn=None, **kw):
    """numba.njit(cache=True, fastmath=False, ...) or the function itself without numba.

    fastmath stays off: it would let LLVM reassociate and fuse multiply-adds,
    and the plant's results would then depend on the compiler version.
    """
    kw.setdefault("cache", True)
    kw.setdefault("fastmath", False)

    def deco(f):
        if not HAVE_NUMBA:
            return f
        return _numba.njit(**kw)(f)

    return deco if fn is None else deco(fn)

