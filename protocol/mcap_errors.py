"""What the MCAP writer and reader share: the file magic, the error, and how a cut file is described."""
from __future__ import annotations

from dataclasses import dataclass

MCAP_MAGIC = b"\x89MCAP0\r\n"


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
