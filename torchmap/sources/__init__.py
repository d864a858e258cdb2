"""Every input as the same object: the sources and their registry ``SOURCES``.

A source turns one kind of input into a :class:`~torchmap.sources.base.SourceRun` (per-step
evidence on a grid, its report entries, optional truth, poses and refinement), which
:mod:`torchmap.pipeline` fits, evaluates and writes the same way for every source.

- ``"sim"`` (:mod:`.sim`) and ``"telemetry"`` (:mod:`.telemetry`): a robot's samples, cut into
  loops at the marks and mapped loop by loop (:mod:`.robot`; the alignment rounds of
  :mod:`.alignment` refine the fit).
- ``"carmen"`` (:mod:`.carmen`) and ``"rosbag"`` (:mod:`.rosbag`): laser scans cut into time
  windows (:mod:`.lidar`); held-out scores instead of truth.

A new source is one module defining ``SOURCE = Source(name, load=..., validate=...,
check=...)`` plus one entry below; ``input.source`` is checked against this registry by
``torchmap.config.validate``. The registry and the source modules import no torch at import
time (the machinery is imported when a source loads), so reading a config stays light.
"""

from __future__ import annotations

from torchmap.sources import carmen, rosbag, sim, telemetry
from torchmap.sources.base import InputError, LoopPoses, Refined, RunContext, Source, SourceRun, Truth

__all__ = ["SOURCES", "Source", "SourceRun", "RunContext", "Truth", "LoopPoses", "Refined", "InputError"]

#: input.source -> Source, in the order the docs and error messages list them.
SOURCES: dict[str, Source] = {s.name: s for s in (sim.SOURCE, telemetry.SOURCE, carmen.SOURCE, rosbag.SOURCE)}
