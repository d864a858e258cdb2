"""Splitting a sample stream into loops at the mark detections.

A loop is the samples from one mark sample to the next one, both included: K + 1 samples,
K steps, the controls of samples 0..K-1 and the readings at poses 0..K (see
docs/interfaces.md). The rules, applied in this order:

1. Double detection: a mark less than ``merge_steps`` sequence numbers after the mark that
   opened its cluster is the same physical mark seen again; it collapses to that first one.
2. Spurious mark: with ``median`` the median span (below) of the loops so far, a mark that
   ends a loop shorter than ``(1 - spurious_tolerance) * median`` is removed when the
   loop through it to the next mark is at most ``(1 + spurious_tolerance) * median`` long
   (a false detection in mid-loop; the loop it splits is one genuine loop). Applied left
   to right, so several false marks in one loop all go.
3. Samples before the first mark and after the last are dropped (no pose anchor).
4. Each pair of consecutive marks is a candidate loop of ``span = seq_end - seq_start``
   steps (lost samples included, so losses do not make a loop look short). With ``median``
   the median span of the candidates:
   - ``span > long_factor * median`` or ``span > max_steps``: dropped. It is reported as
     ``missed_mark`` (with ``missed_marks = round(span / median) - 1``) when that estimate is
     at least 1, else ``too_long``. It is not split: without a pose estimate there is no
     sound place for the missing mark (the smoother needs the mark pose at both ends).
   - ``span < short_factor * median`` or ``span < min_steps``: dropped as ``too_short``
     (e.g. a false mark that rule 2 could not pair, at either end of the run).
   - more than ``max_lost_fraction * span`` lost samples: dropped as ``too_many_lost``.
   - a step with non-positive duration: dropped as ``bad_time``.
   - otherwise kept; lost samples are reported per loop.

Lost samples inside a kept loop: ``dt`` is taken from the timestamps, so the step across a
gap is longer and the last received commanded speed is treated as held over it. That is
what the robot would have done with no new command, but the commands it really sent in the
gap are unknown; the smoother integrates over real elapsed time only because it uses ``dt``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from torchmap.readers.samples import RobotSamples

__all__ = ["Loop", "LoopReport", "split_loops"]


@dataclass
class Loop:
    """One loop: from a mark sample to the next, both included.

    Attributes:
        index: position among the kept loops (the HMM time instant t)
        candidate: position among all candidate loops (see the report)
        samples: the K + 1 samples
        dt: (K,) step durations from the timestamps  # [s]
        controls: (K, 2) commanded (v_left, v_right) of samples 0..K-1  # [unit/s]
        readings: (K + 1, S) uint16 read_u16 IR values at poses 0..K
        lost: samples missing inside the loop (sequence gaps)
    """

    index: int
    candidate: int
    samples: RobotSamples
    dt: np.ndarray
    controls: np.ndarray
    readings: np.ndarray
    lost: int = 0

    @property
    def n_steps(self) -> int:
        """K, the number of steps (rows of ``controls``)."""
        return int(self.dt.shape[0])

    @property
    def start_seq(self) -> int:
        return int(self.samples.seq[0])

    @property
    def end_seq(self) -> int:
        return int(self.samples.seq[-1])


@dataclass
class LoopReport:
    """Every decision :func:`split_loops` took.

    Attributes:
        decisions: one dict per merged mark (``action="merged"``) and per candidate loop
            (``action`` ``"kept"`` or ``"dropped"``, with ``reason``)
        summary: counts (marks, merged, kept, dropped by reason, samples outside loops,
            lost samples in kept loops, median span)
    """

    decisions: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-able form (plain ints, floats, strings)."""
        return {"summary": dict(self.summary), "decisions": [dict(d) for d in self.decisions]}


def _check_int(name: str, value, *, allow_none: bool) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer{' or None' if allow_none else ''}, got {value!r}")


def split_loops(samples: RobotSamples, *, min_steps: int | None = None, max_steps: int | None = None,
                merge_steps: int = 10, spurious_tolerance: float = 0.2, short_factor: float = 0.5,
                long_factor: float = 1.5, max_lost_fraction: float = 0.05,
                median: float | None = None) -> tuple[list[Loop], LoopReport]:
    """Split samples at mark detections into loops (rules in the module docstring).

    Args:
        samples: N samples with strictly increasing ``seq`` (as the parser emits them)
        min_steps: loops spanning fewer steps are dropped (None: only the relative rule)
        max_steps: loops spanning more steps are dropped (None: only the relative rule)
        merge_steps: marks closer than this to their cluster's first mark are merged into it
            # [samples]; 10 = 0.5 s at 20 Hz
        spurious_tolerance: relative loop-length tolerance of the spurious-mark rule
        short_factor: loops under this fraction of the median span are dropped
        long_factor: loops over this multiple of the median span are dropped
        max_lost_fraction: loops with more lost samples than this fraction of their span
            are dropped
        median: the typical span [steps] that rules 2 and 4 compare with; None: the median of
            these samples' own marks (a whole recording). A stream that cuts the loops as they
            arrive (torchmap.readers.loop_stream) passes the median of the loops it already has.

    Returns:
        (loops, report): the kept loops, indexed 0..T-1 in time order, and every decision
    """
    _check_int("min_steps", min_steps, allow_none=True)
    _check_int("max_steps", max_steps, allow_none=True)
    _check_int("merge_steps", merge_steps, allow_none=False)
    if not (0.0 <= spurious_tolerance < 1.0):
        raise ValueError(f"spurious_tolerance must be in [0, 1), got {spurious_tolerance!r}")
    if not (0.0 <= short_factor < 1.0):
        raise ValueError(f"short_factor must be in [0, 1), got {short_factor!r}")
    if not (long_factor > 1.0):
        raise ValueError(f"long_factor must be > 1, got {long_factor!r}")
    if not (0.0 <= max_lost_fraction <= 1.0):
        raise ValueError(f"max_lost_fraction must be in [0, 1], got {max_lost_fraction!r}")
    if not isinstance(samples, RobotSamples):
        raise ValueError(f"samples must be a RobotSamples, got {type(samples).__name__}")
    seq = samples.seq
    if seq.size > 1 and np.any(np.diff(seq) <= 0):
        raise ValueError("samples.seq must be strictly increasing (decode with StreamParser)")

    report = LoopReport()
    raw = np.flatnonzero(samples.mark)  # indices of mark samples
    kept_marks: list[int] = []
    for i in raw.tolist():  # loop over marks (a handful per loop), not over samples
        if kept_marks and seq[i] - seq[kept_marks[-1]] < merge_steps:
            report.decisions.append({"action": "merged", "reason": "double_detection",
                                     "seq": int(seq[i]), "into_seq": int(seq[kept_marks[-1]])})
        else:
            kept_marks.append(i)
    marks = np.asarray(kept_marks, dtype=np.int64)
    if median is not None and not (np.isfinite(median) and median > 0):
        raise ValueError(f"median must be None or a span > 0 [steps], got {median!r}")
    given = median
    if marks.size > 2 or (given is not None and marks.size > 1):
        median = float(np.median(np.diff(seq[marks]))) if given is None else float(given)
        lo, hi = (1 - spurious_tolerance) * median, (1 + spurious_tolerance) * median
        clean = [int(marks[0])]
        for j in range(1, marks.size):  # loop over marks
            short = seq[marks[j]] - seq[clean[-1]] < lo
            if short and j + 1 < marks.size and seq[marks[j + 1]] - seq[clean[-1]] <= hi:
                report.decisions.append({"action": "merged", "reason": "spurious_mark",
                                         "seq": int(seq[marks[j]]), "into_seq": int(seq[clean[-1]])})
            else:
                clean.append(int(marks[j]))
        marks = np.asarray(clean, dtype=np.int64)
    starts, ends = marks[:-1], marks[1:]
    span = seq[ends] - seq[starts]  # (L,) steps including lost samples
    n_rows = ends - starts  # (L,) steps actually received
    lost = span - n_rows
    median = (float(np.median(span)) if span.size else 0.0) if given is None else float(given)
    # Non-positive step durations, per candidate: count them with a cumulative sum.
    bad_step = np.concatenate([[0], np.cumsum(np.diff(samples.t) <= 0)]) if len(samples) else np.zeros(1)
    bad_time = bad_step[ends] - bad_step[starts] if span.size else np.zeros(0)

    loops: list[Loop] = []
    dropped: dict[str, int] = {}
    for c in range(span.size):  # loop over loops
        s, e, k = int(starts[c]), int(ends[c]), int(span[c])
        decision = {"action": "kept", "reason": "ok", "candidate": c, "start_seq": int(seq[s]),
                    "end_seq": int(seq[e]), "span": k, "lost": int(lost[c])}
        missed = int(round(k / median)) - 1 if median > 0 else 0
        if k > long_factor * median or (max_steps is not None and k > max_steps):
            decision.update(action="dropped", reason="missed_mark" if missed >= 1 else "too_long")
            if missed >= 1:
                decision["missed_marks"] = missed
        elif k < short_factor * median or (min_steps is not None and k < min_steps):
            decision.update(action="dropped", reason="too_short")
        elif lost[c] > max_lost_fraction * k:
            decision.update(action="dropped", reason="too_many_lost")
        elif bad_time[c] > 0:
            decision.update(action="dropped", reason="bad_time")
        if decision["action"] == "dropped":
            dropped[decision["reason"]] = dropped.get(decision["reason"], 0) + 1
        else:
            part = samples.take(slice(s, e + 1))
            decision["loop_index"] = len(loops)
            loops.append(Loop(index=len(loops), candidate=c, samples=part, dt=np.diff(part.t),
                              controls=part.wheel_speed[:-1].copy(), readings=part.ir_adc.copy(),
                              lost=int(lost[c])))
        report.decisions.append(decision)

    n = len(samples)
    report.summary = {
        "marks": int(raw.size),
        "merged_marks": int(raw.size - marks.size),
        "candidates": int(span.size),
        "kept": len(loops),
        "dropped": int(sum(dropped.values())),
        "dropped_by_reason": dict(sorted(dropped.items())),
        "median_span": median,
        "samples_before_first_mark": int(marks[0]) if marks.size else n,
        "samples_after_last_mark": int(n - 1 - marks[-1]) if marks.size else 0,
        "lost_in_kept_loops": int(sum(lp.lost for lp in loops)),
        "loops_with_lost_samples": int(sum(lp.lost > 0 for lp in loops)),
    }
    return loops, report
