"""Loops as they complete: the loop splitter (torchmap.readers.loops) applied to a growing stream.

A robot on the link sends samples one by one; a live map wants each loop as soon as the mark
that closes it is seen. :class:`LoopStream` takes the samples in arrival order (batches of any
size, e.g. what one read of the port gave) and hands out every loop that the splitter's rules
keep, once, in order. The rules are those of :func:`torchmap.readers.loops.split_loops`, run
again on all samples so far whenever a new mark sample arrives (a handful of times per loop;
numpy over the samples, no Python loop over them), so a recording replayed through the stream
gives the loops the batch fit gets, with three differences that only a stream has:

* Once two loops are out, the rules' typical span (the median of rule 2 and 4) is that of the
  loops handed out, not of every mark: a false mark cannot lower it before it is recognised.
* A loop is final once handed out. The batch splitter sees every mark; the stream sees the
  marks so far, so a later mark cannot take back a loop the map already used.
* A loop that the spurious-mark rule could still merge (one shorter than
  ``(1 - spurious_tolerance)`` times the median span so far, ending at the newest mark) waits
  for the next mark: if the loop through it is one genuine loop, the false mark goes, as in
  the batch rules. Every other loop is handed out as soon as its closing mark arrives.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from torchmap.readers.loops import Loop, LoopReport, split_loops
from torchmap.readers.samples import RobotSamples

__all__ = ["LoopStream"]


class LoopStream:
    """Samples in, completed loops out (the splitter's rules on the samples so far).

    Args:
        max_loops: stop handing out loops after this many (None: no limit)
        split_options: keywords of :func:`torchmap.readers.loops.split_loops` (``merge_steps``,
            ``spurious_tolerance``, ``short_factor``, ...)
    """

    def __init__(self, *, max_loops: int | None = None, **split_options) -> None:
        if max_loops is not None and (isinstance(max_loops, bool) or not isinstance(max_loops, int) or max_loops < 1):
            raise ValueError(f"max_loops must be None or an integer >= 1, got {max_loops!r}")
        self.max_loops = max_loops
        self.split_options = dict(split_options)
        self._spurious = float(self.split_options.get("spurious_tolerance", 0.2))
        self._parts: list[RobotSamples] = []
        self._samples: RobotSamples | None = None
        self._last_end: int | None = None  # seq of the mark that closed the last loop handed out
        self._marks_seen = 0
        self.loops: list[Loop] = []
        self.report = LoopReport()

    @property
    def samples(self) -> RobotSamples | None:
        """Every sample so far, in one RobotSamples (None before the first)."""
        if self._parts:
            self._samples = _concat(([self._samples] if self._samples is not None else []) + self._parts)
            self._parts = []
        return self._samples

    @property
    def full(self) -> bool:
        """True once ``max_loops`` loops have been handed out."""
        return self.max_loops is not None and len(self.loops) >= self.max_loops

    def feed(self, samples: RobotSamples) -> list[Loop]:
        """Take the next samples (in sequence order after the earlier ones); return the loops they complete.

        Returns:
            the new loops, ``index`` counting every loop handed out from 0, in time order
        Raises:
            ValueError: samples whose sequence numbers do not follow the earlier ones
        """
        if not isinstance(samples, RobotSamples):
            raise ValueError(f"samples must be a RobotSamples, got {type(samples).__name__}")
        if not len(samples) or self.full:
            return []
        last = self._parts[-1] if self._parts else self._samples
        if last is not None and len(last) and int(samples.seq[0]) <= int(last.seq[-1]):
            raise ValueError(f"samples must follow the earlier ones: seq {int(samples.seq[0])} after {int(last.seq[-1])}")
        self._parts.append(samples)
        n_marks = int(np.count_nonzero(samples.mark))
        if not n_marks:
            return []
        self._marks_seen += n_marks
        return self._split(final=False)

    def finish(self) -> list[Loop]:
        """The end of the stream: loops still waiting for a next mark are handed out now."""
        if self.full or self.samples is None:
            return []
        return self._split(final=True)

    def _split(self, *, final: bool) -> list[Loop]:
        samples = self.samples
        median = None
        if len(self.loops) >= 2:
            # The rules' typical span: that of the loops handed out, which a false mark among
            # the new ones cannot pull down; only the samples from the last closing mark on
            # are split again.
            median = float(np.median([lp.end_seq - lp.start_seq for lp in self.loops]))
        if self._last_end is not None:
            samples = samples.take(slice(int(np.searchsorted(samples.seq, self._last_end)), None))
        loops, report = split_loops(samples, median=median, **self.split_options)
        self.report = report
        fresh = [lp for lp in loops if self._last_end is None or lp.start_seq >= self._last_end]
        if not final and fresh:
            typical = median if median is not None else float(np.median([lp.end_seq - lp.start_seq for lp in loops]))
            tail = fresh[-1]
            newest_mark = int(samples.seq[np.flatnonzero(samples.mark)[-1]])
            short = tail.end_seq - tail.start_seq < (1.0 - self._spurious) * typical
            if short and tail.end_seq == newest_mark and (len(loops) > 1 or median is not None):
                fresh = fresh[:-1]  # it may end at a false mark: wait for the next one
        out = []
        for lp in fresh:
            if self.full:
                break
            lp = dataclasses.replace(lp, index=len(self.loops))
            self.loops.append(lp)
            self._last_end = lp.end_seq
            out.append(lp)
        return out


def _concat(parts: list[RobotSamples]) -> RobotSamples:
    """One RobotSamples of ``parts`` in order, with the last part's meta (the header in force)."""
    if len(parts) == 1:
        return parts[0]
    merged = RobotSamples.concatenate(parts)
    merged.meta = dict(parts[-1].meta)
    return merged
