"""``"em"``: EM with the GRF prior (eqs 55-62), accelerated by SQUAREM by default.

One EM evaluation M(x) maps the parameters x = (w, rho, emission rates) to the next: E-step
``hmm.forward_backward`` on all observed cells at once at x; M-step eqs 57-58 maximised over the
whitened parameters w, warm started from x's w; rho = gamma(0) (eq 62); a learned emission takes
its closed-form M-step. With the dense prior (up to ``PRECONDITION_MAX_CELLS`` observed cells)
the w step is L-BFGS with the analytic gradient and a preconditioner I + A^T D A that is
rebuilt only now and then (:class:`_PreconditionedMStep`): 2.7 to 3.5 iterations per M-step
on the problems below, where ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` by autograd (every other prior, or
``options={"precondition": False}``) takes about 50. Every M-step is checked to be an ascent
step on Q, so no EM evaluation decreases the log posterior F.

Plain EM (``options={"accelerate": "none"}``) converges linearly, at a rate set by the fraction
of missing information, which is close to 1 for the weakly identified a11 of free cells.
SQUAREM (Varadhan & Roland 2008, scheme S3; step lengths as ``squarem1`` of the R package
SQUAREM) extrapolates along two EM steps and takes one stabilising EM step; the cycle falls
back to the two plain EM steps when F came out lower than where it started, so F never
decreases. Measured (float64, 1 thread, a shared 2-core CPU, so CPU seconds of the process,
not wall time; defaults: max_iter 200, tol 1e-10, prior "dense"; the reference is "map" with
tol 1e-12; "diff" is the max |a11 - a11_map|, |a22 - a22_map| over the observed cells, as
probabilities; "dF" is (F - F_map) / |F_map|; one run each, all in one process):

    problem (observed cells)               plain EM (200 it.)   SQUAREM (default)                    SQUAREM, M-step by autograd
    make_reference_problem(12, 12, T=50, seed=2) (99)
                                           diff 0.016, 0.40 s   32 cycles (92 EM evaluations),       28 cycles (80), 5.4 s,
                                                                0.18 s, diff 8.8e-5, dF -3.3e-9      diff 2.3e-4, dF -1.0e-8
    make_reference_problem(10, 10, T=50, seed=3) (67)
                                           diff 0.031, 0.43 s   39 cycles (113), 0.28 s,             35 cycles (101), 6.6 s,
                                                                diff 2.6e-5, dF -3.4e-10             diff 8.5e-5, dF -4.2e-9
    make_reference_problem(30, 30, T=80, seed=0) (612)
                                           diff 0.22, 1.5 s     84 cycles (248), 2.3 s,              54 cycles (158), 19 s,
                                                                diff 2.1e-4, dF -2.3e-8              diff 1.0e-4, dF -5.5e-9
    bench.synthetic_problem(30, 30, 100, seed=0) (613)
                                           diff 0.28, 2.1 s     65 cycles (191), 2.0 s,              57 cycles (167), 21 s,
                                                                diff 4.9e-4, dF -4.4e-9              diff 2.9e-4, dF -3.9e-9
    (the "map" default, tol 1e-8: 0.32, 0.30, 0.80 and 0.84 s on the four)

and, with the FFT prior (the autograd M-step) and an earlier, less loaded measurement in wall
seconds: bench.synthetic_problem(100, 100, 100, seed=0) (6831 observed): plain EM diff 0.43,
135 s; SQUAREM 200 cycles (596), 328 s, diff 9.7e-4.

Plain EM converged in none of them (it does on the 36-cell problem of tests/test_estimate.py,
43 iterations; SQUAREM 7 cycles); SQUAREM converged in all but the last, which needs 238
cycles (F at 200 cycles is 1.1e-7 relative below map's; the last cycles still gain about
1e-9 relative each, from weakly identified a11 of sparse cells and rho of cells first observed
late). The first two are tests/test_em_accel.py's. Where the two M-steps' cycle counts differ
(84 against 54) the stopping test decided it: both converge (relative change of F per cycle
below 1e-10) on a slow tail whose last digits set how far F is from map's; with
``mstep_rtol`` 1e-2, 1e-4 or 1e-6 the same problem took 52, 62 or 46 cycles (dF -1.3e-8,
-3e-11, -1.5e-8). Keeping the L-BFGS pairs of one M-step for the next, without a
preconditioner, made no M-step shorter (the same about 50 iterations).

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
from torchmap.prior.dense import DenseGRFPrior
from torchmap.inference.lbfgs import LBFGS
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
    opt = LBFGS(
        x, lr=1.0, max_iter=max_iter, history_size=20, line_search_fn="strong_wolfe",
        tolerance_grad=1e-10, tolerance_change=1e-14,
    )

    def closure():
        opt.zero_grad()
        loss = -objective(x)
        loss.backward()
        return loss

    opt.step(closure)
    return x.detach()


#: The dense prior's M-step (``_PreconditionedMStep``): stop when |grad Q| has fallen by this
#: factor from the M-step's start, where it equals |grad F| (the inner tolerance follows the
#: outer progress; option ``mstep_rtol``).
MSTEP_RTOL = 1e-3
#: Rebuild the preconditioner before an M-step when the previous one took more iterations than this.
PRECONDITION_REFRESH_AFTER = 4
#: The preconditioner holds three (n_obs, n_obs) matrices (K and the two fields' Cholesky
#: factors; two more while it is rebuilt): used by default up to this many observed cells
#: (3 x 4096^2 float64 = 0.4 GB).
PRECONDITION_MAX_CELLS = 4096
#: Curvature pairs of the preconditioned L-BFGS (it rarely takes more than a few iterations).
PRECONDITION_HISTORY = 10


class _PreconditionedMStep:
    """The w part of EM's M-step with a dense prior, by preconditioned L-BFGS.

    Maximises Q(w) = sum_c [xi_ii log a_c + xi_ij log(1 - a_c)] - |w|^2 / 2 (eqs 57-58) over
    the whitened w (2, n_w), with the logits at the observed cells l = mu + A w, A (n_obs, n_w)
    the prior's Cholesky rows of the observed cells. Its Hessian is -(I + A^T D A), D the
    per-cell binomial curvature tot * a (1 - a) (tot = xi_i0 + xi_i1), large where cells are
    densely observed: plain L-BFGS ran into its 50-iteration cap in most M-steps (45 on
    average), having reduced the gradient by only 1e-4 to 1e-2 (measured on
    bench.synthetic_problem(32, 32, 100)). The inverse of P = I + A^T D_ref A, with D_ref the curvature at
    some earlier M-step, is L-BFGS's initial inverse Hessian: by Woodbury,
    P^-1 v = v - A^T S B^-1 S A v with S = D_ref^(1/2), B = I + S K S, K = A A^T, so a
    refresh is one Cholesky factorisation of B per field and an application is two
    matrix-vector products and two triangular solves. D changes slowly from one EM step to
    the next, so P stays a good model for many M-steps; it is rebuilt (at the M-step's start
    point) when the previous M-step needed more than ``PRECONDITION_REFRESH_AFTER`` iterations.
    D_ref is part of the checkpoint, so that a resumed run repeats the uninterrupted one.

    The line search is exact arithmetic along a line: l(t) = l + t A d is one product per
    iteration, so every trial step costs elementwise work only (Q is concave along the line;
    strong Wolfe, c1 = 1e-4, c2 = 0.9, by safeguarded 1-D Newton steps from t = 1). One
    iteration: four products with A or A^T and two triangular solves.

    Stops when |grad Q| <= rtol |grad Q at the start| (at the start grad Q = grad F over w,
    Fisher's identity, so the fixed point of EM is the optimum of F whatever rtol), after
    ``max_iter`` iterations, or when the line search finds no ascent (round-off).
    """

    def __init__(self, p: Problem, *, max_iter: int, rtol: float, history: int = PRECONDITION_HISTORY) -> None:
        self.p, self.max_iter, self.rtol, self.history = p, max_iter, rtol, history
        self.n_w = p.prior.n
        chol = p.prior.chol  # (n_points, n_w) lower
        identity = p.obs_pos.numel() == chol.shape[0] and torch.equal(
            p.obs_pos, torch.arange(chol.shape[0], device=p.obs_pos.device))
        self.A = chol if identity else chol[p.obs_pos].contiguous()  # (n_obs, n_w)
        self.K = self.A @ self.A.T  # (n_obs, n_obs) prior covariance of the observed logits
        self.curvature: torch.Tensor | None = None  # (2, n_obs) D_ref
        self.last_iterations = 0
        self.iterations = 0  # totals over the fit (reported in the solution's extra)
        self.refreshes = 0

    def set_curvature(self, D: torch.Tensor) -> None:
        """Build P^-1 from the per-cell curvature D (2, n_obs) (>= 0)."""
        self.curvature = D
        self._S = D.sqrt()
        B = self.K.mul(self._S[:, :, None])  # (2, n_obs, n_obs)
        B.mul_(self._S[:, None, :])
        B.diagonal(dim1=-2, dim2=-1).add_(1.0)
        self._LB = torch.linalg.cholesky(B)
        self.refreshes += 1

    def _pinv(self, v: torch.Tensor) -> torch.Tensor:
        """P^-1 v for a flat v (2 n_w,)."""
        v2 = v.reshape(2, self.n_w)
        b = (v2 @ self.A.T * self._S).unsqueeze(-1)  # (2, n_obs, 1)
        b = torch.linalg.solve_triangular(self._LB, b, upper=False)
        b = torch.linalg.solve_triangular(self._LB.mT, b, upper=True).squeeze(-1)
        return (v2 - (self._S * b) @ self.A).reshape(-1)

    def _direction(self, g: torch.Tensor, S: list, Y: list, R: list) -> torch.Tensor:
        """-H g by the two-loop recursion with H_0 = P^-1."""
        q = -g
        al = [0.0] * len(S)
        for i in range(len(S) - 1, -1, -1):
            al[i] = R[i] * float(torch.dot(S[i], q))
            q = q - al[i] * Y[i]
        r = self._pinv(q)
        for i in range(len(S)):
            r = r + (al[i] - R[i] * float(torch.dot(Y[i], r))) * S[i]
        return r

    def __call__(self, w0: torch.Tensor, xi: torch.Tensor,
                 l0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, float]:
        """The M-step from w0 (2, n_w) for the expected counts xi (n_obs, 2, 2); l0 (2, n_obs)
        = ``field_logits(p, w0)[:, p.obs_pos]``. Returns (new w, its logits at the observed
        cells (exact, not accumulated), Q at w0, Q at the new w)."""
        p, n_w = self.p, self.n_w
        stay = torch.stack([xi[:, 0, 0], xi[:, 1, 1]])  # (2, n_obs): a11's and a22's "stay" counts
        leave = torch.stack([xi[:, 0, 1], xi[:, 1, 0]])
        tot = stay + leave
        l = l0
        q_old = float(_q_transition(xi, l[0], l[1]) - 0.5 * (w0 * w0).sum())
        if self.curvature is None or self.last_iterations > PRECONDITION_REFRESH_AFTER:
            a = torch.sigmoid(l)
            self.set_curvature(tot * a * (1.0 - a))
        x = w0.reshape(-1).clone()

        def grad(x_, l_):  # gradient of -Q
            return x_ - ((stay - tot * torch.sigmoid(l_)) @ self.A).reshape(-1)

        g = grad(x, l)
        g_stop = self.rtol * float(torch.linalg.vector_norm(g))
        S: list = []
        Y: list = []
        R: list = []
        it = 0
        while it < self.max_iter and float(torch.linalg.vector_norm(g)) > g_stop:
            d = self._direction(g, S, Y, R)
            gd = float(torch.dot(g, d))
            if not gd < 0.0:  # round-off: restart from the preconditioned gradient
                S, Y, R = [], [], []
                d = -self._pinv(g)
                gd = float(torch.dot(g, d))
                if not gd < 0.0:
                    break
            u = d.reshape(2, n_w) @ self.A.T  # (2, n_obs): l moves along u
            xd, dd = float(torch.dot(x, d)), float(torch.dot(d, d))
            ls_pos, ls_neg = logsigmoid(l), logsigmoid(-l)
            t, lo, hi, found = 1.0, 0.0, math.inf, False
            for _ in range(30):
                lt = l + t * u
                # -Q(x + t d) + Q(x), as a sum of differences (no cancellation of the totals)
                df = float(-(stay * (logsigmoid(lt) - ls_pos) + leave * (logsigmoid(-lt) - ls_neg)).sum())
                df += t * xd + 0.5 * t * t * dd
                at = torch.sigmoid(lt)
                slope = float(-((stay - tot * at) * u).sum()) + xd + t * dd
                armijo = df <= 1e-4 * t * gd
                if armijo and abs(slope) <= 0.9 * abs(gd):
                    found = True
                    break
                if not armijo or slope > 0.0:
                    hi = t
                else:
                    lo = t
                curv = float((tot * at * (1.0 - at) * u * u).sum()) + dd
                t_new = t - slope / curv
                t = t_new if lo < t_new < hi else (0.5 * (lo + hi) if math.isfinite(hi) else 4.0 * t)
            if not found:
                break
            x_new, l = x + t * d, l + t * u
            g_new = grad(x_new, l)
            s, y = x_new - x, g_new - g
            sy = float(torch.dot(s, y))
            if sy > 0.0:  # always, up to round-off: -Q is strongly convex
                if len(S) == self.history:
                    S.pop(0), Y.pop(0), R.pop(0)
                S.append(s), Y.append(y), R.append(1.0 / sy)
            x, g = x_new, g_new
            it += 1
        self.last_iterations = it
        self.iterations += it
        w = x.reshape(2, n_w)
        l = field_logits(p, w)[:, p.obs_pos]  # exact (l above accumulated the steps)
        return w, l, q_old, float(_q_transition(xi, l[0], l[1]) - 0.5 * (w * w).sum())


@dataclass
class _Point:
    """EM's parameters: whitened fields w (2, n_w), log rho (n_obs, 2), rates q (K, 2) or None."""

    w: torch.Tensor
    log_rho: torch.Tensor
    q: torch.Tensor | None
    l_obs: torch.Tensor | None = None  # (2, n_obs) field_logits of w at the observed cells, where known


@dataclass
class _EStep:
    """What the E-step at a point gives: its log posterior F, the posteriors and the logits."""

    objective: float
    fb: object  # hmm forward-backward result (gamma, xi, log_likelihood)
    l_obs: torch.Tensor  # (2, n_obs) the point's logits at the observed cells


def _logit(q: torch.Tensor) -> torch.Tensor:
    return torch.log(q) - torch.log1p(-q)


@dataclass(frozen=True)
class EMSolver(Solver):
    """``"em"``: generalised EM with SQUAREM acceleration (:func:`solve_em`, eqs 55-62).

    Args:
        max_iter: cycles (200); tol: relative change of F (1e-10); init_a: the starting a
        mstep_max_iter: LBFGS iterations per M-step, >= 1 (50)
        accelerate: one of ``ACCELERATIONS``: "squarem" (default) or "none" (plain EM)
        precondition: None (default: the preconditioned M-step with the dense prior up to
            ``PRECONDITION_MAX_CELLS`` observed cells), True (needs the dense prior) or False
        mstep_rtol: the preconditioned M-step stops when |grad Q| fell by this factor, in
            [0, 1) (``MSTEP_RTOL``)
    """

    name: ClassVar[str] = "em"
    resumable: ClassVar[bool] = True

    max_iter: int = 200
    tol: float = 1e-10
    mstep_max_iter: int = 50
    accelerate: str = "squarem"
    precondition: bool | None = None
    mstep_rtol: float = MSTEP_RTOL

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.accelerate not in ACCELERATIONS:
            raise ValueError(f"options['accelerate'] must be one of {ACCELERATIONS}, got {self.accelerate!r}")
        m = self.mstep_max_iter
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"options['mstep_max_iter'] must be an integer >= 1, got {m!r}")
        r = self.mstep_rtol
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r < 1.0:
            raise ValueError(f"options['mstep_rtol'] must be a number in [0, 1), got {r!r}")
        if self.precondition is not None and not isinstance(self.precondition, bool):
            raise ValueError(f"options['precondition'] must be None, True or False, got {self.precondition!r}")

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
    ``max_iter`` and ``tol`` count cycles. A cycle costs 3 EM evaluations (E-step + M-step)
    and 3 E-steps (4 when the extrapolation is rejected), 2 and 2 when it does not
    extrapolate; the M-steps dominate the time. ``Solution.extra`` (the map's ``meta``)
    reports ``em_evaluations`` (M-steps), ``e_steps``, ``squarem_rejected`` (cycles that fell
    back), the final ``squarem_step_max`` / ``squarem_step_max_rho``, ``mstep_preconditioned``
    and, when it is, ``mstep_iterations`` (their total) and ``mstep_preconditioner_builds``. A
    learned emission's rate ``history`` gets one entry per cycle (the accepted rates).

    ``accelerate="none"``: plain generalised EM, one iteration = one EM evaluation (bit for
    bit the solver before SQUAREM).

    Either way F never decreases between monitor reports: every EM evaluation is an ascent
    step and an extrapolation is kept only if F did not drop.

    Resume: the callback's state is ``checkpoint_state``'s plus ``"accel"``: the method, the
    step limits and the counters, so a resumed run repeats the uninterrupted one. A state
    without ``"accel"`` (saved before SQUAREM) or from ``accelerate="none"`` resumes with fresh
    step limits; a step limit below 1 or not finite is refused (ValueError).

    With the preconditioned M-step the state's ``"accel"`` also holds ``mstep_curvature``
    ((2, n_obs), the preconditioner's D) and ``mstep_last_iterations``; a state without them
    resumes with a fresh preconditioner, a malformed one is refused (ValueError).

    Options:
        mstep_max_iter (int, 50): L-BFGS iterations per M-step (at most).
        accelerate (str, "squarem"): "squarem" or "none".
        precondition (None, True or False; None): the preconditioned M-step
            (:class:`_PreconditionedMStep`); None = with the dense prior up to
            ``PRECONDITION_MAX_CELLS`` observed cells, True needs the dense prior.
        mstep_rtol (float in [0, 1), ``MSTEP_RTOL``): the preconditioned M-step stops when
            |grad Q| fell by this factor.
    """
    opts = p.options  # EMSolver's fields: checked there
    accelerate, mstep_max_iter = opts["accelerate"], int(opts["mstep_max_iter"])
    rtol = opts["mstep_rtol"]
    precondition = opts["precondition"]
    dense = isinstance(p.prior, DenseGRFPrior)
    if precondition is None:
        precondition = dense and p.obs_cells.numel() <= PRECONDITION_MAX_CELLS
    elif precondition and not dense:
        raise ValueError('options[\'precondition\'] = True needs the dense prior (prior="dense")')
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
    pre = _PreconditionedMStep(p, max_iter=mstep_max_iter, rtol=float(rtol)) if precondition else None
    if isinstance(saved, dict):
        for k in ("em_evaluations", "e_steps", "squarem_rejected", "mstep_rejected"):
            accel[k] = int(saved.get(k, 0))
        if pre is not None and saved.get("mstep_curvature") is not None:
            D = torch.as_tensor(saved["mstep_curvature"], dtype=p.dtype, device=p.device)
            if D.shape != (2, n_obs) or not bool(torch.isfinite(D).all() and (D >= 0).all()):
                raise ValueError(f"state['accel']['mstep_curvature'] must be a finite (2, {n_obs}) tensor >= 0")
            pre.set_curvature(D)
            pre.refreshes = 0
            pre.last_iterations = int(saved.get("mstep_last_iterations", 0))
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
            l_obs = field_logits(p, pt.w)[:, p.obs_pos] if pt.l_obs is None else pt.l_obs  # (2, n_obs)
            fb = hmm.forward_backward(
                scaled_emission(em), hmm.log_transition_from_logits(l_obs[0], l_obs[1]), pt.log_rho,
                full_gamma=em.learned,
            )
            objective = fb.log_likelihood.sum() + em.log_prior() - 0.5 * (pt.w * pt.w).sum()
        accel["e_steps"] += 1
        return _EStep(float(objective), fb, l_obs)

    def m_step(pt: _Point, es: _EStep, record: bool) -> _Point:
        """The M-step from pt's E-step: rho closed form (eq 62), rates closed form, w by L-BFGS
        on eqs 57-58 (the two fields are independent, so one L-BFGS run on both is the same)."""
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

        l_new = None
        if pre is not None:  # the dense prior: preconditioned L-BFGS, analytic gradient
            with torch.no_grad():
                w_new, l_new, q_old, q_val = pre(pt.w, xi, es.l_obs)
        else:  # any prior: L-BFGS by autograd
            with torch.no_grad():
                q_old = float(q_fn(pt.w))
            w_new = _lbfgs_maximise(q_fn, pt.w, mstep_max_iter)
            with torch.no_grad():
                q_val = float(q_fn(w_new))
        # Generalised EM needs Q(new) >= Q(old); keep the old w otherwise (never seen with
        # strong-Wolfe line searches, which only accept ascent steps, but cheap to guarantee).
        if not (math.isfinite(q_val) and q_val >= q_old):
            w_new, l_new = pt.w, es.l_obs
            accel["mstep_rejected"] += 1
        accel["em_evaluations"] += 1
        return _Point(w_new, new_log_rho, q_new, l_new)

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
            if pre is not None:  # the M-step's preconditioner, so that a resumed run repeats this one
                st["accel"].update(mstep_curvature=pre.curvature.detach().cpu().clone(),
                                   mstep_last_iterations=pre.last_iterations)
            p.callback(st)
    if bar is not None:
        bar.close()
    if em.learned:
        em.set_rates(pt.q, record=False)
    l = field_logits(p, pt.w).detach()
    extra = {"w": pt.w, "accelerate": accelerate, "mstep_rejected": accel["mstep_rejected"],
             "em_evaluations": accel["em_evaluations"], "e_steps": accel["e_steps"], "mstep_preconditioned": pre is not None}
    if pre is not None:
        extra.update(mstep_iterations=pre.iterations, mstep_preconditioner_builds=pre.refreshes)
    if accelerate == "squarem":
        extra.update(squarem_rejected=accel["squarem_rejected"], squarem_step_max=accel["step_max"],
                     squarem_step_max_rho=accel["step_max_rho"])
    return Solution(
        logit=l, cells=p.prior.cells, rho_obs=torch.exp(pt.log_rho[:, 0]), history={"em": monitor.to_dict()},
        iterations=monitor.iter, converged=converged, extra=extra,
    )
