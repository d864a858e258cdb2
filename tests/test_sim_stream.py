"""``python -m torchmap.sim``: simulated telemetry through a real pseudo-terminal and a TCP
socket into ``python -m torchmap.record``, decoded back exactly; injected faults against the
parser's counts (oracles: the injection log's byte offsets and a byte-level split of the
recording); a missed mark in the loop report; and the fit from a recording against the
direct simulated run.

The "robot" side runs ``torchmap.sim.__main__.main`` in this process (the same code as
``python -m torchmap.sim``, without a second torch import; one test runs the real module in
a subprocess); the recorder is always a subprocess on the receiving end.
"""

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmap
from torchmap.readers.loops import split_loops
from torchmap.poses.motion import rollout
from torchmap.readers.samples import RobotSamples
from torchmap.sim import SimParams, World, simulate
from torchmap.sim.__main__ import FAULT_KEYS, main as sim_main, parse_faults
from torchmap.readers.telemetry import (BAD_LINE_KEYS, decode_bytes, encode_samples, quantize_time,
                                quantize_wheel_speed, read_recording)

import waiting  # tests/waiting.py

SMALL = Path(torchmap.__file__).parent / "configs" / "small.toml"  # paper world, seed 1, sim defaults
RATE = 200.0  # stream 200x faster than real time: 3 loops of ~13 s each take ~0.2 s


# --------------------------------------------------------------------------------------
# Exact replay of the simulator's samples
# --------------------------------------------------------------------------------------
def test_simulated_samples_are_on_the_wire_grid_and_replay_exactly():
    run = simulate(World.paper(), loops=2, seed=3)
    s = run.samples
    assert np.array_equal(s.t, (np.arange(len(s)) * 50) / 1000.0)  # whole ms, integers divided once
    assert np.array_equal(quantize_time(s.t), s.t)
    assert np.array_equal(quantize_wheel_speed(s.wheel_speed, 10), s.wheel_speed)  # whole mm/s
    assert len(np.unique(s.wheel_speed)) > 20  # the controller really steers (not a constant speed)
    assert s.ir_adc.dtype == np.uint16 and s.meta["vscale"] == 10 and s.meta["rate_hz"] == 20
    decoded, counts = decode_bytes(encode_samples(s))
    assert decoded.equals(s)
    assert counts["samples"] == len(s) and sum(counts[k] for k in BAD_LINE_KEYS) == 0

    # A finer wire grid is honoured too (0.1 mm/s), and the odd period 30 ms stays on the ms grid.
    fine = simulate(World.paper(), loops=1, seed=3, vscale=100, dt=0.03).samples
    assert np.array_equal(np.round(fine.wheel_speed * 100) / 100, fine.wheel_speed)
    assert not np.array_equal(quantize_wheel_speed(fine.wheel_speed, 10), fine.wheel_speed)
    assert np.array_equal(fine.t, (np.arange(len(fine)) * 30) / 1000.0)
    assert decode_bytes(encode_samples(fine))[0].equals(fine)
    with pytest.raises(ValueError, match="dt"):
        SimParams(dt=0.0505)  # not a whole number of milliseconds
    with pytest.raises(ValueError, match="vscale"):
        SimParams(vscale=0)


def test_robot_executes_the_quantised_commands_it_sends():
    quiet = simulate(World.paper(), loops=1, seed=2, motion_noise=(0.0, 0.0, 0.0))
    p, s = quiet.params, quiet.samples
    start = torch.from_numpy(quiet.truth.poses[0])
    truth = torch.from_numpy(quiet.truth.poses)
    sent = torch.from_numpy(s.wheel_speed[:-1])  # (K, 2) what the wire carries
    torch.testing.assert_close(rollout(start, sent, p.dt, p.wheel_base), truth, rtol=0.0, atol=1e-9)
    # Half a wire step off (what unquantised commands would be at worst) is visibly different.
    off = rollout(start, sent + 0.05, p.dt, p.wheel_base)
    assert (off - truth).abs().max() > 1e-3


# --------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------
def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        sim_main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--port", "--write", "--config", "--set", "--rate-factor", "--loops", "--seed", "--faults",
                   "--fault-seed", "--fault-log", "--out-samples", "--header-every", "--baud", "--overwrite"):
        assert option in text, option
    for key in FAULT_KEYS:
        assert key in text, key
    from torchmap.sim.__main__ import _parser
    assert all(a.help for a in _parser()._actions), "an option without help text"


def test_parse_faults_and_bad_options(tmp_path, capsys):
    assert parse_faults("bit_flips=3, missed_marks=1") == {"bit_flips": 3, "dropped_bytes": 0,
                                                           "garbage_bursts": 0, "missed_marks": 1}
    assert parse_faults("") == {k: 0 for k in FAULT_KEYS}
    for bad, word in (("bitflips=3", "bitflips"), ("bit_flips=-1", "bit_flips"), ("bit_flips=2,bit_flips=3", "twice"),
                      ("dropped_bytes", "dropped_bytes")):
        with pytest.raises(ValueError, match=word):
            parse_faults(bad)
    with pytest.raises(SystemExit) as exc:
        sim_main(["--write", str(tmp_path / "x.tm1"), "--faults", "bogus=1"])
    assert exc.value.code == 2 and "bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one destination, not both
        sim_main(["--write", str(tmp_path / "x.tm1"), "--port", "loop://"])
    assert sim_main(["--write", str(tmp_path / "x.tm1"), "--set", "sim.nope=1"]) == 2
    assert "sim.nope" in capsys.readouterr().err
    existing = tmp_path / "exists.tm1"
    existing.write_bytes(b"keep")
    assert sim_main(["--write", str(existing), "--config", str(SMALL), "--loops", "2"]) == 2
    assert existing.read_bytes() == b"keep" and "overwrite" in capsys.readouterr().err
    missing = tmp_path / "no-such-tty"
    assert sim_main(["--port", str(missing), "--config", str(SMALL), "--loops", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("torchmap.sim: error: cannot open") and "Traceback" not in "".join(err)


def test_write_file_with_faults_is_what_the_log_says(tmp_path):
    out, flog, npz = tmp_path / "w.tm1", tmp_path / "faults.json", tmp_path / "sent.npz"
    args = ["--write", str(out), "--config", str(SMALL), "--loops", "2", "--seed", "5", "--header-every", "0",
            "--faults", "bit_flips=4,dropped_bytes=3,garbage_bursts=2", "--fault-seed", "3",
            "--fault-log", str(flog), "--out-samples", str(npz)]
    assert sim_main(args) == 0
    log = json.loads(flog.read_text())
    sent = load_sent(npz)
    assert sent.equals(simulate(World.paper(), loops=2, seed=5).samples)  # no missed marks asked
    assert log["injected_counts"] == {"bit_flips": 4, "dropped_bytes": 3, "garbage_bursts": 2, "missed_marks": 0}
    data = out.read_bytes()
    assert log["bytes_sent"] == len(data)
    check_faults_against_oracles(data, sent, log)
    first = data
    out.unlink()
    assert sim_main(args) == 0 and out.read_bytes() == first  # seeded: the same bytes again


# --------------------------------------------------------------------------------------
# Transports: two joined pseudo-terminals, and a TCP relay
# --------------------------------------------------------------------------------------
class PtyBridge:
    """Two pseudo-terminals joined master to master (like ``socat pty pty``): bytes written to
    ``sender_path`` come out of ``receiver_path``. Both slaves are raw (no newline mapping)."""

    def __init__(self) -> None:
        self.m1, self.s1 = os.openpty()
        self.m2, self.s2 = os.openpty()
        for fd in (self.s1, self.s2):
            tty.setraw(fd)
        self.sender_path, self.receiver_path = os.ttyname(self.s1), os.ttyname(self.s2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.m1], [], [], 0.05)
            if ready:
                os.write(self.m2, os.read(self.m1, 65536))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for fd in (self.m1, self.s1, self.m2, self.s2):
            os.close(fd)


class SocketRelay:
    """TCP on 127.0.0.1: the recorder connects to ``receiver_url``, the sender to ``sender_url``;
    bytes flow sender -> recorder. The recorder's connection stays open after the sender's ends."""

    def __init__(self) -> None:
        self._rx = socket.create_server(("127.0.0.1", 0))
        self._tx = socket.create_server(("127.0.0.1", 0))
        self.receiver_url = f"socket://127.0.0.1:{self._rx.getsockname()[1]}"
        self.sender_url = f"socket://127.0.0.1:{self._tx.getsockname()[1]}"
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        for listener in (self._rx, self._tx):
            listener.settimeout(20.0)
        rx, _ = self._rx.accept()
        tx, _ = self._tx.accept()
        self._conns += [rx, tx]
        for conn in (rx, tx):  # no blocking read or write without an end
            conn.settimeout(20.0)
        while data := tx.recv(65536):
            rx.sendall(data)

    def close(self) -> None:
        self._thread.join(5.0)
        for s in self._conns + [self._rx, self._tx]:
            s.close()


def wait_for(predicate, timeout=15.0, what="condition"):
    waiting.wait_for(predicate, timeout, what)


def size(path: Path) -> int:
    return path.stat().st_size if path.exists() else -1


def start_recorder(port: str, out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "torchmap.record", "--port", port, "--out", str(out)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:  # printed once the port is open
        first = waiting.readline(proc.stderr, 30.0, "the recorder's first line")
    except AssertionError:
        proc.kill()
        proc.communicate(timeout=10)
        raise
    assert "recording" in first, first
    return proc


def stop_recorder(proc: subprocess.Popen, out: Path, n_bytes: int) -> None:
    wait_for(lambda: size(out) == n_bytes, what=f"{n_bytes} bytes on disk")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "stopped" in err and "Traceback" not in err, err


def load_sent(path: Path) -> RobotSamples:
    with np.load(path) as z:
        return RobotSamples(seq=z["seq"], t=z["t"], wheel_speed=z["wheel_speed"], ir_adc=z["ir_adc"],
                            mark=z["mark"])


# --------------------------------------------------------------------------------------
# Oracles for faults
# --------------------------------------------------------------------------------------
def survivors_from_log(clean_body: bytes, seqs: np.ndarray, log: dict) -> list[int]:
    """Sequence numbers of the sample lines a parser can still read, from the injection log.

    Line i spans bytes [start_i, end_i) of the clean stream, its ``\\n`` at end_i - 1. It
    survives when none of its bytes was flipped or dropped, no burst went in before one of its
    bytes, and the previous line's ``\\n`` is intact (else the two lines splice into one).
    (A burst that ends in ``\\n`` just before a line would leave it readable; the seeds here
    have none, and the byte-level oracle, which compares with it, would catch one.)
    """
    ends = np.cumsum([len(x) for x in clean_body.splitlines(keepends=True)])  # (N,) end_i
    inj = log["injected"]
    touched = np.array([f["offset"] for f in inj["bit_flips"]] + inj["dropped_bytes"], dtype=np.int64)
    bursts = np.array([b["offset"] for b in inj["garbage_bursts"]], dtype=np.int64)
    bursts = bursts[bursts < ends[-1]]  # a burst after the last byte corrupts no line
    bad = np.zeros(len(ends), dtype=bool)
    bad[np.searchsorted(ends, touched, side="right")] = True  # the line holding each byte
    bad[np.searchsorted(ends, bursts, side="right")] = True
    newline_broken = np.isin(ends - 1, touched)  # line i's own '\n' flipped or dropped
    bad[1:] |= newline_broken[:-1]
    return seqs[~bad].tolist()


def segment_oracle(data: bytes, clean_body: bytes, seqs: np.ndarray) -> tuple[list[int], int]:
    """Byte-level truth on the received bytes: a segment between ``\\n`` is a sample iff it is a
    clean sample line, a header iff it starts with ``#TM1`` and equals the first header; every
    other non-empty segment (and an unterminated tail) is one bad line."""
    originals = {seg: int(q) for seg, q in zip(clean_body.split(b"\n")[:-1], seqs)}
    *segs, tail = data.split(b"\n")
    header = segs[0]
    assert header.startswith(b"#TM1 ")
    survivors = sorted(originals[s] for s in segs if s in originals)
    bad = sum(1 for s in segs if s and s not in originals and s != header) + (1 if tail else 0)
    return survivors, bad


def check_faults_against_oracles(data: bytes, sent: RobotSamples, log: dict) -> dict:
    """The parser's output and counts against both oracles; returns the parser counts."""
    clean_body = encode_samples(sent, header=False)
    inj = log["injected"]
    header_len = data.index(b"\n") + 1
    # The log accounts for every byte: drops removed, bursts added (header sent once, clean).
    assert len(data) - header_len == (len(clean_body) - len(inj["dropped_bytes"])
                                      + sum(b["length"] for b in inj["garbage_bursts"]))
    decoded, counts = decode_bytes(data)
    from_log = survivors_from_log(clean_body, sent.seq, log)
    from_bytes, n_bad = segment_oracle(data, clean_body, sent.seq)
    assert from_log == from_bytes
    assert decoded.seq.tolist() == from_log
    assert decoded.equals(sent.take(np.isin(sent.seq, from_log)))
    assert sum(counts[k] for k in BAD_LINE_KEYS) == n_bad > 0
    span = from_log[-1] - from_log[0] + 1
    assert counts["lost"] == span - len(from_log) > 0
    assert counts["duplicate"] == counts["late"] == counts["resync"] == counts["reordered"] == 0
    return counts


# --------------------------------------------------------------------------------------
# stream -> record -> read_recording
# --------------------------------------------------------------------------------------
FAULTS = "bit_flips=6,dropped_bytes=4,garbage_bursts=3,missed_marks=1"


@pytest.mark.parametrize("transport,faults,loops,seed,fault_seed", [
    ("pty", "", 3, 4, 0),
    ("socket", "", 3, 6, 0),
    ("socket", FAULTS, 4, 8, 1),  # fault seed 1: the missed mark is an inner one (seq 527 of 0..1053)
])
def test_stream_record_read_back(tmp_path, transport, faults, loops, seed, fault_seed):
    out, flog, npz = tmp_path / "rec.tm1", tmp_path / "faults.json", tmp_path / "sent.npz"
    bridge = PtyBridge() if transport == "pty" else SocketRelay()
    try:
        receiver = bridge.receiver_path if transport == "pty" else bridge.receiver_url
        sender = bridge.sender_path if transport == "pty" else bridge.sender_url
        recorder = start_recorder(receiver, out)
        args = ["--port", sender, "--config", str(SMALL), "--loops", str(loops), "--seed", str(seed),
                "--rate-factor", str(RATE), "--fault-log", str(flog), "--out-samples", str(npz),
                "--fault-seed", str(fault_seed)]
        if faults:
            args += ["--faults", faults, "--header-every", "0"]
        if transport == "pty":  # the real entry point, as a user runs it, once
            done = subprocess.run([sys.executable, "-m", "torchmap.sim", *args], capture_output=True,
                                  text=True, timeout=60)
            assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
            assert "sent" in done.stderr
        else:
            assert sim_main(args) == 0
        log = json.loads(flog.read_text())
        stop_recorder(recorder, out, log["bytes_sent"])
    finally:
        bridge.close()

    clean = simulate(World.paper(), loops=loops, seed=seed).samples  # what a default config simulates
    sent = load_sent(npz)
    recorded, counts = read_recording(out)
    assert log["samples"] == len(clean) and recorded.meta["header_seen"]
    if not faults:
        assert sent.equals(clean)
        assert recorded.equals(clean)  # exact arrays: seq, t, wheel speeds, ADC, marks
        assert counts["samples"] == len(clean) and counts["lost"] == 0
        assert sum(counts[k] for k in BAD_LINE_KEYS) == 0 and counts["headers"] >= 2  # repeated every 10 s
        assert len(split_loops(recorded)[0]) == loops
        return

    # Faults: the marks the robot missed, then what the link did to the bytes.
    missed = log["injected"]["missed_marks"]
    assert len(missed) == 1 and log["injected_counts"]["bit_flips"] == 6
    expected_sent = clean.take(slice(None))
    expected_sent.mark = np.where(np.isin(clean.seq, missed), False, clean.mark)
    assert clean.mark[np.isin(clean.seq, missed)].all() and sent.equals(expected_sent)
    counts = check_faults_against_oracles(out.read_bytes(), sent, log)
    assert counts == read_recording(out)[1]
    # The missed mark joins two loops into one twice as long: dropped and reported as such.
    marks = clean.seq[clean.mark]
    assert marks[0] < missed[0] < marks[-1], "the missed mark must be inside the run (pick another seed)"
    loops_kept, report = split_loops(recorded)
    hit = [d for d in report.decisions if d.get("reason") == "missed_mark"
           and d["start_seq"] < missed[0] < d["end_seq"]]
    assert len(hit) == 1 and hit[0]["action"] == "dropped" and hit[0]["missed_marks"] == 1
    assert report.summary["dropped_by_reason"]["missed_mark"] >= 1
    assert len(loops_kept) <= loops - 2  # the joined pair is gone (byte faults may cost more)


# --------------------------------------------------------------------------------------
# torchmap.fit from a recording
# --------------------------------------------------------------------------------------
# small.toml cut down to seconds: 2 loops, a 3 cm grid (720 cells), 2 short EM iterations.
# The sim CLI and the fit CLI take the same overrides, so they describe the same run.
FIT_SETS = ["--set", "run.loops=2", "--set", "run.threads=1", "--set", "fit.max_iter=2",
            "--set", "fit.em_mstep_max_iter=5", "--set", "grid.from_world=false",
            "--set", "grid.resolution=3.0", "--set", "grid.shape=[24, 30]"]


def fit(out: Path, *extra: str) -> dict:
    from torchmap.cli.fit import main as fit_main

    assert fit_main(["--config", str(SMALL), "--out", str(out), "--quiet", "--set", "run.figures=false",
                     *FIT_SETS, *extra]) == 0
    return json.loads((out / "report.json").read_text())


def without_timings(obj):
    """A JSON value with every key that holds a timing removed (they differ run to run)."""
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if "timing" not in k}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def direct_fit(tmp_path_factory):
    out = tmp_path_factory.mktemp("direct")
    return out, fit(out)


def test_fit_from_a_clean_recording_equals_the_direct_run(tmp_path, direct_fit):
    direct_out, direct_report = direct_fit
    rec = tmp_path / "clean.tm1"
    assert sim_main(["--write", str(rec), "--config", str(SMALL), *FIT_SETS]) == 0
    report = fit(tmp_path / "replay", "--telemetry", str(rec))
    with np.load(direct_out / "map.npz") as a, np.load(tmp_path / "replay" / "map.npz") as b:
        assert set(a.files) - set(b.files) == {"truth_labels", "pose_true_xy", "identifiable"}  # no truth without the simulator
        assert set(b.files) <= set(a.files)
        for key in b.files:
            if key in ("meta", "history"):  # JSON text holding timings
                assert without_timings(json.loads(str(a[key]))) == without_timings(json.loads(str(b[key]))), key
            else:
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key
        assert b["observed"].any() and np.isfinite(b["logit_a11"]).all()
    counts = report["telemetry_counts"]
    assert counts["samples"] == read_recording(rec)[1]["samples"] > 500
    assert counts["lost"] == 0 and sum(counts[k] for k in BAD_LINE_KEYS) == 0
    assert report["loop_report"] == direct_report["loop_report"]
    assert report["extra"]["reading_counts"] == direct_report["extra"]["reading_counts"]


def test_fit_from_a_faulty_recording_reports_the_loss(tmp_path, direct_fit):
    direct_out, direct_report = direct_fit
    rec = tmp_path / "faulty.tm1"
    assert sim_main(["--write", str(rec), "--config", str(SMALL), *FIT_SETS, "--faults",
                     "bit_flips=3,dropped_bytes=2,garbage_bursts=1", "--fault-seed", "4"]) == 0
    report = fit(tmp_path / "faulty", "--telemetry", str(rec))
    counts = report["telemetry_counts"]
    assert counts == read_recording(rec)[1]  # the parser's counts, unchanged, in the report
    assert sum(counts[k] for k in BAD_LINE_KEYS) > 0 and counts["lost"] > 0
    n_sent = len(simulate(World.paper(), loops=2, seed=1).samples)  # small.toml: seed 1
    assert counts["samples"] + counts["lost"] == n_sent  # (first and last lines survived this seed)
    loops = report["loop_report"]
    assert loops["kept"] == 2 and loops["lost_in_kept_loops"] == counts["lost"]
    with np.load(direct_out / "map.npz") as a, np.load(tmp_path / "faulty" / "map.npz") as b:
        assert not np.array_equal(a["logit_a11"], b["logit_a11"])  # the lost samples changed the poses


def test_write_overwrite_replaces_an_existing_file(tmp_path, capsys):
    """--overwrite lets --write replace a file, with exactly the bytes a fresh write gives."""
    fresh, existing = tmp_path / "fresh.tm1", tmp_path / "existing.tm1"
    args = ["--config", str(SMALL), "--loops", "2", "--seed", "3"]
    assert sim_main(["--write", str(fresh), *args]) == 0
    existing.write_bytes(b"an older, longer recording " * 1000)
    assert sim_main(["--write", str(existing), *args]) == 2  # refused without --overwrite
    assert existing.read_bytes().startswith(b"an older")
    assert sim_main(["--write", str(existing), *args, "--overwrite"]) == 0
    assert existing.read_bytes() == fresh.read_bytes()  # replaced, not appended to or merged
    assert read_recording(existing)[1]["samples"] == len(simulate(World.paper(), loops=2, seed=3).samples)
