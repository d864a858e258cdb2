"""A robot's samples as they arrive, in chunks: from the simulator, a recording, or a growing file.

The live command (torchmap.cli.live) maps a robot's loops as their marks close them
(torchmap.readers.loop_stream). It reads the samples from one of these iterators of
:class:`~torchmap.readers.samples.RobotSamples` chunks:

* :func:`simulated_chunks`: the simulator's run cut into chunks of ``seconds`` of samples;
* :func:`recording_chunks`: a TM1 recording (torchmap.readers.telemetry) decoded as it is read,
  followed as it grows with ``idle`` > 0 (the file ``python -m torchmap.record`` or the live
  command's own recorder thread is writing).

Corrupt lines are counted by the parser (:attr:`RecordingChunks.counts`) and skipped, never fatal.
"""

from __future__ import annotations

import threading
from typing import Iterator

import numpy as np

from torchmap.readers.follow import follow
from torchmap.readers.samples import RobotSamples
from torchmap.readers.telemetry import StreamParser, to_robot_samples

__all__ = ["simulated_chunks", "RecordingChunks"]


def simulated_chunks(samples: RobotSamples, seconds: float = 1.0) -> Iterator[RobotSamples]:
    """The samples in time order, ``seconds`` of them per chunk (> 0) [s]."""
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    if not len(samples):
        return
    edges = np.searchsorted(samples.t, np.arange(samples.t[0], samples.t[-1] + seconds, seconds), side="left")
    edges = np.unique(np.concatenate([edges, [len(samples)]]))
    for a, b in zip(edges[:-1], edges[1:]):  # a loop over chunks, not samples
        if b > a:
            yield samples.take(slice(int(a), int(b)))


class RecordingChunks:
    """Iterate over the samples of a TM1 recording, decoded as the file is read (and grows).

    Args:
        path: the recording
        idle: end after the file has not grown for this long [s]; 0 (default): at its end
        stop: set it to end after the current read
        wait_for_file: how long the file may take to appear [s]
        reorder_window: the parser's (torchmap.readers.telemetry.StreamParser)
    Attributes:
        counts: the parser's counts so far (lines, samples, bad lines by kind, lost, ...)
        bytes: bytes read so far
    """

    def __init__(self, path, *, idle: float | None = 0.0, stop: threading.Event | None = None,
                 wait_for_file: float = 0.0, reorder_window: int = 4) -> None:
        self.path, self.idle, self.stop, self.wait_for_file = path, idle, stop, wait_for_file
        self.parser = StreamParser(reorder_window=reorder_window)
        self.bytes = 0

    @property
    def counts(self) -> dict:
        return dict(self.parser.counts)

    def __iter__(self) -> Iterator[RobotSamples]:
        p = self.parser
        for data in follow(self.path, idle=self.idle, stop=self.stop, wait_for_file=self.wait_for_file):
            self.bytes += len(data)
            parsed = p.feed(data)
            if parsed:
                yield to_robot_samples(parsed, p.meta, p.n_sensors)
        parsed = p.flush()  # the end: samples held for reordering, a last unterminated line
        if parsed:
            yield to_robot_samples(parsed, p.meta, p.n_sensors)
