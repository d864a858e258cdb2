"""A telemetry recording as a source: a robot's TM1 byte stream (readers.telemetry), loop by loop.

The recorded samples go through the robot sources' half (torchmap.sources.robot); there is no
truth, so the report has no Table 3 and the pose consistency is the loop-closure NIS alone.
The parser's counts are report.json's "telemetry_counts". Stages: "read_telemetry",
"split_loops", "poses_and_grids".
"""

from __future__ import annotations

import os

from torchmap.config import Config, require
from torchmap.readers.telemetry import BAD_LINE_KEYS, read_recording
from torchmap.sources import robot
from torchmap.sources.base import InputError, RunContext, Source, SourceRun, check_input_file, input_warning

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


# What each unusable-line kind of the parser (torchmap.readers.telemetry.BAD_LINE_KEYS) means.
_BAD_LINES = {"overlong": "longer than 255 bytes", "non_ascii": "with a non-ASCII byte",
              "garbage": "neither a sample nor a header", "truncated": "cut short before the checksum",
              "bad_checksum": "with a wrong checksum", "bad_format": "with a missing or malformed field",
              "bad_header": "unusable header"}


def recording_warnings(path: str, counts: dict, *, prog: str = "torchmap.fit") -> list[str]:
    """The warning line (:func:`torchmap.sources.base.input_warning`, printed on stderr) of a
    recording with unusable lines (by kind), dropped samples (duplicate, late) or samples missing
    between the ones read; [] when none."""
    problems = []
    dropped = {k: counts.get(k, 0) for k in ("duplicate", "late") if counts.get(k)}
    if dropped:
        problems.append(f"{sum(dropped.values())} samples dropped ("
                        + ", ".join(f"{n} {k}" for k, n in dropped.items()) + ")")
    if counts.get("lost"):
        problems.append(f"{counts['lost']} samples missing in {counts.get('gaps', 0)} gaps of the sequence numbers")
    skipped = {k: counts.get(k, 0) for k in BAD_LINE_KEYS}
    return input_warning(path, problems, skipped, "lines", labels={k: f"{_BAD_LINES[k]} ({k})" for k in BAD_LINE_KEYS},
                         prog=prog)


def _load(ctx: RunContext) -> SourceRun:
    cfg = ctx.cfg
    samples, counts = read_recording(cfg.input.path)
    warnings = recording_warnings(cfg.input.path, counts) if len(samples) else []  # none: _check_loops says it all
    ctx.lap("read_telemetry")
    grid = robot.grid_for(cfg, None)
    loops, loop_report = robot.split_loops(cfg, samples)
    _check_loops(cfg, samples, loops, counts)
    ctx.lap("split_loops")
    run = robot.loops_run(ctx, grid, loops, loop_report, report={"telemetry_counts": counts})
    run.warnings = warnings
    return run


SOURCE = Source("telemetry", load=_load, validate=_validate, check=_check,
                description="a robot's TM1 telemetry recording (torchmap.readers.telemetry, torchmap.record)")
