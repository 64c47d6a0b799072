"""Zenoh session setup for the ground station (same rules as the agent's link).

Multicast scouting and gossip are always off. Without a config file no
endpoint is implicit (a peer would otherwise listen on tcp/[::]:0, on every
interface); with one, --connect / --listen / --mode override it.
"""
from __future__ import annotations

import json
from typing import Optional, Sequence

from protocol import zenoh_rules


class ConfigError(Exception):
    """The Zenoh config file or an endpoint/mode flag is unusable (exit status 78)."""


class ConnectError(Exception):
    """The session could not be opened (peer unreachable in client mode, port in use...)."""


def _short(e: Exception) -> str:
    """Zenoh errors carry Rust source locations and line breaks; users need one line without them."""
    from protocol.cli import one_line

    return one_line(e)


def build_config(config_file: Optional[str] = None, connect: Sequence[str] = (), listen: Sequence[str] = (),
                 mode: Optional[str] = None, connect_timeout_s: Optional[float] = None):
    """connect_timeout_s bounds zenoh.open in client mode (a client config may say 10 s; a one-shot
    command must not wait longer than its own --timeout)."""
    import zenoh

    try:
        zc = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as e:
        raise ConfigError(f"cannot load Zenoh config {config_file}: {_short(e)}") from None
    try:
        zenoh_rules.apply(zc, zenoh_rules.session_overrides(bool(config_file), mode, listen, connect))
        if connect_timeout_s is not None and json.loads(zc.get_json("mode")) == "client":
            zc.insert_json5("connect/timeout_ms", str(max(1, int(connect_timeout_s * 1000))))
            zc.insert_json5("connect/exit_on_failure", "true")
    except Exception as e:
        raise ConfigError(f"bad Zenoh endpoint or mode: {_short(e)}") from None
    return zc


def open_session(config_file: Optional[str] = None, connect: Sequence[str] = (), listen: Sequence[str] = (),
                 mode: Optional[str] = None, connect_timeout_s: Optional[float] = None):
    import zenoh

    zc = build_config(config_file, connect, listen, mode, connect_timeout_s)
    try:
        return zenoh.open(zc)
    except Exception as e:
        where = ", ".join(connect) if connect else (config_file or "no endpoints")
        raise ConnectError(f"cannot open Zenoh session ({where}): {_short(e)}") from None
