"""Shared synthetic problems drawn from the model itself (importable by any test).

``make_reference_problem`` draws a smooth GRF of logits (OU kernel, the model's prior) for a11
and a22 on a small grid, runs one two-state Markov chain per cell over T loops, and emits noisy
per-loop log-odds L = +-(2..6) (sign = true state, flipped with a small probability) with
uneven coverage: a densely observed block, a sparsely observed band, a rarely observed band, and
regions never observed (an interior hole and the right-hand columns). Everything is seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bench import coverage_pattern  # noqa: F401  (used below and re-exported)
from torchmap.model.dynmap import DynamicMap
from torchmap.model.grid import Grid


@dataclass
class ReferenceProblem:
    """One synthetic data set and its truth.

    Attributes:
        grid: (H, W) grid of unit cells.
        log_odds: (T, H, W) float64 per-loop log-odds, 0 where not observed.
        true_logit_a11, true_logit_a22: (H, W) the field the data were drawn from.
        states: (T, H, W) bool, True = occupied (state 0).
        coverage: (H, W) probability that a cell is observed in a loop.
        lengthscale, variance: OU kernel used to draw the field [cells], [logit^2].
        mean_a11, mean_a22: prior mean probabilities used to draw the field.
    """

    grid: Grid
    log_odds: torch.Tensor
    true_logit_a11: torch.Tensor
    true_logit_a22: torch.Tensor
    states: torch.Tensor
    coverage: torch.Tensor
    lengthscale: float
    variance: float
    mean_a11: float
    mean_a22: float

    @property
    def observed(self) -> torch.Tensor:
        """(H, W) bool: at least one loop with L != 0."""
        return (self.log_odds != 0).any(dim=0)

    @property
    def n_obs(self) -> torch.Tensor:
        """(H, W) number of loops in which each cell was observed."""
        return (self.log_odds != 0).sum(dim=0)

    def fit_kwargs(self) -> dict:
        """The prior the data were drawn from, as ``fit_map`` keywords."""
        return {"lengthscale": self.lengthscale, "variance": self.variance,
                "mean_a11": self.mean_a11, "mean_a22": self.mean_a22}




def make_reference_problem(
    H: int = 20,
    W: int = 20,
    T: int = 80,
    *,
    seed: int = 0,
    lengthscale: float = 4.0,
    variance: float = 2.0,
    mean_a11: float = 0.8,
    mean_a22: float = 0.9,
    flip: float = 0.05,
    magnitude: tuple[float, float] = (2.0, 6.0),
    coverage: torch.Tensor | None = None,
) -> ReferenceProblem:
    """Draw a reference problem from the model (see the module docstring).

    Args:
        H, W: grid shape (unit cells, origin (0, 0)).
        T: number of loops.
        seed: torch generator seed.
        lengthscale, variance: OU kernel of the logit fields [cells], [logit^2].
        mean_a11, mean_a22: prior mean probabilities (the field mean is their logit).
        flip: probability that an observation's sign is wrong.
        magnitude: range of |L| of one observation (uniform).
        coverage: (H, W) observation probability per loop; ``coverage_pattern`` by default.
    """
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(H, W))
    xy = grid.centers()
    d = torch.cdist(xy, xy)
    K = variance * torch.exp(-d / lengthscale) + 1e-10 * variance * torch.eye(H * W, dtype=torch.float64)
    chol = torch.linalg.cholesky(K)
    z = torch.randn(2, H * W, generator=g, dtype=torch.float64)
    mu = torch.tensor([math.log(mean_a11 / (1 - mean_a11)), math.log(mean_a22 / (1 - mean_a22))], dtype=torch.float64)
    logits = mu[:, None] + z @ chol.T  # (2, H*W)
    a11, a22 = torch.sigmoid(logits[0]), torch.sigmoid(logits[1])
    # initial state from the stationary distribution (eq 6)
    p_occ = (1 - a22) / (2 - a11 - a22)
    occ = torch.rand(H * W, generator=g, dtype=torch.float64) < p_occ
    states = [occ]
    for _ in range(1, T):  # loop over time, vectorised over cells
        stay = torch.where(occ, a11, a22)
        keep = torch.rand(H * W, generator=g, dtype=torch.float64) < stay
        occ = torch.where(keep, occ, ~occ)
        states.append(occ)
    states_t = torch.stack(states).reshape(T, H, W)
    cov = coverage_pattern(H, W) if coverage is None else coverage.to(torch.float64)
    seen = torch.rand(T, H, W, generator=g, dtype=torch.float64) < cov
    lo, hi = magnitude
    mag = lo + (hi - lo) * torch.rand(T, H, W, generator=g, dtype=torch.float64)
    sign = torch.where(states_t, 1.0, -1.0).to(torch.float64)
    wrong = torch.rand(T, H, W, generator=g, dtype=torch.float64) < flip
    sign = torch.where(wrong, -sign, sign)
    log_odds = torch.where(seen, sign * mag, torch.zeros_like(mag))
    return ReferenceProblem(
        grid=grid, log_odds=log_odds, true_logit_a11=logits[0].reshape(H, W), true_logit_a22=logits[1].reshape(H, W),
        states=states_t, coverage=cov, lengthscale=lengthscale, variance=variance, mean_a11=mean_a11, mean_a22=mean_a22,
    )


def random_map(grid: Grid, seed: int, emission: dict | None = None) -> DynamicMap:
    """A DynamicMap with random chains (a11, a22 in about (0.05, 0.99)) and rho."""
    g = torch.Generator().manual_seed(seed)
    H, W = grid.shape
    l11 = -3.0 + 7.5 * torch.rand(H, W, generator=g, dtype=torch.float64)
    l22 = -3.0 + 7.5 * torch.rand(H, W, generator=g, dtype=torch.float64)
    rho = 0.05 + 0.9 * torch.rand(H, W, generator=g, dtype=torch.float64)
    return DynamicMap(grid, l11, l22, rho, torch.zeros(2, H, W, dtype=torch.float64), torch.ones(H, W, dtype=torch.bool),
                      meta={"emission": emission or {"name": "paper"}})


def random_counts(T: int, H: int, W: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (T, H, W) hit and pass counts, about a third of the cell-steps unobserved."""
    g = torch.Generator().manual_seed(seed)
    seen = torch.rand(T, H, W, generator=g) < 0.67
    hits = torch.randint(0, 3, (T, H, W), generator=g).to(torch.float64) * seen
    passes = torch.randint(0, 5, (T, H, W), generator=g).to(torch.float64) * seen
    return hits, passes
