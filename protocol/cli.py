"""The command-line contract every drift-hil program keeps.

- A usage error (bad flag or value, checked at parse time by protocol.argtypes)
  is one line on stderr and exit 2.
- A runtime failure that is not the user's fault (disk full while logging, a
  bug, a crash in a worker thread) is one line on stderr and exit 1; the full
  traceback goes to a crash file (named in that line) or, with --debug or
  DRIFT_HIL_DEBUG=1, to stderr. Output files are closed by the code that owns
  them (try/finally), so what was written so far stays a readable MCAP log.

It lives in protocol/ because it is an interface convention shared by all
three programs (systemd units and scripts rely on exit 2 meaning "do not
retry, fix the command line"), and protocol/ is what they may all import.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import threading
import time
import traceback
from typing import Callable, Optional, Sequence

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
CRASH_DIR_ENV = "DRIFT_HIL_CRASH_DIR"  # where crash files go (default: the temp folder)
DEBUG_ENV = "DRIFT_HIL_DEBUG"  # 1: tracebacks on stderr, as --debug


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (its subparsers inherit the class)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {one_line(message)} (see --help)\n")
        raise SystemExit(EXIT_USAGE)


_RUST_LOCATION = re.compile(r" at /\S+?\.rs:\d+\.?")


def one_line(text: object) -> str:
    """A message as one line: a library's multi-line text folded, Zenoh's Rust source locations dropped."""
    return _RUST_LOCATION.sub("", " ".join(str(text).split()))


def add_debug_flag(p: argparse.ArgumentParser) -> None:
    """--debug on a parser and on every subparser (guarded() reads it from argv, so it works anywhere)."""
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="on an internal error, print the full traceback instead of writing it to a crash file")
    for act in p._actions:
        if isinstance(act, argparse._SubParsersAction):
            for sub in act.choices.values():
                add_debug_flag(sub)


def _crash_file(prog: str, text: str) -> Optional[str]:
    """Write the traceback to <crash dir>/<prog>-crash-<time>-<pid>.txt; None if even that fails."""
    d = os.environ.get(CRASH_DIR_ENV) or tempfile.gettempdir()
    name = prog.replace(" ", "_").replace("/", "_")
    path = os.path.join(d, f"{name}-crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.txt")
    try:
        os.makedirs(d, exist_ok=True)
        with open(path, "a") as f:  # a second crash in the same second (a worker, then main) is appended
            f.write(text)
    except OSError:
        return None
    return path


def report_crash(prog: str, exc: BaseException, debug: bool, where: str = "") -> None:
    """One line for the user, the traceback for the developer (stderr with debug, else a crash file)."""
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    what = f"{type(exc).__name__}: {one_line(exc)}" if str(exc) else type(exc).__name__
    path = None if debug else _crash_file(prog, tb)
    if debug or path is None:
        sys.stderr.write(tb)
    hint = f"traceback in {path}" if path else "traceback above"
    if isinstance(exc, OSError):  # the machine's fault (disk full, device gone), not a bug to report
        sys.stderr.write(f"{prog}: failed{where}: {what} ({hint})\n")
    else:
        sys.stderr.write(f"{prog}: internal error{where}: {what} ({hint}; please report it)\n")
    sys.stderr.flush()


def guarded(prog: str, body: Callable[[list[str]], int], argv: Optional[Sequence[str]] = None) -> int:
    """Run a program's main body under the contract above; returns its exit status.

    SystemExit passes through (argparse's exit 2, --help's 0). An exception
    becomes report_crash + exit 1; so does one in a worker thread, if the body
    then returns 0 (a recording whose writer died is not a success).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    worker_crashed: list[BaseException] = []
    old_hook = threading.excepthook

    def on_thread_crash(a: threading.ExceptHookArgs) -> None:
        if a.exc_type is SystemExit or a.exc_value is None:
            return
        worker_crashed.append(a.exc_value)
        name = a.thread.name if a.thread is not None else "?"
        report_crash(prog, a.exc_value, debug, where=f" in worker thread {name!r}")

    threading.excepthook = on_thread_crash
    try:
        rc = body(args)
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return EXIT_INTERRUPTED
    except SystemExit:
        raise
    except BaseException as e:  # noqa: BLE001 - the one place that turns any crash into one line
        report_crash(prog, e, debug)
        return EXIT_FAIL
    finally:
        threading.excepthook = old_hook
    if rc == EXIT_OK and worker_crashed:
        return EXIT_FAIL
    return rc


def subcommand_main(prog: str, name: str, add_parser: Callable, argv: Optional[Sequence[str]] = None) -> int:
    """`python -m <module> ARGS` as `<prog> <name> ARGS`: one subcommand's parser (added by add_parser to a
    fresh OneLineParser) run under guarded(). For modules the program's own cli imports, which therefore
    cannot import that cli back."""
    def body(args: list[str]) -> int:
        ap = OneLineParser(prog=prog)
        add_parser(ap.add_subparsers(dest="cmd", required=True))
        a = ap.parse_args([name, *args])
        return a.func(a)

    return guarded(f"{prog} {name}", body, argv)
