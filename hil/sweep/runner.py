"""The campaign on Ray: a local Ray by default, an existing cluster with `address`.

Each run is one Ray task calling `hil.sweep.worker.execute`. Ray keeps its
worker processes and reuses them, and `execute` lives in a module that
imports the project at module level, so each worker imports drift-hil once
and then runs many tasks. A task whose worker process dies (killed, OOM, a
lost node) is retried by Ray (`max_retries`); a run that raises is not a
task failure but a result (its row has `error` set). Tasks are kept in
flight a bounded number at a time: results come back as they finish, and a
Ctrl-C has little to cancel.

A local Ray runs without a dashboard and talks over loopback only (LOOPBACK_IP;
Ray 2.61's GCS and raylet still bind the wildcard address, which token
authentication guards). Ray's usage
statistics are off unless the caller turned them on. Token authentication
is Ray's own (on by default since Ray 2.61): a local Ray gets a fresh token
held in this process's environment only, and a cluster is joined with its
token in RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token
(deploy/README.md, "Campaigns on a Ray cluster").
"""
from __future__ import annotations

import logging
import os
import socket
import sys
from dataclasses import dataclass
from typing import Callable, Iterable, Optional

# Ray turns 127.0.0.1 (and localhost) into the host's outward address ("reachable from other nodes");
# any other address of the loopback net it keeps, so a local Ray advertises this one and talks over lo.
# (On macOS and Windows Ray stays on 127.0.0.1 by itself.)
LOOPBACK_IP = "127.0.0.2"
MAX_RETRIES = 3  # Ray's retries of a task whose worker died
PROBE_TIMEOUT_S = 3.0


class ClusterError(RuntimeError):
    """The Ray cluster given by --address does not answer or refuses us (exit 1, the message names it)."""


@dataclass
class Cluster:
    address: str  # what was joined ("local" for a Ray started here)
    cpus: int
    nodes: int
    local: bool


def split_address(address: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); ValueError (a usage error) otherwise."""
    host, sep, port = address.strip().rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--address {address!r}: expected auto or HOST:PORT, e.g. 127.0.0.1:6379")
    return host, int(port)


def probe(address: str, timeout: float = PROBE_TIMEOUT_S) -> None:
    """Fail in seconds when nothing listens at the cluster's GCS port (ray.init would retry for a minute)."""
    host, port = split_address(address)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as e:
        raise ClusterError(f"no Ray cluster answers at {address}: {e.strerror or e}") from None


def _ephemeral_token() -> None:
    """A local Ray gets a token for this process and its workers only, instead of Ray writing one to
    ~/.ray/auth_token: authentication stays on, and no credential outlives the campaign."""
    if not (os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")):
        import secrets

        os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)


def connect(address: Optional[str] = None, workers: Optional[int] = None) -> Cluster:
    """Start a local Ray (address None) or join a cluster ('auto' or HOST:PORT, probed first)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_AUTH_MODE", "token")  # DESIGN.md: Ray's token authentication stays on
    if address not in (None, "auto"):
        probe(address)
    try:
        import ray
    except ImportError:
        raise ClusterError("hil sweep needs Ray: pip install 'drift-hil[sweep]'") from None

    kw = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        if address is None:
            n = workers or os.cpu_count() or 1
            _ephemeral_token()
            ip = {"_node_ip_address": LOOPBACK_IP} if sys.platform.startswith("linux") else {}
            ray.init(address="local", num_cpus=n, **ip, **kw)
        else:
            ray.init(address=address, **kw)
    except Exception as e:  # noqa: BLE001 -- Ray raises many kinds (ConnectionError, AuthenticationError, ...)
        what = "start a local Ray" if address is None else f"join the Ray cluster at {address}"
        raise ClusterError(f"cannot {what}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                           ) from None
    res = ray.cluster_resources()
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    return Cluster(address or "local", int(res.get("CPU", 1)), nodes, address is None)


def disconnect() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()


def run_tasks(specs: Iterable[dict], keep: str, on_result: Callable[[dict, dict], None], in_flight: int,
              max_retries: int = MAX_RETRIES, poll_s: float = 1.0) -> list[tuple[dict, str]]:
    """Run every spec as a Ray task, at most `in_flight` at a time; on_result(spec, result) as each finishes.

    Returns the specs whose task failed for good (worker died more than max_retries times, node lost,
    cancelled) with Ray's reason: they get no row, so the next invocation tries them again. A
    KeyboardInterrupt passes through untouched: the tasks in flight end with the driver's job
    (`disconnect`: Ray kills a finished job's workers on every node). They are not `ray.cancel`led:
    a cancel racing the task's own reply aborts the driver inside Ray (Check failed:
    it != submissible_tasks_.end(), ray-project/ray#54798), seen on a Ctrl-C in CI with Ray 2.61.
    """
    import ray
    from ray.exceptions import RayError

    from . import worker

    task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(worker.execute)
    todo = iter(specs)
    pending: dict = {}
    lost: list[tuple[dict, str]] = []

    def refill() -> None:
        while len(pending) < max(1, in_flight):
            spec = next(todo, None)
            if spec is None:
                return
            pending[task.remote(spec, keep)] = spec

    refill()
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
        for ref in done:
            spec = pending.pop(ref)
            try:
                res = ray.get(ref)
            except RayError as e:
                lost.append((spec, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"))
            else:
                on_result(spec, res)
        refill()
    return lost
