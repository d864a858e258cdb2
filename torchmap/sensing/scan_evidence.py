"""Per-step evidence of lidar scans with known poses: the lidar beam model, the grid covering a
log, one hits / passes / log-odds grid per step (:func:`build_window_grids`, through
:func:`torchmap.sensing.step_evidence.loop_evidence`). Units: metres and radians.
"""

from __future__ import annotations

from collections import Counter
import math

import torch

from torchmap.model.grid import Grid
from torchmap.readers.carmen import LaserScans, READING_KEYS
from torchmap.sensing.beam import BeamModel
from torchmap.sensing.step_evidence import loop_evidence

__all__ = [
    "lidar_beam_model",
    "grid_for_scans",
    "build_window_grids",
]


def lidar_beam_model(
    *,
    p_occ_hit: float = 0.7,
    p_free_hit: float = 0.3,
    p_occ_pass: float = 0.4,
    p_free_pass: float = 0.6,
    min_range: float = 0.05,
    max_range: float = 15.0,
) -> BeamModel:
    """The beam model with lidar defaults (metres).

    Why these defaults: a 180-beam scan every few seconds puts tens of beams through a cell in
    one window and those beams are far from independent (same pose error, same surface), so the
    per-beam evidence must be mild; hit 0.7 / 0.3 and pass 0.4 / 0.6 (log-odds +0.85 / -0.41,
    the usual lidar occupancy-grid values) keep one window's log-odds in the tens, not the
    hundreds the paper's IR values (0.998 / 0.008) would give. ``max_range`` = 15 m: 96 % of the
    shipped logs' readings are shorter, longer rays are the least accurate (angular error grows
    with range) and cost the most cells to trace; readings >= 15 m, including the 50 / 51.1 m
    'no return' values, become free rays of 15 m with no hit. ``min_range`` = 0.05 m drops only
    zero / garbage readings (the logs' shortest reading is 0.32 m).

    Returns:
        BeamModel
    """
    return BeamModel(
        p_occ_hit=p_occ_hit,
        p_free_hit=p_free_hit,
        p_occ_pass=p_occ_pass,
        p_free_pass=p_free_pass,
        min_range=min_range,
        max_range=max_range,
    )


def grid_for_scans(scans: LaserScans, *, resolution: float = 0.2, margin: float = 15.0) -> Grid:
    """The grid covering every laser pose plus ``margin`` on each side.

    Args:
        scans: the scans
        resolution: cell side  # [m]
        margin: extra border around the poses' bounding box, normally the modelling
            max_range so that every traced ray stays on the grid  # [m]
    Returns:
        Grid
    Raises:
        ValueError: if there are no scans, or resolution / margin are not positive / >= 0.
    """
    if scans.n_scans == 0:
        raise ValueError("scans must hold at least one scan to size a grid")
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"margin must be a non-negative number of metres, got {margin!r}")
    lo = scans.pose[:, :2].min(dim=0).values - margin
    hi = scans.pose[:, :2].max(dim=0).values + margin
    return Grid.covering(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), resolution)


def build_window_grids(
    scans: LaserScans,
    windows: list[torch.Tensor],
    grid: Grid,
    model: BeamModel,
    *,
    beam_step: int = 1,
    scan_chunk: int = 256,
    hit_rule: str = "end",
) -> tuple[torch.Tensor, dict]:
    """One log-odds grid (and hit / pass counts) per time window, corrected poses taken as exact.

    Every scan of window k is traced through ``model`` by
    :func:`torchmap.sensing.step_evidence.loop_log_odds` with no pose covariance (``pose_points="mean"``) and the laser at the pose itself (mount
    (0, 0, 0)); the window's grid is the sum of its scans' log-odds (independent beams, eq 1).
    Scans of a window are passed ``scan_chunk`` at a time (loop_log_odds bounds its own memory
    further); log-odds add, so the result does not depend on the chunking.

    Args:
        scans: the scans of one log
        windows: list of T index tensors into the scans (from :func:`window_indices`)
        grid: the grid  # [m]
        model: the beam model (metres)
        beam_step: use every ``beam_step``-th beam (1 = all)
        scan_chunk: scans traced at once
        hit_rule: which cell a hit is attributed to (:data:`torchmap.sensing.step_evidence.HIT_RULES`)
    Returns:
        log_odds: (T, H, W) float64, 0 where a window did not observe a cell
        stats: dict: ``n_scans`` list of T scan counts, ``n_beams`` beams per scan used,
            ``readings`` beam-reading counts summed over the log (``readings``, ``valid``,
            ``hits``, ``no_return``, ``nan``, ``negative``, ``below_min``, see
            :meth:`BeamModel.readings`), ``observations`` (T, H, W) int64 number of readings
            whose rays touched each cell in each window, ``hits`` and ``passes`` (T, H, W)
            float64 counts (the evidence of :class:`torchmap.model.evidence.Evidence`)
    Raises:
        ValueError: on a bad ``beam_step`` / ``scan_chunk`` or an index outside the scans.
    """
    if int(beam_step) != beam_step or beam_step < 1:
        raise ValueError(f"beam_step must be a positive integer, got {beam_step!r}")
    if int(scan_chunk) != scan_chunk or scan_chunk < 1:
        raise ValueError(f"scan_chunk must be a positive integer, got {scan_chunk!r}")
    angles = scans.angles[::beam_step]  # (B',)
    ranges_all = scans.ranges[:, ::beam_step]  # (N, B')
    mounts = torch.zeros(angles.shape[0], 3, dtype=torch.float64)  # laser at the logged pose
    H, W = grid.shape
    out = torch.zeros(len(windows), H, W, dtype=torch.float64)
    observations = torch.zeros(len(windows), H, W, dtype=torch.int64)
    hits = torch.zeros(len(windows), H, W, dtype=torch.float64)
    passes = torch.zeros(len(windows), H, W, dtype=torch.float64)
    readings: Counter = Counter()
    for k, idx in enumerate(windows):
        idx = torch.as_tensor(idx, dtype=torch.int64)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= scans.n_scans):
            raise ValueError(f"windows[{k}] holds indices outside [0, {scans.n_scans})")
        for chunk in torch.split(idx, int(scan_chunk)):
            ev = loop_evidence(grid, scans.pose[chunk], None, ranges_all[chunk], angles, mounts, model,
                               pose_points="mean", hit_rule=hit_rule)
            st = ev.stats
            out[k] += ev.log_odds
            hits[k] += ev.hits
            passes[k] += ev.passes
            observations[k] += st["observations"].reshape(H, W)
            for key in READING_KEYS:
                readings[key] += int(st[key])
    stats = {
        "n_scans": [int(torch.as_tensor(w).numel()) for w in windows],
        "n_beams": int(angles.shape[0]),
        "readings": {key: int(readings[key]) for key in READING_KEYS},
        "observations": observations,
        "hits": hits,
        "passes": passes,
    }
    return out, stats
