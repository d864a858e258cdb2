"""Loop splitting at marks: clean, double, missed and spurious marks, sequence gaps."""

import json

import numpy as np
import pytest

from torchmap.sim.faults import miss_marks
from torchmap.readers.loops import split_loops
from torchmap.readers.samples import RobotSamples
from torchmap.readers.telemetry import decode_bytes, encode_samples, quantize_wheel_speed

L = 100  # steps per loop
DT_MS = 50


def track(n_loops=6, *, lead=30, tail=20, seed=0):
    """Marks every L samples after ``lead`` samples; ``tail`` samples after the last mark."""
    rng = np.random.default_rng(seed)
    n = lead + n_loops * L + 1 + tail
    mark = np.zeros(n, bool)
    mark[lead + L * np.arange(n_loops + 1)] = True
    return RobotSamples(seq=np.arange(n), t=(np.arange(n) * DT_MS) / 1000.0,
                        wheel_speed=quantize_wheel_speed(rng.uniform(5, 20, size=(n, 2))),
                        ir_adc=rng.integers(0, 65536, size=(n, 2)), mark=mark)


def reasons(report):
    return [(d["start_seq"], d["action"], d["reason"]) for d in report.decisions if "candidate" in d]


def test_clean_loops_and_their_arrays():
    s = track(6, lead=30, tail=20)
    loops, report = split_loops(s)
    assert len(loops) == 6
    for i, lp in enumerate(loops):
        a = 30 + i * L  # first sample index of loop i, by construction
        assert lp.index == i and lp.n_steps == L and lp.lost == 0
        assert lp.samples.mark[0] and lp.samples.mark[-1] and not lp.samples.mark[1:-1].any()
        np.testing.assert_array_equal(lp.controls, s.wheel_speed[a:a + L])
        np.testing.assert_array_equal(lp.readings, s.ir_adc[a:a + L + 1])
        np.testing.assert_allclose(lp.dt, np.full(L, DT_MS / 1000.0), rtol=0.0, atol=1e-12)
    summary = report.summary
    assert summary["samples_before_first_mark"] == 30 and summary["samples_after_last_mark"] == 20
    assert summary["kept"] == 6 and summary["dropped"] == 0 and summary["median_span"] == L
    json.dumps(report.to_dict())  # JSON-able


def test_double_detection_collapses_to_the_first_mark():
    s = track(4)
    s.mark[[30 + L + 1, 30 + L + 2, 30 + 3 * L + 9]] = True  # held mark, and a late re-detection
    loops, report = split_loops(s, merge_steps=10)
    assert [lp.start_seq for lp in loops] == [30, 130, 230, 330]
    assert [lp.n_steps for lp in loops] == [L] * 4
    merged = [(d["seq"], d["into_seq"]) for d in report.decisions if d["action"] == "merged"]
    assert merged == [(131, 130), (132, 130), (339, 330)]
    assert report.summary["merged_marks"] == 3


def test_missed_mark_loop_is_dropped_and_flagged():
    s = track(6)
    s.mark[30 + 3 * L] = False  # the mark closing loop 2 (and opening loop 3) was missed
    loops, report = split_loops(s)
    assert [lp.start_seq for lp in loops] == [30, 130, 430, 530]
    assert [lp.index for lp in loops] == [0, 1, 2, 3]
    dropped = [d for d in report.decisions if d.get("action") == "dropped"]
    assert len(dropped) == 1
    assert dropped[0]["reason"] == "missed_mark" and dropped[0]["missed_marks"] == 1
    assert dropped[0]["span"] == 2 * L and dropped[0]["start_seq"] == 230


def test_two_missed_marks_and_too_long_by_absolute_bound():
    s = track(8)
    s.mark[[30 + 3 * L, 30 + 4 * L]] = False
    _, report = split_loops(s)
    d = [x for x in report.decisions if x.get("action") == "dropped"]
    assert d[0]["reason"] == "missed_mark" and d[0]["missed_marks"] == 2
    s = track(4)
    _, report = split_loops(s, max_steps=L - 1)
    assert report.summary["dropped_by_reason"] == {"too_long": 4}


def test_spurious_mark_is_removed_when_its_two_pieces_make_one_loop():
    s = track(6)
    s.mark[[30 + 2 * L + 40, 30 + 2 * L + 70]] = True  # two false detections in loop 2
    loops, report = split_loops(s)
    assert [lp.start_seq for lp in loops] == [30, 130, 230, 330, 430, 530]
    assert loops[2].n_steps == L
    merged = [(d["seq"], d["into_seq"], d["reason"]) for d in report.decisions if d["action"] == "merged"]
    assert merged == [(270, 230, "spurious_mark"), (300, 230, "spurious_mark")]


def test_unpaired_short_loops_are_dropped():
    s = track(6)
    s.mark[30 + 6 * L + 15] = True  # a false mark in the tail: a 15-step last loop
    loops, report = split_loops(s)
    assert len(loops) == 6 and reasons(report)[-1] == (630, "dropped", "too_short")
    _, report = split_loops(track(3), min_steps=L + 1)
    assert report.summary["dropped_by_reason"] == {"too_short": 3}


def test_lost_samples_lengthen_a_step_and_hold_the_command():
    s = track(4)
    gap = np.arange(30 + L + 20, 30 + L + 25)  # 5 lost samples in loop 1 (5 % of L: kept)
    big = np.arange(30 + 3 * L + 10, 30 + 3 * L + 16)  # 6 lost in loop 3: dropped
    kept = s.take(~np.isin(np.arange(len(s)), np.concatenate([gap, big])))
    loops, report = split_loops(kept, max_lost_fraction=0.05)
    assert [lp.start_seq for lp in loops] == [30, 130, 230]
    lp = loops[1]
    assert lp.lost == 5 and lp.n_steps == L - 5
    j = 19  # the step from sample 30+L+19 to 30+L+25 across the gap
    np.testing.assert_allclose(lp.dt[j], 6 * DT_MS / 1000.0, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(lp.controls[j], s.wheel_speed[30 + L + 19])
    np.testing.assert_allclose(lp.dt.sum(), L * DT_MS / 1000.0, rtol=0.0, atol=1e-9)
    assert report.summary["dropped_by_reason"] == {"too_many_lost": 1}
    assert report.summary["lost_in_kept_loops"] == 5


def test_non_increasing_time_inside_a_loop_is_dropped():
    s = track(3)
    s.t[30 + L + 50] = s.t[30 + L + 49]
    _, report = split_loops(s)
    assert reasons(report)[1] == (130, "dropped", "bad_time")


def test_no_marks_and_one_mark():
    s = track(2)
    s.mark[:] = False
    loops, report = split_loops(s)
    assert loops == [] and report.summary["samples_before_first_mark"] == len(s)
    s.mark[40] = True
    loops, report = split_loops(s)
    assert loops == [] and report.summary["candidates"] == 0


@pytest.mark.parametrize("kwargs,name", [
    (dict(min_steps=0), "min_steps"), (dict(merge_steps=1.5), "merge_steps"),
    (dict(long_factor=1.0), "long_factor"), (dict(short_factor=1.0), "short_factor"),
    (dict(max_lost_fraction=2.0), "max_lost_fraction"),
    (dict(spurious_tolerance=-0.1), "spurious_tolerance")])
def test_bad_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        split_loops(track(2), **kwargs)


def test_unsorted_sequence_raises():
    s = track(2)
    with pytest.raises(ValueError, match="seq"):
        split_loops(s.take(np.r_[1, 0, 2:len(s)]))


def test_injected_missed_mark_through_the_wire():
    s = track(10, seed=3)
    faulty, log = miss_marks(s, 1, seed=5)
    assert len(log.missed_mark_seqs) == 1
    missed = log.missed_mark_seqs[0]
    decoded, _ = decode_bytes(encode_samples(faulty))
    loops, report = split_loops(decoded)
    first, last = 30, 30 + 10 * L
    for d in report.decisions:
        if d.get("action") == "dropped":  # the only drop spans the missed mark
            assert d["start_seq"] < missed < d["end_seq"] and d["reason"] == "missed_mark"
    expected_kept = 10 - (1 if missed in (first, last) else 2)
    assert len(loops) == expected_kept
    assert all(not (lp.start_seq < missed < lp.end_seq) for lp in loops)
