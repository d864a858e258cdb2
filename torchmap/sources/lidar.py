"""Laser scans -> time windows -> per-window evidence: the half the lidar sources share.

A lidar source (CARMEN logs, ROS bags) reads its input into ``torchmap.carmen.LaserScans``
(poses, ranges, beam angles) and reader counts; :func:`scans_run` puts a grid around the
scans (``grid.resolution``, ``grid.margin``), cuts them into steps (``input.step``: time
windows, scan counts or passes, torchmap.carmen.step_indices) and builds one step of evidence
per window (torchmap.carmen.build_window_grids). A lidar run has no truth: the pipeline scores
held-out one-step predictions instead (``SourceRun.heldout``), and draws the stationary map.
Stages: "read_carmen" (reading and the grid), "window_grids".
"""

from __future__ import annotations

import sys
from typing import Callable

import torch

from torchmap.config import Config
from torchmap.sources.base import InputError, RunContext, SourceRun, progress

__all__ = ["scans_run", "window_evidence"]


def window_evidence(cfg: Config, scans, grid):
    """The windows' Evidence (T, H, W), one tqdm step per window, and the summed stats.

    Args:
        cfg: the run's config ([input] steps, [sensor] beam model, ``sensor.hit_rule``)
        scans: torchmap.carmen.LaserScans
        grid: the Grid around the scans
    Returns:
        (Evidence, {"n_scans": scans per window, "n_beams": beams per scan, "readings":
        reading counts by kind, "observations": (H, W) int64 beams that saw each cell})
    Raises:
        InputError: timestamps unusable for ``input.step = "time"``, or fewer than 2 steps.
    """
    from torchmap.carmen import build_window_grids, lidar_beam_model, step_indices

    e = cfg.sensor
    model = lidar_beam_model(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                             p_free_pass=e.p_free_pass, min_range=e.min_range, max_range=e.max_range)
    i = cfg.input
    try:
        windows, step_info = step_indices(scans, step=i.step, window=i.window, keep_empty=i.keep_empty_windows,
                                          scans_per_step=i.scans_per_step, pass_radius=i.pass_radius,
                                          pass_min_travel=i.pass_min_travel)
    except ValueError as err:  # unusable timestamps for step = "time", or fewer than 2 steps
        raise InputError(str(err)) from None
    if step_info["message"]:
        print(f"torchmap.fit: {step_info['message']}", file=sys.stderr)
    H, W = grid.shape
    L = torch.zeros(len(windows), H, W, dtype=torch.float64)
    hits, passes = torch.zeros_like(L), torch.zeros_like(L)
    observations = torch.zeros(H, W, dtype=torch.int64)
    readings: dict[str, int] = {}
    n_scans, n_beams = [], 0
    for k in progress(range(len(windows)), len(windows), "per-window grids", cfg.run.progress):
        Lk, st = build_window_grids(scans, [windows[k]], grid, model, beam_step=cfg.input.beam_step,
                                    hit_rule=cfg.sensor.hit_rule)
        L[k], hits[k], passes[k] = Lk[0], st["hits"][0], st["passes"][0]
        observations += st["observations"][0]
        for key, v in st["readings"].items():
            readings[key] = readings.get(key, 0) + v
        n_scans += st["n_scans"]
        n_beams = st["n_beams"]
    from torchmap.evidence import Evidence

    meta = {"source": "carmen", "unit": cfg.input.unit, "step": step_info["description"],
            "step_kind": step_info["kind"], "step_message": step_info["message"],
            "hit_rule": cfg.sensor.hit_rule, "pose_points": "mean"}
    evidence = Evidence(grid, L, hits, passes, meta)
    return evidence, {"n_scans": n_scans, "n_beams": n_beams, "readings": readings, "observations": observations}


def scans_run(ctx: RunContext, read: Callable[[], tuple]) -> SourceRun:
    """The SourceRun of a lidar input.

    Args:
        ctx: the run
        read: ``read() -> (LaserScans, reader counts)``; a ValueError it raises (a bag without
            the map frame, ...) is bad input
    Returns:
        the SourceRun: per-window evidence, the reader's counts as report.json "carmen_counts",
        reading counts / scans per window / beams per scan in "extra", the per-cell beam counts
        as map.npz "observations", held-out scoring on, no pathwise map variance.
    Raises:
        InputError: unreadable input, no usable scan, unusable steps.
    """
    from torchmap.carmen import grid_for_scans

    cfg = ctx.cfg
    try:
        scans, reader_counts = read()
    except ValueError as err:  # a bag without the map frame, ...: bad input, one line
        raise InputError(str(err)) from None
    if scans.n_scans == 0:
        raise InputError(f"no usable scan in {cfg.input.path!r} (reader counts: {reader_counts})")
    grid = grid_for_scans(scans, resolution=cfg.grid.resolution, margin=cfg.grid.margin)
    ctx.lap("read_carmen")
    evidence, stats = window_evidence(cfg, scans, grid)
    ctx.lap("window_grids")
    return SourceRun(
        evidence=evidence,
        # "carmen_counts" for every lidar source (ROS bags too): the report's field name since CARMEN came first
        report={"carmen_counts": reader_counts},
        extra={"reading_counts": stats["readings"], "scans_per_window": stats["n_scans"],
               "beams_per_scan": stats["n_beams"]},
        arrays={"observations": stats["observations"].numpy()},
        heldout=True,
        map_variance=False,
    )
