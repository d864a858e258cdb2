"""``"map"``: the log posterior F maximised directly over (w, logit rho) by LBFGS.

The forward algorithm (``hmm.log_likelihood``) is differentiated by autograd; same function as
"em", same optimum. A learned emission is updated in closed-form blocks between LBFGS runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch.nn.functional import logsigmoid

from torchmap.model import hmm
from torchmap.inference.lbfgs import LBFGS
from torchmap.inference.monitor import ConvergenceMonitor
from torchmap.inference.solvers.base import (
    MAX_LOGIT, Problem, Solution, check_state, checkpoint_state, field_logits, initial_w, log_initial,
    Solver, log_rho_from_gamma, map_objective, progress_bar, release_freed_memory, roundoff, scaled_emission,
    warm_log_rho,
)

__all__ = ["MapSolver", "solve_map"]


#: The "map" solver's defaults, shared with the CLI (config.FitConfig.map_max_iter / map_tol;
#: tests/test_config.py checks that they agree). 150 iterations do not converge on the paper
#: run or on 10^4 synthetic cells (582 iterations there); the default run's recall moves by at
#: most 0.011 per class with 1000 (docs/speed.md "When the map solver stops").
DEFAULT_MAX_ITER = 150
DEFAULT_TOL = 1e-8
#: Convergence also needs the RMS gradient of F over (w, logit rho) at most this. In the
#: whitened coordinates the prior's Hessian is the identity, so near a (local) optimum where
#: the data's Hessian is positive semi-definite the Newton step to it is at most |grad|_2 in
#: the posterior's Mahalanobis norm: RMS <= 1e-3 bounds the remaining step at 1e-3 posterior
#: standard deviations per parameter (root mean square), and the remaining gain of F at
#: n * 1e-6 / 2 nats. A flat stretch of F alone (relative change < tol) is not convergence.
DEFAULT_GTOL = 1e-3
#: LBFGS curvature pairs kept (option ``history_size``; None = this many, fewer where they
#: would hold more than ``HISTORY_BUDGET_BYTES``). Each pair is two vectors of
#: (2 n_points + n_observed) numbers: at 10^6 cells 30 pairs hold 1.3 GB.
DEFAULT_HISTORY = 30
#: Memory for the LBFGS pairs when ``history_size`` is None: 30 pairs up to about 4 x 10^5
#: cells (2.7 parameters per cell), 12 at 10^6 (to fit in 4 GiB in all there).
#: With a learned emission and the default restarts, LBFGS never holds more than
#: ``emission_every`` (10) pairs anyway.
HISTORY_BUDGET_BYTES = 512 * 2**20
#: The fewest pairs the budget rule gives.
MIN_HISTORY = 3


def auto_history(n_params: int, itemsize: int = 8) -> int:
    """LBFGS pairs for ``n_params`` parameters: ``DEFAULT_HISTORY`` within ``HISTORY_BUDGET_BYTES``."""
    pair_bytes = 2 * max(int(n_params), 1) * int(itemsize)
    return int(min(DEFAULT_HISTORY, max(MIN_HISTORY, HISTORY_BUDGET_BYTES // pair_bytes)))
#: LBFGS iterations between emission updates (a learned emission's closed-form block steps).
DEFAULT_EMISSION_EVERY = 10
#: Restart LBFGS after each emission update (False) or keep its curvature pairs (True). Keeping
#: them is the better optimiser (on the paper run's evidence: converged in 642-692 iterations
#: at a higher F, against not converged after 1000 with restarts) and the worse map: at 150
#: iterations the default command's mean object recall fell on all four worlds (paper 0.790 ->
#: 0.770, hall 0.693 -> 0.674, ell 0.706 -> 0.651, slant 0.677 -> 0.640), as it does when
#: the fit is run to convergence. The early stop is a regulariser here (docs/speed.md "When the map solver stops").
DEFAULT_KEEP_CURVATURE = False
#: LBFGS iterations between returns of freed heap pages to the OS (``release_freed_memory``):
#: every iteration re-faults the ~0.6 GB of temporaries an iteration allocates at 10^6 cells
#: (measured +61 s of system time over 150 iterations), never lets glibc's fragments grow.
TRIM_EVERY = 10
#: Trim only when the parameters (w, logit rho) take at least this many bytes: below it an
#: iteration's temporaries are a few hundred kB, nothing to give back, and each trim only makes
#: the next iteration fault its pages in again (the default run's final fit, 3990 observed
#: cells, 150 iterations: 0.33 s of system time with trims, 0.10 s without, the same iterates).
TRIM_MIN_BYTES = 4 * 2**20


@dataclass(frozen=True)
class MapSolver(Solver):
    """``"map"``: LBFGS on the log posterior F over (w, logit rho), by autograd (:func:`solve_map`).

    Args:
        max_iter: LBFGS iterations (``DEFAULT_MAX_ITER``); tol: relative change of F
            (``DEFAULT_TOL``); init_a: the starting a
        emission_every: LBFGS iterations between emission updates, >= 1
        gtol: RMS gradient bound of convergence (``DEFAULT_GTOL``); None = the relative change alone
        history_size: LBFGS curvature pairs, an int >= 1; None = :func:`auto_history`
        keep_curvature: keep LBFGS's pairs across emission updates (``DEFAULT_KEEP_CURVATURE``)
    """

    name: ClassVar[str] = "map"
    resumable: ClassVar[bool] = True

    max_iter: int = DEFAULT_MAX_ITER
    tol: float = DEFAULT_TOL
    emission_every: int = DEFAULT_EMISSION_EVERY
    gtol: float | None = DEFAULT_GTOL
    history_size: int | None = None
    keep_curvature: bool = DEFAULT_KEEP_CURVATURE

    def __post_init__(self) -> None:
        super().__post_init__()
        every = self.emission_every
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"options['emission_every'] must be an integer >= 1, got {every!r}")
        h = self.history_size
        if h is not None and (isinstance(h, bool) or not isinstance(h, int) or h < 1):
            raise ValueError(f"options['history_size'] must be None or an int >= 1, got {h!r}")
        g = self.gtol
        if g is not None and not (isinstance(g, (int, float)) and g >= 0 and math.isfinite(g)):
            raise ValueError(f"options['gtol'] must be None or a finite number >= 0, got {g!r}")
        object.__setattr__(self, "keep_curvature", bool(self.keep_curvature))

    def solve(self, problem: Problem) -> Solution:
        return solve_map(problem)


def solve_map(p: Problem) -> Solution:
    """Direct MAP: LBFGS on (w, logit rho) through the forward algorithm, by autograd.

    rho is free (no prior), so this maximises the same F as "em" (whose eq 62 update is rho's
    exact maximiser given the posterior). One monitor entry per LBFGS iteration.

    With a learned emission the emission parameters are updated in blocks: every
    ``emission_every`` LBFGS iterations one forward-backward pass gives the state posteriors
    and the emission takes its closed-form M-step, and rho its closed form gamma(0) (eq 62;
    LBFGS moves the rho logits, which go to +-inf for a cell whose first state is certain,
    only slowly). Both are exact EM steps, so F cannot drop. By default LBFGS then restarts
    (the function changed), so it never holds more than ``emission_every`` curvature pairs;
    ``keep_curvature=True`` keeps them across the update (a few shared rates hardly change
    the Hessian in (w, rho)) and drops only the pair that would straddle it: it converges
    sooner and higher, and gives worse maps at the default cap (``DEFAULT_KEEP_CURVATURE``).
    Convergence is accepted only when an emission update right after LBFGS converged changes
    F by less than ``tol`` as well.

    Converged: the relative change of F below ``tol`` and the RMS gradient at most ``gtol``
    (``DEFAULT_GTOL``); the monitor keeps the RMS gradient of every iteration (``grad_norms``).
    F, its gradient and LBFGS's own first evaluation of each step are one evaluation: the line
    search's accepted point, cached.

    Options:
        emission_every (int, 10): LBFGS iterations between emission updates.
        gtol (float or None, ``DEFAULT_GTOL``): RMS gradient bound of convergence; None = the
            relative change alone.
        history_size (int or None): LBFGS curvature pairs kept (memory: two parameter-sized
            vectors each); None = :func:`auto_history` (``DEFAULT_HISTORY`` within
            ``HISTORY_BUDGET_BYTES``).
        keep_curvature (bool, ``DEFAULT_KEEP_CURVATURE``): keep LBFGS's pairs across
            emission updates instead of restarting it.
    """
    opts = p.options  # MapSolver.options(): checked there
    every, keep_curvature, history, gtol = (opts["emission_every"], bool(opts["keep_curvature"]), opts["history_size"],
                                            opts["gtol"])
    max_iter, tol = p.max_iter, p.tol
    n_obs = p.obs_cells.numel()
    n_w = p.prior.n
    em = p.emission
    resumed = check_state(p, "map", n_obs)
    if resumed is None:
        w = initial_w(p)
        logit_rho = torch.zeros(n_obs, dtype=p.dtype, device=p.device)
        if p.warm is not None:
            lr = warm_log_rho(p)
            logit_rho = (lr[:, 0] - lr[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        monitor = ConvergenceMonitor(tol=tol, max_iter=max_iter, name="log_posterior", roundoff_rtol=roundoff(p),
                                     gtol=gtol)
    else:
        w, log_rho, monitor = resumed
        logit_rho = (log_rho[:, 0] - log_rho[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        monitor.tol, monitor.max_iter, monitor.gtol = tol, max_iter, gtol

    x = torch.cat([w.reshape(-1), logit_rho]).detach().requires_grad_(True)
    if history is None:
        history = auto_history(x.numel(), x.element_size())
    trim = x.numel() * x.element_size() >= TRIM_MIN_BYTES
    # The compiled E-step's compact form (one ratio per cell-step, no exp per step): built
    # once per emission, read at every evaluation.
    log_em = scaled_emission(em)

    def parts(x_):
        w_ = x_[: 2 * n_w].reshape(2, n_w)
        # index_select, not [:, obs_pos]: the same values, and a backward that is a plain
        # index_add (advanced indexing's backward is an accumulating index_put, slower at 10^6)
        l_ = torch.index_select(field_logits(p, w_), 1, p.obs_pos)
        return w_, l_, x_[2 * n_w :]

    def objective(x_):
        w_, l_, lr_ = parts(x_)
        return map_objective(log_em, l_[0], l_[1], lr_, w_) + em.log_prior()

    def new_optimiser():
        return LBFGS(
            x, lr=1.0, max_iter=1, max_eval=30, history_size=history, line_search_fn="strong_wolfe",
            tolerance_grad=1e-12, tolerance_change=1e-15,
        )

    opt = new_optimiser()
    # The last evaluation (point, -F, gradient). LBFGS's step() starts by evaluating the point
    # where its previous line search ended, and the monitor needs F and the gradient there too:
    # both are that line search's accepted evaluation (the same floating-point x), so the
    # cache turns two of the three evaluations per iteration into lookups.
    cache: dict = {}

    def closure():
        xd = x.detach()
        if cache and torch.equal(xd, cache["x"]):
            # The cached gradient itself, not a copy: nothing writes to a parameter's .grad
            # in place (LBFGS reads it through a concatenated copy, and every evaluation
            # starts from zero_grad(), which drops it, so backward makes a new tensor).
            x.grad = cache["grad"]
            return cache["loss"]
        opt.zero_grad()
        loss = -objective(x)
        loss.backward()
        # the point copied into the buffer of the last one: a fresh clone per evaluation would be
        # one more parameter-sized block in the heap's churn (26 MB at 10^6 cells)
        point = cache.get("x")
        if point is None:
            point = xd.clone()
        else:
            point.copy_(xd)
        cache.update(x=point, loss=loss.detach(), grad=x.grad.detach())
        return loss

    def current() -> tuple[float, float]:
        """(F, RMS of grad F over (w, logit rho)) at x, from the cache where x was just evaluated."""
        loss = closure()
        g = cache["grad"]
        return -float(loss.detach()), float(g.norm()) / math.sqrt(max(g.numel(), 1))

    bar = progress_bar(p, max_iter, "MAP")
    converged = monitor.converged
    if monitor.iter == 0:
        f0, g0 = current()
        converged = monitor.report(f0, grad_norm=g0)
    def emission_step() -> None:
        """Closed-form EM steps of the emission and of rho at the current transitions."""
        nonlocal log_em, opt
        with torch.no_grad():
            _, l_, lr_ = parts(x)
            log_init = log_initial(logsigmoid(lr_), logsigmoid(-lr_))
            fb = hmm.forward_backward(log_em, hmm.log_transition_from_logits(l_[0], l_[1]), log_init)
            em.update(fb.gamma[..., 0])
            log_rho = log_rho_from_gamma(fb.gamma)
            del fb  # the (n, T, 2) gamma: freed before the new emissions are built
            x[2 * n_w :] = (log_rho[:, 0] - log_rho[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT)
        log_em = scaled_emission(em)
        cache.clear()  # the function changed
        st = opt.state.get(x) if keep_curvature else None
        if not st or st.get("prev_flat_grad") is None:
            opt = new_optimiser()
            return
        # Keep LBFGS's curvature pairs: the Hessian in (w, rho) hardly changes when a few
        # shared rates move. Only the pair that would straddle the change must go: LBFGS's
        # next pair is y = grad(x) - prev_flat_grad; with prev_flat_grad = the new
        # function's gradient at x, y = 0 and LBFGS skips it (y's <= 1e-10).
        closure()  # F and its gradient at x, cached for the next step
        st["prev_flat_grad"].copy_(cache["grad"].reshape(-1))

    since_update = 0
    while not monitor.stop:
        if em.learned and since_update == every:
            emission_step()
            since_update = 0
        opt.step(closure)  # one LBFGS iteration (direction + strong-Wolfe line search)
        since_update += 1
        if monitor.iter % TRIM_EVERY == 0 and trim:
            release_freed_memory()  # the line searches' temporaries (docs/speed.md "Peak memory: 10^6 cells x 100 loops")
        f, g = current()
        converged = monitor.report(f, grad_norm=g)
        if converged and em.learned and since_update > 1:
            # LBFGS settled for these rates; converged only if updating them changes nothing.
            emission_step()
            since_update = 0
            before = monitor.history[-1]
            after, _ = current()
            if abs(after - before) >= monitor.tol * max(abs(before), 1e-300):
                monitor.converged = converged = False
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{monitor.history[-1]:.10g}")
        if p.callback is not None:
            xd = x.detach()
            lr = xd[2 * n_w :]
            p.callback(checkpoint_state("map", xd[: 2 * n_w].reshape(2, n_w), log_initial(logsigmoid(lr), logsigmoid(-lr)),
                                 monitor, em))
    if bar is not None:
        bar.close()
    xd = x.detach()
    w = xd[: 2 * n_w].reshape(2, n_w)
    return Solution(
        logit=field_logits(p, w).detach(), cells=p.prior.cells, rho_obs=torch.sigmoid(xd[2 * n_w :]),
        history={"map": monitor.to_dict()}, iterations=monitor.iter, converged=converged, extra={"w": w},
    )
