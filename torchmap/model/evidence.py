"""The evidence every source produces: what the beams said about each cell at each step.

One step is one time instant of every cell's Markov chain: a loop of the robot (the paper's
experiment), or a time window of a lidar log. Per step and cell the evidence keeps

- ``hits``: the (pose-weighted) number of readings whose obstacle was attributed to the cell;
- ``passes``: the (pose-weighted) number of readings whose ray crossed the cell before its
  obstacle, or along a no-return beam;
- ``log_odds``: the paper's summed log-odds of its fixed inverse sensor model (eq 1, with the
  pose mixture of eqs 74/97), L = 0 meaning "not observed in that step".

Keeping hits and passes apart is the point (docs/design.md "Finding the objects: what we measured and what we built"): the paper's L sums
many over-confident beams into one number, and a loop in which a present object's face was hit
once and passed three times (pose and range noise) then reads "free" about as often as
"occupied". An observation model with learned hit rates (:mod:`torchmap.model.emission`) needs the
counts; the paper's emission needs only ``log_odds``, which stays derivable from the same
traversal. Counts are stored, never probabilities.

Sources: :func:`torchmap.sensing.step_evidence.loop_evidence` per loop (simulator, telemetry),
:func:`torchmap.sensing.scan_evidence.build_window_grids` per window (lidar logs).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import torch

from torchmap.model.grid import Grid
from torchmap.io import atomic_savez

__all__ = ["Evidence", "EVIDENCE_FORMAT"]

#: Version of the npz layout written by :meth:`Evidence.save`.
EVIDENCE_FORMAT = 1


def _as_steps(name: str, x, shape: tuple[int, int] | None) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.dtype == torch.bool or not (t.is_floating_point() or t.dtype in (torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise ValueError(f"{name} must be a real tensor, got dtype {t.dtype}")
    t = t.to(torch.float64)
    if t.ndim != 3 or (shape is not None and tuple(t.shape[1:]) != tuple(shape)):
        want = "(T, H, W)" if shape is None else f"(T, {shape[0]}, {shape[1]})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return t


@dataclass
class Evidence:
    """Per-step evidence grids of one run.

    Args:
        grid: the Grid the cells belong to
        log_odds: (T, H, W) the paper's per-step log-odds (0 = not observed)
        hits: (T, H, W) pose-weighted hit counts >= 0, or None when only log-odds are known
            (then only the paper's fixed emission can use this evidence)
        passes: (T, H, W) pose-weighted pass counts >= 0, or None (with ``hits``)
        meta: JSON-able description (source, unit, step definition, hit rule, ...)
    Raises:
        ValueError: shapes that disagree with each other or the grid, T < 1, NaN / inf,
            negative counts, or only one of hits / passes.
    """

    grid: Grid
    log_odds: torch.Tensor
    hits: torch.Tensor | None = None
    passes: torch.Tensor | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.grid, Grid):
            raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(self.grid).__name__}")
        shape = self.grid.shape
        self.log_odds = _as_steps("log_odds", self.log_odds, shape)
        if self.log_odds.shape[0] < 1:
            raise ValueError("evidence must hold at least one step (T >= 1)")
        if (self.hits is None) != (self.passes is None):
            raise ValueError("hits and passes must be given together (or both None)")
        if self.hits is not None:
            self.hits = _as_steps("hits", self.hits, shape)
            self.passes = _as_steps("passes", self.passes, shape)
            for name in ("hits", "passes"):
                x = getattr(self, name)
                if x.shape != self.log_odds.shape:
                    raise ValueError(f"{name} must have the shape of log_odds {tuple(self.log_odds.shape)}, got {tuple(x.shape)}")
                if bool((x < 0).any()):
                    raise ValueError(f"{name} must be counts >= 0 (found {int((x < 0).sum())} negative entries)")
        if not isinstance(self.meta, dict):
            raise ValueError(f"meta must be a dict, got {type(self.meta).__name__}")

    # --- views ---------------------------------------------------------------------------
    @property
    def T(self) -> int:  # noqa: N802 - the paper's name for the number of time instants
        return int(self.log_odds.shape[0])

    @property
    def has_counts(self) -> bool:
        """True when hits and passes are known (a learned emission can use them)."""
        return self.hits is not None

    @property
    def seen(self) -> torch.Tensor:
        """(T, H, W) bool: some beam reached the cell in that step."""
        if self.hits is None:
            return self.log_odds != 0
        return (self.hits + self.passes > 0) | (self.log_odds != 0)

    @property
    def observed(self) -> torch.Tensor:
        """(H, W) bool: the cell was reached in at least one step (the paper's observed space)."""
        return self.seen.any(dim=0)

    def steps(self, index) -> "Evidence":
        """The evidence of a subset or range of steps (e.g. ``ev.steps(slice(0, 10))``)."""
        pick = lambda x: None if x is None else x[index]  # noqa: E731
        out = Evidence(self.grid, pick(self.log_odds), pick(self.hits), pick(self.passes), dict(self.meta))
        return out

    def crop(self, i0: int, i1: int, j0: int, j1: int) -> "Evidence":
        """The evidence of rows ``i0:i1`` and columns ``j0:j1`` (half-open), on its own grid.

        The sub-grid has the same resolution and its origin moved by ``j0`` cells in x and
        ``i0`` cells in y, so every cell keeps its world position (used by
        :mod:`torchmap.inference.tiles`). Tensors are views of this evidence's tensors.

        Raises:
            ValueError: a range that is empty or not inside the grid.
        """
        H, W = self.grid.shape
        i0, i1, j0, j1 = (int(v) for v in (i0, i1, j0, j1))
        if not (0 <= i0 < i1 <= H and 0 <= j0 < j1 <= W):
            raise ValueError(f"crop rows {i0}:{i1}, columns {j0}:{j1} must be non-empty ranges inside the {H} x {W} grid")
        x0, y0 = self.grid.origin
        r = self.grid.resolution
        grid = Grid((x0 + j0 * r, y0 + i0 * r), r, (i1 - i0, j1 - j0))
        pick = lambda x: None if x is None else x[:, i0:i1, j0:j1]  # noqa: E731
        return Evidence(grid, pick(self.log_odds), pick(self.hits), pick(self.passes), dict(self.meta))

    @classmethod
    def stack(cls, grid: Grid, log_odds, hits=None, passes=None, meta: dict | None = None) -> "Evidence":
        """Evidence from per-step lists of (H, W) grids (``hits``/``passes`` lists or None)."""
        st = lambda xs: None if xs is None else torch.stack([torch.as_tensor(x, dtype=torch.float64) for x in xs])  # noqa: E731
        if not len(log_odds):
            raise ValueError("evidence must hold at least one step (T >= 1)")
        return cls(grid, st(log_odds), st(hits), st(passes), dict(meta or {}))

    # --- files ---------------------------------------------------------------------------
    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """The arrays of :meth:`save` (to embed evidence in another npz)."""
        out = {f"{prefix}log_odds": self.log_odds.cpu().numpy(),
               f"{prefix}grid": np.array(json.dumps(self.grid.to_dict())),
               f"{prefix}meta": np.array(json.dumps(self.meta)),
               f"{prefix}evidence_format": np.int64(EVIDENCE_FORMAT)}
        if self.hits is not None:
            out[f"{prefix}hits"] = self.hits.cpu().numpy()
            out[f"{prefix}passes"] = self.passes.cpu().numpy()
        return out

    def save(self, path: str | os.PathLike) -> None:
        """Write an npz file atomically (no pickles)."""
        atomic_savez(path, **self.arrays())

    @classmethod
    def from_arrays(cls, z, prefix: str = "") -> "Evidence":
        """Read evidence from a mapping of arrays written by :meth:`arrays`."""
        version = int(z[f"{prefix}evidence_format"])
        if version != EVIDENCE_FORMAT:
            raise ValueError(f"evidence format {version} is not {EVIDENCE_FORMAT} (written by another torchmap version)")
        grid = Grid.from_dict(json.loads(str(z[f"{prefix}grid"])))
        has = f"{prefix}hits" in z
        return cls(grid, torch.from_numpy(np.array(z[f"{prefix}log_odds"])),
                   torch.from_numpy(np.array(z[f"{prefix}hits"])) if has else None,
                   torch.from_numpy(np.array(z[f"{prefix}passes"])) if has else None,
                   json.loads(str(z[f"{prefix}meta"])))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Evidence":
        """Read a file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays(z)
