"""The source contract: what every input gives the pipeline, and what the pipeline gives it.

A source (the simulator, a telemetry recording, a CARMEN log, a ROS bag, ...) is a
:class:`Source` entry of ``torchmap.sources.SOURCES``. Its ``load`` receives a
:class:`RunContext` (the config, the checkpoint folder and the config's fingerprint, whether to
resume, the stage clock) and returns one :class:`SourceRun`: the per-step :class:`Evidence`
on its grid, the source's own report entries, and what only some sources have (the truth of
a simulated run, one loop's poses for Figures 10-11, a refinement of the fit). Everything
after that is :mod:`torchmap.pipeline.run`'s, the same for every source.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol

from tqdm.auto import tqdm

from torchmap.config import ConfigError

if TYPE_CHECKING:
    import numpy as np
    import torch

    from torchmap.config import Config
    from torchmap.model.dynmap import DynamicMap
    from torchmap.model.evidence import Evidence
    from torchmap.model.grid import Grid

__all__ = ["InputError", "RunContext", "Truth", "LoopPoses", "Refined", "Refinement", "SourceRun", "Source",
           "check_input_file", "progress", "input_warning"]


class InputError(RuntimeError):
    """The input (a recording, a log) cannot give a map: one line and exit status 2 from main()."""


@dataclass
class RunContext:
    """What a source's ``load`` and a refinement get from the pipeline (``pipeline.start_run``).

    Attributes:
        cfg: the resolved, validated config
        out: the output folder (``run.out``)
        ckpt: ``out / "checkpoint"``, where stages keep what ``--resume`` reuses
        fingerprint: hash of the config's numerics; a checkpoint written under another is refused
        resume: reuse the checkpoints in ``ckpt`` that match ``fingerprint``
        timings: stage name -> seconds, filled by ``lap``
        lap: ``lap(name)`` closes the stage that ran since the last lap (report.json "timings")
    """

    cfg: Config
    out: Path
    ckpt: Path
    fingerprint: str
    resume: bool
    timings: dict[str, float]
    lap: Callable[[str], None]


@dataclass
class Truth:
    """What really happened (a simulated run only); never given to the estimator.

    Attributes:
        labels: (H, W) int64 truth class per cell: 0 free, 1 occupied, 2 low, 3 high dynamic
        occupancy: (T_sim, H, W) bool, the cell's centre inside an object present in loop t
            (every simulated loop; the evidence block needs T_sim = the fitted T)
        poses: (N, 3) true pose (x, y, phi) at each sample  # [unit, unit, rad]
        world: the simulated world (its layout figure, the track in the pose figures)
    """

    labels: torch.Tensor
    occupancy: torch.Tensor
    poses: np.ndarray
    world: Any = None


@dataclass
class LoopPoses:
    """One loop's poses before and after the loop closure (Figures 10-11; saved in map.npz).

    Attributes:
        predicted: (mean (K+1, 3), cov (K+1, 3, 3)) forward-predicted poses  # [unit, unit, rad]
        smoothed: (mean (K+1, 3), cov (K+1, 3, 3)) the loop-closure smoother's poses
        true_xy: (K+1, 2) true positions of that loop (simulated runs), or None
        mark: (x, y) of the mark, for the figures  # [unit]
    """

    predicted: tuple[torch.Tensor, torch.Tensor]
    smoothed: tuple[torch.Tensor, torch.Tensor]
    true_xy: np.ndarray | None = None
    mark: list[float] | None = None


@dataclass
class Refined:
    """What a refinement returns: the final evidence and its fit, and the rounds' statistics.

    Attributes:
        evidence: the evidence the final map was fitted to (e.g. rebuilt at aligned poses)
        dynmap: the final fit
        resumed: whether the final fit resumed from its checkpoint
        stats: one JSON-able dict per round (report.json ``extra.align``)
    """

    evidence: Evidence
    dynmap: DynamicMap
    resumed: bool
    stats: list[dict]


class Refinement(Protocol):
    """A source's own fit procedure, e.g. fits alternating with map-based pose alignment.

    ``fit(evidence, *, state_name="fit_state.pt", warm=None, max_iter=None, label="fit",
    predict_variance=True) -> (DynamicMap, resumed)`` is the pipeline's fit with the config's
    settings and checkpoints (``state_name`` under ``ctx.ckpt``; ``warm`` a map to start from;
    ``label`` names the stage on its progress bar; ``predict_variance=False`` skips the
    unobserved cells' predictive variance of an intermediate map). The refinement's last call
    of ``fit`` gives the map.
    """

    def __call__(self, ctx: RunContext, evidence: Evidence, fit: Callable[..., tuple]) -> Refined: ...


@dataclass
class SourceRun:
    """What every source produces; :func:`torchmap.pipeline.run.run_source` takes it from here.

    Attributes:
        evidence: per-step hits, passes and log-odds (T, H, W) on the source's grid
        report: the source's top-level report.json entries (its reader's counts under
            "telemetry_counts" / "carmen_counts", the loop splitter's "loop_report")
        extra: the source's entries of report.json "extra" ("reading_counts", resumed loops,
            scans per window, ...)
        truth: a simulated run's truth (evaluation blocks, truth figures), or None
        poses: one loop's predicted and smoothed poses (Figures 10-11, map.npz), or None
        refine: a :class:`Refinement` that replaces the single fit, or None
        diagnostics: report "extra" entries computed after the outputs, each timed as a stage
            of its own name (the robot's "pose_consistency")
        arrays: further map.npz arrays ("observations" of a lidar run)
        paper: the paper's experiment: Table 1's free points, their per-cell traces and the
            paper's figures only; False adds the stationary occupancy figure instead
        heldout: score held-out one-step predictions (torchmap.evaluation.heldout) when
            ``heldout.enabled`` (a source without truth)
        map_variance: the outputs need the map's predictive variance; False lets an FFT prior
            skip its pathwise variance (lidar-sized maps: several times the fit; the variance
            layer of covered unobserved cells is then NaN)
        rays: the readings as rays (torchmap.sensing.forward_model.Rays) for ``emission.model =
            "forward"`` when the single fit runs (a refinement builds its own), or None
        warnings: one line per input file that was cut short or partly unreadable
            (:func:`input_warning`): report.json "input_warnings", report.md "Input warnings"
    """

    evidence: Evidence
    report: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    truth: Truth | None = None
    poses: LoopPoses | None = None
    refine: Refinement | None = None
    diagnostics: dict[str, Callable[[], Any]] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    paper: bool = False
    heldout: bool = False
    map_variance: bool = True
    rays: Any = None
    warnings: list[str] = field(default_factory=list)

    @property
    def grid(self) -> Grid:
        """The grid of the evidence (and of the map)."""
        return self.evidence.grid


def _nothing(cfg: Config) -> None:
    return None


@dataclass(frozen=True)
class Source:
    """One entry of ``torchmap.sources.SOURCES``.

    Attributes:
        name: the ``input.source`` value
        load: ``load(ctx: RunContext) -> SourceRun``; raises :class:`InputError` for an input
            that cannot give a map (one line, exit status 2)
        validate: ``validate(cfg)`` checks this source's config keys (``torchmap.config.require``);
            called by ``torchmap.sources.validate`` (the CLI, the pipeline)
        check: ``check(cfg)`` checks what needs the file system (the input exists, opens),
            raising ConfigError; called by the CLI before any work
        description: one line for the docs and error messages
    """

    name: str
    load: Callable[[RunContext], SourceRun]
    validate: Callable[[Config], None] = _nothing
    check: Callable[[Config], None] = _nothing
    description: str = ""


def check_input_file(path: str, what: str) -> None:
    """ConfigError unless ``input.path`` is an existing file (``what``: "recording", ...)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"input.path: {what} {path!r} is a directory, not a file")
    if not p.is_file():
        raise ConfigError(f"input.path: {what} {path!r} does not exist")


def input_warning(path: str, problems: list[str], skipped: dict[str, int], what: str,
                  labels: dict[str, str] | None = None, *, prog: str = "torchmap.fit") -> list[str]:
    """One warning line for an input file that was cut short or partly unreadable, printed on
    stderr at once (``<prog>: warning: ...``) and returned for ``SourceRun.warnings``.

    Args:
        path: the input file
        problems: what was wrong beyond skipped units (e.g. "gzip stream cut short: read up to the cut")
        skipped: kind -> number of ``what`` skipped for it (zeros are left out)
        what: the unit skipped, plural ("FLASER lines", "lines", "scan messages")
        labels: kind -> a few words saying what the kind means (default: the kind itself)
        prog: the command named on the printed line
    Returns:
        [the line], or [] when nothing was wrong
    """
    labels = labels or {}
    kinds = {k: int(n) for k, n in skipped.items() if n}
    parts = list(problems)
    if kinds:
        parts.append(f"{sum(kinds.values())} {what} skipped (" + ", ".join(
            f"{n} {labels.get(k, k)}" for k, n in kinds.items()) + ")")
    if not parts:
        return []
    line = f"{path}: " + "; ".join(parts)
    print(f"{prog}: warning: {line}", file=sys.stderr, flush=True)
    return [line]


def progress(iterable, total: int, desc: str, enabled: bool):
    """``iterable`` with a tqdm bar named ``desc`` when ``enabled`` (run.progress)."""
    if not enabled:
        return iterable

    return tqdm(iterable, total=total, desc=desc, leave=False)
