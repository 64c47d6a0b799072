"""The command-line contract every drift-hil program keeps: a usage error is one line and exit 2.

It lives in protocol/ because it is an interface convention shared by all
three programs (systemd units and scripts rely on exit 2 meaning "do not
retry, fix the command line"), and protocol/ is what they may all import.
"""
from __future__ import annotations

import argparse
import sys

EXIT_USAGE = 2


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (its subparsers inherit the class)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(EXIT_USAGE)


def positive_float(s: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {s!r}")
    return v
