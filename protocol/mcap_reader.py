"""The truncation-aware MCAP reader and summary: a sequential walk that never needs summary or footer.

See protocol.mcap_log for why; this module is the reading half.
"""
from __future__ import annotations

import json
import os
import struct
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Optional, Union

from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk

from .mcap_errors import MCAP_MAGIC, LogTruncated, McapLogError, Truncation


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
