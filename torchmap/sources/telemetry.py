"""A telemetry recording as a source: a robot's TM1 byte stream (readers.telemetry), loop by loop.

The recorded samples go through the robot sources' half (torchmap.sources.robot); there is no
truth, so the report has no Table 3 and the pose consistency is the loop-closure NIS alone.
The parser's counts are report.json's "telemetry_counts". Stages: "read_telemetry",
"split_loops", "poses_and_grids".
"""

from __future__ import annotations

import os

from torchmap.config import Config, require
from torchmap.readers.telemetry import read_recording
from torchmap.sources import robot
from torchmap.sources.base import InputError, RunContext, Source, SourceRun, check_input_file

__all__ = ["SOURCE"]


def _validate(cfg: Config) -> None:
    require(cfg, cfg.input.path != "", "input.path",
            'a recording file when input.source is "telemetry" (set it with --set input.path=FILE)')


def _check(cfg: Config) -> None:
    check_input_file(cfg.input.path, "recording")


def _check_loops(cfg: Config, samples, loops, counts: dict | None) -> None:
    """InputError unless the recording gave at least two loops of the two IR sensors the config maps."""
    name = f"input.path: recording {cfg.input.path!r}"
    if len(samples) == 0:
        if os.path.getsize(cfg.input.path) == 0:
            raise InputError(f"{name} is empty")
        bad = ", ".join(f"{v} {k}" for k, v in (counts or {}).items() if v and k not in ("lines", "samples"))
        raise InputError(f"{name} holds no valid TM1 sample ({(counts or {}).get('lines', 0)} lines"
                         f"{': ' + bad if bad else ''}); is it a torchmap.record recording?")
    if samples.n_sensors != 2:
        raise InputError(f"{name} has {samples.n_sensors} IR readings per sample; the config maps a pair (2)")
    if len(loops) < 2:
        raise InputError(f"{name} holds only {len(loops)} complete loop(s) between marks ({len(samples)} samples); "
                         "an HMM needs at least 2")


def _load(ctx: RunContext) -> SourceRun:
    cfg = ctx.cfg
    samples, counts = read_recording(cfg.input.path)
    ctx.lap("read_telemetry")
    grid = robot.grid_for(cfg, None)
    loops, loop_report = robot.split_loops(cfg, samples)
    _check_loops(cfg, samples, loops, counts)
    ctx.lap("split_loops")
    return robot.loops_run(ctx, grid, loops, loop_report, report={"telemetry_counts": counts})


SOURCE = Source("telemetry", load=_load, validate=_validate, check=_check,
                description="a robot's TM1 telemetry recording (torchmap.readers.telemetry, torchmap.record)")
