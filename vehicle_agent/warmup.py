"""Compile (or load from numba's disk cache) every kernel the agent and the virtual car use.

Lives apart from :mod:`vehicle_agent.jit` so that the decorator every kernel
module imports imports nothing of the project itself: this module sits above
the kernels and imports them, never the other way round.

Run once after installing (``python -m vehicle_agent.warmup``, as
deploy/install-jetson.sh does) so the agent's first start does not spend
~10 s compiling; the test suite calls :func:`warm_up` before it starts
processes.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from . import model_kernel
from .estimation.ukf import SideslipUKF
from .jit import HAVE_NUMBA
from .params import SIM


def warm_up() -> dict:
    """Compile every kernel family once; returns seconds per family ("plant", "ukf")."""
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


def main() -> int:
    times = warm_up()
    where = os.environ.get("NUMBA_CACHE_DIR") or "next to the sources (__pycache__)"
    print(f"numba {'on' if HAVE_NUMBA else 'OFF'}; kernels ready: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()) + f"; cache {where}")
    return 0


if __name__ == "__main__":  # pragma: no cover - exercised by the deploy script
    sys.exit(main())
