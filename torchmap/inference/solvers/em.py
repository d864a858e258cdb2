"""``"em"``: EM with the GRF prior (eqs 55-62), accelerated by SQUAREM by default.

One EM evaluation M(x) maps the parameters x = (w, rho, emission rates) to the next: E-step
``hmm.forward_backward`` on all observed cells at once at x; M-step eqs 57-58 maximised over the
whitened parameters w by ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` with autograd,
warm started from x's w; rho = gamma(0) (eq 62); a learned emission takes its closed-form
M-step. Every M-step is checked to be an ascent step on Q, so no EM evaluation decreases the
log posterior F.

Plain EM (``options={"accelerate": "none"}``) converges linearly, at a rate set by the fraction
of missing information, which is close to 1 for the weakly identified a11 of free cells.
SQUAREM (Varadhan & Roland 2008, scheme S3; step lengths as ``squarem1`` of the R package
SQUAREM) extrapolates along two EM steps and takes one stabilising EM step; the cycle falls
back to the two plain EM steps when F came out lower than where it started, so F never
decreases. Measured (float64, 1 thread, a shared 2-core CPU; defaults: max_iter 200, tol 1e-10,
prior "auto"; the reference is "map" with tol 1e-12; "diff" is the max |a11 - a11_map|,
|a22 - a22_map| over the observed cells, as probabilities; one run each):

    problem (observed cells)                       plain EM (200 iterations)   SQUAREM (default)
    make_reference_problem(12, 12, T=50, seed=2) (99)    diff 0.016, 17 s      32 cycles (92 EM evaluations), 8 s, diff 4.5e-5
    make_reference_problem(10, 10, T=50, seed=3) (67)    diff 0.031, 15 s      35 cycles (101), 7 s, diff 2.8e-5
    make_reference_problem(30, 30, T=80, seed=0) (612)   diff 0.22, 29 s       47 cycles (137), 13 s, diff 1.8e-4
    bench.synthetic_problem(30, 30, 100, seed=0) (613)   diff 0.28, 27 s       72 cycles (212), 29 s, diff 4.1e-4
    bench.synthetic_problem(100, 100, 100, seed=0) (6831, FFT prior)
                                                         diff 0.43, 135 s      200 cycles (596), 328 s, diff 9.7e-4

Plain EM converged in none of them (it does on the 36-cell problem of tests/test_estimate.py,
43 iterations; SQUAREM 7 cycles); SQUAREM converged in all but the last, which needs 238
cycles (F at 200 cycles is 1.1e-7 relative below map's; the last cycles still gain about
1e-9 relative each, from weakly identified a11 of sparse cells and rho of cells first observed
late). The first two are tests/test_em_accel.py's.

rho has a step length of its own. For one chain the maximum of F over rho is 0 or 1, so EM's
rho = gamma(0) has no interior fixed point: its logit moves towards +-inf by about
log(p(O | m_0 occupied) / p(O | m_0 free)) per step, a nearly constant step (r != 0, v ~ 0),
smallest for cells first observed late. In one vector with w these components set |r| / |v|,
the extrapolated w overshot and was rejected: on make_reference_problem(30, 30), 77 of 200
cycles rejected and not converged at 200 (rho as a probability instead: 155 cycles, 21
rejected). With the rho block's own step length alpha_rho (clipped to [1, step_max_rho],
which grows by 4 each time it is reached, up to 4^10) the same run converges in 47 cycles
with none rejected. One step length per cell (rho_c's own |r_c| / |v_c|) was as fast on the
30 x 30 problems but ended the 100 x 100 run at a lower local optimum (converged, F 3e-6
relative below map's, a11 0.05 away): jumping the rho of still undecided cells to a boundary
early changes the optimum their chains settle in. Not used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, ClassVar

import torch
from torch.nn.functional import logsigmoid

from torchmap.model import hmm
from torchmap.inference.monitor import ConvergenceMonitor
from torchmap.inference.solvers.base import (
    MAX_LOGIT, Problem, Solution, check_state, checkpoint_state, field_logits, initial_w, log_rho_from_gamma,
    Solver, progress_bar, roundoff, scaled_emission, warm_log_rho,
)

__all__ = ["EMSolver", "solve_em", "ACCELERATIONS"]

#: Values of ``options["accelerate"]``.
ACCELERATIONS = ("squarem", "none")

# SQUAREM's step-length control, as squarem1 of the R package SQUAREM (Varadhan 2010): the
# step length alpha (>= 1 here; the paper's alpha is its negative) is clipped to
# [1, step_max]; step_max starts at 1 and is multiplied by MSTEP whenever alpha reached it
# (and the cycle was accepted), divided by MSTEP (not below 1) when such a step was rejected.
# The rho block's alpha_rho has its own limit step_max_rho, adapted the same way.
MSTEP = 4.0
STEP_MAX0 = 1.0
STEP_MAX_CAP = MSTEP**10  # keeps alpha^2 finite however often alpha reaches its cap
# Rates are clamped by LearnedHitRate to [1e-9, 1 - 1e-9]; their logits lie within this.
_RATE_LOGIT = math.log((1.0 - 1e-9) / 1e-9)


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


@dataclass
class _Point:
    """EM's parameters: whitened fields w (2, n_w), log rho (n_obs, 2), rates q (K, 2) or None."""

    w: torch.Tensor
    log_rho: torch.Tensor
    q: torch.Tensor | None


@dataclass
class _EStep:
    """What the E-step at a point gives: its log posterior F and the posteriors."""

    objective: float
    fb: object  # hmm forward-backward result (gamma, xi, log_likelihood)


def _logit(q: torch.Tensor) -> torch.Tensor:
    return torch.log(q) - torch.log1p(-q)


@dataclass(frozen=True)
class EMSolver(Solver):
    """``"em"``: generalised EM with SQUAREM acceleration (:func:`solve_em`, eqs 55-62).

    Args:
        max_iter: cycles (200); tol: relative change of F (1e-10); init_a: the starting a
        mstep_max_iter: LBFGS iterations per M-step, >= 1 (50)
        accelerate: one of ``ACCELERATIONS``: "squarem" (default) or "none" (plain EM)
    """

    name: ClassVar[str] = "em"
    resumable: ClassVar[bool] = True

    max_iter: int = 200
    tol: float = 1e-10
    mstep_max_iter: int = 50
    accelerate: str = "squarem"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.accelerate not in ACCELERATIONS:
            raise ValueError(f"options['accelerate'] must be one of {ACCELERATIONS}, got {self.accelerate!r}")
        m = self.mstep_max_iter
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"options['mstep_max_iter'] must be an integer >= 1, got {m!r}")

    def solve(self, problem: Problem) -> Solution:
        return solve_em(problem)


def solve_em(p: Problem) -> Solution:
    """EM with the GRF prior: E-step forward-backward, M-step LBFGS on whitened w (eqs 55-62).

    ``accelerate="squarem"`` (default): one iteration is one SQUAREM cycle. From x0 it takes
    two EM evaluations x1 = M(x0), x2 = M(x1); with r = x1 - x0 and v = x2 - 2 x1 + x0 it
    extrapolates x' = x0 + 2 alpha r + alpha^2 v (the paper's alpha is -alpha here), where
    alpha = |r| / |v| over the block (w, logit rates), clipped to [1, step_max], and alpha_rho
    the same over the block logit rho (see the module docstring), clipped to [1, step_max_rho];
    then one stabilising EM evaluation M(x'). The cycle's result is M(x') when its F is at
    least F(x0), else x2 (and a step limit that was reached is divided by 4, not below 1); a
    step limit that was reached and kept is multiplied by 4. When both step lengths are 1,
    x' = x2 and the cycle is the two plain EM steps (no stabilising step, as squarem1).
    Logits are clamped to +-MAX_LOGIT (rho) and to the rates' [1e-9, 1 - 1e-9].

    Iterations: the monitor gets one value per cycle (F at the cycle's result), so
    ``max_iter`` and ``tol`` count cycles. A cycle costs 3 EM evaluations (E-step + LBFGS
    M-step) and 3 E-steps (4 when the extrapolation is rejected), 2 and 2 when it does not
    extrapolate; the M-steps dominate the time. ``Solution.extra`` (the map's ``meta``)
    reports ``em_evaluations`` (M-steps), ``e_steps``, ``squarem_rejected`` (cycles that fell
    back) and the final ``squarem_step_max`` / ``squarem_step_max_rho``. A learned emission's
    rate ``history`` gets one entry per cycle (the accepted rates).

    ``accelerate="none"``: plain generalised EM, one iteration = one EM evaluation (bit for
    bit the solver before SQUAREM).

    Either way F never decreases between monitor reports: every EM evaluation is an ascent
    step and an extrapolation is kept only if F did not drop.

    Resume: the callback's state is ``checkpoint_state``'s plus ``"accel"``: the method, the
    step limits and the counters, so a resumed run repeats the uninterrupted one. A state
    without ``"accel"`` (saved before SQUAREM) or from ``accelerate="none"`` resumes with fresh
    step limits; a step limit below 1 or not finite is refused (ValueError).

    Options:
        mstep_max_iter (int, 50): LBFGS iterations per M-step.
        accelerate (str, "squarem"): "squarem" or "none".
    """
    opts = p.options  # EMSolver.options(): checked there
    accelerate, mstep_max_iter = opts["accelerate"], int(opts["mstep_max_iter"])
    max_iter, tol = p.max_iter, p.tol
    n_obs = p.obs_cells.numel()
    n_w = p.prior.n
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
    # the step control and counters (checkpointed as state["accel"])
    accel = {"method": accelerate, "step_max": STEP_MAX0, "step_max_rho": STEP_MAX0, "em_evaluations": 0, "e_steps": 0,
             "squarem_rejected": 0, "mstep_rejected": 0}
    saved = p.state.get("accel") if isinstance(p.state, dict) else None
    if isinstance(saved, dict):
        for k in ("em_evaluations", "e_steps", "squarem_rejected", "mstep_rejected"):
            accel[k] = int(saved.get(k, 0))
        if saved.get("method") == accelerate == "squarem":
            for key in ("step_max", "step_max_rho"):
                step_max = float(saved.get(key, STEP_MAX0))
                if not (math.isfinite(step_max) and step_max >= 1.0):
                    raise ValueError(f"state['accel'][{key!r}] must be a number >= 1, got {saved.get(key)!r}")
                accel[key] = step_max

    # --- one E-step and one M-step ---------------------------------------------------------
    def e_step(pt: _Point) -> _EStep:
        """F at pt (the log posterior up to a constant) and the state posteriors there."""
        if em.learned:
            em.set_rates(pt.q, record=False)
        with torch.no_grad():
            l_obs = field_logits(p, pt.w)[:, p.obs_pos]  # (2, n_obs)
            fb = hmm.forward_backward(
                scaled_emission(em), hmm.log_transition_from_logits(l_obs[0], l_obs[1]), pt.log_rho,
                full_gamma=em.learned,
            )
            objective = fb.log_likelihood.sum() + em.log_prior() - 0.5 * (pt.w * pt.w).sum()
        accel["e_steps"] += 1
        return _EStep(float(objective), fb)

    def m_step(pt: _Point, es: _EStep, record: bool) -> _Point:
        """The M-step from pt's E-step: rho closed form (eq 62), rates closed form, w by LBFGS
        on eqs 57-58 (the two fields are independent, so one LBFGS run on both is the same)."""
        fb = es.fb
        new_log_rho = log_rho_from_gamma(fb.gamma)
        q_new = None
        if em.learned:
            em.set_rates(pt.q, record=False)
            em.update(fb.gamma[..., 0], record=record)  # closed form, exact: F cannot drop
            q_new = em.get_rates()
        xi = fb.xi

        def q_fn(w_):
            l_ = field_logits(p, w_)[:, p.obs_pos]
            return _q_transition(xi, l_[0], l_[1]) - 0.5 * (w_ * w_).sum()

        with torch.no_grad():
            q_old = q_fn(pt.w)
        w_new = _lbfgs_maximise(q_fn, pt.w, mstep_max_iter)
        with torch.no_grad():
            q_val = q_fn(w_new)
        # Generalised EM needs Q(new) >= Q(old); keep the old w otherwise (never seen with
        # strong-Wolfe LBFGS, which only accepts decreasing steps, but cheap to guarantee).
        if not (torch.isfinite(q_val) and q_val >= q_old):
            w_new = pt.w
            accel["mstep_rejected"] += 1
        accel["em_evaluations"] += 1
        return _Point(w_new, new_log_rho, q_new)

    # --- SQUAREM -------------------------------------------------------------------------------
    # x = (w, logit rates | logit rho): the main block and the rho block, each with its own
    # step length (see the docstring for why rho has one of its own).
    n_main = 2 * n_w + (em.get_rates().numel() if em.learned else 0)

    def to_vec(pt: _Point) -> torch.Tensor:
        parts = [pt.w.reshape(-1)]
        if em.learned:
            parts.append(_logit(pt.q).clamp(-_RATE_LOGIT, _RATE_LOGIT).reshape(-1))
        parts.append((pt.log_rho[:, 0] - pt.log_rho[:, 1]).clamp(-MAX_LOGIT, MAX_LOGIT))
        return torch.cat(parts)

    def from_vec(x: torch.Tensor) -> _Point:
        w_ = x[: 2 * n_w].reshape(2, n_w).clone()
        q_ = None
        if em.learned:
            q_ = torch.sigmoid(x[2 * n_w : n_main].clamp(-_RATE_LOGIT, _RATE_LOGIT)).reshape(-1, 2)
        lr = x[n_main:].clamp(-MAX_LOGIT, MAX_LOGIT)
        return _Point(w_, torch.stack([logsigmoid(lr), logsigmoid(-lr)], dim=-1), q_)

    def step_length(r: torch.Tensor, v: torch.Tensor, key: str) -> float:
        """|r| / |v| clipped to [1, accel[key]] (|v| = 0: the cap; not finite: 1)."""
        sr, sv = float(torch.linalg.vector_norm(r)), float(torch.linalg.vector_norm(v))
        if not (math.isfinite(sr) and math.isfinite(sv)):
            return 1.0
        raw = sr / sv if sv > 0.0 else (accel[key] if sr > 0.0 else 1.0)
        return max(1.0, min(accel[key], raw))

    def squarem_cycle(x0: _Point, e0: _EStep) -> tuple[_Point, _EStep]:
        x1 = m_step(x0, e0, record=False)
        e1 = e_step(x1)
        x2 = m_step(x1, e1, record=False)
        v0, v1, v2 = to_vec(x0), to_vec(x1), to_vec(x2)
        r = v1 - v0
        v = v2 - 2.0 * v1 + v0
        steps = {"step_max": step_length(r[:n_main], v[:n_main], "step_max"),
                 "step_max_rho": step_length(r[n_main:], v[n_main:], "step_max_rho")}
        result = None
        if max(steps.values()) > 1.01:  # else x' would be x2 (squarem1 skips the stabilising step too)
            a = torch.full_like(r, steps["step_max"])
            a[n_main:] = steps["step_max_rho"]
            x_ext = from_vec(v0 + 2.0 * a * r + a * a * v)
            e_ext = e_step(x_ext)
            if math.isfinite(e_ext.objective):
                x_new = m_step(x_ext, e_ext, record=False)  # the stabilising EM step
                e_new = e_step(x_new)
                if math.isfinite(e_new.objective) and e_new.objective >= e0.objective:
                    result = (x_new, e_new)
            if result is None:
                accel["squarem_rejected"] += 1
                for key, alpha in steps.items():
                    if alpha == accel[key]:
                        accel[key] = max(STEP_MAX0, accel[key] / MSTEP)
                    steps[key] = 1.0
        if result is None:  # two plain EM steps (F(x2) >= F(x1) >= F(x0))
            result = (x2, e_step(x2))
        for key, alpha in steps.items():
            if alpha == accel[key]:
                accel[key] = min(STEP_MAX_CAP, MSTEP * accel[key])
        return result

    # --- the iterations ------------------------------------------------------------------------
    bar = progress_bar(p, max_iter, "EM")
    converged = monitor.converged
    pt = _Point(w, log_rho, em.get_rates() if em.learned else None)
    es = None
    while not monitor.stop:
        if es is None:  # the first E-step (later ones come with the previous iteration)
            es = e_step(pt)
            if isinstance(saved, dict):
                accel["e_steps"] -= 1  # the uninterrupted run had this one already (in the iteration that ended)
        # F at the current parameters, from the E-step there.
        converged = monitor.report(es.objective)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{monitor.history[-1]:.10g}")
        if monitor.stop:
            break
        if accelerate == "squarem":
            pt, es = squarem_cycle(pt, es)
            if em.learned:
                em.set_rates(pt.q, record=True)  # one history entry per cycle: the accepted rates
        else:
            pt = m_step(pt, es, record=True)
            es = e_step(pt)
        if p.callback is not None:
            st = checkpoint_state("em", pt.w, pt.log_rho, monitor, em)
            st["accel"] = dict(accel)
            p.callback(st)
    if bar is not None:
        bar.close()
    if em.learned:
        em.set_rates(pt.q, record=False)
    l = field_logits(p, pt.w).detach()
    extra = {"w": pt.w, "accelerate": accelerate, "mstep_rejected": accel["mstep_rejected"],
             "em_evaluations": accel["em_evaluations"], "e_steps": accel["e_steps"]}
    if accelerate == "squarem":
        extra.update(squarem_rejected=accel["squarem_rejected"], squarem_step_max=accel["step_max"],
                     squarem_step_max_rho=accel["step_max_rho"])
    return Solution(
        logit=l, cells=p.prior.cells, rho_obs=torch.exp(pt.log_rho[:, 0]), history={"em": monitor.to_dict()},
        iterations=monitor.iter, converged=converged, extra=extra,
    )
