"""The recorder: byte-exact over loop:// and a real pty, signals, overwrite, reconnect."""

import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import serial

from torchmap.record import RecorderError, main, record
from torchmap.samples import RobotSamples
from torchmap.telemetry import encode_samples, quantize_wheel_speed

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
        "loop://", out, open_port=lambda url, **kw: port, stop=stop, log=log, status_interval=0.0)))
    worker.start()
    for i in range(0, len(data), 97):  # arriving in pieces
        port.write(data[i:i + 97])
    wait_for(lambda: size(out) == len(data), what="all bytes on disk")
    stop.set()
    worker.join(5.0)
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
    first = proc.stderr.readline()  # "recording ..." once the port is open and configured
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


def test_sigkill_loses_no_line_complete_a_second_before(tmp_path, pty_pair):
    master, path = pty_pair
    out = tmp_path / "kill.tm1"
    proc = start_on_pty(path, out)
    data = telemetry(400, seed=4)
    os.write(master, data[:len(data) // 2])
    time.sleep(0.3)
    os.write(master, data[len(data) // 2:])
    time.sleep(1.2)  # every line is now complete for more than a second
    proc.kill()
    proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert out.read_bytes() == data


def serve_once(listener, payload, served):
    conn, _ = listener.accept()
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
    threading.Thread(target=serve_once, args=(listener, first, served), daemon=True).start()
    out, stop, log, result = tmp_path / "sock.tm1", threading.Event(), io.StringIO(), {}
    worker = threading.Thread(target=lambda: result.update(s=record(
        f"socket://127.0.0.1:{port}", out, stop=stop, log=log, backoff_initial=0.05,
        backoff_max=0.2)))
    worker.start()
    wait_for(lambda: "reconnect attempt" in log.getvalue(), what="a failed reconnect attempt")
    assert served.is_set() and size(out) == len(first)
    served.clear()
    threading.Thread(target=serve_once, args=(listen(port), second, served), daemon=True).start()
    wait_for(lambda: size(out) == len(first) + len(second), what="the second connection's bytes")
    stop.set()
    worker.join(5.0)
    assert out.read_bytes() == first + second
    text = log.getvalue()
    assert "lost" in text and "reconnected" in text
    assert result["s"].reconnects >= 1 and result["s"].counts["samples"] == 160
