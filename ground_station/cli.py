"""`ground-station`: record a car's telemetry, watch it in Rerun, command it, report on a log."""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from typing import Optional, Sequence

from protocol import argtypes as at
from protocol.cli import OneLineParser, add_debug_flag, guarded

from . import commands as gc
from .hold_window import DEFAULT_WINDOW_S
from .zconf import ConfigError, ConnectError, open_session

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_USAGE = 2
EXIT_NO_REPLY = 3
EXIT_CONFIG = 78

EXIT_CODES = """exit status:
  0   recording finished cleanly / command accepted / report printed
  1   command rejected by the agent / runtime failure (cannot open the session or the output file,
      report on a log without HIL truth; an internal error: one line, the traceback in a crash file
      or on stderr with --debug)
  2   usage error (bad flag or value, checked before anything starts)
  3   cmd: no reply (no agent, or it did not answer within --timeout)
  78  unusable Zenoh config file (--config)"""

DESCRIPTION = """\
Ground station for drift-hil cars, over Zenoh.

  ground-station [options]                 record: MCAP + optional Rerun, heartbeats, link status
  ground-station [options] cmd VERB ...    send one command (arm, circle, estop, ...) and print the reply
  ground-station report LOG.mcap ...       the paper's metrics table for a recorded HIL run

The recorder subscribes to drift/<vid>/telemetry/**, hil/<vid>/truth and
can/<vid>/frames (--vehicle '*': every car), writes every payload after a
validating decode to MCAP (topic = key), adds Foxglove PoseInFrame and Log
channels, sends a heartbeat to the car at 10 Hz, prints a line when the car's
agent appears or goes away, and prints per-topic lost-message counts (from
seq gaps) at exit. It stops on SIGINT/SIGTERM or after --duration and always
finishes the MCAP file."""


def _vehicle(allow_all: bool):
    return at.vehicle_or_all if allow_all else at.vehicle_id


def _rerun_spec(s: str) -> str:
    from .rerun_view import RerunError, parse_mode

    try:
        kind, arg = parse_mode(s)
    except RerunError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if kind == "save":
        at.output_file(arg)  # the .rrd's folder must exist: checked now, not after the recording
    return s


def _add_zenoh_opts(p: argparse.ArgumentParser, suppress: bool) -> None:
    d = (lambda v: argparse.SUPPRESS) if suppress else (lambda v: v)
    p.add_argument("--config", metavar="FILE", default=d(None),
                   help="Zenoh JSON5 config (deploy/zenoh/ground-station.json5); the flags below override it")
    p.add_argument("--connect", metavar="ENDPOINT", type=at.zenoh_endpoint, action="append", default=d([]),
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", metavar="ENDPOINT", type=at.zenoh_endpoint, action="append", default=d([]),
                   help="endpoint to listen on (repeatable; default: none)")
    p.add_argument("--mode", choices=("peer", "client"), default=d(None),
                   help="Zenoh mode (default: the config file's, else peer)")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="ground-station", description=DESCRIPTION, epilog=EXIT_CODES,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_zenoh_opts(p, suppress=False)
    p.add_argument("--vehicle", type=_vehicle(True), default=None,
                   help="vehicle id to record, or '*' for every vehicle (default car0)")
    rec = p.add_argument_group("recording (no subcommand)")
    rec.add_argument("--record", metavar="PATH|off", type=at.output_file_or_off, default=None,
                     help="MCAP output file (default: drift-<vehicle>-<UTC time>.mcap here); off: no file")
    rec.add_argument("--rerun", metavar="MODE", type=_rerun_spec, default="off",
                     help="spawn | connect[:URL] | save:FILE.rrd | off (default off)")
    rec.add_argument("--duration", metavar="S", type=at.positive_float, default=None,
                     help="stop after S seconds (default: until SIGINT/SIGTERM)")
    rec.add_argument("--no-heartbeat", action="store_true",
                     help="passive observer: send no heartbeat and declare no liveliness token")
    rec.add_argument("--heartbeat-hz", metavar="HZ", type=at.float_range(0.0, 1000.0, "Hz", lo_open=True),
                     default=10.0, help="heartbeat rate, (0, 1000] Hz (default 10)")
    rec.add_argument("--pose-hz", metavar="HZ", type=at.nonneg_float, default=50.0,
                     help="rate of the derived foxglove.PoseInFrame channels, 0 = every message (default 50)")
    rec.add_argument("--queue", metavar="N", type=at.positive_int, default=200_000,
                     help="receive queue bound; beyond it messages are dropped and counted (default 200000)")
    rec.add_argument("--status", metavar="S", type=at.nonneg_float, default=0.0,
                     help="print a status line every S seconds (default 0: only link changes and the summary)")
    rec.add_argument("--foxglove", metavar="PORT", nargs="?", type=at.tcp_port, const=8765, default=None,
                     help="serve the recorded channels live to Foxglove (WebSocket, foxglove.websocket.v1) on "
                          "PORT (default 8765): open ws://127.0.0.1:PORT in Foxglove")
    rec.add_argument("--foxglove-host", metavar="HOST", type=at.bind_host, default=None,
                     help="address the Foxglove server listens on (default 127.0.0.1; another address opens it "
                          "to that network, with no authentication)")
    sub = p.add_subparsers(dest="command", metavar="{cmd,report}", help="cmd: send a command; report: score a log",
                           description="without a subcommand, ground-station records")
    c = sub.add_parser("cmd", help="send one command and print the reply", epilog=EXIT_CODES,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Send VERB to the car (a Zenoh get on drift/<vehicle>/cmd/<verb>) and print "
                                   "the agent's reply.")
    c.add_argument("verb", choices=gc.COMMAND_VERBS, metavar="VERB", help=" | ".join(gc.COMMAND_VERBS))
    _add_zenoh_opts(c, suppress=True)
    c.add_argument("--vehicle", type=_vehicle(False), default=argparse.SUPPRESS, help="vehicle id (default car0)")
    c.add_argument("--arg", metavar="K=V", action="append", default=[],
                   help="command argument (repeatable); V is JSON if it parses (2.1, true, \"x\"), else a string")
    c.add_argument("--timeout", metavar="S", type=at.positive_float, default=2.0,
                   help="how long to wait for the agent and its reply (default 2)")
    rp = sub.add_parser("report", help="metrics table of a recorded HIL run",
                        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter,
                        description="The paper's error table for a recorded run: truth from "
                                    "hil/<vid>/truth against the reference in drift/<vid>/telemetry/state, over the "
                                    "hold phases. Logs of the real car have no truth: use --summary for those.")
    rp.add_argument("log", metavar="LOG.mcap", help="an MCAP file written by ground-station or hil")
    rp.add_argument("--json", action="store_true", help="print the metrics as JSON")
    rp.add_argument("--window", metavar="S", type=at.nonneg_float, default=None,
                    help=f"seconds excluded after each hold starts (default {DEFAULT_WINDOW_S})")
    rp.add_argument("--plot", metavar="PNG", type=at.output_file, default=None, help="also write the paper-style plot")
    rp.add_argument("--vehicle", type=_vehicle(False), default=argparse.SUPPRESS,
                    help="vehicle to report (default: the only one in the log)")
    rp.add_argument("--summary", action="store_true",
                    help="print the log's channels and counts instead (works for any log)")
    add_debug_flag(p)
    return p


# --- record -----------------------------------------------------------------

def default_record_path(vehicle: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return f"drift-{'all' if vehicle == '*' else vehicle}-{stamp}.mcap"


def cmd_record(a: argparse.Namespace) -> int:
    from protocol.mcap_log import McapLogWriter

    from .recorder import LogSink, Recorder, RecorderConfig

    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    try:
        session = open_session(a.config, a.connect, a.listen, a.mode)
    except ConfigError as e:
        print(f"ground-station: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ConnectError as e:
        print(f"ground-station: {e}", file=sys.stderr)
        return EXIT_FAIL
    writer = view = live = None
    try:
        if a.foxglove is not None:
            from .foxglove_live import FoxgloveLive, FoxgloveLiveError

            try:
                live = FoxgloveLive(host=a.foxglove_host or "127.0.0.1", port=a.foxglove)
            except FoxgloveLiveError as e:
                print(f"ground-station: {e}", file=sys.stderr)
                return EXIT_FAIL
        path = a.record if a.record is not None else default_record_path(a.vehicle)
        if path != "off":
            try:
                writer = McapLogWriter(path, profile="drift-hil")
            except OSError as e:
                print(f"ground-station: cannot write {path}: {e.strerror or e}", file=sys.stderr)
                return EXIT_FAIL
            writer.add_metadata("recording", {"vehicle": a.vehicle, "started_utc": time.strftime(
                "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "zenoh_config": a.config or "", "connect": ",".join(a.connect)})
        if a.rerun != "off":
            from .rerun_view import RerunError, RerunView

            try:
                view = RerunView(a.rerun)
            except RerunError as e:
                print(f"ground-station: {e}; continuing without Rerun", file=sys.stderr)
        sink = LogSink(writer, view, pose_hz=a.pose_hz, out=lambda s: print(s, flush=True), live=live)
        cfg = RecorderConfig(vehicle=a.vehicle, heartbeat_hz=0.0 if a.no_heartbeat else a.heartbeat_hz,
                             queue_size=a.queue, status_interval_s=a.status)
        rec = Recorder(session, cfg, sink, out=lambda s: print(s, flush=True))
        writer = None  # owned by the sink from here on; rec.stop() finishes it
        try:
            print(f"ground-station: recording {', '.join(rec.subscriptions)} -> {path}"
                  + (f", rerun {a.rerun}" if view else "") + (f", foxglove {live.url}" if live else "")
                  + ("" if a.no_heartbeat else f"; heartbeat {a.heartbeat_hz:g} Hz as {cfg.sender}"), flush=True)
            deadline = None if a.duration is None else time.monotonic() + a.duration
            while not stop.is_set():
                left = 0.5 if deadline is None else deadline - time.monotonic()
                if left <= 0:
                    break
                stop.wait(min(left, 0.5))
        finally:
            summary = rec.stop()
    finally:
        if writer is not None:
            writer.close()
        if live is not None:
            live.close()
        try:
            session.close()
        except Exception:
            pass
    print(f"ground-station: {summary['received']} messages, {summary['written']} written, "
          f"lost {summary['lost_total']} (seq gaps), dropped here {summary['gs_dropped_total']}, "
          f"undecodable {sum(summary['undecodable'].values())}", flush=True)
    print(sink.seq.format(summary["gs_dropped"]), flush=True)
    if summary.get("write_errors"):  # e.g. the disk filled up: the file holds what was written before
        print(f"ground-station: {summary['write_errors']} writes to {path} failed (first error above); the file is "
              f"readable up to the first failure", file=sys.stderr, flush=True)
        return EXIT_FAIL
    if path != "off":
        print(f"ground-station: wrote {path}", flush=True)
    return EXIT_OK


# --- cmd --------------------------------------------------------------------

def cmd_cmd(a: argparse.Namespace) -> int:
    from .recorder import default_sender

    try:
        args = gc.parse_args_kv(a.arg)
    except gc.ArgError as e:
        print(f"ground-station cmd: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    t0 = time.monotonic()
    try:
        session = open_session(a.config, a.connect, a.listen, a.mode, connect_timeout_s=a.timeout)
    except ConfigError as e:
        print(f"ground-station cmd: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ConnectError as e:
        print(f"ground-station cmd: {e}", file=sys.stderr)
        return EXIT_NO_REPLY
    try:
        left = max(0.1, a.timeout - (time.monotonic() - t0))
        res = gc.send_command(session, a.vehicle, a.verb, args, left, sender=default_sender())
    finally:
        session.close()
    print(res.text, file=sys.stdout if res.code in (EXIT_OK, EXIT_FAIL) else sys.stderr, flush=True)
    return res.code


# --- report -----------------------------------------------------------------

def cmd_report(a: argparse.Namespace) -> int:
    if not os.path.exists(a.log):
        print(f"ground-station report: no such file: {a.log}", file=sys.stderr)
        return EXIT_FAIL
    if a.summary:
        from protocol.mcap_log import McapLogError, summarize

        try:
            print(summarize(a.log).format())
        except (McapLogError, OSError) as e:
            print(f"ground-station report: {e}", file=sys.stderr)
            return EXIT_FAIL
        return EXIT_OK
    from .report import report  # lazily: matplotlib and numpy only when reporting

    kw = {} if a.window is None else {"window_s": a.window}
    try:
        text, _ = report(a.log, as_json=a.json, plot_out=a.plot, vehicle_id=a.vehicle, **kw)
    except (ValueError, KeyError, OSError) as e:
        print(f"ground-station report: {a.log}: {e}", file=sys.stderr)
        return EXIT_FAIL
    except Exception as e:  # McapLogError and friends: one line, not a traceback
        print(f"ground-station report: {a.log}: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_FAIL
    print(text)
    return EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """EXIT_CODES above; a crash is one line and exit 1 (protocol.cli.guarded)."""
    return guarded("ground-station", _main, argv)


def _main(argv: Sequence[str]) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    command = a.command or "record"
    if command == "cmd":
        if a.vehicle == "*":
            p.error("cmd needs one vehicle id, not '*'")
        a.vehicle = a.vehicle or "car0"
        return cmd_cmd(a)
    if command == "report":
        if a.vehicle == "*":
            p.error("report takes one vehicle id, not '*' (omit --vehicle for the only one in the log)")
        return cmd_report(a)  # vehicle None: the only vehicle in the log
    a.vehicle = a.vehicle or "car0"
    if a.foxglove_host is not None and a.foxglove is None:
        p.error("argument --foxglove-host: needs --foxglove [PORT]")
    return cmd_record(a)

if __name__ == "__main__":
    raise SystemExit(main())
