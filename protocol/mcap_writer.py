"""The crash-tolerant MCAP writer: chunks bounded in time and size, flushed to the kernel as each ends.

See protocol.mcap_log for why; this module is the writing half.
"""
from __future__ import annotations

import json
import os
import struct
import threading
import time
from typing import Any, Iterable, Optional, Union

from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex, Statistics
from mcap.writer import CompressionType, IndexType, Writer

from protocol import messages as _messages

from .mcap_errors import McapLogError

_MESSAGE_OVERHEAD = 9 + 2 + 4 + 8 + 8  # record header + channel, sequence, log/publish time


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)


class _PackedMessageIndex(MessageIndex):
    """mcap's MessageIndex with its per-entry write loop done as one struct.pack (same bytes)."""

    def write(self, stream: RecordBuilder):
        n = len(self.records)
        flat = [v for rec in self.records for v in rec]
        stream.write(struct.pack(f"<BQHI{2 * n}Q", _OP_MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n, *flat))


def _writer_internals(w: Writer):
    """(statistics, chunk builder) of an mcap Writer, or None if this mcap's layout is not the known one.

    The fast path of McapLogWriter.write appends Message records to the open
    chunk itself, byte for byte what Writer.add_message writes (mcap 1.x:
    Message.write through RecordBuilder), and keeps the Writer's statistics,
    chunk time range and message index exactly as add_message would, so
    finish() writes the same summary. Anything unexpected -> the plain API.
    """
    stats = getattr(w, "_Writer__statistics", None)
    cb = getattr(w, "_Writer__chunk_builder", None)
    if not isinstance(stats, Statistics) or not isinstance(cb, ChunkBuilder):
        return None
    rw = getattr(cb, "record_writer", None)
    if not isinstance(rw, RecordBuilder) or not hasattr(rw, "_buffer"):
        return None
    if not all(hasattr(cb, a) for a in ("message_indices", "num_messages", "message_start_time",
                                        "message_end_time")):
        return None
    if getattr(w, "_Writer__chunk_size", None) != 1 << 62:  # add_message's size trigger must be off
        return None
    return stats, cb

def schema_bytes(schema_name: str, schema: Union[dict, bytes, str, None]) -> bytes:
    """A channel's JSON Schema as it goes into the log (and to a live Foxglove client): None means
    protocol.messages' schema of that name (MessageError if there is none); a dict is compact JSON."""
    if schema is None:
        schema = _messages.json_schema(schema_name)
    if isinstance(schema, dict):
        return json.dumps(schema, separators=(",", ":")).encode("utf-8")
    return schema.encode("utf-8") if isinstance(schema, str) else bytes(schema)


class McapLogWriter:
    """Append-only MCAP writer whose open chunk is bounded in time and size.

    write() registers a topic's channel (and its JSON Schema, shared between
    topics with the same schema) on first use. It is thread-safe: the
    background flusher and any number of writer threads share one lock.
    fsync=True also fsyncs after each chunk, for power loss (not needed for
    SIGKILL: flushed data is in the kernel already).
    """

    fast_path = True
    """Append messages to the open chunk directly (same bytes as mcap's add_message); False: the plain API."""

    def __init__(
        self,
        path: Union[str, os.PathLike],
        chunk_size_bytes: int = 256 * 1024,
        max_chunk_interval_s: float = 0.5,
        profile: str = "",
        *,
        background_flush: bool = True,
        fsync: bool = False,
        library: str = "drift-hil protocol.mcap_log",
        clock: Optional[Any] = None,
    ):
        """clock: seconds source for the chunk interval (default time.monotonic).
        A lockstep run passes its simulated clock with background_flush=False,
        so chunk boundaries -- and so the file's bytes -- depend only on the
        seed, never on the host's speed."""
        if chunk_size_bytes <= 0:
            raise McapLogError(f"chunk_size_bytes must be > 0, got {chunk_size_bytes}")
        if not max_chunk_interval_s > 0:
            raise McapLogError(f"max_chunk_interval_s must be > 0, got {max_chunk_interval_s}")
        self.path = os.fspath(path)
        self.chunk_size_bytes = int(chunk_size_bytes)
        self.max_chunk_interval_s = float(max_chunk_interval_s)
        self._fsync = fsync
        self._now = clock or time.monotonic
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")
        # The mcap Writer's own size trigger is disabled (huge chunk_size):
        # this class decides when a chunk ends, from its own byte count.
        self._w = Writer(
            self._file,
            chunk_size=1 << 62,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
            use_chunking=True,
        )
        self._w.start(profile=profile, library=library)
        self._fast = _writer_internals(self._w) if McapLogWriter.fast_path else None
        # fast path, open chunk: index records per channel, log time range (see _sync_fast), record buffer
        self._recs: dict[int, list] = {}
        self._tmin = self._tmax = 0
        self._buf = self._fast[1].record_writer._buffer if self._fast else None
        self._schema_ids: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_opened = 0.0  # monotonic time of the open chunk's first message
        self.message_count = 0
        self.chunk_count = 0
        self._closed = False
        self._error: Optional[BaseException] = None
        self._end_chunk()  # header on disk: even an instant crash leaves a readable, empty log
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        if background_flush:
            self._thread = threading.Thread(target=self._flusher, name="mcap-chunk-flusher", daemon=True)
            self._thread.start()

    # public API

    @property
    def closed(self) -> bool:
        return self._closed

    def write(
        self,
        topic: str,
        schema_name: str,
        schema: Union[dict, bytes, str, None],
        message: Union[dict, bytes, bytearray, memoryview, str, "_messages.Message"],
        log_time_ns: int,
        publish_time_ns: Optional[int] = None,
        sequence: int = 0,
    ) -> None:
        """Append one message.

        schema: the JSON Schema (dict, or its JSON text); None looks it up by
        schema_name among protocol.messages' drift.* and foxglove.* schemas.
        message: a dict (JSON-encoded here, NaN rejected), a protocol Message,
        or already-encoded JSON bytes/str (written as-is, e.g. a Zenoh
        payload). Only the first call for a topic uses schema; later calls
        must give the same schema_name.
        """
        data, log_time, pub = self._coerce(topic, message, log_time_ns, publish_time_ns)
        with self._lock:
            self._put(topic, schema_name, schema, ((data, log_time, sequence),), pub)

    @staticmethod
    def _coerce(topic: str, message: Any, log_time_ns: Any, publish_time_ns: Any) -> tuple[bytes, int, int]:
        """write()'s argument checks: (payload bytes, log time, publish time) or McapLogError."""
        cls = message.__class__
        if cls is bytes:
            data = message
        elif isinstance(message, (bytes, bytearray, memoryview)):
            data = bytes(message)
        elif cls is str:
            data = message.encode("utf-8")
        elif isinstance(message, _messages.Message):
            data = message.encode()
        elif isinstance(message, dict):
            try:
                data = _messages.dumps(message)
            except (TypeError, ValueError) as e:
                raise McapLogError(f"{topic}: message is not JSON-encodable: {e}") from None
        elif isinstance(message, str):
            data = message.encode("utf-8")
        else:
            raise McapLogError(f"{topic}: message must be a dict, Message or JSON bytes, got {type(message).__name__}")
        log_time = log_time_ns if log_time_ns.__class__ is int else int(log_time_ns)
        if log_time < 0:
            raise McapLogError(f"{topic}: log_time_ns must be >= 0, got {log_time}")
        pub = log_time if publish_time_ns is None else int(publish_time_ns)
        return data, log_time, pub

    def write_encoded(self, topic: str, schema_name: str, data: bytes, log_time_ns: int, sequence: int = 0,
                      schema: Union[dict, bytes, str, None] = None, publish_time_ns: Optional[int] = None) -> None:
        """write(topic, schema_name, schema, data, log_time_ns, publish_time_ns, sequence) for encoded JSON bytes.

        The logging hot path: no type dispatch for the common case (bytes,
        int times); anything else goes through write()'s checks.
        """
        if (data.__class__ is bytes and log_time_ns.__class__ is int and log_time_ns >= 0
                and (publish_time_ns is None or publish_time_ns.__class__ is int)):
            with self._lock:
                self._put(topic, schema_name, schema, ((data, log_time_ns, sequence),), publish_time_ns)
        else:
            self.write(topic, schema_name, schema, data, log_time_ns, publish_time_ns, sequence)

    def write_batch(self, topic: str, schema_name: str, items: Iterable[tuple[bytes, int, int]],
                    schema: Union[dict, bytes, str, None] = None) -> None:
        """write_encoded(topic, schema_name, data, log_time_ns, sequence) for each (data, log_time_ns,
        sequence) in order, under one lock: the same records (and chunk ends) as one call each."""
        with self._lock:
            self._put(topic, schema_name, schema, items)

    def _put(self, topic: str, schema_name: str, schema: Union[dict, bytes, str, None],
             items: Iterable[tuple[Any, Any, int]], pub: Optional[int] = None) -> None:
        """Append (data, log_time, sequence) messages to topic; caller holds the lock.

        pub: the publish time of a single message (None: each message's log
        time). Items that are not (bytes, int >= 0) go through write()'s
        checks first.

        The fast path is Writer.add_message for a chunked writer done in
        place: the Message record as one pack + write, its message index
        entry, and the statistics and chunk time range -- those kept here
        per open chunk and handed to mcap's objects when the chunk ends
        (_sync_fast), in the order add_message would have made them.
        """
        if self._closed or self._error is not None:
            self._check_open()
        entry = self._channels.get(topic)
        if entry is not None and entry[1] != schema_name:
            raise McapLogError(f"{topic}: already registered with schema {entry[1]!r}, not {schema_name!r}")
        if self._fast is None:
            self._put_plain(topic, schema_name, schema, items, pub, entry)
            return
        # One clock read per call: every message of a batch is checked against it, which ends chunks
        # where per-message reads would whenever the clock does not move within a call (a lockstep run).
        t_now = self._now()
        limit, interval = self.chunk_size_bytes, self.max_chunk_interval_s
        pack = _MESSAGE_HEAD.pack
        buf, recs_by, recs = self._buf, self._recs, None
        cid = entry[0] if entry is not None else -1
        for data, log_time, sequence in items:
            if data.__class__ is bytes and log_time.__class__ is int and log_time >= 0:
                p = log_time if pub is None else pub
            else:
                data, log_time, p = self._coerce(topic, data, log_time, pub)
            if entry is None:  # registered at its first message, as before (the records sit in the chunk)
                entry = self._register(topic, schema_name, schema)
                cid = entry[0]
            if recs is None:
                recs = recs_by.get(cid)
                if recs is None:
                    recs = recs_by[cid] = []
                    self._fast[1].message_indices[cid] = _PackedMessageIndex(channel_id=cid, records=recs)
            n = self._chunk_messages
            if n == 0:
                self._chunk_opened = t_now
                self._tmin = self._tmax = log_time
            elif log_time < self._tmin:
                self._tmin = log_time
            elif log_time > self._tmax:
                self._tmax = log_time
            try:
                recs.append((log_time, buf.tell()))
                buf.write(pack(_OP_MESSAGE, 22 + len(data), cid, sequence & 0xFFFFFFFF, log_time, p))
                buf.write(data)
            except Exception as e:  # pragma: no cover - I/O failure
                self._error = e
                raise
            self.message_count += 1
            self._chunk_messages = n + 1
            size = self._chunk_bytes = self._chunk_bytes + len(data) + _MESSAGE_OVERHEAD
            if size >= limit or t_now - self._chunk_opened >= interval:
                self._end_chunk()
                buf, recs_by, recs = self._buf, self._recs, None  # a fresh chunk buffer and index

    def _put_plain(self, topic: str, schema_name: str, schema: Union[dict, bytes, str, None],
                   items: Iterable[tuple[Any, Any, int]], pub: Optional[int], entry: Optional[tuple[int, str]]) -> None:
        """_put through mcap's public Writer.add_message (fast_path = False)."""
        now = self._now
        for data, log_time, sequence in items:
            if data.__class__ is bytes and log_time.__class__ is int and log_time >= 0:
                p = log_time if pub is None else pub
            else:
                data, log_time, p = self._coerce(topic, data, log_time, pub)
            if entry is None:
                entry = self._register(topic, schema_name, schema)
            if self._chunk_messages == 0:
                self._chunk_opened = now()
            try:
                self._w.add_message(entry[0], log_time, data, p, sequence & 0xFFFFFFFF)
            except Exception as e:  # pragma: no cover - I/O failure
                self._error = e
                raise
            self.message_count += 1
            self._chunk_messages += 1
            self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
            if self._chunk_bytes >= self.chunk_size_bytes or now() - self._chunk_opened >= self.max_chunk_interval_s:
                self._end_chunk()

    def _sync_fast(self) -> None:
        """Give mcap's Statistics and ChunkBuilder what add_message would have for the open chunk's messages.

        Caller holds the lock, right before mcap ends the chunk. Per-channel
        counts come from the index records (one per message), in the chunk's
        first-appearance order, so the Statistics record lists channels in the
        order add_message would have.
        """
        if self._fast is None or not self._recs:
            return
        recs_by_cid, self._recs = self._recs, {}  # synced once, even if mcap then fails
        n = sum(len(r) for r in recs_by_cid.values())
        st, cb = self._fast
        lo, hi = self._tmin, self._tmax
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        st.message_count += n
        counts = st.channel_message_counts
        for cid, recs in recs_by_cid.items():
            counts[cid] += len(recs)
        cb.num_messages += n
        cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi

    def write_message(self, topic: str, msg: "_messages.Message", log_time_ns: int,
                      publish_time_ns: Optional[int] = None) -> None:
        """write() for a protocol Message: schema name and schema from its class."""
        if publish_time_ns is None and isinstance(msg, _messages.Message):
            self.write_encoded(topic, msg.schema_name, msg.encode(), log_time_ns, msg.seq, type(msg).schema_json)
        else:
            self.write(topic, msg.schema_name, type(msg).schema_json, msg, log_time_ns, publish_time_ns,
                       sequence=msg.seq)

    def flush(self) -> None:
        """End the open chunk now and push it to the kernel."""
        with self._lock:
            self._check_open()
            self._end_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (e.g. vehicle profile, git revision), written immediately."""
        with self._lock:
            self._check_open()
            self._end_chunk()  # keep the file in time order: metadata after earlier messages
            self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._file.flush()

    def close(self) -> None:
        """Finish the file: last chunk, summary, footer. Idempotent."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._chunk_messages:
                    self.chunk_count += 1
                self._sync_fast()
                self._w.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()

    def __enter__(self) -> "McapLogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # internals

    def _check_open(self) -> None:
        if self._closed:
            raise McapLogError(f"{self.path}: writer is closed")
        if self._error is not None:
            raise McapLogError(f"{self.path}: writer failed earlier: {self._error}")

    def _register(self, topic: str, schema_name: str, schema: Union[dict, bytes, str, None]) -> tuple[int, str]:
        if not isinstance(topic, str) or not topic:
            raise McapLogError(f"topic must be a non-empty str, got {topic!r}")
        try:
            sb = schema_bytes(schema_name, schema)
        except _messages.MessageError:
            raise McapLogError(f"{topic}: no schema given and {schema_name!r} is not a known schema") from None
        key = (schema_name, sb)
        sid = self._schema_ids.get(key)
        if sid is None:
            sid = self._w.register_schema(schema_name, _messages.SCHEMA_ENCODING, sb)
            self._schema_ids[key] = sid
        cid = self._w.register_channel(topic, _messages.MESSAGE_ENCODING, sid)
        self._channels[topic] = (cid, schema_name)
        return self._channels[topic]

    def _end_chunk(self) -> None:
        """Caller holds the lock (or is __init__)."""
        try:
            self._sync_fast()
            self._w.flush()  # public since mcap 1.2: ends the open chunk and flushes the stream
            if self._fsync:
                os.fsync(self._file.fileno())
        except Exception as e:
            self._error = e
            raise
        if self._chunk_messages:
            self.chunk_count += 1
        self._chunk_messages = 0
        self._chunk_bytes = 0
        if self._fast is not None:
            self._buf = self._fast[1].record_writer._buffer  # mcap starts a fresh buffer per chunk

    def _flusher(self) -> None:
        period = min(0.1, self.max_chunk_interval_s / 4)
        while not self._stop.wait(period):
            with self._lock:
                if self._closed or self._error is not None:
                    return
                if self._chunk_messages and self._now() - self._chunk_opened >= self.max_chunk_interval_s:
                    try:
                        self._end_chunk()
                    except Exception:
                        return  # reported by the next write()
