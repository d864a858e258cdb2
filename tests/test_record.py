"""The recorder: byte-exact over loop:// and a real pty, signals, overwrite, reconnect."""

import io
import os
import signal
import socket
import subprocess
import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import serial

from torchmap.cli.record import main
from torchmap.readers.record import RecorderError, record
from torchmap.readers.samples import RobotSamples
from torchmap.readers.telemetry import encode_samples, quantize_wheel_speed

import waiting  # tests/waiting.py


def telemetry(n, seed):
    rng = np.random.default_rng(seed)
    mark = np.zeros(n, bool)
    mark[::50] = True
    s = RobotSamples(seq=np.arange(n), t=(np.arange(n) * 50) / 1000.0,
                     wheel_speed=quantize_wheel_speed(rng.uniform(-30, 30, size=(n, 2))),
                     ir_adc=rng.integers(0, 65536, size=(n, 2)), mark=mark)
    return encode_samples(s)


def wait_for(predicate, timeout=10.0, what="condition"):
    waiting.wait_for(predicate, timeout, what)


def size(path):
    return path.stat().st_size if path.exists() else -1


def test_loop_url_records_byte_for_byte_with_status(tmp_path):
    out = tmp_path / "loop.tm1"
    port = serial.serial_for_url("loop://", timeout=0.05)
    data = telemetry(300, seed=1) + bytes(range(256)) + telemetry(10, seed=2)
    stop, log, result = threading.Event(), io.StringIO(), {}
    worker = threading.Thread(target=lambda: result.update(s=record(
        "loop://", out, open_port=lambda url, **kw: port, stop=stop, log=log, status_interval=0.0)), daemon=True)
    worker.start()
    try:
        for i in range(0, len(data), 97):  # arriving in pieces
            port.write(data[i:i + 97])
        wait_for(lambda: size(out) == len(data), what="all bytes on disk")
    finally:
        stop.set()
    worker.join(5.0)
    assert not worker.is_alive(), "record() did not stop within 5 s of stop.set()"
    assert out.read_bytes() == data
    summary = result["s"]
    assert summary.bytes == len(data) and summary.marks == 6 + 1
    assert summary.counts["samples"] == 310
    assert "samples" in log.getvalue() and "stopped" in log.getvalue()


def test_refuses_to_overwrite_unless_told(tmp_path, capsys):
    out = tmp_path / "old.tm1"
    out.write_bytes(b"precious")
    assert main(["--port", "loop://", "--out", str(out), "--max-seconds", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to overwrite" in err[0]
    assert out.read_bytes() == b"precious"
    assert main(["--port", "loop://", "--out", str(out), "--max-seconds", "0.1", "--overwrite"]) == 0
    assert out.read_bytes() == b""
    with pytest.raises(RecorderError):
        record("loop://", out, max_seconds=0.1)


def run_recorder(port, out, *extra):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "torchmap.record", "--port", port, "--out", str(out),
                             *extra], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env, text=True)


def test_missing_port_is_one_line_and_exit_2(tmp_path, capsys):
    # in-process (a subprocess would only add the torch import time); main() returns the code
    out = tmp_path / "x.tm1"
    assert main(["--port", str(tmp_path / "no-such-tty"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot open port" in lines[0] and "Traceback" not in err
    assert not out.exists()
    assert main(["--port", "socket://127.0.0.1:1", "--out", str(out)]) == 2  # refused
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def start_on_pty(path, out):
    proc = run_recorder(path, out)
    try:  # "recording ..." once the port is open and configured
        first = waiting.readline(proc.stderr, 30.0, "the recorder's first line")
    except AssertionError:
        proc.kill()
        proc.communicate(timeout=10)
        raise
    assert "recording" in first, first
    return proc


def test_pty_records_byte_for_byte_and_sigterm_stops_cleanly(tmp_path, pty_pair):
    master, path = pty_pair
    out = tmp_path / "pty.tm1"
    proc = start_on_pty(path, out)
    rng = np.random.default_rng(3)
    data = telemetry(200, seed=3) + rng.integers(0, 256, size=2000).astype(np.uint8).tobytes()
    for i in range(0, len(data), 64):
        os.write(master, data[i:i + 64])
    wait_for(lambda: size(out) == len(data), what="all bytes on disk")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "stopped" in err and "Traceback" not in err
    assert out.read_bytes() == data


def test_sigkill_loses_nothing_the_recorder_has_read(tmp_path, pty_pair):
    # Bytes are written unbuffered as each read returns: once a byte is in the file (polled,
    # not slept for) a SIGKILL of the recorder cannot lose it. (Durability against a crash of
    # the machine is os.fsync's job: test_fsync_runs_once_per_flushed_interval_and_at_stop.)
    master, path = pty_pair
    out = tmp_path / "kill.tm1"
    proc = start_on_pty(path, out)
    data = telemetry(400, seed=4)
    half = len(data) // 2
    os.write(master, data[:half])
    wait_for(lambda: size(out) == half, what="the first half on disk")
    os.write(master, data[half:])
    wait_for(lambda: size(out) == len(data), what="all bytes on disk")
    proc.kill()
    proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert out.read_bytes() == data


def serve_once(listener, payload, served, ready=lambda: True):
    listener.settimeout(20.0)  # (the recorder connects within the test's own deadlines)
    conn, _ = listener.accept()
    # pyserial's socket open() ends by discarding whatever has arrived (reset_input_buffer):
    # send only once the recorder says the port is open, or the bytes may be thrown away.
    wait_for(ready, what="the recorder to finish opening the port")
    conn.sendall(payload)
    conn.close()
    listener.close()
    served.set()


def listen(port=0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", port))
    sock.listen(1)
    return sock


def test_reconnects_when_the_socket_server_comes_back(tmp_path):
    first, second = telemetry(100, seed=5), telemetry(60, seed=6)
    listener = listen()
    port = listener.getsockname()[1]
    served = threading.Event()
    out, stop, log, result = tmp_path / "sock.tm1", threading.Event(), io.StringIO(), {}
    threading.Thread(target=serve_once, args=(listener, first, served, lambda: "recording" in log.getvalue()),
                     daemon=True).start()
    worker = threading.Thread(target=lambda: result.update(s=record(
        f"socket://127.0.0.1:{port}", out, stop=stop, log=log, backoff_initial=0.05,
        backoff_max=0.2)), daemon=True)
    worker.start()
    try:
        wait_for(lambda: "reconnect attempt" in log.getvalue(), what="a failed reconnect attempt")
        assert served.is_set() and size(out) == len(first)
        served.clear()
        threading.Thread(target=serve_once, args=(listen(port), second, served,
                                                  lambda: "reconnected" in log.getvalue()), daemon=True).start()
        wait_for(lambda: size(out) == len(first) + len(second), what="the second connection's bytes")
    finally:
        stop.set()
    worker.join(5.0)
    assert not worker.is_alive(), "record() did not stop within 5 s of stop.set()"
    assert out.read_bytes() == first + second
    text = log.getvalue()
    assert "lost" in text and "reconnected" in text
    assert result["s"].reconnects >= 1 and result["s"].counts["samples"] == 160


# --------------------------------------------------------------------------------------
# Durability: os.fsync per flushed interval, on a fake clock
# --------------------------------------------------------------------------------------
class ScriptedPort:
    """A port whose every read advances a fake clock by ``step`` seconds and returns the next
    scripted chunk (b"" = nothing arrived); after the script it sets ``stop``."""

    def __init__(self, script, clock, step, stop):
        self.script, self.clock, self.step, self.stop = list(script), clock, step, stop
        self.reads = []  # (clock after the read, bytes delivered so far)
        self.delivered = 0

    @property
    def in_waiting(self):
        return len(self.script[0]) if self.script else 0

    def read(self, n):
        self.clock[0] += self.step
        if not self.script:
            self.stop.set()
            return b""
        chunk = self.script.pop(0)
        self.delivered += len(chunk)
        self.reads.append((self.clock[0], self.delivered, len(chunk)))
        return chunk

    def close(self):
        pass


def test_fsync_runs_once_per_flushed_interval_and_at_stop(tmp_path, monkeypatch):
    """Counted by a wrapped os.fsync on a fake clock (the page cache cannot hide a missing
    fsync from it, unlike a SIGKILL test): while data flows an fsync follows every interval of
    fsync_interval (each covering every byte read before it), none while the port is idle, and
    one at stop covers the tail."""
    import torchmap.readers.record as rec

    step, interval = 0.0625, 0.5  # exact binary fractions: 8 reads per interval
    clock = [0.0]
    monkeypatch.setattr(rec, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    data = telemetry(400, seed=9)
    chunks = [data[i:i + 150] for i in range(0, len(data), 150)]
    flow1, flow2 = chunks[:30], chunks[30:40]  # 30 reads (1.875 s) with data, then 10 more
    script = flow1 + [b""] * 40 + flow2  # ... separated by 40 idle reads (2.5 s)
    stop = threading.Event()
    port = ScriptedPort(script, clock, step, stop)
    out = tmp_path / "sync.tm1"
    calls = []  # (fake time, file size at the fsync, bytes the port had delivered)
    real_fsync = os.fsync

    def counting_fsync(fd):
        calls.append((clock[0], os.fstat(fd).st_size, port.delivered))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", counting_fsync)
    summary = record("loop://", out, open_port=lambda url, **kw: port, stop=stop, log=io.StringIO(),
                     fsync_interval=interval, status_interval=1e9)
    assert out.read_bytes() == b"".join(script) and summary.bytes == len(data[:40 * 150])
    assert calls, "no os.fsync at all"
    # every fsync covers every byte delivered before it (the write precedes it)
    assert all(size == delivered for _, size, delivered in calls), calls
    # durability bound: each byte read is fsynced within fsync_interval + one read
    for t_read, delivered, n in port.reads:
        if n:
            assert any(t >= t_read and size >= delivered and t - t_read <= interval + step + 1e-12
                       for t, size, _ in calls), (t_read, delivered, calls)
    # once per flushed interval: consecutive syncs while data flows are interval to interval + step apart
    t_flow1_end = port.reads[len(flow1) - 1][0]
    t_flow2_start = port.reads[len(flow1) + 40][0]
    periodic1 = [t for t, _, _ in calls if t <= t_flow1_end]
    assert len(periodic1) == 3, calls  # 1.875 s of flow, 0.5 s interval: at 0.5, 1.0, 1.5 s
    gaps = [b - a for a, b in zip([0.0] + periodic1, periodic1)]
    assert all(interval <= g <= interval + step for g in gaps), gaps
    # idle: only the one sync that the last bytes of the first flow were owed, none after it
    idle = [t for t, _, _ in calls if t_flow1_end < t < t_flow2_start]
    assert len(idle) == 1 and idle[0] - t_flow1_end <= interval + step, (idle, calls)
    # the stop: a final fsync after the last read covers the whole file
    t_last, size_last, _ = calls[-1]
    assert t_last > port.reads[-1][0] and size_last == summary.bytes
    # after an idle longer than the interval the first bytes are synced at once, then once per interval
    flow2_syncs = [t for t, _, _ in calls if t >= t_flow2_start]
    assert flow2_syncs[0] == t_flow2_start and flow2_syncs[1] - flow2_syncs[0] == interval, calls
    assert calls[-2][1] < size_last  # a tail that only the final fsync covers
    assert len(calls) == 3 + 1 + 2 + 1  # flow 1, owed in the idle, flow 2, stop


class ShortWriteFile:
    """A raw file whose write() takes at most 7 bytes per call, as os.write may do."""

    def __init__(self, fh):
        self.fh = fh

    def write(self, data):
        return self.fh.write(bytes(data[:7]))

    def __getattr__(self, name):
        return getattr(self.fh, name)


def test_short_writes_lose_nothing(tmp_path, monkeypatch):
    """An unbuffered file's write() may write fewer bytes than asked; the recorder must
    write the rest instead of dropping it."""
    import builtins

    import torchmap.readers.record as rec

    real_open = builtins.open
    monkeypatch.setattr(rec, "open", lambda *a, **kw: ShortWriteFile(real_open(*a, **kw)), raising=False)
    out = tmp_path / "short.tm1"
    port = serial.serial_for_url("loop://", timeout=0.05)
    data = telemetry(50, seed=10)
    stop = threading.Event()
    worker = threading.Thread(target=lambda: record("loop://", out, open_port=lambda url, **kw: port, stop=stop,
                                                    log=io.StringIO()), daemon=True)
    worker.start()
    try:
        port.write(data)
        wait_for(lambda: size(out) == len(data), what="all bytes on disk")
    finally:
        stop.set()
    worker.join(5.0)
    assert not worker.is_alive()
    assert out.read_bytes() == data
