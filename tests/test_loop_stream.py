"""LoopStream: loops handed out as their marks arrive equal the batch splitter's loops."""

from __future__ import annotations

import numpy as np
import pytest

from torchmap.readers.loop_stream import LoopStream
from torchmap.readers.loops import split_loops
from torchmap.readers.samples import RobotSamples


def _samples(marks, n, *, seed=0, drop=()):
    """n samples at 20 Hz with the mark flag at the given sample indices (and samples ``drop`` lost)."""
    rng = np.random.default_rng(seed)
    keep = np.setdiff1d(np.arange(n), np.asarray(drop, dtype=np.int64))
    mark = np.zeros(n, dtype=bool)
    mark[list(marks)] = True
    return RobotSamples(seq=keep, t=keep * 0.05, wheel_speed=rng.normal(10.0, 1.0, (n, 2))[keep],
                        ir_adc=rng.integers(0, 65536, (n, 2))[keep], mark=mark[keep], meta={"rate_hz": 20})


def _stream(samples, sizes, **kw):
    stream, out, a, k = LoopStream(**kw), [], 0, 0
    while a < len(samples):
        b = min(len(samples), a + sizes[k % len(sizes)])
        out += stream.feed(samples.take(slice(a, b)))
        a, k = b, k + 1
    return stream, out + stream.finish()


def _same(a, b):
    assert [lp.index for lp in a] == list(range(len(a)))
    assert [(lp.start_seq, lp.end_seq) for lp in a] == [(lp.start_seq, lp.end_seq) for lp in b]
    for x, y in zip(a, b):
        assert x.samples.equals(y.samples)
        np.testing.assert_array_equal(x.controls, y.controls)
        np.testing.assert_array_equal(x.dt, y.dt)
        np.testing.assert_array_equal(x.readings, y.readings)
        assert x.lost == y.lost


@pytest.mark.parametrize("sizes", [[1], [7], [3, 50, 1, 200], [10_000]])
def test_clean_run_any_chunking_gives_the_batch_loops(sizes):
    marks = [5 + 100 * k for k in range(8)] + [5 + 100 * 3 + 2]  # one double detection (merged)
    s = _samples(sorted(marks), 760, seed=1, drop=(150, 151, 420))
    batch, _ = split_loops(s)
    _, live = _stream(s, sizes)
    assert len(batch) == 7
    _same(live, batch)


def test_a_false_mark_waits_for_the_next_one_and_is_merged_as_in_batch():
    marks = [0, 100, 200, 250, 300, 400]  # 250: a false detection inside the loop 200 -> 300
    s = _samples(marks, 420, seed=2)
    batch, report = split_loops(s)
    assert any(d.get("reason") == "spurious_mark" for d in report.decisions)
    stream = LoopStream()
    handed = []
    for a in range(0, len(s), 10):
        new = stream.feed(s.take(slice(a, a + 10)))
        handed.append((a + 10, [(lp.start_seq, lp.end_seq) for lp in new]))
    # the loop 200 -> 250 is short: held back at 250, then the loop 200 -> 300 is handed out at 300
    at = {end: loops for end, loops in handed if loops}
    assert at == {110: [(0, 100)], 210: [(100, 200)], 310: [(200, 300)], 410: [(300, 400)]}
    _same(stream.loops + stream.finish(), batch)


def test_each_loop_is_handed_out_when_its_closing_mark_arrives():
    marks = [0, 100, 200, 300]
    s = _samples(marks, 310)
    stream = LoopStream()
    assert stream.feed(s.take(slice(0, 100))) == []
    got = stream.feed(s.take(slice(100, 101)))  # the closing mark of loop 0
    assert [(lp.start_seq, lp.end_seq) for lp in got] == [(0, 100)]
    assert stream.feed(s.take(slice(101, 200))) == []
    assert [(lp.index, lp.end_seq) for lp in stream.feed(s.take(slice(200, 310)))] == [(1, 200), (2, 300)]
    assert stream.finish() == []


def test_a_short_last_loop_is_handed_out_at_the_end():
    marks = [0, 100, 200, 260]  # the last loop is short: it waits for a mark that never comes
    s = _samples(marks, 270)
    stream, live = _stream(s, [30])
    batch, _ = split_loops(s)
    _same(live, batch)
    assert live[-1].end_seq == 260


def test_max_loops_stops_the_stream():
    s = _samples([0, 100, 200, 300, 400], 410)
    stream, live = _stream(s, [25], max_loops=2)
    assert [(lp.start_seq, lp.end_seq) for lp in live] == [(0, 100), (100, 200)]
    assert stream.full and stream.feed(s.take(slice(0, 1))) == []


def test_bad_input_is_named():
    s = _samples([0, 100], 120)
    stream = LoopStream()
    stream.feed(s.take(slice(0, 60)))
    with pytest.raises(ValueError, match="follow the earlier"):
        stream.feed(s.take(slice(30, 80)))
    with pytest.raises(ValueError, match="RobotSamples"):
        stream.feed([1, 2, 3])
    with pytest.raises(ValueError, match="max_loops"):
        LoopStream(max_loops=0)


def test_split_loops_takes_the_typical_span_from_the_caller():
    s = _samples([0, 100, 150], 160)  # 100 then 50: alone, the median is 75 and both loops are kept
    assert [(lp.start_seq, lp.end_seq) for lp in split_loops(s)[0]] == [(0, 100), (100, 150)]
    # against a typical span of 200 the mark at 100 is a false one (0 -> 150 is one loop of 150 <= 240)
    assert [(lp.start_seq, lp.end_seq) for lp in split_loops(s, median=200.0)[0]] == [(0, 150)]
    # and against 400 that loop is too short (< 0.5 x 400)
    assert split_loops(s, median=400.0)[0] == []
    with pytest.raises(ValueError, match="median"):
        split_loops(s, median=0.0)
