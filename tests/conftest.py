"""Session set-up shared by every test module."""
from __future__ import annotations


def pytest_sessionstart(session):
    """Compile the numba kernels once, in this process, before any test starts an agent or a car.

    On a fresh clone numba has no cache yet and each process would compile
    for ~10 s on its own; tests that start agents in subprocesses with
    start-up timeouts must not pay that. Afterwards every process loads the
    cache written here (vehicle_agent/**/__pycache__) in ~0.2 s.
    """
    from vehicle_agent.warmup import warm_up

    warm_up()
