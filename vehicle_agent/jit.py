"""numba's njit, or a no-op when numba is absent or switched off.

The lockstep targets (issue 2: >= 20x real time with a 1 kHz plant; issue 3:
>= 10x for the whole agent with its UKF) are out of reach for the model
arithmetic in the interpreter, so the plant's RK4 and the UKF's kernel are
compiled with numba. Compiled code is cached on disk (`cache=True`) so that
only the first process after an install pays the compile.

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


def warm_up() -> dict:
    """Compile (or load from the cache) every compiled kernel the agent and the virtual car use.

    Returns seconds per kernel family. Run once after installing
    (`python -m vehicle_agent.jit`), so the first start of the agent does not
    spend ~10 s compiling, and by the test suite before it starts processes.
    """
    import time

    import numpy as np

    from . import model_kernel
    from .estimation.ukf import SideslipUKF
    from .params import SIM

    out = {}
    t0 = time.perf_counter()
    x = np.zeros(10)
    x[3] = 1.0
    model_kernel.rk4_inplace(x, np.zeros(4), 1e-3, model_kernel.consts(SIM), 1)
    out["plant"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    SideslipUKF()
    out["ukf"] = time.perf_counter() - t0
    return out


if __name__ == "__main__":  # pragma: no cover - exercised by the deploy script
    import sys

    times = warm_up()
    where = os.environ.get("NUMBA_CACHE_DIR") or "next to the sources (__pycache__)"
    print(f"numba {'on' if HAVE_NUMBA else 'OFF'}; kernels ready: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()) + f"; cache {where}")
    sys.exit(0)
