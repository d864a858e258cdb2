"""Record robot telemetry from a serial port to a file, losing as little as possible.

The file holds the raw bytes exactly as they arrived (decode it later with
:func:`torchmap.readers.telemetry.read_recording`): a parser bug can never destroy a recording.
Bytes are written unbuffered as each read returns, so killing the recorder loses nothing it
had read; ``os.fsync`` runs at least every ``fsync_interval`` (0.5 s) while data flows, so a
power cut or a crash of the machine loses at most that much. A port that goes away (cable
pulled, radio reset, socket server restarted) is reopened with exponential backoff; each
event is one line on stderr. Setting ``stop`` (the command line does on Ctrl-C or SIGTERM)
stops cleanly (final fsync, summary line).
A live status line (samples, loops = marks seen, bad lines, lost samples, rate) comes from a
:class:`~torchmap.readers.telemetry.StreamParser` fed the same bytes; it never changes the file.

:func:`record` raises :class:`RecorderError` when recording cannot start (the output file
exists and ``overwrite`` was not given, or the port cannot be opened: missing, permission
denied, busy). Its command line is ``python -m torchmap.record`` (:mod:`torchmap.cli.record`).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field

from torchmap.readers.telemetry import StreamParser

__all__ = ["RecorderError", "RecordSummary", "record", "RecorderThread"]

#: The name on every line the recorder writes.
PROG = "torchmap.record"


class RecorderError(Exception):
    """Recording cannot start; the message is the one line shown to the user."""


@dataclass
class RecordSummary:
    """What a recording got.

    Attributes:
        bytes: bytes written to the file
        seconds: wall-clock duration  # [s]
        reconnects: successful reopenings of the port
        counts: the status parser's counts (see :data:`torchmap.readers.telemetry.COUNT_KEYS`)
        marks: samples with the mark flag set
    """

    bytes: int = 0
    seconds: float = 0.0
    reconnects: int = 0
    counts: dict = field(default_factory=dict)
    marks: int = 0


def _status_text(parser: StreamParser, n_bytes: int, elapsed: float) -> str:
    c = parser.counts
    rate = c["samples"] / elapsed if elapsed > 0 else 0.0
    return (f"{c['samples']} samples, {parser.marks} loops (marks), {parser.bad_lines} bad lines, "
            f"{c['lost']} lost, {rate:.1f} Hz, {n_bytes} bytes")


def _open(open_port, url: str, baudrate: int, timeout: float):
    kwargs = {"baudrate": baudrate, "timeout": timeout}
    if "://" not in url:
        kwargs["exclusive"] = True  # a device another program holds is "busy", not shared
    return open_port(url, **kwargs)


def record(port_url: str, out_path, *, baudrate: int = 9600, overwrite: bool = False,
           max_seconds: float | None = None, stop: threading.Event | None = None,
           open_port=None, log=None, read_timeout: float = 0.1, fsync_interval: float = 0.5,
           backoff_initial: float = 0.1, backoff_max: float = 5.0,
           status_interval: float | None = None) -> RecordSummary:
    """Append everything the port delivers to ``out_path`` until stopped.

    Args:
        port_url: a device path or any ``serial.serial_for_url`` URL (``loop://``,
            ``socket://host:port``, ``spy://...``)
        out_path: the recording file; must not exist unless ``overwrite``
        baudrate: serial speed  # [baud]
        overwrite: replace an existing file
        max_seconds: stop after this long  # [s]; None: until ``stop`` is set
        stop: set it to stop (the command line's signal handlers do)
        open_port: port factory with the ``serial.serial_for_url`` signature, for tests
        log: text stream for status and events (default stderr)
        read_timeout: longest a read blocks  # [s]
        fsync_interval: longest time written bytes stay un-fsynced  # [s]
        backoff_initial: first reconnect delay  # [s]; doubles up to ``backoff_max``
        backoff_max: longest reconnect delay  # [s]
        status_interval: status period  # [s]; default 0.5 on a terminal, 10 otherwise

    Returns:
        the recording's summary

    Raises:
        RecorderError: the file exists without ``overwrite``, or the port cannot be opened
    """
    import serial

    log = sys.stderr if log is None else log
    stop = threading.Event() if stop is None else stop
    open_port = serial.serial_for_url if open_port is None else open_port
    if max_seconds is not None and not (max_seconds > 0):
        raise ValueError(f"max_seconds must be > 0 [s] or None, got {max_seconds!r}")
    out_path = os.fspath(out_path)
    if os.path.exists(out_path) and not overwrite:
        raise RecorderError(f"{out_path} exists; refusing to overwrite it (use --overwrite)")
    try:
        port = _open(open_port, port_url, baudrate, read_timeout)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise RecorderError(f"cannot open port {port_url}: {exc}") from None
    try:
        fh = open(out_path, "wb" if overwrite else "xb", buffering=0)
    except OSError as exc:
        port.close()
        raise RecorderError(f"cannot create {out_path}: {exc}") from None

    tty = hasattr(log, "isatty") and log.isatty()
    status_interval = (0.5 if tty else 10.0) if status_interval is None else status_interval
    parser = StreamParser()
    summary = RecordSummary()
    start = time.monotonic()
    last_sync = last_status = start
    unsynced = False
    print(f"{PROG}: recording {port_url} at {baudrate} baud to {out_path}", file=log, flush=True)
    try:
        while not stop.is_set():
            now = time.monotonic()
            if max_seconds is not None and now - start >= max_seconds:
                break
            try:
                if port is None:
                    raise serial.SerialException("not connected")
                data = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                print(f"{PROG}: port {port_url} lost ({exc}); reconnecting", file=log, flush=True)
                if port is not None:
                    try:
                        port.close()
                    except Exception:  # closing a vanished port may fail any way; it is gone
                        pass
                port = _reconnect(open_port, port_url, baudrate, read_timeout, stop, log,
                                  backoff_initial, backoff_max, start, max_seconds)
                if port is not None:
                    summary.reconnects += 1
                continue
            if data:
                _write_all(fh, data)  # unbuffered: in the kernel now, safe from our own crash
                summary.bytes += len(data)
                unsynced = True
                parser.feed(data)
            now = time.monotonic()
            if unsynced and now - last_sync >= fsync_interval:
                os.fsync(fh.fileno())
                last_sync, unsynced = now, False
            if now - last_status >= status_interval:
                end = "\r" if tty else "\n"
                log.write(f"{PROG}: {_status_text(parser, summary.bytes, now - start)}{end}")
                log.flush()
                last_status = now
    finally:
        os.fsync(fh.fileno())
        fh.close()
        if port is not None:
            try:
                port.close()
            except Exception:  # the port may already be gone; the data is safe
                pass
        parser.flush()
        summary.seconds = time.monotonic() - start
        summary.counts = dict(parser.counts)
        summary.marks = parser.marks
        print(("\n" if tty else "") + f"{PROG}: stopped; {_status_text(parser, summary.bytes, summary.seconds)}, "
              f"{summary.reconnects} reconnects -> {out_path}", file=log, flush=True)
    return summary


def _write_all(fh, data: bytes) -> None:
    """Write every byte of ``data``: a raw (unbuffered) file's write may take fewer than asked."""
    view = memoryview(data)
    while view:
        n = fh.write(view)
        if not n:
            raise OSError(f"write to the recording took {n!r} of {len(view)} bytes")
        view = view[n:]


def _reconnect(open_port, url, baudrate, timeout, stop, log, delay, delay_max, start, max_seconds):
    """Reopen the port with exponential backoff; None if stopped first."""
    import serial

    attempt = 0
    while not stop.is_set():
        if max_seconds is not None and time.monotonic() - start >= max_seconds:
            return None
        if stop.wait(delay):
            return None
        attempt += 1
        try:
            port = _open(open_port, url, baudrate, timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            delay = min(2 * delay, delay_max)
            print(f"{PROG}: reconnect attempt {attempt} failed ({exc}); next in {delay:.1f} s",
                  file=log, flush=True)
            continue
        print(f"{PROG}: reconnected to {url} after {attempt} attempt(s)", file=log, flush=True)
        return port
    return None


class RecorderThread:
    """:func:`record` in a background thread, for a program that reads the recording as it grows
    (``python -m torchmap.live --port``): the file is written exactly as the recorder writes it.

    Args:
        port_url, out_path: as :func:`record`
        **options: the other keywords of :func:`record` (``baudrate``, ``overwrite``, ``log``, ...)
    Attributes:
        summary: the RecordSummary once stopped (None before)
        error: the exception that ended the recording, or None
    """

    def __init__(self, port_url: str, out_path, **options) -> None:
        self.port_url, self.out_path, self.options = port_url, os.fspath(out_path), options
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=PROG, daemon=True)
        self.summary: RecordSummary | None = None
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.summary = record(self.port_url, self.out_path, stop=self._stop, **self.options)
        except BaseException as exc:  # handed to the caller (start, running, stop)
            self.error = exc

    def start(self, timeout: float = 10.0) -> "RecorderThread":
        """Start recording; return once the file exists.

        Raises:
            RecorderError: the port cannot be opened or the file created (as :func:`record`),
                or neither happened within ``timeout`` seconds
        """
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not os.path.exists(self.out_path):
            if not self._thread.is_alive():
                raise self.error if isinstance(self.error, RecorderError) else RecorderError(
                    f"the recorder stopped before creating {self.out_path}: {self.error}")
            if time.monotonic() >= deadline:
                self._stop.set()
                raise RecorderError(f"the recorder did not create {self.out_path} within {timeout:g} s")
            time.sleep(0.01)
        return self

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout: float = 10.0) -> RecordSummary | None:
        """Stop (final fsync, summary line) and wait for the thread; returns the summary."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return self.summary
