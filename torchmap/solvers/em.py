"""``"em"``: EM with the GRF prior (eqs 55-62).

E-step: ``hmm.forward_backward`` on all observed cells at once. M-step: eqs 57-58 maximised over
the whitened parameters w by ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` with autograd,
warm started from the previous w; rho = gamma(0) (eq 62); a learned emission takes its closed-form
M-step. Every M-step is checked to be an ascent step on Q, so the log posterior never decreases
(the monitor warns otherwise).
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch.nn.functional import logsigmoid

from torchmap import hmm
from torchmap.monitor import ConvergenceMonitor
from torchmap.solvers.base import (
    Problem, Solution, check_state, checkpoint_state, field_logits, initial_w, log_rho_from_gamma,
    pop_options, progress_bar, roundoff, warm_log_rho,
)

__all__ = ["solve_em"]


def _q_transition(xi: torch.Tensor, l11: torch.Tensor, l22: torch.Tensor) -> torch.Tensor:
    """Transition part of EM's Q (eqs 57-58 without U): sum_c xi_ii log a + xi_ij log(1 - a)."""
    return (
        xi[:, 0, 0] * logsigmoid(l11)
        + xi[:, 0, 1] * logsigmoid(-l11)
        + xi[:, 1, 1] * logsigmoid(l22)
        + xi[:, 1, 0] * logsigmoid(-l22)
    ).sum()


def _lbfgs_maximise(objective: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor, max_iter: int) -> torch.Tensor:
    """Maximise ``objective(x)`` from x0 with LBFGS (strong Wolfe); returns the new x (detached)."""
    x = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [x], lr=1.0, max_iter=max_iter, history_size=20, line_search_fn="strong_wolfe",
        tolerance_grad=1e-10, tolerance_change=1e-14,
    )

    def closure():
        opt.zero_grad()
        loss = -objective(x)
        loss.backward()
        return loss

    opt.step(closure)
    return x.detach()


def solve_em(p: Problem) -> Solution:
    """EM with the GRF prior: E-step forward-backward, M-step LBFGS on whitened w (eqs 55-62).

    Options:
        mstep_max_iter (int, 50): LBFGS iterations per M-step.
    """
    opts = pop_options(p.options, {"mstep_max_iter": 50}, "em")
    max_iter = 200 if p.max_iter is None else p.max_iter
    tol = 1e-10 if p.tol is None else p.tol
    n_obs = p.obs_cells.numel()
    em = p.emission
    resumed = check_state(p, "em", n_obs)
    if resumed is None:
        w = initial_w(p)
        log_rho = torch.full((n_obs, 2), math.log(0.5), dtype=p.dtype, device=p.device)
        if p.warm is not None:
            log_rho = warm_log_rho(p)
        monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=roundoff(p))
    else:
        w, log_rho, monitor = resumed
        monitor.tol, monitor.max_iter = tol, max_iter
    n_rejected = 0
    bar = progress_bar(p, max_iter, "EM")
    converged = monitor.converged
    while not monitor.stop:
        # E-step at the current parameters; its log-likelihood plus the prior term is the log
        # posterior F (up to a constant) of the parameters before this iteration's M-step.
        with torch.no_grad():
            l_obs = field_logits(p, w)[:, p.obs_pos]  # (2, n_obs)
            fb = hmm.forward_backward(
                em.log_emission(), hmm.log_transition_from_logits(l_obs[0], l_obs[1]), log_rho, full_gamma=em.learned
            )
            objective = fb.log_likelihood.sum() + em.log_prior() - 0.5 * (w * w).sum()
        converged = monitor.report(objective)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{monitor.history[-1]:.10g}")
        if monitor.stop:
            break
        # M-step. rho has a closed form (eq 62); the fields maximise eqs 57-58 jointly (they are
        # independent, so one LBFGS run on the concatenated w is the same as two).
        log_rho = log_rho_from_gamma(fb.gamma)
        em.update(fb.gamma[..., 0])  # emission M-step (closed form; exact, so F cannot drop)
        xi = fb.xi

        def q_fn(w_):
            l_ = field_logits(p, w_)[:, p.obs_pos]
            return _q_transition(xi, l_[0], l_[1]) - 0.5 * (w_ * w_).sum()

        with torch.no_grad():
            q_old = q_fn(w)
        w_new = _lbfgs_maximise(q_fn, w, opts["mstep_max_iter"])
        with torch.no_grad():
            q_new = q_fn(w_new)
        # Generalised EM needs Q(new) >= Q(old); keep the old w otherwise (never seen with
        # strong-Wolfe LBFGS, which only accepts decreasing steps, but cheap to guarantee).
        if torch.isfinite(q_new) and q_new >= q_old:
            w = w_new
        else:
            n_rejected += 1
        if p.callback is not None:
            p.callback(checkpoint_state("em", w, log_rho, monitor, em))
    if bar is not None:
        bar.close()
    l = field_logits(p, w).detach()
    return Solution(
        logit=l, cells=p.prior.cells, rho_obs=torch.exp(log_rho[:, 0]), history={"em": monitor.to_dict()},
        iterations=monitor.iter, converged=converged, extra={"mstep_rejected": n_rejected, "w": w},
    )
