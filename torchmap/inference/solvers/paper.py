"""``"paper"``: the paper's own procedure (Sections 4.1 and 6.4), to reproduce its Figures 14-21.

Projected gradient line search in a-space on the dense prior, with the paper's halt at 0.995 and
its fake unknown observations (:func:`fake_unknown_mask`, applied by :meth:`PaperSolver.prepare`
before the emissions are built).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from torchmap.model import hmm
from torchmap.inference.monitor import ConvergenceMonitor
from torchmap.prior.dense import DenseGRFPrior
from torchmap.inference.solvers.base import Problem, Solution, Solver, log_rho_from_gamma, progress_bar, roundoff

__all__ = ["PaperSolver", "solve_paper", "fake_unknown_mask"]


def fake_unknown_mask(log_odds: torch.Tensor, more_than: int = 95, n_fake: int = 45) -> torch.Tensor:
    """Which observations the paper's trick replaces by 'unknown' (L = 0), Section 6.4.

    For every cell with more than ``more_than`` free observations (L < 0), ``n_fake`` of them
    are chosen, spread evenly over that cell's free observations in time order: the free
    observation of rank r (0-based) among k is chosen iff floor((r+1) n/k) > floor(r n/k),
    which picks exactly n of the k (a Bresenham selection), deterministic and unbiased in time.

    Args:
        log_odds: (T, ...) per-loop log-odds
    Returns:
        (T, ...) bool, True where an observation is to be replaced by L = 0.
    """
    free = log_odds < 0
    k = free.sum(dim=0, keepdim=True)  # (1, ...)
    rank = torch.cumsum(free.to(torch.int64), dim=0) - 1  # rank among the cell's free obs
    k_safe = k.clamp_min(1)
    pick = torch.div((rank + 1) * n_fake, k_safe, rounding_mode="floor") > torch.div(
        rank * n_fake, k_safe, rounding_mode="floor"
    )
    return free & pick & (k > more_than)


@dataclass(frozen=True)
class PaperSolver(Solver):
    """``"paper"``: the paper's projected gradient line search (:func:`solve_paper`, Sections 4.1, 6.4).

    Its special cases live here: the fake unknown observations (:meth:`prepare`), the dense
    prior only (:meth:`prior_kind`), the paper's fixed emission (checked by :func:`solve_paper`).

    Args:
        max_iter: iterations (800; 1500 in the paper's second experiment); tol: 0 = run to
            max_iter; init_a: the starting a (the paper: 0.5)
        halt_at: a cell stops being searched when its a reaches this (0.995)
        trace_cells: up to four observed cells' flat indices whose a and dQ/da are traced
        initial_step: the first line search's step length (1e-3)
        a_min: a is kept inside [a_min, 1 - a_min] (1e-6)
        fake_more_than, fake_n: cells with more than ``fake_more_than`` free observations get
            ``fake_n`` of them replaced by 'unknown' (95, 45; ``fake_n = 0``: none)
    """

    name: ClassVar[str] = "paper"

    max_iter: int = 800
    tol: float = 0.0
    halt_at: float = 0.995
    trace_cells: tuple = ()
    initial_step: float = 1e-3
    a_min: float = 1e-6
    fake_more_than: int = 95
    fake_n: int = 45

    def __post_init__(self) -> None:
        super().__post_init__()
        cells = tuple(int(c) for c in self.trace_cells)
        if len(cells) > 4:
            raise ValueError(f"options['trace_cells'] must list at most four cells, got {len(cells)}")
        object.__setattr__(self, "trace_cells", cells)
        for key in ("fake_more_than", "fake_n"):
            v = getattr(self, key)
            if int(v) != v or v < 0:
                raise ValueError(f"options[{key!r}] must be a count >= 0, got {v!r}")
            object.__setattr__(self, key, int(v))

    def prior_kind(self, kind: str) -> str:
        """The dense prior: "dense", or "auto" read as "dense"."""
        if kind not in ("dense", "auto"):
            raise ValueError(f'the "paper" solver needs the dense prior ("dense" or "auto"), got {kind!r}')
        return "dense"

    def prepare(self, log_odds: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The paper's fake unknown observations (Section 6.4): :func:`fake_unknown_mask`'s
        entries set to L = 0; ``meta["n_faked_cells"]`` counts the cells that had any."""
        n_faked = 0
        if self.fake_n > 0:
            fake = fake_unknown_mask(log_odds, more_than=self.fake_more_than, n_fake=self.fake_n)
            n_faked = int(fake.any(dim=0).sum())
            log_odds = torch.where(fake, torch.zeros_like(log_odds), log_odds)
        return log_odds, {"n_faked_cells": n_faked}

    def solve(self, problem: Problem) -> Solution:
        return solve_paper(problem)


def solve_paper(p: Problem) -> Solution:
    """The paper's procedure: projected gradient line search in a-space (Sections 4.1, 6.4).

    Each iteration is one E-step (forward-backward at the current a) followed by one line-search
    step of each field along its a-space gradient (eqs 60-61), a single step length per field
    found by backtracking (Armijo) on that field's Q (eqs 57-58), with a kept inside
    [a_min, 1 - a_min]. Cells whose estimate reaches ``halt_at`` stop being searched (the
    paper's halt at 0.995). The fake unknown observations are applied by
    :meth:`PaperSolver.prepare` before the emissions are built. Runs to ``max_iter`` (800; 1500 in the paper's second experiment)
    unless ``tol`` > 0 is given. Dense prior only.

    Options:
        halt_at (0.995), trace_cells (list of up to four flat cell indices, [] by default),
        initial_step (1e-3), a_min (1e-6), fake_more_than (95), fake_n (45).
    """
    opts = p.options  # PaperSolver.options()
    if not isinstance(p.prior, DenseGRFPrior):
        raise ValueError('prior: the "paper" solver needs the dense prior (prior="dense")')
    max_iter, tol = p.max_iter, p.tol
    if p.emission.learned:
        raise ValueError('emission: the "paper" solver uses the paper\'s fixed emission (emission="paper")')
    n_obs = p.obs_cells.numel()
    log_emission = p.emission.log_emission()
    halt_at, a_min = float(opts["halt_at"]), float(opts["a_min"])
    trace_cells = [int(c) for c in opts["trace_cells"]]
    pos_of = torch.full((p.grid.n_cells,), -1, dtype=torch.int64)
    pos_of[p.obs_cells.cpu()] = torch.arange(n_obs)
    trace_pos = []
    for c in trace_cells:
        if not (0 <= c < p.grid.n_cells) or pos_of[c] < 0:
            raise ValueError(f"options['trace_cells']: cell {c} is not an observed cell's flat index")
        trace_pos.append(int(pos_of[c]))
    trace_pos_t = torch.tensor(trace_pos, dtype=torch.int64, device=p.device)

    mu = p.mean_logit
    a = torch.full((2, n_obs), torch.sigmoid(torch.tensor(p.init_logit)).item(), dtype=p.dtype, device=p.device)
    halted = torch.zeros(2, n_obs, dtype=torch.bool, device=p.device)
    log_rho = torch.full((n_obs, 2), math.log(0.5), dtype=p.dtype, device=p.device)
    step = torch.full((2,), float(opts["initial_step"]), dtype=p.dtype, device=p.device)
    monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=roundoff(p))
    trace = {"cells": trace_cells, "a11": [[] for _ in trace_pos], "a22": [[] for _ in trace_pos],
             "dq_da11": [[] for _ in trace_pos], "dq_da22": [[] for _ in trace_pos]}

    def logit(x):
        return torch.log(x) - torch.log1p(-x)

    def q_fields(a_, xi):
        """(2,) Q of each field (eqs 57-58) at a_ (2, n_obs)."""
        la = torch.log(a_)
        l1a = torch.log1p(-a_)
        data = torch.stack([xi[:, 0, 0] * la[0] + xi[:, 0, 1] * l1a[0], xi[:, 1, 1] * la[1] + xi[:, 1, 0] * l1a[1]])
        r = logit(a_) - mu[:, None]
        return data.sum(dim=1) - 0.5 * (p.prior.whiten(r) ** 2).sum(dim=1)

    def grad_fields(a_, xi):
        """(2, n_obs) dQ/da11, dQ/da22 (eqs 60-61)."""
        num = torch.stack([xi[:, 0, 0], xi[:, 1, 1]])
        den = torch.stack([xi[:, 0, 1], xi[:, 1, 0]])
        prior_grad = p.prior.solve(logit(a_) - mu[:, None]) / (a_ * (1.0 - a_))
        return num / a_ - den / (1.0 - a_) - prior_grad

    bar = progress_bar(p, max_iter, "paper LSM")
    converged = False
    while True:
        with torch.no_grad():
            la = logit(a)
            fb = hmm.forward_backward(log_emission, hmm.log_transition_from_logits(la[0], la[1]), log_rho, full_gamma=False)
            u = (p.prior.whiten(la - mu[:, None]) ** 2).sum()
            converged = monitor.report(fb.log_likelihood.sum() - 0.5 * u)
            xi = fb.xi
            g = grad_fields(a, xi)
            for k, pos in enumerate(trace_pos):
                trace["a11"][k].append(a[0, pos].item())
                trace["a22"][k].append(a[1, pos].item())
                trace["dq_da11"][k].append(g[0, pos].item())
                trace["dq_da22"][k].append(g[1, pos].item())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{monitor.history[-1]:.10g}")
        if monitor.stop or bool(halted.all()):
            break
        with torch.no_grad():
            log_rho = log_rho_from_gamma(fb.gamma)  # eq 62
            g = torch.where(halted, torch.zeros_like(g), g)
            q0 = q_fields(a, xi)
            t = step * 4.0  # try a longer step than last time, then backtrack
            accepted = torch.zeros(2, dtype=torch.bool, device=p.device)
            a_new = a.clone()
            for _ in range(60):  # backtracking halvings (loop over trials, not cells)
                cand = (a + t[:, None] * g).clamp(a_min, 1.0 - a_min)
                q1 = q_fields(cand, xi)
                # Armijo on the projected step: Q rises by at least 1e-4 of the linear prediction
                ok = q1 >= q0 + 1e-4 * (g * (cand - a)).sum(dim=1)
                newly = ok & ~accepted
                a_new = torch.where(newly[:, None], cand, a_new)
                step = torch.where(newly, t, step)
                accepted |= ok
                if bool(accepted.all()):
                    break
                t = torch.where(accepted, t, t * 0.5)
            a = a_new
            halted |= a >= halt_at
        if p.callback is not None:
            p.callback({"solver": "paper", "iteration": monitor.iter, "a": a.detach().cpu().clone(),
                        "history": monitor.to_dict()})
    if bar is not None:
        bar.close()
    return Solution(
        logit=logit(a), cells=p.obs_cells, rho_obs=torch.exp(log_rho[:, 0]),
        history={"paper": monitor.to_dict(), "paper_trace": trace}, iterations=monitor.iter, converged=converged,
        extra={"n_halted_a11": int(halted[0].sum()), "n_halted_a22": int(halted[1].sum())},
    )

