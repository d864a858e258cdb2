"""TM1 wire format: exact round trips, every fault kind with exact counts, fuzzing."""

import numpy as np
import pytest

from torchmap.sim.faults import FaultSpec, inject_faults
from torchmap.readers.samples import RobotSamples
from torchmap.readers.telemetry import (BAD_LINE_KEYS, COUNT_KEYS, StreamParser, crc16, decode_bytes,
                                encode_header, encode_sample, encode_samples, quantize_time,
                                quantize_wheel_speed, read_recording, stream_samples)


def crc16_bitwise(data: bytes) -> int:
    """Independent CRC-16/CCITT-FALSE, bit by bit from the polynomial definition."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def line(payload: str) -> bytes:
    """A correctly checksummed line, built with the independent CRC."""
    return payload.encode() + b"*%04X\n" % crc16_bitwise(payload.encode())


def random_samples(rng, n, *, seq0=0, t0_ms=0, sensors=2, vscale=10):
    t_ms = t0_ms + np.cumsum(rng.integers(1, 200, size=n))
    return RobotSamples(
        seq=seq0 + np.arange(n), t=t_ms / 1000.0,
        wheel_speed=quantize_wheel_speed(rng.uniform(-30.0, 30.0, size=(n, 2)), vscale),
        ir_adc=rng.integers(0, 65536, size=(n, sensors)), mark=rng.random(n) < 0.1,
        meta={"vscale": vscale, "sensors": sensors, "world": "paper"})


def test_crc_matches_check_value_and_bitwise_definition():
    assert crc16(b"123456789") == 0x29B1  # the catalogued check value of CRC-16/CCITT-FALSE
    rng = np.random.default_rng(1)
    for n in (0, 1, 7, 43, 200):
        data = rng.integers(0, 256, size=n).astype(np.uint8).tobytes()
        assert crc16(data) == crc16_bitwise(data)


@pytest.mark.parametrize("seed,seq0,t0_ms,sensors,vscale", [
    (0, 0, 0, 2, 10), (1, 65500, 0, 2, 10),               # sequence number wraps
    (2, 100, 2**32 - 3000, 2, 10),                         # time wraps at 2**32 ms
    (3, 7, 123456, 1, 100), (4, 0, 5, 5, 1)])
def test_round_trip_is_exact(seed, seq0, t0_ms, sensors, vscale):
    rng = np.random.default_rng(seed)
    s = random_samples(rng, 400, seq0=seq0, t0_ms=t0_ms, sensors=sensors, vscale=vscale)
    d, counts = decode_bytes(encode_samples(s))
    assert d.equals(s)
    assert d.t.dtype == np.float64 and d.ir_adc.dtype == np.uint16
    assert d.meta["world"] == "paper" and d.meta["vscale"] == vscale and d.meta["header_seen"]
    assert counts["samples"] == 400 and counts["headers"] == 1
    assert sum(counts[k] for k in BAD_LINE_KEYS) == 0 and counts["lost"] == 0


def test_simulator_time_grid_and_speed_quantisation():
    k = np.arange(10000)
    t = (k * 50) / 1000.0  # the recommended way to build dt = 0.05 s timestamps
    assert np.array_equal(quantize_time(t), t)
    assert not np.array_equal(k * 0.05, t)  # k * 0.05 is off the millisecond grid
    v = np.random.default_rng(5).uniform(-30, 30, size=(1000, 2))
    q = quantize_wheel_speed(v)
    assert np.array_equal(quantize_wheel_speed(q), q)
    assert np.abs(q - v).max() <= 0.05 + 1e-12  # half of 1 mm/s, in cm/s
    s = RobotSamples(seq=k[:1000], t=t[:1000], wheel_speed=v, ir_adc=np.zeros((1000, 2)),
                     mark=np.zeros(1000, bool))
    d, _ = decode_bytes(encode_samples(s))  # off-grid speeds are rounded like quantize_*
    assert np.array_equal(d.wheel_speed, q)


def test_encode_sample_layout_and_half_even_rounding():
    got = encode_sample(70000, 1.2345, [12.25, -0.05], [4096, 65535], True)
    # 70000 mod 65536 = 4464; 1234.5 ms -> 1234 (half to even); 122.5 -> 122; -0.5 -> 0
    assert got == line("4464,1234,122,0,4096,65535,1")


@pytest.mark.parametrize("kwargs,name", [
    (dict(wheel_speed=[1.0]), "wheel_speed"), (dict(ir_adc=[70000, 1]), "ir_adc"),
    (dict(t=-1.0), "t"), (dict(vscale=0), "vscale")])
def test_encode_sample_rejects_bad_arguments(kwargs, name):
    args = dict(seq=1, t=0.0, wheel_speed=[0.0, 0.0], ir_adc=[1, 2], mark=False)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        encode_sample(**args)


def test_header_rejects_bad_meta_and_types_survive():
    with pytest.raises(ValueError, match="meta"):
        encode_header({"note": "two words"})
    p = StreamParser()
    p.feed(encode_header({"rate_hz": 25, "vref": 3.3, "run": "a-1"}))
    assert p.meta["rate_hz"] == 25 and p.meta["vref"] == 3.3 and p.meta["run"] == "a-1"
    assert p.counts["headers"] == 1


def counts_of(data: bytes, **kw) -> tuple[list, dict]:
    p = StreamParser(**kw)
    out = p.feed(data) + p.flush()
    return [s.seq for s in out], p.counts


def nonzero(counts):
    return {k: v for k, v in counts.items() if v and k not in ("lines", "samples")}


def test_every_bad_line_kind_is_counted_exactly():
    good = [line(f"{i},{50 * i},100,-100,1000,2000,0") for i in range(8)]
    bad_crc = bytearray(good[3])
    bad_crc[2] = ord("9")  # payload changed, checksum not
    stream = b"".join([
        good[0],
        b"\n",                                  # blank
        b"\r\n",                                # blank (CRLF)
        b"x" * 300 + b"\n",                     # overlong
        good[1],
        b"\xff\xfe" + good[2][2:],              # non_ascii (non-UTF-8 bytes)
        b"hello robot\n",                       # garbage
        good[2],
        b"3,150,100,-10",                       # truncated (cut short, then the next line)
        b"\n",
        bytes(bad_crc),                         # bad_checksum
        good[3],
        line("4,200,100,-100,1000,2000"),       # bad_format: a field missing
        line("4,200,100,-100,70000,2000,0"),    # bad_format: ADC out of range
        line("4,200,1e2,-100,1000,2000,0"),     # bad_format: not an integer
        line("#TM2 rate_hz=20"),                # bad_header: unknown version
        good[4].replace(b"\n", b"\r\n"),        # CRLF accepted
        good[5],
        b"5,250,100",                           # truncated by the end of data
    ])
    seqs, counts = counts_of(stream)
    assert seqs == [0, 1, 2, 3, 4, 5]
    assert nonzero(counts) == {"blank": 2, "overlong": 1, "non_ascii": 1, "garbage": 1,
                               "truncated": 2, "bad_checksum": 1, "bad_format": 3, "bad_header": 1}
    assert counts["lines"] == 18 and counts["samples"] == 6


def test_overlong_line_without_newline_is_discarded_once():
    junk = b"7" * 1000  # no terminator for a long time, arriving in pieces
    p = StreamParser()
    out = []
    for i in range(0, len(junk), 37):
        out += p.feed(junk[i:i + 37])
    out += p.feed(b"\n" + line("0,0,1,1,5,5,1")) + p.flush()
    assert [s.seq for s in out] == [0] and p.counts["overlong"] == 1 and p.bad_lines == 1


def sample_line(seq, t_ms, mark=0):
    return line(f"{seq % 65536},{t_ms % 2**32},10,20,300,400,{mark}")


def test_gaps_duplicates_reordering_and_late_lines():
    order = [0, 1, 2, 2, 4, 3, 5, 9, 10, 11, 12, 13, 14, 8, 15, 1]
    stream = b"".join(sample_line(i, 50 * i) for i in order)
    seqs, counts = counts_of(stream, reorder_window=4)
    # 3 arrives one late and is put back; 6-8 are given up when the window (4) overflows,
    # so 8 is late; the second 2 and the final 1 are duplicates.
    assert seqs == [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14, 15]
    assert nonzero(counts) == {"duplicate": 2, "reordered": 1, "late": 1, "gaps": 1, "lost": 3}


def test_without_reorder_window_anything_out_of_order_is_late():
    stream = b"".join(sample_line(i, 50 * i) for i in [0, 2, 1, 3])
    seqs, counts = counts_of(stream, reorder_window=0)
    assert seqs == [0, 2, 3] and counts["late"] == 1 and counts["lost"] == 1


def test_wraps_are_unwrapped():
    seqs_w = [65534, 65535, 0, 1]
    t_w = [2**32 - 60, 2**32 - 10, 40, 90]
    stream = b"".join(line(f"{s},{t},0,0,1,2,0") for s, t in zip(seqs_w, t_w))
    p = StreamParser()
    out = p.feed(stream) + p.flush()
    assert [s.seq for s in out] == [65534, 65535, 65536, 65537]
    assert [s.t_ms for s in out] == [2**32 - 60, 2**32 - 10, 2**32 + 40, 2**32 + 90]
    assert nonzero(p.counts) == {}


@pytest.mark.parametrize("before", [[500, 501, 502], [40000, 40001]])
def test_reboot_resyncs_to_increasing_numbers(before):
    # the robot restarts at seq 0, t 0 after its header: far behind (500) or, modulo
    # 65536, far ahead with time going back (40000)
    stream = b"".join(sample_line(i, 50 * i) for i in before)
    stream += encode_header({}) + b"".join(sample_line(i, 50 * i) for i in range(3))
    p = StreamParser()
    out = p.feed(stream) + p.flush()
    last = before[-1]
    assert [s.seq for s in out] == before + [last + 1, last + 2, last + 3]
    assert [s.t_ms for s in out] == [50 * i for i in before] + [50 * last + 50 * j for j in (1, 2, 3)]
    assert nonzero(p.counts) == {"headers": 1, "resync": 1}


def test_header_change_applies_to_later_lines():
    stream = (encode_header({"vscale": 10}) + line("0,0,15,-15,1,2,0")
              + encode_header({"vscale": 100}) + line("1,50,15,-15,1,2,0"))
    d, counts = decode_bytes(stream)
    np.testing.assert_array_equal(d.wheel_speed, [[1.5, -1.5], [0.15, -0.15]])
    assert counts["header_changed"] == 1 and counts["headers"] == 2


def test_no_header_uses_defaults_and_infers_sensors():
    d, counts = decode_bytes(line("0,0,15,-15,1,2,3,0") + line("1,50,15,-15,1,2,0"))
    assert d.n_sensors == 3 and len(d) == 1 and counts["bad_format"] == 1
    assert d.meta["header_seen"] is False and d.meta["vscale"] == 10


def test_chunking_does_not_matter():
    rng = np.random.default_rng(7)
    data = encode_samples(random_samples(rng, 200))
    bad, _ = inject_faults(data, FaultSpec(bit_flips=10, dropped_bytes=5, garbage_bursts=5), seed=7)
    whole = counts_of(bad)
    p = StreamParser()
    out, pos = [], 0
    while pos < len(bad):  # random chunk sizes, including single bytes
        step = int(rng.integers(1, 64))
        out += p.feed(bad[pos:pos + step])
        pos += step
    out += p.flush()
    assert [s.seq for s in out] == whole[0] and p.counts == whole[1]


def test_fuzz_random_bytes_never_raise():
    rng = np.random.default_rng(20221214)
    alphabet = np.frombuffer(b"0123456789,*-#\r\nABCDEF =TM", dtype=np.uint8)
    valid = encode_samples(random_samples(rng, 50))
    for trial in range(3000):
        n = int(rng.integers(0, 200))
        if trial % 3 == 0:
            data = rng.integers(0, 256, size=n).astype(np.uint8).tobytes()
        elif trial % 3 == 1:  # protocol-like characters: reach the deeper branches
            data = rng.choice(alphabet, size=n).tobytes()
        else:  # valid lines spliced with random bytes
            cut = int(rng.integers(0, len(valid)))
            data = valid[:cut] + rng.integers(0, 256, size=n).astype(np.uint8).tobytes() + valid[cut:]
        p = StreamParser()
        out = p.feed(data) + p.flush()
        assert set(p.counts) == set(COUNT_KEYS)
        assert p.counts["samples"] == len(out)
        assert all(b > a for a, b in zip([s.seq for s in out], [s.seq for s in out][1:]))


def segment_oracle(clean: bytes, corrupted: bytes):
    """Byte-level truth: a corrupted-stream segment is a sample iff it equals an original line."""
    originals = {seg: i for i, seg in enumerate(clean.split(b"\n")[1:-1])}  # sample lines only
    *segs, tail = corrupted.split(b"\n")
    survivors = sorted(originals[s] for s in segs if s in originals)
    bad = sum(1 for s in segs[1:] if s and s not in originals) + (1 if tail else 0)
    return survivors, bad


@pytest.mark.parametrize("seed", [11, 12, 13, 14])
def test_injected_faults_match_parser_counts(seed):
    rng = np.random.default_rng(seed)
    s = random_samples(rng, 1500)
    clean = encode_samples(s)
    header_len = clean.index(b"\n") + 1
    spec = FaultSpec(bit_flips=25, dropped_bytes=15, garbage_bursts=8, skip_first=header_len)
    bad, log = inject_faults(clean, spec, seed=seed)
    assert log.flip_offsets.size == 25 and log.drop_offsets.size == 15 and len(log.burst_bytes) == 8
    d, counts = decode_bytes(bad)
    survivors, n_bad = segment_oracle(clean, bad)
    assert d.seq.tolist() == survivors
    assert counts["lost"] == (survivors[-1] - survivors[0] + 1) - len(survivors)
    assert sum(counts[k] for k in BAD_LINE_KEYS) == n_bad
    assert counts["duplicate"] == counts["late"] == counts["resync"] == 0
    keep = np.isin(s.seq, survivors)
    assert d.equals(s.take(keep))


def test_read_recording(tmp_path):
    s = random_samples(np.random.default_rng(3), 100)
    path = tmp_path / "run.tm1"
    path.write_bytes(encode_samples(s))
    d, counts = read_recording(path)
    assert d.equals(s) and counts["samples"] == 100


class FakePort:
    def __init__(self):
        self.chunks = []
        self.closed = False

    def write(self, data):
        self.chunks.append(bytes(data))

    def flush(self):
        pass

    def close(self):
        self.closed = True


def test_stream_samples_paces_lines_and_logs_faults():
    s = random_samples(np.random.default_rng(4), 300)
    s.t = np.arange(300) * 50 / 1000.0
    port, sleeps = FakePort(), []
    clock = {"now": 0.0}

    def fake_sleep(x):
        sleeps.append(x)
        clock["now"] += x

    import torchmap.readers.telemetry as tel
    real_monotonic = tel.time.monotonic
    tel.time.monotonic = lambda: clock["now"]
    try:
        log = stream_samples(s, "fake://", rate_factor=2.0, open_port=lambda url, **kw: port,
                             sleep=fake_sleep, header_every_s=5.0,
                             faults=FaultSpec(bit_flips=10), seed=9)
    finally:
        tel.time.monotonic = real_monotonic
    assert port.closed
    np.testing.assert_allclose(np.sum(sleeps), (s.t[-1] - s.t[0]) / 2.0, rtol=0.0, atol=1e-9)
    data = b"".join(port.chunks)
    assert data.count(encode_header(dict(s.meta))) == 3  # at t = 0, 5, 10 s
    d, counts = decode_bytes(data)
    assert counts["headers"] == 3 and counts["header_changed"] == 0
    assert log.flip_offsets.size == 10 and len(d) >= 300 - 10
    assert d.equals(s.take(np.isin(s.seq, d.seq)))
