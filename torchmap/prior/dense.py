"""The dense GRF prior: a Cholesky factor of the kernel over a point set (Section 4).

``DenseGRFPrior`` is the reference prior over an arbitrary point set: it factorises
K = L L^T once, so that the optimiser works on whitened parameters w with l = mu + L w
(prior term |w|^2 / 2; the standard cure for slow, ill-conditioned GP-prior optimisation).
Over the observed cells of a grid (zero mean: the solver adds each field's mean logit) it is
the ``"dense"`` entry of ``PRIORS``, registered here; unobserved cells are then predicted by
:func:`torchmap.prior.kernel.predict` (eqs 66-67, 71).
"""

from __future__ import annotations

import math

import torch

from torchmap.model.grid import Grid
from torchmap.prior.base import register_prior
from torchmap.prior.kernel import OUKernel, mean_vector

__all__ = ["DenseGRFPrior"]


class DenseGRFPrior:
    """GRF prior N(mean, K) over a point set, with its Cholesky factor (eqs 37-43).

    Over grid cells (``cells`` given, :meth:`on_cells`) it is a :class:`~torchmap.prior.base.LogitPrior`;
    the solvers' ``"dense"`` prior is the zero-mean one over the observed cells.

    Args:
        points: (n, 2) coordinates of the points the field is defined on  # [unit]
        kernel: an ``OUKernel``
        mean: scalar or (n,) prior mean of the logits
        jitter: added to the diagonal, relative to the kernel variance (round-off guard)
        cells: (n,) int64 flat grid indices of the points, when they are a grid's cell centres;
            stored as ``self.cells`` (without it the prior has no ``cells`` attribute)
    """

    def __init__(self, points: torch.Tensor, kernel: OUKernel, mean, *, jitter: float = 1e-10,
                 cells: torch.Tensor | None = None) -> None:
        points = torch.as_tensor(points)
        if not torch.is_floating_point(points):
            points = points.to(torch.get_default_dtype())
        if points.ndim != 2 or points.shape[0] < 1:
            raise ValueError(f"points must be (n, d) with n >= 1, got {tuple(points.shape)}")
        self.points = points
        self.kernel = kernel
        self.n = points.shape[0]
        self.mean = mean_vector(mean, self.n, points, "mean")
        K = kernel(points, points)
        K.diagonal().add_(jitter * kernel.variance)
        self.chol = torch.linalg.cholesky(K)  # (n, n) lower
        if cells is not None:
            self.cells = cells

    @classmethod
    def on_cells(cls, grid: Grid, cells: torch.Tensor, kernel: OUKernel, dtype, device) -> DenseGRFPrior:
        """The zero-mean prior over grid cells (the solvers' ``"dense"`` prior).

        Args:
            grid: the Grid
            cells: (n,) int64 flat indices of the covered cells
            kernel: ``OUKernel``
            dtype, device: of the Cholesky factor
        """
        cells = cells.to(device)
        points = grid.centers(dtype=dtype, device=device)[cells]  # (n, 2)
        return cls(points, kernel, 0.0, cells=cells)

    def to_logit(self, w: torch.Tensor) -> torch.Tensor:
        """Logits from whitened parameters: l = mean + L w.  w: (..., n) -> (..., n)."""
        return self.mean + w @ self.chol.T

    def whiten(self, logit: torch.Tensor) -> torch.Tensor:
        """Inverse of ``to_logit``: w = L^-1 (l - mean).  (..., n) -> (..., n)."""
        r = (torch.as_tensor(logit, dtype=self.chol.dtype) - self.mean).unsqueeze(-1)
        return torch.linalg.solve_triangular(self.chol, r, upper=False).squeeze(-1)

    def quad(self, logit: torch.Tensor) -> torch.Tensor:
        """U = (l - mu)^T K^-1 (l - mu) (eq 40/43).  (..., n) -> (...)."""
        return (self.whiten(logit) ** 2).sum(dim=-1)

    def log_prob(self, logit: torch.Tensor) -> torch.Tensor:
        """log N(l; mu, K) (eq 39/42, as a density of the logits).  (..., n) -> (...)."""
        half_logdet = torch.log(torch.diagonal(self.chol)).sum()
        return -0.5 * self.quad(logit) - half_logdet - 0.5 * self.n * math.log(2 * math.pi)

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        """K^-1 v for v (..., n) (the paper's gradient, eqs 60-61, needs it)."""
        return torch.cholesky_solve(v.unsqueeze(-1), self.chol).squeeze(-1)


def _build_dense(grid: Grid, observed_cells: torch.Tensor, kernel: OUKernel, dtype, device) -> DenseGRFPrior:
    return DenseGRFPrior.on_cells(grid, observed_cells, kernel, dtype, device)


# "dense" in the registry of fit_map(prior=...); torchmap.prior imports this module.
register_prior("dense", _build_dense)
