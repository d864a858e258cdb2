"""Every input as the same object: the sources and their registry ``SOURCES``.

A source turns one kind of input into a :class:`~torchmap.sources.base.SourceRun` (per-step
evidence on a grid, its report entries, optional truth, poses and refinement), which
:mod:`torchmap.pipeline.run` fits, evaluates and writes the same way for every source.

- ``"sim"`` (:mod:`.sim`) and ``"telemetry"`` (:mod:`.telemetry`): a robot's samples, cut into
  loops at the marks and mapped loop by loop (:mod:`.robot`; the alignment rounds of
  :mod:`.alignment` refine the fit).
- ``"carmen"`` (:mod:`.carmen`) and ``"rosbag"`` (:mod:`.rosbag`): laser scans cut into time
  windows (:mod:`.lidar`); held-out scores instead of truth.

A new source is one module defining ``SOURCE = Source(name, load=..., validate=...,
check=...)`` plus one entry below. :func:`validate` checks ``input.source`` against this
registry and lets the source check its own keys; :func:`check` adds the source's checks of the
file system. The CLI calls :func:`check` before any work, the pipeline :func:`validate`.
"""

from __future__ import annotations

from torchmap.config import Config, require
from torchmap.sources import carmen, rosbag, sim, telemetry
from torchmap.sources.base import InputError, LoopPoses, Refined, RunContext, Source, SourceRun, Truth

__all__ = ["SOURCES", "Source", "SourceRun", "RunContext", "Truth", "LoopPoses", "Refined", "InputError",
           "validate", "check"]

#: input.source -> Source, in the order the docs and error messages list them.
SOURCES: dict[str, Source] = {s.name: s for s in (sim.SOURCE, telemetry.SOURCE, carmen.SOURCE, rosbag.SOURCE)}


def validate(cfg: Config) -> None:
    """``input.source`` names a registered source, and that source's keys are valid (its ``validate``).

    Raises:
        ConfigError: naming the offending dotted key (``input.source``, ``input.path``, ...).
    """
    names = [f'"{name}"' for name in SOURCES]
    require(cfg, cfg.input.source in SOURCES, "input.source", ", ".join(names[:-1]) + " or " + names[-1])
    SOURCES[cfg.input.source].validate(cfg)


def check(cfg: Config) -> None:
    """:func:`validate`, then the source's checks of the file system (its ``check``: the input
    exists and opens); the CLI's checks before any work.

    Raises:
        ConfigError: naming the offending dotted key.
    """
    validate(cfg)
    SOURCES[cfg.input.source].check(cfg)
