"""Live view in Foxglove: the recorder's channels served over the Foxglove WebSocket protocol.

`ground-station --foxglove [PORT]` starts foxglove-sdk's WebSocket server
(subprotocol foxglove.websocket.v1) and the recorder's writer thread hands it
every message it writes to MCAP, with the same topic, schema name, JSON
Schema and JSON bytes (the derived foxglove.PoseInFrame and foxglove.Log
channels included). So a client sees exactly the MCAP file's channels, live.

Why it cannot slow the recorder: `Channel.log` only copies the bytes into
each subscribed client's bounded queue (foxglove-sdk's
``message_backlog_size``, 1024 by default); the SDK's own threads do the
sending. A client that reads too slowly loses its *own* oldest messages;
the MCAP write happened before the hand-over and never waits for it. A
channel nobody subscribed to costs one check. Any error here is counted
and the recording goes on.

The server has its own foxglove.Context, so nothing else in the process
(a foxglove MCAP sink, another server) sees these channels.
"""
from __future__ import annotations

from typing import Any, Optional, Union

from protocol import messages as m
from protocol.mcap_writer import schema_bytes

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


class FoxgloveLiveError(RuntimeError):
    """The server could not start (port in use, unknown host, foxglove-sdk missing)."""


def _json_bytes(data: Union[bytes, dict]) -> bytes:
    """A dict in the MCAP writer's encoding (protocol.messages.dumps), so live and logged bytes are the same."""
    if data.__class__ is bytes:
        return data  # type: ignore[return-value]
    return m.dumps(data)


class FoxgloveLive:
    """One foxglove-sdk WebSocket server and a channel per recorder topic (opened at its first message)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "drift-hil ground-station",
                 backlog: Optional[int] = None):
        try:
            import foxglove
        except ImportError as e:  # pragma: no cover - it is a dependency
            raise FoxgloveLiveError(f"foxglove-sdk is not installed ({e}); pip install foxglove-sdk") from None
        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                 message_backlog_size=backlog)
        except Exception as e:
            raise FoxgloveLiveError(f"cannot serve Foxglove on {host}:{port}: "
                                    f"{str(e).removeprefix('FoxgloveError: ')}") from None
        self.host = host
        self.port = int(self._server.port)
        self._channels: dict[str, Any] = {}
        self.published = 0
        self.errors = 0
        self.last_error = ""

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _open(self, topic: str, schema_name: str, schema: Union[dict, bytes, str, None]) -> Any:
        fox = self._fox
        sch = fox.Schema(name=schema_name, encoding=m.SCHEMA_ENCODING, data=schema_bytes(schema_name, schema))
        ch = fox.Channel(topic, schema=sch, message_encoding=m.MESSAGE_ENCODING, context=self._ctx)
        self._channels[topic] = ch.base  # log() on the Rust channel: no per-message type dispatch
        return ch.base

    def publish(self, topic: str, schema_name: str, schema: Union[dict, bytes, str, None],
                data: Union[bytes, dict], log_time_ns: int) -> None:
        """Hand one message to every subscribed client (never blocks, never raises)."""
        try:
            ch = self._channels.get(topic)
            if ch is None:
                ch = self._open(topic, schema_name, schema)
            ch.log(_json_bytes(data), log_time_ns, None)
            self.published += 1
        except Exception as e:
            self.errors += 1
            self.last_error = f"{topic}: {type(e).__name__}: {e}"

    def close(self) -> None:
        """Stop the server (clients see the connection close); idempotent."""
        srv, self._server = self._server, None
        if srv is None:
            return
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
        try:
            srv.stop()
        except Exception:
            pass
