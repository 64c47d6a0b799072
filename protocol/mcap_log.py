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

The writer is protocol/mcap_writer.py, the reader and summary
protocol/mcap_reader.py, what they share protocol/mcap_errors.py; this
module is the one name the rest of the project imports them by.
"""
from .mcap_errors import MCAP_MAGIC, LogTruncated, McapLogError, Truncation
from .mcap_reader import LogSummary, MessageIterator, TopicSummary, read_messages, summarize
from .mcap_writer import McapLogWriter

__all__ = [
    "McapLogWriter", "McapLogError", "LogTruncated", "Truncation", "MessageIterator", "read_messages",
    "TopicSummary", "LogSummary", "summarize", "MCAP_MAGIC",
]
