"""A CARMEN log as a source: FLASER lines with corrected poses (torchmap.readers.carmen), windowed in time."""

from __future__ import annotations

from torchmap.config import Config, require
from torchmap.readers.carmen import read_carmen
from torchmap.sources.base import RunContext, Source, SourceRun, check_input_file
from torchmap.sources.lidar import scans_run

__all__ = ["SOURCE", "read_scans"]


def _validate(cfg: Config) -> None:
    require(cfg, cfg.input.path != "", "input.path",
            'a CARMEN log file when input.source is "carmen" (set it with --set input.path=LOG)')


def _check(cfg: Config) -> None:
    check_input_file(cfg.input.path, "CARMEN log")


def read_scans(cfg: Config):
    """(LaserScans, reader counts) of the config's log (torchmap.readers.carmen.read_carmen)."""
    return read_carmen(cfg.input.path)


def _load(ctx: RunContext) -> SourceRun:
    return scans_run(ctx, lambda: read_scans(ctx.cfg))


SOURCE = Source("carmen", load=_load, validate=_validate, check=_check,
                description="a CARMEN 2-D lidar log (torchmap.readers.carmen)")
