"""``"independent"``: per-cell Baum-Welch without a prior (eqs 18-19, 62), the baseline."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from torchmap.model import hmm
from torchmap.inference.monitor import ConvergenceMonitor
from torchmap.inference.solvers.base import (
    MAX_LOGIT, Problem, Solution, Solver, log_rho_from_gamma, progress_bar, roundoff, scaled_emission,
)

__all__ = ["IndependentSolver", "solve_independent"]


def _logit_from_counts(num: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """logit(num / (num + other)) computed as log num - log other, so a near 1 keeps its digits."""
    l = torch.log(num) - torch.log(other)
    l = torch.where((num == 0) & (other == 0), torch.zeros_like(l), l)  # no information: 0.5
    return l.clamp(-MAX_LOGIT, MAX_LOGIT)


@dataclass(frozen=True)
class IndependentSolver(Solver):
    """``"independent"``: per-cell Baum-Welch, no spatial prior (:func:`solve_independent`), the baseline.

    Args:
        max_iter: EM iterations (200); tol: relative change of the log-likelihood (1e-9);
            init_a: the starting a
    """

    name: ClassVar[str] = "independent"
    requires_prior: ClassVar[bool] = False

    max_iter: int = 200
    tol: float = 1e-9

    def solve(self, problem: Problem) -> Solution:
        return solve_independent(problem)


def solve_independent(p: Problem) -> Solution:
    """Per-cell Baum-Welch EM (eqs 18-19, 62) on the observed cells; no spatial prior.

    Cells never observed get the prior mean logits (0.9 / 0.99 by default) with the prior
    variance sigma_f^2 as their logit variance: without a prior there is nothing better to say.
    """
    max_iter, tol = p.max_iter, p.tol
    n = p.obs_cells.numel()
    em = p.emission
    l11 = torch.full((n,), p.init_logit, dtype=p.dtype, device=p.device)
    l22 = l11.clone()
    log_rho = torch.full((n, 2), math.log(0.5), dtype=p.dtype, device=p.device)
    monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_likelihood", roundoff_rtol=roundoff(p))
    bar = progress_bar(p, max_iter, "independent EM")
    while True:
        fb = hmm.forward_backward(scaled_emission(em), hmm.log_transition_from_logits(l11, l22), log_rho,
                                  full_gamma=em.learned)
        converged = monitor.report(fb.log_likelihood.sum() + em.log_prior())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=monitor.history[-1])
        if monitor.stop:
            break
        # Closed-form M-step. hmm.baum_welch_update gives a = xi_ii / row; we take the same
        # ratio in logit space, log xi_ii - log xi_ij, because a rounds to exactly 1.0 for
        # all-free cells long before its logit stops carrying information.
        # rho = gamma(0) as in hmm.baum_welch_update, kept in log space.
        l11 = _logit_from_counts(fb.xi[:, 0, 0], fb.xi[:, 0, 1])
        l22 = _logit_from_counts(fb.xi[:, 1, 1], fb.xi[:, 1, 0])
        log_rho = log_rho_from_gamma(fb.gamma)
        em.update(fb.gamma[..., 0])  # closed-form emission M-step (no-op for the paper's model)
        rho1 = torch.exp(log_rho[:, 0])
        if p.callback is not None:
            p.callback({"solver": "independent", "iteration": monitor.iter, "logit": torch.stack([l11, l22]),
                        "rho": rho1, "history": monitor.to_dict()})
    if bar is not None:
        bar.close()
    return Solution(
        logit=torch.stack([l11, l22]),
        cells=p.obs_cells,
        rho_obs=torch.exp(log_rho[:, 0]),
        history={"independent": monitor.to_dict()},
        iterations=monitor.iter,
        converged=converged,
        predict_rest=False,
    )
