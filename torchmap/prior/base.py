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

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import torch

from torchmap.prior.kernel import OUKernel

__all__ = ["LogitPrior", "PRIORS", "register_prior", "GRFPrior"]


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


# --------------------------------------------------------------------------------------
# The prior spec: what ``fit_map(prior=...)`` takes
# --------------------------------------------------------------------------------------
#: The OU kernel's length-scale l [grid unit] and signal variance sigma_f^2 [logit^2] (the paper: 3 cells, 25).
DEFAULT_LENGTHSCALE = 3.0
DEFAULT_VARIANCE = 25.0


def _default_kernel() -> OUKernel:
    return OUKernel(lengthscale=DEFAULT_LENGTHSCALE, variance=DEFAULT_VARIANCE)


def _probability(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}") from None
    if not (0.0 < v < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class GRFPrior:
    """The GRF prior of the two logit fields (eq 40): which prior, its kernel and its means.

    Args:
        kind: a name in ``PRIORS`` ("dense", "fft", "auto") or a built :class:`LogitPrior`
            (zero-mean; its ``cells`` must contain every observed cell)
        kernel: the OU kernel (eq 38); also the GP prediction of cells the prior does not cover
        mean_a11, mean_a22: prior means of a11, a22 as probabilities in (0, 1); the field means
            are their logits. Default 0.5 (logit 0): an uninformed parameter then sits at Table
            2's "unknown" value (the paper's 0.9 / 0.99: docs/design.md "Prior means")
    Raises:
        ValueError: an unknown kind, a kernel that is not an ``OUKernel``, a mean outside (0, 1).
    """

    kind: object = "dense"
    kernel: OUKernel = field(default_factory=_default_kernel)
    mean_a11: float = 0.5
    mean_a22: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.kind, str):
            if self.kind not in PRIORS:
                raise ValueError(f"prior must be one of {sorted(PRIORS)} or a LogitPrior object, got {self.kind!r}")
        elif not isinstance(self.kind, LogitPrior):
            raise ValueError(f"prior must be a name in {sorted(PRIORS)} or an object with n, cells, to_logit; "
                             f"got {self.kind!r}")
        if not isinstance(self.kernel, OUKernel):
            raise ValueError(f"prior kernel must be a torchmap.prior.kernel.OUKernel, got {type(self.kernel).__name__}")
        object.__setattr__(self, "mean_a11", _probability("mean_a11", self.mean_a11))
        object.__setattr__(self, "mean_a22", _probability("mean_a22", self.mean_a22))

    @property
    def name(self) -> str:
        """The registry name, or the class name of a built prior (``meta["prior"]``)."""
        return self.kind if isinstance(self.kind, str) else type(self.kind).__name__

    def mean_logit(self, dtype: torch.dtype, device) -> torch.Tensor:
        """(2,) the field means logit(mean_a11), logit(mean_a22)."""
        return torch.tensor([math.log(p) - math.log1p(-p) for p in (self.mean_a11, self.mean_a22)],
                            dtype=dtype, device=device)

    def build(self, grid, obs_cells: torch.Tensor, dtype: torch.dtype, device) -> LogitPrior:
        """The LogitPrior over (at least) the observed cells ``obs_cells`` ((n_obs,) int64)."""
        if isinstance(self.kind, str):
            return PRIORS[self.kind](grid, obs_cells, self.kernel, dtype, device)
        return self.kind
