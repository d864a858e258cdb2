"""GRF priors the solvers optimise over, and the ``PRIORS`` registry (DESIGN.md "Whitening").

A prior is one zero-mean Gaussian random field over a set of cells that both transition
fields share (the solver adds each field's mean logit). The solvers see it only through the
:class:`LogitPrior` protocol: whitened parameters ``w`` (2, n) map to logits at the prior's
cells by ``to_logit``, so the prior term of the log posterior is ``-|w|^2 / 2``.

Registry: ``PRIORS`` maps a name to a builder ``(grid, observed_cells (n_obs,) int64, kernel,
dtype, device) -> LogitPrior``. This module registers ``"dense"`` (Cholesky of K over the
observed cells); :mod:`torchmap.fftprior` registers ``"fft"`` and ``"auto"`` into it with
:func:`register_prior` when imported. Imports go one way: ``estimate -> solvers -> priors <-
fftprior``; this module imports neither.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import torch

from torchmap import grf
from torchmap.grid import Grid

__all__ = ["LogitPrior", "DensePrior", "PRIORS", "register_prior"]


@runtime_checkable
class LogitPrior(Protocol):
    """What a solver needs from a GRF prior (one zero-mean field; both fields share it).

    Attributes:
        n: number of whitened parameters w per field.
        cells: (n_points,) int64 flat grid indices of the points the prior covers; it must
            contain every observed cell.
    Methods:
        to_logit(w (..., n)) -> (..., n_points): the zero-mean field K^(1/2) w at ``cells``
            (the solver adds the prior mean logit of each field). With w ~ N(0, I) this has
            covariance K, so the prior term of the log posterior is -|w|^2 / 2.
        whiten(l (..., n_points)) -> (..., n) (optional): a w with to_logit(w) = l, used to
            start from ``init_a``; without it the solver starts from w = 0 (the prior mean).
        predictive_variance(observed (n_points,) bool) -> (n_points,) (optional): noise-free
            GP variance of each covered point given the observed ones; without it covered
            unobserved cells get NaN variance.
    """

    n: int
    cells: torch.Tensor

    def to_logit(self, w: torch.Tensor) -> torch.Tensor: ...


class DensePrior:
    """Dense zero-mean GRF prior over the observed cells (wraps ``grf.DenseGRFPrior``).

    Args:
        grid: the Grid
        cells: (n,) int64 flat indices of the covered cells
        kernel: ``grf.OUKernel``
        dtype, device: of the Cholesky factor
    """

    def __init__(self, grid: Grid, cells: torch.Tensor, kernel: grf.OUKernel, dtype, device) -> None:
        self.cells = cells.to(device)
        points = grid.centers(dtype=dtype, device=device)[self.cells]  # (n, 2)
        self.dense = grf.DenseGRFPrior(points, kernel, 0.0)
        self.n = self.dense.n
        self.points = points

    def to_logit(self, w: torch.Tensor) -> torch.Tensor:
        return self.dense.to_logit(w)

    def whiten(self, logit: torch.Tensor) -> torch.Tensor:
        return self.dense.whiten(logit)

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        """K^-1 v for v (..., n) (the paper's gradient, eqs 60-61, needs it)."""
        return torch.cholesky_solve(v.unsqueeze(-1), self.dense.chol).squeeze(-1)


def _build_dense(grid: Grid, observed_cells: torch.Tensor, kernel: grf.OUKernel, dtype, device) -> DensePrior:
    return DensePrior(grid, observed_cells, kernel, dtype, device)


#: name -> builder(grid, observed_cells (n_obs,) int64, kernel, dtype, device) -> LogitPrior
PRIORS: dict[str, Callable] = {"dense": _build_dense}


def register_prior(name: str, builder: Callable) -> None:
    """Register a prior builder under ``name`` (``torchmap.fftprior`` registers "fft", "auto")."""
    PRIORS[name] = builder
