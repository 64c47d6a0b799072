"""Crash-tolerant MCAP logs: a chunk-bounding writer and a truncation-aware reader.

Why this module exists (DESIGN.md "Logs"): the `mcap` Writer keeps the open
chunk in memory and writes the summary only at finish(). A recorder or agent
that is SIGKILLed (or loses power) therefore loses its open chunk and has no
summary. So the writer here ends the open chunk whenever it has been open
longer than ``max_chunk_interval_s`` (0.5 s by default) or holds more than
``chunk_size_bytes``, from the write path and from a small background timer
(so a quiet stream is not held back either), and flushes the file to the
kernel each time. A SIGKILL then loses at most one interval of messages.

The reader walks the file sequentially with mcap's non-seeking StreamReader,
which needs neither summary nor footer, and turns every way a file can end
early (inside the magic, inside a record, inside a chunk, inside the
summary) into a ``Truncation`` report -- as an attribute of the result and
as a ``LogTruncated`` warning -- instead of an exception. Messages are
returned in file order, which for files written here is log-time order.

Files are zstd-chunked, JSON message encoding, one channel per topic with
its JSON Schema, so Foxglove and the ``mcap`` CLI read them without plugins.
"""
from __future__ import annotations

import json
import os
import struct
import threading
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Optional, Union

from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from protocol import messages as _messages

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_OVERHEAD = 9 + 2 + 4 + 8 + 8  # record header + channel, sequence, log/publish time
_ENC = json.JSONEncoder(ensure_ascii=True, allow_nan=False, separators=(",", ":"), check_circular=False)


class McapLogError(Exception):
    """Misuse of the writer or a file that is not an MCAP file at all."""


class LogTruncated(UserWarning):
    """Warning category: the log ended early (unfinished or cut); carries .truncation."""

    def __init__(self, truncation: "Truncation"):
        super().__init__(str(truncation))
        self.truncation = truncation


@dataclass(frozen=True)
class Truncation:
    """Where and why a log stops early.

    good_bytes: the file is intact up to here (end of the last complete
    record); everything after it is lost. data_complete: the data section
    (all chunks) was read to its end, so no message was lost -- only the
    summary/footer is missing or cut.
    """

    path: str
    good_bytes: int
    file_size: int
    reason: str
    data_complete: bool = False

    def __str__(self) -> str:
        lost = "no messages lost" if self.data_complete else f"{self.file_size - self.good_bytes} trailing bytes unreadable"
        return f"{self.path}: truncated log ({self.reason}); intact up to byte {self.good_bytes} of {self.file_size}, {lost}"


# --- writer ---------------------------------------------------------------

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
                data = _messages._dumps_ascii(message)  # = _ENC.encode(message).encode("ascii")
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
                      schema: Union[dict, bytes, str, None] = None) -> None:
        """write(topic, schema_name, schema, data, log_time_ns, sequence=sequence) for encoded JSON bytes.

        The logging hot path: no type dispatch for the common case (bytes,
        an int time); anything else goes through write()'s checks.
        """
        if data.__class__ is bytes and log_time_ns.__class__ is int and log_time_ns >= 0:
            with self._lock:
                self._put(topic, schema_name, schema, ((data, log_time_ns, sequence),))
        else:
            self.write(topic, schema_name, schema, data, log_time_ns, None, sequence)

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
        fast = self._fast
        now = self._now
        for data, log_time, sequence in items:
            if data.__class__ is bytes and log_time.__class__ is int and log_time >= 0:
                p = log_time if pub is None else pub
            else:
                data, log_time, p = self._coerce(topic, data, log_time, pub)
            if entry is None:  # registered at its first message, as before (the records sit in the chunk)
                entry = self._register(topic, schema_name, schema)
            cid = entry[0]
            n = self._chunk_messages
            if n == 0:
                self._chunk_opened = now()
            try:
                if fast is not None:
                    head = _MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, sequence & 0xFFFFFFFF, log_time, p)
                    recs = self._recs.get(cid)
                    if recs is None:
                        recs = self._recs[cid] = []
                        fast[1].message_indices[cid] = _PackedMessageIndex(channel_id=cid, records=recs)
                    if n == 0:
                        self._tmin = self._tmax = log_time
                    elif log_time < self._tmin:
                        self._tmin = log_time
                    elif log_time > self._tmax:
                        self._tmax = log_time
                    buf = self._buf
                    recs.append((log_time, buf.tell()))
                    buf.write(head)
                    buf.write(data)
                else:
                    self._w.add_message(cid, log_time, data, p, sequence & 0xFFFFFFFF)
            except Exception as e:  # pragma: no cover - I/O failure
                self._error = e
                raise
            self.message_count += 1
            self._chunk_messages = n + 1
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
            self.write_encoded(topic, msg.schema_name, msg.encode(), log_time_ns, msg.seq, type(msg)._full_schema)
        else:
            self.write(topic, msg.schema_name, type(msg)._full_schema, msg, log_time_ns, publish_time_ns,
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
        if schema is None:
            try:
                schema = _messages.json_schema(schema_name)
            except _messages.MessageError:
                raise McapLogError(f"{topic}: no schema given and {schema_name!r} is not a known schema") from None
        if isinstance(schema, dict):
            schema_bytes = json.dumps(schema, separators=(",", ":")).encode("utf-8")
        elif isinstance(schema, str):
            schema_bytes = schema.encode("utf-8")
        else:
            schema_bytes = bytes(schema)
        key = (schema_name, schema_bytes)
        sid = self._schema_ids.get(key)
        if sid is None:
            sid = self._w.register_schema(schema_name, _messages.SCHEMA_ENCODING, schema_bytes)
            self._schema_ids[key] = sid
        cid = self._w.register_channel(topic, _messages.MESSAGE_ENCODING, sid)
        self._channels[topic] = (cid, schema_name)
        return self._channels[topic]

    def _end_chunk(self) -> None:
        """Caller holds the lock (or is __init__)."""
        try:
            self._sync_fast()
            if hasattr(self._w, "flush"):  # mcap >= 1.2: ends the chunk and flushes the stream
                self._w.flush()
            else:  # pragma: no cover - older mcap
                self._w._Writer__finalize_chunk()  # type: ignore[attr-defined]
                self._file.flush()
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


# --- reader ---------------------------------------------------------------

def _opname(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"opcode {op:#x}"


class _Scan:
    """Sequential record walk shared by the reader and summarize()."""

    def __init__(self, path: Union[str, os.PathLike]):
        self.path = os.fspath(path)
        self.file_size = os.path.getsize(self.path)
        self.truncation: Optional[Truncation] = None
        self.problems: list[str] = []
        self.header: Optional[Header] = None
        self.statistics: Optional[Statistics] = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.data_end = False
        self.footer = False
        self.chunk_count = 0
        self.bad_chunks = 0

    def _truncated(self, good: int, reason: str) -> None:
        self.truncation = Truncation(self.path, good, self.file_size, reason, data_complete=self.data_end)

    def messages(self) -> Iterator[Message]:
        """Yield Message records; record schemas/channels; never raise on a bad file end."""
        with open(self.path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            if len(head) < len(MCAP_MAGIC):
                if MCAP_MAGIC.startswith(head):
                    self._truncated(0, "empty file" if not head else "file ends inside the leading magic")
                    return
                raise McapLogError(f"{self.path}: not an MCAP file (bad magic)")
            if head != MCAP_MAGIC:
                raise McapLogError(f"{self.path}: not an MCAP file (bad magic {head!r})")
            sr = StreamReader(f, skip_magic=True, emit_chunks=True, record_size_limit=max(self.file_size, 1))
            records = sr.records
            good = f.tell()
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except Exception as e:  # EndOfFile, struct.error, RecordLengthLimitExceeded, bad UTF-8 ...
                    self._truncated(good, self._describe_cut(f, good, e))
                    return
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as e:  # zstd error, CRC mismatch: a damaged (not cut) chunk
                        self.bad_chunks += 1
                        self.problems.append(f"chunk at byte {good}: unreadable ({type(e).__name__}: {e}); skipped")
                        good = f.tell()
                        continue
                    self.chunk_count += 1
                    good = f.tell()
                    for r in inner:
                        if isinstance(r, Message):
                            yield r
                        else:
                            self._note(r)
                    continue
                good = f.tell()
                if isinstance(rec, Message):
                    yield rec
                elif isinstance(rec, Footer):
                    self.footer = True
                    tail = f.read(len(MCAP_MAGIC))
                    if tail != MCAP_MAGIC:
                        self._truncated(good, "file ends inside the trailing magic" if MCAP_MAGIC.startswith(tail)
                                        else "bad trailing magic")
                    return
                else:
                    self._note(rec)
            # StreamReader stops only after a footer, so we normally return above.
            self._truncated(good, "no footer")  # pragma: no cover

    def _note(self, rec: Any) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Header):
            self.header = rec
        elif isinstance(rec, DataEnd):
            self.data_end = True
        elif isinstance(rec, Statistics):
            self.statistics = rec

    def _describe_cut(self, f: Any, good: int, e: Exception) -> str:
        """Say which record the file ends in; re-reads the record header at good."""
        where = "summary section" if self.data_end else "data section"
        try:
            f.seek(good)
            hdr = f.read(9)
        except OSError:  # pragma: no cover
            hdr = b""
        if len(hdr) == 0:
            what = "unfinished log: ends after a complete record, no footer" if not self.data_end \
                else "ends before the footer"
            return f"{what} ({where})"
        if len(hdr) < 9:
            return f"file ends inside a record header ({where})"
        op, length = struct.unpack("<BQ", hdr)
        if good + 9 + length > self.file_size:
            return f"file ends inside a {_opname(op)} record ({where}, {self.file_size - good - 9} of {length} bytes)"
        return f"unreadable {_opname(op)} record ({where}): {type(e).__name__}: {e}"


class MessageIterator:
    """Iterator of (topic, schema_name, log_time_ns, message) with a result report.

    message is the decoded JSON dict (or the raw bytes with decode=False, or
    for a non-JSON channel). After iteration: .truncation (None for a
    finished, intact file), .finished, .problems (damaged chunks, bad JSON),
    .count.
    """

    def __init__(self, path: Union[str, os.PathLike], topics: Optional[Iterable[str]] = None,
                 decode: bool = True, warn: bool = True):
        self._scan = _Scan(path)
        self._topics = None if topics is None else frozenset(topics)
        self._decode = decode
        self._warn = warn
        self.count = 0
        self.bad_json = 0
        self._gen = self._run()

    @property
    def truncation(self) -> Optional[Truncation]:
        return self._scan.truncation

    @property
    def truncated(self) -> bool:
        return self._scan.truncation is not None

    @property
    def finished(self) -> bool:
        """The writer closed the file and it is intact."""
        return self._scan.footer and self._scan.truncation is None

    @property
    def problems(self) -> list[str]:
        return self._scan.problems

    def __iter__(self) -> "MessageIterator":
        return self

    def __next__(self) -> tuple[str, str, int, Any]:
        return next(self._gen)

    def _run(self) -> Iterator[tuple[str, str, int, Any]]:
        scan = self._scan
        cache: dict[int, Optional[tuple[str, str, bool]]] = {}
        for m in scan.messages():
            info = cache.get(m.channel_id)
            if info is None:
                ch = scan.channels.get(m.channel_id)
                if ch is None:
                    scan.problems.append(f"message on unknown channel {m.channel_id} skipped")
                    continue
                sch = scan.schemas.get(ch.schema_id)
                info = (ch.topic, sch.name if sch else "", ch.message_encoding == "json")
                cache[m.channel_id] = info
            topic, sname, is_json = info
            if self._topics is not None and topic not in self._topics:
                continue
            payload: Any = m.data
            if self._decode and is_json:
                try:
                    payload = json.loads(m.data)
                except (ValueError, UnicodeDecodeError) as e:
                    self.bad_json += 1
                    if self.bad_json <= 5:
                        scan.problems.append(f"{topic} @ {m.log_time}: undecodable JSON skipped ({e})")
                    continue
            self.count += 1
            yield topic, sname, m.log_time, payload
        if self.bad_json > 5:
            scan.problems.append(f"{self.bad_json} undecodable JSON messages in total")
        if self._warn and scan.truncation is not None:
            warnings.warn(LogTruncated(scan.truncation), stacklevel=3)


def read_messages(path: Union[str, os.PathLike], topics: Optional[Iterable[str]] = None, *,
                  decode: bool = True, warn: bool = True) -> MessageIterator:
    """Iterate a log's messages (finished, unfinished or truncated file).

    Stops cleanly at the first unreadable byte; a truncated file yields every
    message of its complete chunks, then emits a LogTruncated warning (warn=
    False to silence) and sets .truncation on the returned iterator. Raises
    McapLogError only for a file that is not MCAP at all, OSError if it
    cannot be opened.
    """
    return MessageIterator(path, topics, decode=decode, warn=warn)


# --- summary --------------------------------------------------------------

@dataclass
class TopicSummary:
    topic: str
    schema_name: str
    message_encoding: str
    count: int = 0
    start_ns: Optional[int] = None
    end_ns: Optional[int] = None


@dataclass
class LogSummary:
    """An `mcap info`-like summary computed by reading every record."""

    path: str
    file_size: int
    profile: str
    library: str
    finished: bool
    message_count: int
    chunk_count: int
    start_ns: Optional[int]
    end_ns: Optional[int]
    topics: dict[str, TopicSummary] = field(default_factory=dict)
    truncation: Optional[Truncation] = None
    problems: list[str] = field(default_factory=list)
    statistics_match: Optional[bool] = None  # finished files: counts equal the writer's Statistics record

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None or self.end_ns is None else (self.end_ns - self.start_ns) / 1e9

    def format(self) -> str:
        lines = [
            f"file:     {self.path} ({self.file_size} bytes)",
            f"library:  {self.library}" + (f"   profile: {self.profile}" if self.profile else ""),
            f"status:   {'finished' if self.finished else 'UNFINISHED/TRUNCATED'}",
            f"messages: {self.message_count} in {self.chunk_count} chunks",
            f"duration: {self.duration_s:.3f} s" + (
                f"  ({self.start_ns} .. {self.end_ns} ns)" if self.start_ns is not None else ""),
            "channels:",
        ]
        w = max((len(t) for t in self.topics), default=0)
        for t in sorted(self.topics):
            s = self.topics[t]
            span = (s.end_ns - s.start_ns) / 1e9 if s.count > 1 else 0.0
            hz = f"{(s.count - 1) / span:8.1f} Hz" if span > 0 else "       - Hz"
            lines.append(f"  {t:<{w}}  {s.count:>8} msgs {hz}  [{s.schema_name}] ({s.message_encoding})")
        if self.truncation is not None:
            lines.append(f"truncated: {self.truncation.reason}; intact up to byte {self.truncation.good_bytes}")
        lines += [f"problem:  {p}" for p in self.problems]
        if self.statistics_match is False:
            lines.append("problem:  message counts differ from the file's Statistics record")
        return "\n".join(lines)


def summarize(path: Union[str, os.PathLike]) -> LogSummary:
    """Per-topic counts, schema names and time spans; works on unfinished files."""
    scan = _Scan(path)
    per_ch: dict[int, list[int]] = {}  # channel -> [count, start, end]
    for m in scan.messages():
        s = per_ch.get(m.channel_id)
        t = m.log_time
        if s is None:
            per_ch[m.channel_id] = [1, t, t]
        else:
            s[0] += 1
            if t < s[1]:
                s[1] = t
            if t > s[2]:
                s[2] = t
    topics: dict[str, TopicSummary] = {}
    for cid, ch in scan.channels.items():
        sch = scan.schemas.get(ch.schema_id)
        c = per_ch.get(cid, [0, None, None])
        ts = topics.get(ch.topic)
        if ts is None:
            topics[ch.topic] = TopicSummary(ch.topic, sch.name if sch else "", ch.message_encoding, c[0], c[1], c[2])
        else:  # same topic on two channels: merge
            ts.count += c[0]
            if c[1] is not None:
                ts.start_ns = c[1] if ts.start_ns is None else min(ts.start_ns, c[1])
                ts.end_ns = c[2] if ts.end_ns is None else max(ts.end_ns, c[2])
    orphans = sum(c[0] for cid, c in per_ch.items() if cid not in scan.channels)
    if orphans:
        scan.problems.append(f"{orphans} messages on unknown channels")
    starts = [c[1] for c in per_ch.values()]
    ends = [c[2] for c in per_ch.values()]
    total = sum(c[0] for c in per_ch.values())
    match = None
    if scan.statistics is not None:
        st = scan.statistics
        match = st.message_count == total and all(
            st.channel_message_counts.get(cid, 0) == c[0] for cid, c in per_ch.items())
    return LogSummary(
        path=scan.path,
        file_size=scan.file_size,
        profile=scan.header.profile if scan.header else "",
        library=scan.header.library if scan.header else "",
        finished=scan.footer and scan.truncation is None,
        message_count=total,
        chunk_count=scan.chunk_count,
        start_ns=min(starts) if starts else None,
        end_ns=max(ends) if ends else None,
        topics=topics,
        truncation=scan.truncation,
        problems=scan.problems,
        statistics_match=match,
    )


__all__ = [
    "McapLogWriter", "McapLogError", "LogTruncated", "Truncation", "MessageIterator", "read_messages",
    "TopicSummary", "LogSummary", "summarize", "MCAP_MAGIC",
]
