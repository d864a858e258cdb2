"""Regular 2-D grid of square cells: the discretisation every per-loop map lives on.

Cell (i, j) is row i (the y direction) and column j (the x direction); its flat index is
``i * W + j``. The grid's ``origin`` is the world position of the lower-left corner of cell
(0, 0), so cell (i, j) covers ``[x0 + j r, x0 + (j + 1) r) x [y0 + i r, y0 + (i + 1) r)``.
Units are whatever the run's config states (cm for the paper's experiment, m for lidar logs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Grid"]


@dataclass(frozen=True)
class Grid:
    """A regular grid of ``shape = (H, W)`` square cells of side ``resolution``.

    Args:
        origin: (x0, y0) world coordinates of the lower-left corner of cell (0, 0)  # [unit]
        resolution: side of one cell  # [unit]
        shape: (H, W) number of rows (along y) and columns (along x)
    """

    origin: tuple[float, float]
    resolution: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if len(self.origin) != 2:
            raise ValueError(f"origin must be (x0, y0), got {self.origin!r}")
        if not (float(self.resolution) > 0.0) or self.resolution != self.resolution:
            raise ValueError(f"resolution must be a positive number, got {self.resolution!r}")
        if len(self.shape) != 2 or any(int(s) != s or s < 1 for s in self.shape):
            raise ValueError(f"shape must be (H, W) of positive integers, got {self.shape!r}")
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "shape", (int(self.shape[0]), int(self.shape[1])))

    # --- sizes -------------------------------------------------------------------------
    @property
    def H(self) -> int:  # noqa: N802 - the conventional name
        return self.shape[0]

    @property
    def W(self) -> int:  # noqa: N802
        return self.shape[1]

    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the whole grid, as matplotlib's ``imshow`` wants."""
        x0, y0 = self.origin
        return (x0, x0 + self.W * self.resolution, y0, y0 + self.H * self.resolution)

    # --- coordinates -------------------------------------------------------------------
    def centers(self, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """World coordinates of all cell centres in flat order.

        Returns:
            (H*W, 2) tensor of (x, y)  # [unit]
        """
        x0, y0 = self.origin
        r = self.resolution
        ys = y0 + (torch.arange(self.H, dtype=dtype, device=device) + 0.5) * r  # (H,)
        xs = x0 + (torch.arange(self.W, dtype=dtype, device=device) + 0.5) * r  # (W,)
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")  # (H, W) each
        return torch.stack([xx.reshape(-1), yy.reshape(-1)], dim=-1)

    def ij_of(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Integer (row, column) of the cell holding each point; may lie outside the grid.

        Args:
            xy: (..., 2) world points  # [unit]
        Returns:
            (i, j): two (...) int64 tensors (not clipped)
        """
        xy = torch.as_tensor(xy)
        x0, y0 = self.origin
        j = torch.floor((xy[..., 0] - x0) / self.resolution).to(torch.int64)
        i = torch.floor((xy[..., 1] - y0) / self.resolution).to(torch.int64)
        return i, j

    def contains_ij(self, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """Boolean mask of (row, column) pairs inside the grid."""
        return (i >= 0) & (i < self.H) & (j >= 0) & (j < self.W)

    def cell_of(self, xy: torch.Tensor) -> torch.Tensor:
        """Flat index of the cell holding each point, -1 outside the grid (or for NaN).

        Args:
            xy: (..., 2) world points  # [unit]
        Returns:
            (...) int64 flat indices in ``[-1, H*W)``
        """
        xy = torch.as_tensor(xy)
        finite = torch.isfinite(xy).all(dim=-1)
        i, j = self.ij_of(torch.where(finite[..., None], xy, torch.zeros_like(xy)))
        inside = self.contains_ij(i, j) & finite
        flat = i * self.W + j
        return torch.where(inside, flat, torch.full_like(flat, -1))

    # --- serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "resolution": self.resolution, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(origin=tuple(d["origin"]), resolution=float(d["resolution"]), shape=tuple(d["shape"]))

    @classmethod
    def covering(cls, x_min: float, y_min: float, x_max: float, y_max: float, resolution: float) -> "Grid":
        """The smallest grid of the given resolution that covers the box, anchored at (x_min, y_min)."""
        W = max(1, math.ceil((x_max - x_min) / resolution - 1e-9))
        H = max(1, math.ceil((y_max - y_min) / resolution - 1e-9))
        return cls(origin=(x_min, y_min), resolution=resolution, shape=(H, W))
