"""What a GRF prior is to the solvers, and the ``PRIORS`` registry (docs/design.md "Whitening").

A prior is one zero-mean Gaussian random field over a set of cells that both transition
fields share (the solver adds each field's mean logit). The solvers see it only through the
:class:`LogitPrior` protocol: whitened parameters ``w`` (2, n) map to logits at the prior's
cells by ``to_logit``, so the prior term of the log posterior is ``-|w|^2 / 2``.

Registry: ``PRIORS`` maps a name to a builder ``(grid, observed_cells (n_obs,) int64, kernel,
dtype, device) -> LogitPrior``. :mod:`torchmap.prior.dense` registers ``"dense"`` (Cholesky of
K over the observed cells), :mod:`torchmap.prior.fft` ``"fft"`` and ``"auto"``, each with
:func:`register_prior`; the package (``torchmap.prior``) imports both, so the registry is full
whichever of its modules is imported. This module imports neither.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import torch

__all__ = ["LogitPrior", "PRIORS", "register_prior"]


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


#: name -> builder(grid, observed_cells (n_obs,) int64, kernel, dtype, device) -> LogitPrior
PRIORS: dict[str, Callable] = {}


def register_prior(name: str, builder: Callable) -> None:
    """Register a prior builder under ``name`` (``torchmap.prior.dense`` registers "dense",
    ``torchmap.prior.fft`` "fft" and "auto")."""
    PRIORS[name] = builder
