"""``python -m torchmap.record``: record robot telemetry from a serial port to a file.

Usage::

    python -m torchmap.record --port /dev/ttyUSB0 --baud 9600 --out run1.tm1
    python -m torchmap.record --port socket://127.0.0.1:7000 --out sim.tm1 --max-seconds 60

The recorder is :func:`torchmap.readers.record.record` (raw bytes as they arrive, fsync at
least every 0.5 s, reconnects with backoff, a live status line). Ctrl-C or SIGTERM stops
cleanly (final fsync, summary line).

Exit codes: 0 after a clean stop, 2 when recording cannot start (the output file exists and
``--overwrite`` was not given, or the port cannot be opened: missing, permission denied,
busy); the reason is one line on stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from torchmap.readers.record import PROG, RecorderError, record

__all__ = ["main"]

DESCRIPTION = "Record robot telemetry from a serial port to a file, losing as little as possible."


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code."""
    ap = argparse.ArgumentParser(prog=f"python -m {PROG}", description=DESCRIPTION)
    ap.add_argument("--port", required=True, help="device path or serial URL (loop://, socket://host:port)")
    ap.add_argument("--baud", type=int, default=9600, help="baud rate (default 9600)")
    ap.add_argument("--out", required=True, help="recording file (raw bytes)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    ap.add_argument("--max-seconds", type=float, default=None, help="stop after this many seconds")
    args = ap.parse_args(argv)
    if args.max_seconds is not None and not args.max_seconds > 0:
        ap.error("--max-seconds must be > 0")
    stop = threading.Event()

    def _on_signal(signum, frame):  # SIGINT and SIGTERM: finish the current read, then stop
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        record(args.port, args.out, baudrate=args.baud, overwrite=args.overwrite,
               max_seconds=args.max_seconds, stop=stop)
    except RecorderError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
