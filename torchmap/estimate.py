"""MAP estimation of the Markov-chain field from per-loop log-odds grids (paper Sections 3-4).

Input: ``log_odds`` (T, H, W), one log-odds number per cell and loop, 0 = not observed in that
loop. Output: a :class:`~torchmap.dynmap.DynamicMap`. The objective every GRF solver maximises is
the log posterior of the logits l11 = logit(a11), l22 = logit(a22) and the initial occupancy
probabilities rho (no prior on rho, as the paper's eq 62):

    F(l11, l22, rho) = sum_c log p(O_c | a_c, rho_c) - U(l11) / 2 - U(l22) / 2      (+ const)

with U the GRF quadratic form (eq 40). The optimiser works on whitened parameters w with
l = mu + K^(1/2) w, so that U = |w|^2 (DESIGN.md "Whitening").

Solvers (registry ``SOLVERS``, chosen by name):

- ``"em"``: EM. E-step: ``hmm.forward_backward`` on all observed cells at once. M-step: eqs 57-58
  maximised over w by ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` with autograd, warm
  started from the previous w; rho = gamma(0) (eq 62). Every M-step is checked to be an ascent
  step on Q, so the log posterior never decreases (the monitor warns otherwise).
- ``"map"``: F maximised directly over (w, logit rho) by LBFGS through ``hmm.log_likelihood``.
  Same function as "em", same optimum.
- ``"paper"``: the paper's own procedure (Sections 4.1 and 6.4), to reproduce its Figures 14-21.
- ``"independent"``: per-cell Baum-Welch without prior (eqs 18-19), the baseline.

Priors (registry ``PRIORS``): ``"dense"`` covers the observed cells only (Cholesky of K_II);
unobserved cells are then predicted by ``grf.predict`` (eqs 66-67, 71). ``torchmap.fftprior``,
when present, registers ``"fft"`` / ``"auto"`` (a matrix-free prior over the whole grid): with a
prior covering every cell the unobserved cells come out of the same optimisation (the joint MAP
equals the paper's two-step answer, DESIGN.md "GP prediction") and no predict step is needed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import torch
from torch.nn.functional import logsigmoid

from torchmap import grf, hmm
from torchmap.dynmap import DynamicMap
from torchmap.emission import EMISSIONS, FixedLogOdds, LearnedHitRate
from torchmap.evidence import Evidence
from torchmap.grid import Grid
from torchmap.monitor import ConvergenceMonitor

__all__ = [
    "fit_map",
    "SOLVERS",
    "PRIORS",
    "register_prior",
    "LogitPrior",
    "DensePrior",
    "map_objective",
    "fake_unknown_mask",
]

# Logits are kept within +-MAX_LOGIT where a closed form would give +-inf (a count that is
# exactly zero): |l| = 40 means a within 4e-18 of 0 or 1, below float64 resolution near 1.
MAX_LOGIT = 40.0


# --------------------------------------------------------------------------------------
# Priors
# --------------------------------------------------------------------------------------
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


def _try_import_fftprior() -> None:
    """Import torchmap.fftprior if it exists: importing it registers "fft" and "auto"."""
    import importlib.util

    if importlib.util.find_spec("torchmap.fftprior") is not None:
        importlib.import_module("torchmap.fftprior")


def register_prior(name: str, builder: Callable) -> None:
    """Register a prior builder under ``name`` (``torchmap.fftprior`` registers "fft", "auto")."""
    PRIORS[name] = builder


# --------------------------------------------------------------------------------------
# The problem every solver receives
# --------------------------------------------------------------------------------------
@dataclass
class _Problem:
    grid: Grid
    emission: object  # torchmap.emission model over the observed cells (log_emission() -> (n_obs, T, 2))
    obs_cells: torch.Tensor  # (n_obs,) int64 flat indices of the observed cells
    mean_logit: torch.Tensor  # (2,) prior mean logits of a11, a22
    init_logit: float  # logit(init_a)
    kernel: grf.OUKernel
    prior: object | None  # LogitPrior, None for "independent"
    obs_pos: torch.Tensor | None  # (n_obs,) positions of the observed cells in prior.cells
    max_iter: int | None
    tol: float | None
    progress: bool | str
    callback: Callable | None
    state: dict | None
    options: dict
    dtype: torch.dtype
    device: torch.device
    warm: DynamicMap | None = None  # a previous map to start from (fresh monitor)


@dataclass
class _Solution:
    logit: torch.Tensor  # (2, n_cov) estimated logits at ``cells``
    cells: torch.Tensor  # (n_cov,) flat indices
    rho_obs: torch.Tensor  # (n_obs,) p(m_0 = occupied) of the observed cells
    history: dict
    iterations: int
    converged: bool
    predict_rest: bool = True  # False: cells not covered get the prior mean (no GP step)
    variance: torch.Tensor | None = None  # (n_cov,) logit variance at ``cells`` (default 0)
    extra: dict = field(default_factory=dict)


def _pop_options(options: dict, defaults: dict, solver: str) -> dict:
    unknown = set(options) - set(defaults)
    if unknown:
        raise ValueError(f"options: unknown key(s) {sorted(unknown)} for solver {solver!r}; known: {sorted(defaults)}")
    return {**defaults, **options}


def _log_rho_from_gamma(gamma: torch.Tensor) -> torch.Tensor:
    """(n, 2) log rho = log gamma(0) (eq 62), renormalised: gamma can exceed 1 by round-off."""
    lg = torch.log(gamma[:, 0, :])
    return lg - torch.logsumexp(lg, dim=-1, keepdim=True)


def _log_initial(log_rho_occ: torch.Tensor, log_rho_free: torch.Tensor) -> torch.Tensor:
    return torch.stack([log_rho_occ, log_rho_free], dim=-1)  # (n, 2)


def _bar(problem: _Problem, total: int, desc: str):
    """A tqdm bar named by the solver, after the caller's stage label when ``progress`` is one."""
    if not problem.progress:
        return None
    from tqdm.auto import tqdm

    label = problem.progress if isinstance(problem.progress, str) else None
    return tqdm(total=total, desc=f"{label} ({desc})" if label else desc, leave=False)


# --------------------------------------------------------------------------------------
# The objective (shared by "em", "map" and the tests)
# --------------------------------------------------------------------------------------
def map_objective(
    log_emission: torch.Tensor,
    logit_a11: torch.Tensor,
    logit_a22: torch.Tensor,
    logit_rho: torch.Tensor,
    w: torch.Tensor,
) -> torch.Tensor:
    """Log posterior F up to a constant: sum_c log p(O_c | a_c, rho_c) - |w|^2 / 2.

    Differentiable (forward algorithm only, ``hmm.log_likelihood``).

    Args:
        log_emission: (n, T, 2) normalised log emissions of the observed cells
        logit_a11, logit_a22: (n,) logits at the observed cells (= mean + K^(1/2) w there)
        logit_rho: (n,) logit of p(m_0 = occupied)
        w: (2, n_w) whitened parameters of both fields
    Returns:
        0-d tensor; the dropped constant is -n_w log(2 pi) - log|K| (it does not depend on w).
    """
    log_a = hmm.log_transition_from_logits(logit_a11, logit_a22)
    log_init = _log_initial(logsigmoid(logit_rho), logsigmoid(-logit_rho))
    return hmm.log_likelihood(log_emission, log_a, log_init).sum() - 0.5 * (w * w).sum()


def _q_transition(xi: torch.Tensor, l11: torch.Tensor, l22: torch.Tensor) -> torch.Tensor:
    """Transition part of EM's Q (eqs 57-58 without U): sum_c xi_ii log a + xi_ij log(1 - a)."""
    return (
        xi[:, 0, 0] * logsigmoid(l11)
        + xi[:, 0, 1] * logsigmoid(-l11)
        + xi[:, 1, 1] * logsigmoid(l22)
        + xi[:, 1, 0] * logsigmoid(-l22)
    ).sum()


# --------------------------------------------------------------------------------------
# "independent": per-cell Baum-Welch, no prior
# --------------------------------------------------------------------------------------
def _logit_from_counts(num: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """logit(num / (num + other)) computed as log num - log other, so a near 1 keeps its digits."""
    l = torch.log(num) - torch.log(other)
    l = torch.where((num == 0) & (other == 0), torch.zeros_like(l), l)  # no information: 0.5
    return l.clamp(-MAX_LOGIT, MAX_LOGIT)


def _solve_independent(p: _Problem) -> _Solution:
    """Per-cell Baum-Welch EM (eqs 18-19, 62) on the observed cells; no spatial prior.

    Cells never observed get the prior mean logits (0.9 / 0.99 by default) with the prior
    variance sigma_f^2 as their logit variance: without a prior there is nothing better to say.
    """
    _pop_options(p.options, {}, "independent")
    max_iter = 200 if p.max_iter is None else p.max_iter
    tol = 1e-9 if p.tol is None else p.tol
    n = p.obs_cells.numel()
    em = p.emission
    l11 = torch.full((n,), p.init_logit, dtype=p.dtype, device=p.device)
    l22 = l11.clone()
    log_rho = torch.full((n, 2), math.log(0.5), dtype=p.dtype, device=p.device)
    monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_likelihood", roundoff_rtol=_roundoff(p))
    bar = _bar(p, max_iter, "independent EM")
    while True:
        fb = hmm.forward_backward(em.log_emission(), hmm.log_transition_from_logits(l11, l22), log_rho,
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
        log_rho = _log_rho_from_gamma(fb.gamma)
        em.update(fb.gamma[..., 0])  # closed-form emission M-step (no-op for the paper's model)
        rho1 = torch.exp(log_rho[:, 0])
        if p.callback is not None:
            p.callback({"solver": "independent", "iteration": monitor.iter, "logit": torch.stack([l11, l22]),
                        "rho": rho1, "history": monitor.to_dict()})
    if bar is not None:
        bar.close()
    return _Solution(
        logit=torch.stack([l11, l22]),
        cells=p.obs_cells,
        rho_obs=torch.exp(log_rho[:, 0]),
        history={"independent": monitor.to_dict()},
        iterations=monitor.iter,
        converged=converged,
        predict_rest=False,
    )


def _roundoff(p: _Problem) -> float:
    return 1e-9 if p.dtype == torch.float64 else 1e-4


# --------------------------------------------------------------------------------------
# Helpers shared by the GRF solvers
# --------------------------------------------------------------------------------------
def _field_logits(p: _Problem, w: torch.Tensor) -> torch.Tensor:
    """(2, n_points) logits of both fields at the prior's points: mean + K^(1/2) w."""
    return p.mean_logit[:, None] + p.prior.to_logit(w)


def _initial_w(p: _Problem) -> torch.Tensor:
    n_points = p.prior.cells.shape[0]
    target = torch.full((2, n_points), p.init_logit, dtype=p.dtype, device=p.device) - p.mean_logit[:, None]
    if p.warm is not None:
        cells = torch.as_tensor(p.prior.cells, device=p.device)
        warm = torch.stack([p.warm.logit_a11.reshape(-1), p.warm.logit_a22.reshape(-1)]).to(p.device, p.dtype)
        target = warm[:, cells] - p.mean_logit[:, None]
    whiten = getattr(p.prior, "whiten", None)
    if whiten is None:
        return torch.zeros(2, p.prior.n, dtype=p.dtype, device=p.device)
    return whiten(target).detach().clone()


def _warm_log_rho(p: _Problem) -> torch.Tensor | None:
    """(n_obs, 2) log rho from the warm-start map, or None."""
    if p.warm is None:
        return None
    rho = p.warm.rho.reshape(-1).to(p.device, p.dtype)[p.obs_cells].clamp(1e-300, 1.0)
    return torch.stack([torch.log(rho), torch.log1p(-rho).clamp_min(-1e300)], dim=-1)


def _check_state(p: _Problem, solver: str, n_rho: int) -> tuple[torch.Tensor, torch.Tensor, ConvergenceMonitor] | None:
    """(w, log_rho (n, 2), monitor) from a checkpoint, or None when not resuming."""
    s = p.state
    if s is None:
        return None
    if not isinstance(s, dict) or s.get("solver") != solver:
        raise ValueError(f"state must be a dict saved by solver {solver!r} (state['solver'])")
    w = torch.as_tensor(s["w"], dtype=p.dtype, device=p.device)
    rho = torch.as_tensor(s["rho"], dtype=p.dtype, device=p.device)
    if w.shape != (2, p.prior.n):
        raise ValueError(f"state['w'] must have shape (2, {p.prior.n}), got {tuple(w.shape)}")
    if rho.shape != (n_rho,):
        raise ValueError(f"state['rho'] must have shape ({n_rho},), got {tuple(rho.shape)}")
    if "log_rho" in s:
        log_rho = torch.as_tensor(s["log_rho"], dtype=p.dtype, device=p.device)
        if log_rho.shape != (n_rho, 2):
            raise ValueError(f"state['log_rho'] must have shape ({n_rho}, 2), got {tuple(log_rho.shape)}")
    else:
        log_rho = torch.log(torch.stack([rho, 1.0 - rho], dim=-1))
    if isinstance(s.get("emission"), dict) and p.emission.learned:
        if s["emission"].get("name") != p.emission.state()["name"]:
            raise ValueError(f"state['emission'] is a {s['emission'].get('name')!r} model, the fit uses {p.emission.state()['name']!r}")
        p.emission.load_state(s["emission"])
    return w.clone(), log_rho.clone(), ConvergenceMonitor.from_dict(s["history"])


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


# --------------------------------------------------------------------------------------
# "em"
# --------------------------------------------------------------------------------------
def _solve_em(p: _Problem) -> _Solution:
    """EM with the GRF prior: E-step forward-backward, M-step LBFGS on whitened w (eqs 55-62).

    Options:
        mstep_max_iter (int, 50): LBFGS iterations per M-step.
    """
    opts = _pop_options(p.options, {"mstep_max_iter": 50}, "em")
    max_iter = 200 if p.max_iter is None else p.max_iter
    tol = 1e-10 if p.tol is None else p.tol
    n_obs = p.obs_cells.numel()
    em = p.emission
    resumed = _check_state(p, "em", n_obs)
    if resumed is None:
        w = _initial_w(p)
        log_rho = torch.full((n_obs, 2), math.log(0.5), dtype=p.dtype, device=p.device)
        if p.warm is not None:
            log_rho = _warm_log_rho(p)
        monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=_roundoff(p))
    else:
        w, log_rho, monitor = resumed
        monitor.tol, monitor.max_iter = tol, max_iter
    n_rejected = 0
    bar = _bar(p, max_iter, "EM")
    converged = monitor.converged
    while not monitor.stop:
        # E-step at the current parameters; its log-likelihood plus the prior term is the log
        # posterior F (up to a constant) of the parameters before this iteration's M-step.
        with torch.no_grad():
            l_obs = _field_logits(p, w)[:, p.obs_pos]  # (2, n_obs)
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
        log_rho = _log_rho_from_gamma(fb.gamma)
        em.update(fb.gamma[..., 0])  # emission M-step (closed form; exact, so F cannot drop)
        xi = fb.xi

        def q_fn(w_):
            l_ = _field_logits(p, w_)[:, p.obs_pos]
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
            p.callback(_em_state("em", w, log_rho, monitor, em))
    if bar is not None:
        bar.close()
    l = _field_logits(p, w).detach()
    return _Solution(
        logit=l, cells=p.prior.cells, rho_obs=torch.exp(log_rho[:, 0]), history={"em": monitor.to_dict()},
        iterations=monitor.iter, converged=converged, extra={"mstep_rejected": n_rejected, "w": w},
    )


def _em_state(solver: str, w: torch.Tensor, log_rho: torch.Tensor, monitor: ConvergenceMonitor, emission) -> dict:
    """Checkpoint: plain tensors and lists (torch.save-, npz- and, via .tolist(), JSON-able)."""
    return {
        "solver": solver,
        "iteration": monitor.iter,
        "w": w.detach().cpu().clone(),
        "rho": torch.exp(log_rho[:, 0]).detach().cpu().clone(),
        "log_rho": log_rho.detach().cpu().clone(),  # exact resume (rho alone loses ulps)
        "history": monitor.to_dict(),
        "emission": emission.state(),
    }


# --------------------------------------------------------------------------------------
# "map"
# --------------------------------------------------------------------------------------
def _solve_map(p: _Problem) -> _Solution:
    """Direct MAP: LBFGS on (w, logit rho) through the forward algorithm, by autograd.

    rho is free (no prior), so this maximises the same F as "em" (whose eq 62 update is rho's
    exact maximiser given the posterior). One monitor entry per LBFGS iteration.

    With a learned emission the emission parameters are updated in blocks: every
    ``emission_every`` LBFGS iterations one forward-backward pass gives the state posteriors
    and the emission takes its closed-form M-step, and rho its closed form gamma(0) (eq 62;
    LBFGS moves the rho logits, which go to +-inf for a cell whose first state is certain,
    only slowly). Both are exact EM steps, so F cannot drop; LBFGS then restarts its curvature
    history (the function changed). Convergence is accepted only when an emission update
    right after LBFGS converged changes F by less than ``tol`` as well.

    Options:
        emission_every (int, 10): LBFGS iterations between emission updates.
    """
    opts = _pop_options(p.options, {"emission_every": 10}, "map")
    every = int(opts["emission_every"])
    if every < 1:
        raise ValueError(f"options['emission_every'] must be >= 1, got {every}")
    max_iter = 1000 if p.max_iter is None else p.max_iter
    tol = 1e-12 if p.tol is None else p.tol
    n_obs = p.obs_cells.numel()
    n_w = p.prior.n
    em = p.emission
    resumed = _check_state(p, "map", n_obs)
    if resumed is None:
        w = _initial_w(p)
        logit_rho = torch.zeros(n_obs, dtype=p.dtype, device=p.device)
        if p.warm is not None:
            lr = _warm_log_rho(p)
            logit_rho = (lr[:, 0] - lr[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=_roundoff(p))
    else:
        w, log_rho, monitor = resumed
        logit_rho = (log_rho[:, 0] - log_rho[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        monitor.tol, monitor.max_iter = tol, max_iter

    x = torch.cat([w.reshape(-1), logit_rho]).detach().requires_grad_(True)
    log_em = em.log_emission()

    def parts(x_):
        w_ = x_[: 2 * n_w].reshape(2, n_w)
        l_ = _field_logits(p, w_)[:, p.obs_pos]
        return w_, l_, x_[2 * n_w :]

    def objective(x_):
        w_, l_, lr_ = parts(x_)
        return map_objective(log_em, l_[0], l_[1], lr_, w_) + em.log_prior()

    def new_optimiser():
        return torch.optim.LBFGS(
            [x], lr=1.0, max_iter=1, max_eval=30, history_size=30, line_search_fn="strong_wolfe",
            tolerance_grad=1e-12, tolerance_change=1e-15,
        )

    opt = new_optimiser()

    def closure():
        opt.zero_grad()
        loss = -objective(x)
        loss.backward()
        return loss

    bar = _bar(p, max_iter, "MAP")
    converged = monitor.converged
    if monitor.iter == 0:
        with torch.no_grad():
            converged = monitor.report(objective(x))
    def emission_step() -> None:
        """Closed-form EM steps of the emission and of rho at the current transitions."""
        nonlocal log_em, opt
        with torch.no_grad():
            _, l_, lr_ = parts(x)
            log_init = _log_initial(logsigmoid(lr_), logsigmoid(-lr_))
            fb = hmm.forward_backward(log_em, hmm.log_transition_from_logits(l_[0], l_[1]), log_init)
            em.update(fb.gamma[..., 0])
            log_rho = _log_rho_from_gamma(fb.gamma)
            x[2 * n_w :] = (log_rho[:, 0] - log_rho[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        log_em = em.log_emission()
        opt = new_optimiser()

    since_update = 0
    while not monitor.stop:
        if em.learned and since_update == every:
            emission_step()
            since_update = 0
        opt.step(closure)  # one LBFGS iteration (direction + strong-Wolfe line search)
        since_update += 1
        with torch.no_grad():
            converged = monitor.report(objective(x))
        if converged and em.learned and since_update > 1:
            # LBFGS settled for these rates; converged only if updating them changes nothing.
            emission_step()
            since_update = 0
            with torch.no_grad():
                before = monitor.history[-1]
                after = float(objective(x))
            if abs(after - before) >= monitor.tol * max(abs(before), 1e-300):
                monitor.converged = converged = False
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{monitor.history[-1]:.10g}")
        if p.callback is not None:
            xd = x.detach()
            lr = xd[2 * n_w :]
            p.callback(_em_state("map", xd[: 2 * n_w].reshape(2, n_w), _log_initial(logsigmoid(lr), logsigmoid(-lr)),
                                 monitor, em))
    if bar is not None:
        bar.close()
    xd = x.detach()
    w = xd[: 2 * n_w].reshape(2, n_w)
    return _Solution(
        logit=_field_logits(p, w).detach(), cells=p.prior.cells, rho_obs=torch.sigmoid(xd[2 * n_w :]),
        history={"map": monitor.to_dict()}, iterations=monitor.iter, converged=converged, extra={"w": w},
    )


# --------------------------------------------------------------------------------------
# "paper"
# --------------------------------------------------------------------------------------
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


def _solve_paper(p: _Problem) -> _Solution:
    """The paper's procedure: projected gradient line search in a-space (Sections 4.1, 6.4).

    Each iteration is one E-step (forward-backward at the current a) followed by one line-search
    step of each field along its a-space gradient (eqs 60-61), a single step length per field
    found by backtracking (Armijo) on that field's Q (eqs 57-58), with a kept inside
    [a_min, 1 - a_min]. Cells whose estimate reaches ``halt_at`` stop being searched (the
    paper's halt at 0.995). The fake unknown observations are applied by ``fit_map`` before the
    emissions are built. Runs to ``max_iter`` (800; 1500 in the paper's second experiment)
    unless ``tol`` > 0 is given. Dense prior only.

    Options:
        halt_at (0.995), trace_cells (list of up to four flat cell indices, [] by default),
        initial_step (1e-3), a_min (1e-6), fake_more_than (95), fake_n (45).
    """
    opts = _pop_options(
        p.options,
        {"halt_at": 0.995, "trace_cells": [], "initial_step": 1e-3, "a_min": 1e-6, "fake_more_than": 95, "fake_n": 45},
        "paper",
    )
    if not isinstance(p.prior, DensePrior):
        raise ValueError('prior: the "paper" solver needs the dense prior (prior="dense")')
    max_iter = 800 if p.max_iter is None else p.max_iter
    tol = 0.0 if p.tol is None else p.tol
    if p.emission.learned:
        raise ValueError('emission: the "paper" solver uses the paper\'s fixed emission (emission="paper")')
    n_obs = p.obs_cells.numel()
    log_emission = p.emission.log_emission()
    halt_at, a_min = float(opts["halt_at"]), float(opts["a_min"])
    trace_cells = [int(c) for c in opts["trace_cells"]]
    if len(trace_cells) > 4:
        raise ValueError(f"options['trace_cells'] must list at most four cells, got {len(trace_cells)}")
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
    monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=_roundoff(p))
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

    bar = _bar(p, max_iter, "paper LSM")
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
            log_rho = _log_rho_from_gamma(fb.gamma)  # eq 62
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
    return _Solution(
        logit=logit(a), cells=p.obs_cells, rho_obs=torch.exp(log_rho[:, 0]),
        history={"paper": monitor.to_dict(), "paper_trace": trace}, iterations=monitor.iter, converged=converged,
        extra={"n_halted_a11": int(halted[0].sum()), "n_halted_a22": int(halted[1].sum())},
    )


#: name -> solver(problem) -> solution. Choose with ``fit_map(..., solver=name)``.
SOLVERS: dict[str, Callable] = {
    "em": _solve_em,
    "map": _solve_map,
    "paper": _solve_paper,
    "independent": _solve_independent,
}


# --------------------------------------------------------------------------------------
# The public entry point
# --------------------------------------------------------------------------------------
def _build_emission(name: str, opts: dict, log_odds: torch.Tensor, counts, obs_cells: torch.Tensor, grid: Grid):
    """The emission model over the observed cells (rows in ``obs_cells`` order)."""
    T = log_odds.shape[0]
    if name == "paper":
        if opts:
            raise ValueError(f'emission_options: the "paper" emission takes none, got {sorted(opts)}')
        return FixedLogOdds(log_odds.reshape(T, -1)[:, obs_cells].T)
    known = {"classes", "init", "prior_occ", "prior_free"}
    unknown = set(opts) - known
    if unknown:
        raise ValueError(f"emission_options: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    classes = opts.get("classes")
    n_classes = None
    if classes is not None:
        classes = torch.as_tensor(classes).to(device=log_odds.device, dtype=torch.int64)
        if tuple(classes.shape) != tuple(grid.shape):
            raise ValueError(f"emission_options['classes'] must be an (H, W) = {grid.shape} int map, got {tuple(classes.shape)}")
        n_classes = int(classes.max()) + 1
        classes = classes.reshape(-1)[obs_cells]
    hits, passes = (c.reshape(T, -1)[:, obs_cells].T for c in counts)
    kw = {k: tuple(float(v) for v in opts[k]) for k in ("init", "prior_occ", "prior_free") if k in opts}
    return LearnedHitRate(hits, passes, classes, n_classes=n_classes, fixed=(name == "counts_fixed"), **kw)


def _probability(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}") from None
    if not (0.0 < v < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}")
    return v


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def fit_map(
    evidence,
    grid: Grid,
    *,
    solver: str = "em",
    lengthscale: float = 3.0,
    variance: float = 25.0,
    mean_a11: float = 0.9,
    mean_a22: float = 0.99,
    init_a: float = 0.5,
    max_iter: int | None = None,
    tol: float | None = None,
    device=None,
    dtype: torch.dtype = torch.float64,
    progress: bool | str = False,
    prior="dense",
    callback: Callable[[dict], None] | None = None,
    state: dict | None = None,
    options: dict | None = None,
    emission: str = "paper",
    emission_options: dict | None = None,
    warm_start: DynamicMap | None = None,
) -> DynamicMap:
    """Estimate the Markov-chain field from per-step evidence (or per-loop log-odds grids).

    Observed cells (at least one loop with L != 0) are estimated by the chosen solver; with the
    dense prior the others are then predicted by GP regression on the observed cells' logits
    (eqs 66-67, 71) and get their predictive variance.

    Args:
        evidence: a :class:`~torchmap.evidence.Evidence` (per-step hits, passes and log-odds),
            or a (T, H, W) tensor of per-loop log-odds (0 = not observed in that loop), T >= 2, finite.
        grid: the Grid, ``grid.shape == (H, W)``; its resolution and the length-scale share a unit.
        solver: a key of ``SOLVERS``: "em" (default), "map", "paper", "independent".
        lengthscale: OU kernel length-scale l [grid unit], > 0 (the paper: 3 cells).
        variance: OU kernel signal variance sigma_f^2 [logit^2], > 0 (the paper: 25).
        mean_a11, mean_a22: prior mean of a11, a22 as probabilities in (0, 1); the GRF mean is
            their logit. The defaults are the paper's (0.9 -> log 9, 0.99 -> log 99); at a
            converged optimum they turn never-occupied free cells into "low dynamic", because
            such cells carry no information on a11 (see README "What we found"). The config
            (``torchmap.config``) and the CLI use 0.5 / 0.5; pass those for Table 2 classes.
        init_a: initial a11 = a22 in (0, 1) (the paper: 0.5).
        max_iter: iteration cap; None = the solver's default (em 200, map 1000 LBFGS
            iterations, paper 800, independent 200).
        tol: relative change of the objective that counts as converged; None = the solver's
            default (em 1e-10, map 1e-12, paper 0 = run to max_iter, independent 1e-9).
        device, dtype: where and in what precision to compute (float64 CPU by default; float32
            on GPU works). The returned map's tensors live there too.
        progress: show a tqdm bar over iterations with the objective in the postfix; a string
            names the stage on the bar ("fit" -> "fit (MAP)").
        prior: "dense", another key of ``PRIORS`` ("fft", "auto" once ``torchmap.fftprior`` is
            imported), or a ``LogitPrior`` object (zero-mean field; its ``cells`` must contain
            every observed cell).
        callback: called as ``callback(state)`` after each iteration; "em" and "map" states are
            dicts {"solver", "iteration", "w" (2, n), "rho" (n_obs,), "log_rho" (n_obs, 2), "history"} of plain
            tensors and lists that can be passed back as ``state=`` to resume.
        state: a state from ``callback`` to resume from ("em", "map").
        options: solver-specific settings (see each solver's docstring), e.g. for "paper":
            {"trace_cells": [c1, c2, c3, c4], "halt_at": 0.995}; for "em": {"mstep_max_iter": 50}.
        emission: the observation model (:mod:`torchmap.emission`): "paper" (the fixed
            log-odds of the evidence, eqs 26-31), "learned" (hit rates per state learned in the
            same objective; needs evidence with hits and passes) or "counts_fixed" (the same
            model with the rates held at ``emission_options["init"]``).
        emission_options: for "learned" / "counts_fixed": ``classes`` ((H, W) int64 emission
            class of every cell, default one class), ``init`` ((q_occ, q_free), default
            (0.5, 0.01)), ``prior_occ`` / ``prior_free`` (Beta (a, b), default flat).
        warm_start: a DynamicMap on the same grid (e.g. the fit of slightly different evidence)
            whose logits, rho and learned emission rates are the starting point of "em" / "map"
            (a fresh convergence monitor; unlike ``state``, which resumes an interrupted run).
    Returns:
        DynamicMap with ``meta`` = {solver, prior, kernel, mean_a11, mean_a22, mean_logit_a11,
        mean_logit_a22, init_a, iterations, converged, n_observed, T, timings [s], ...} and
        ``history`` holding the solver's monitor (``to_dict``) and any traces.
    Raises:
        ValueError: on a bad argument (wrong shape, NaN/inf, a probability outside (0, 1), a
            non-positive length-scale/variance, no observed cell, unknown solver/prior/option).
    """
    t_start = time.perf_counter()
    # --- checks --------------------------------------------------------------------------
    if not isinstance(grid, Grid):
        raise ValueError(f"grid must be a torchmap.grid.Grid, got {type(grid).__name__}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {solver!r}")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype (torch.float64 or torch.float32), got {dtype!r}")
    lengthscale = _positive("lengthscale", lengthscale)
    variance = _positive("variance", variance)
    mean_a11 = _probability("mean_a11", mean_a11)
    mean_a22 = _probability("mean_a22", mean_a22)
    init_a = _probability("init_a", init_a)
    if max_iter is not None and not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be None or an integer >= 1, got {max_iter!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be None or a finite number >= 0, got {tol!r}")
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"options must be None or a dict, got {type(options).__name__}")
    if callback is not None and not callable(callback):
        raise ValueError("callback must be callable (state) -> None")
    device = torch.device("cpu") if device is None else torch.device(device)
    H, W = grid.shape
    if emission not in EMISSIONS:
        raise ValueError(f"emission must be one of {EMISSIONS}, got {emission!r}")
    if emission_options is not None and not isinstance(emission_options, dict):
        raise ValueError(f"emission_options must be None or a dict, got {type(emission_options).__name__}")
    if isinstance(evidence, Evidence):
        if evidence.grid.shape != (H, W):
            raise ValueError(f"evidence is on a {evidence.grid.shape} grid, grid is {(H, W)}")
        log_odds, counts = evidence.log_odds, (evidence.hits, evidence.passes) if evidence.has_counts else None
    else:
        log_odds, counts = torch.as_tensor(evidence), None
        if log_odds.ndim != 3 or tuple(log_odds.shape[1:]) != (H, W):
            raise ValueError(f"log_odds must have shape (T, H, W) = (T, {H}, {W}), got {tuple(log_odds.shape)}")
        if not (log_odds.is_floating_point() or log_odds.dtype in (torch.int32, torch.int64, torch.int16)):
            raise ValueError(f"log_odds must be a real tensor, got dtype {log_odds.dtype}")
    if log_odds.shape[0] < 2:
        raise ValueError(f"log_odds must hold at least two loops (T >= 2), got T = {log_odds.shape[0]}")
    log_odds = log_odds.to(device=device, dtype=dtype)
    if not torch.isfinite(log_odds).all():
        raise ValueError("log_odds must be finite (no NaN or inf); use 0 for 'not observed'")
    if emission != "paper" and counts is None:
        raise ValueError(f'emission "{emission}" needs evidence with hits and passes (a torchmap.evidence.Evidence '
                         "built with counts), not log-odds alone")
    T = log_odds.shape[0]
    opts = dict(options or {})

    # --- the paper's fake unknown observations (Section 6.4) -----------------------------
    n_faked_cells = 0
    if solver == "paper":
        more_than = int(opts.get("fake_more_than", 95))
        n_fake = int(opts.get("fake_n", 45))
        if n_fake > 0:
            fake = fake_unknown_mask(log_odds, more_than=more_than, n_fake=n_fake)
            n_faked_cells = int(fake.any(dim=0).sum())
            log_odds = torch.where(fake, torch.zeros_like(log_odds), log_odds)

    seen = log_odds != 0
    if counts is not None:
        counts = tuple(c.to(device=device, dtype=dtype) for c in counts)
        seen = seen | (counts[0] + counts[1] > 0)
    observed = seen.any(dim=0)  # (H, W)
    obs_cells = torch.nonzero(observed.reshape(-1)).squeeze(-1)  # (n_obs,)
    n_obs = int(obs_cells.numel())
    if n_obs == 0:
        raise ValueError("log_odds has no observed cell (every entry is 0); at least one L != 0 is needed")
    emission_model = _build_emission(emission, dict(emission_options or {}), log_odds, counts, obs_cells, grid)
    kernel = grf.OUKernel(lengthscale=lengthscale, variance=variance)
    mean_logit = torch.tensor(
        [math.log(mean_a11) - math.log1p(-mean_a11), math.log(mean_a22) - math.log1p(-mean_a22)], dtype=dtype, device=device
    )

    # --- prior -----------------------------------------------------------------------------
    prior_obj, obs_pos, prior_name = None, None, None
    if solver != "independent":
        if isinstance(prior, str):
            if prior not in PRIORS and prior in ("fft", "auto"):
                _try_import_fftprior()
            if prior not in PRIORS:
                raise ValueError(
                    f"prior must be one of {sorted(PRIORS)} (\"fft\"/\"auto\" need torchmap.fftprior) or a "
                    f"LogitPrior object, got {prior!r}"
                )
            prior_name = prior
            prior_obj = PRIORS[prior](grid, obs_cells, kernel, dtype, device)
        elif isinstance(prior, LogitPrior):
            prior_name = type(prior).__name__
            prior_obj = prior
        else:
            raise ValueError(f"prior must be a name in {sorted(PRIORS)} or an object with n, cells, to_logit; got {prior!r}")
        cells = torch.as_tensor(prior_obj.cells, device=device).to(torch.int64)
        pos_of = torch.full((grid.n_cells,), -1, dtype=torch.int64, device=device)
        pos_of[cells] = torch.arange(cells.numel(), device=device)
        obs_pos = pos_of[obs_cells]
        if bool((obs_pos < 0).any()):
            raise ValueError("prior.cells must contain every observed cell")
        zero = prior_obj.to_logit(torch.zeros(2, prior_obj.n, dtype=dtype, device=device))
        if tuple(zero.shape) != (2, cells.numel()) or bool(zero.abs().max() > 0):
            raise ValueError("prior.to_logit must map w (2, n) to a zero-mean field (2, n_points) (to_logit(0) = 0)")

    if warm_start is not None:
        if not isinstance(warm_start, DynamicMap) or warm_start.shape != (H, W):
            raise ValueError(f"warm_start must be a DynamicMap on the ({H}, {W}) grid")
        if solver not in ("em", "map"):
            raise ValueError(f'warm_start applies to the "em" and "map" solvers, not {solver!r}')
        if state is not None:
            raise ValueError("give warm_start or state (resume), not both")
        ws = warm_start.meta.get("emission") or {}
        if emission_model.learned and ws.get("name") == emission_model.state()["name"]:
            emission_model.load_state({"q_occ": ws["q_occ"], "q_free": ws["q_free"]})  # rates only
    problem = _Problem(
        grid=grid, emission=emission_model, obs_cells=obs_cells, mean_logit=mean_logit,
        init_logit=math.log(init_a) - math.log1p(-init_a), kernel=kernel, prior=prior_obj, obs_pos=obs_pos,
        max_iter=max_iter, tol=tol, progress=progress, callback=callback, state=state, options=opts,
        dtype=dtype, device=device, warm=warm_start,
    )
    t_setup = time.perf_counter()
    sol = SOLVERS[solver](problem)
    t_solve = time.perf_counter()

    # --- assemble the map ----------------------------------------------------------------
    n_cells = grid.n_cells
    logit = mean_logit[:, None].expand(2, n_cells).clone()  # (2, H*W) prior mean by default
    logit[:, sol.cells] = sol.logit.to(dtype)
    var = torch.zeros(n_cells, dtype=dtype, device=device)
    covered = torch.zeros(n_cells, dtype=torch.bool, device=device)
    covered[sol.cells] = True
    flat_obs = observed.reshape(-1)
    rest = ~covered
    if sol.predict_rest and bool(rest.any()):
        centers = grid.centers(dtype=dtype, device=device)
        centred = logit[:, obs_cells] - mean_logit[:, None]
        mean, v = grf.predict(centers[obs_cells], centred, centers[rest], kernel, 0.0, 0.0)
        logit[:, rest] = mean + mean_logit[:, None]
        var[rest] = v
    elif bool(rest.any()):
        var[rest] = variance  # no GP step: the prior variance
    covered_unobs = covered & ~flat_obs
    if bool(covered_unobs.any()):
        pv = getattr(prior_obj, "predictive_variance", None)
        if pv is not None:
            var[sol.cells] = torch.where(flat_obs[sol.cells], torch.zeros_like(var[sol.cells]), pv(flat_obs[sol.cells]))
        else:
            var[covered_unobs] = math.nan
    rho = torch.full((n_cells,), 0.5, dtype=dtype, device=device)
    rho[obs_cells] = sol.rho_obs.to(dtype)
    t_end = time.perf_counter()

    meta = {
        "solver": solver,
        "prior": prior_name,
        "kernel": {"name": "ou", "lengthscale": lengthscale, "variance": variance},
        "mean_a11": mean_a11,
        "mean_a22": mean_a22,
        "mean_logit_a11": float(mean_logit[0]),
        "mean_logit_a22": float(mean_logit[1]),
        "init_a": init_a,
        "iterations": sol.iterations,
        "converged": bool(sol.converged),
        "n_observed": n_obs,
        "T": T,
        "dtype": str(dtype).replace("torch.", ""),
        "device": str(device),
        "options": {k: v for k, v in opts.items()},
        "timings": {"setup_s": t_setup - t_start, "solve_s": t_solve - t_setup, "assemble_s": t_end - t_solve,
                    "total_s": t_end - t_start},
    }
    if solver == "paper":
        meta["n_faked_cells"] = n_faked_cells
    meta["emission"] = emission_model.state()
    meta.update({k: v for k, v in sol.extra.items() if k != "w"})
    return DynamicMap(
        grid=grid,
        logit_a11=logit[0].reshape(H, W),
        logit_a22=logit[1].reshape(H, W),
        rho=rho.reshape(H, W),
        logit_variance=torch.stack([var, var]).reshape(2, H, W),
        observed=observed,
        history=sol.history,
        meta=meta,
    )
