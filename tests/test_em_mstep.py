"""Tests of the "em" solver's M-step with the dense prior (torchmap/inference/solvers/em.py,
``_PreconditionedMStep``: L-BFGS with the Woodbury preconditioner, options "precondition" and
"mstep_rtol").

Oracles: Newton's method on the M-step objective written out here in the logits (eqs 57-58 with
K^-1 from torch.linalg.inv, not the prior's Cholesky factor), the "map" solver run to tight
convergence (the same log posterior maximised directly), and the M-step by L-BFGS through
autograd (``precondition=False``, the path of the other priors). float64, explicit seeds, one
thread.
"""

import math
import warnings

import pytest
import torch

from reference_problems import make_reference_problem
from torchmap.inference.fit import fit_map
from torchmap.inference.monitor import ObjectiveDecreaseWarning
from torchmap.model import hmm


def _small():
    """36 cells, all observed (test_em_accel's small problem)."""
    return make_reference_problem(6, 6, T=40, seed=1, coverage=torch.full((6, 6), 0.7), variance=1.0, mean_a11=0.7,
                                  mean_a22=0.8)


def _newton_mstep(pr, l11, l22, log_rho, iters=40):
    """The M-step's maximiser over the logits of the observed cells, by Newton's method.

    From the E-step at (l11, l22, log_rho) (n_obs,) it maximises, for each field,
    sum_c stay_c log sigmoid(l_c) + leave_c log sigmoid(-l_c) - (l - mu)^T K^-1 (l - mu) / 2.
    """
    T = pr.log_odds.shape[0]
    obs = pr.observed.reshape(-1)
    L = pr.log_odds.reshape(T, -1).T[obs]  # (n_obs, T)
    fb = hmm.forward_backward(hmm.log_emission_from_log_odds(L), hmm.log_transition_from_logits(l11, l22), log_rho)
    xi = fb.xi
    xy = pr.grid.centers()[obs]
    K = pr.variance * torch.exp(-torch.cdist(xy, xy) / pr.lengthscale)
    K = K + 1e-10 * pr.variance * torch.eye(K.shape[0], dtype=torch.float64)  # the prior's jitter
    Kinv = torch.linalg.inv(K)
    out = []
    for stay, leave, mean, l in ((xi[:, 0, 0], xi[:, 0, 1], pr.mean_a11, l11), (xi[:, 1, 1], xi[:, 1, 0], pr.mean_a22, l22)):
        mu = math.log(mean / (1 - mean))
        l = l.clone()
        for _ in range(iters):
            a = torch.sigmoid(l)
            grad = stay - (stay + leave) * a - Kinv @ (l - mu)
            hess = torch.diag((stay + leave) * a * (1 - a)) + Kinv
            l = l + torch.linalg.solve(hess, grad)
        out.append(l)
    return out


@pytest.mark.parametrize("precondition", [True, False])
def test_one_mstep_is_the_maximiser_of_q(precondition):
    """One plain EM evaluation from the start (a11 = a22 = init_a, rho = 1/2) lands on the
    maximiser of Q at the start's posteriors, with either M-step."""
    pr = _small()
    kw = pr.fit_kwargs()
    dm = fit_map(pr.log_odds, pr.grid, solver="em", max_iter=2, tol=0.0, init_a=0.6,
                 options={"accelerate": "none", "precondition": precondition, "mstep_rtol": 1e-12,
                          "mstep_max_iter": 300}, **kw)
    assert dm.meta["iterations"] == 2 and dm.meta["em_evaluations"] == 1
    assert dm.meta["mstep_preconditioned"] is precondition
    n = int(pr.observed.sum())
    start = torch.full((n,), math.log(0.6 / 0.4), dtype=torch.float64)
    o11, o22 = _newton_mstep(pr, start, start, torch.full((n, 2), math.log(0.5), dtype=torch.float64))
    obs = pr.observed
    # L-BFGS by autograd stops on its change tolerance a little earlier
    atol = 1e-8 if precondition else 1e-5
    torch.testing.assert_close(dm.logit_a11[obs], o11, rtol=0.0, atol=atol)
    torch.testing.assert_close(dm.logit_a22[obs], o22, rtol=0.0, atol=atol)


@pytest.mark.parametrize("H,T,seed", [(6, 40, 1), (10, 50, 3)])
def test_preconditioned_em_reaches_the_map_optimum_and_the_autograd_em_one(H, T, seed):
    """The default em (preconditioned M-step) lands where map (tol 1e-12) and em with the
    autograd M-step land: F to 1e-8 relative, a11 / a22 to 1e-3 (the weakly identified a11 of
    sparse cells set the last digits); F never decreases."""
    pr = _small() if H == 6 else make_reference_problem(H, H, T=T, seed=seed)
    kw = pr.fit_kwargs()
    ref = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=5000, tol=1e-12, **kw)
    assert ref.meta["converged"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectiveDecreaseWarning)
        fast = fit_map(pr.log_odds, pr.grid, solver="em", **kw)
    slow = fit_map(pr.log_odds, pr.grid, solver="em", options={"precondition": False}, **kw)
    assert fast.meta["mstep_preconditioned"] and not slow.meta["mstep_preconditioned"]
    assert fast.meta["converged"] and slow.meta["converged"]
    f_ref = ref.history["map"]["history"][-1]
    obs = ref.observed
    for other, f_other in ((ref, f_ref), (slow, slow.history["em"]["history"][-1])):
        f_fast = fast.history["em"]["history"][-1]
        assert abs(f_fast - f_other) <= 1e-8 * abs(f_other), (f_fast, f_other)
        torch.testing.assert_close(fast.a11[obs], other.a11[obs], rtol=0.0, atol=1e-3)
        torch.testing.assert_close(fast.a22[obs], other.a22[obs], rtol=0.0, atol=1e-3)
    h = torch.tensor(fast.history["em"]["history"], dtype=torch.float64)
    assert bool((h[1:] - h[:-1] >= -1e-10 * h[:-1].abs()).all())
    # Near the optimum an M-step's gain is below Q's round-off (2e-13 on |Q| = 1459 here), and the
    # GEM guard may then keep the old w, which differs from the rejected one at round-off: such
    # rejections are rare and never a real decrease.
    assert fast.meta["mstep_rejected"] <= 0.05 * fast.meta["em_evaluations"]


def test_few_iterations_per_mstep_and_few_preconditioner_builds():
    """What makes it fast, counted (no timing): on test_estimate's sparse-cells problem an
    M-step takes a few preconditioned iterations where L-BFGS by autograd takes about 50 (its
    cap), and the preconditioner is rebuilt for a minority of the M-steps."""
    pr = make_reference_problem(12, 12, T=50, seed=2)
    dm = fit_map(pr.log_odds, pr.grid, solver="em", **pr.fit_kwargs())
    n_m = dm.meta["em_evaluations"]
    assert dm.meta["converged"] and n_m > 20
    assert dm.meta["mstep_iterations"] <= 6 * n_m, (dm.meta["mstep_iterations"], n_m)
    assert 1 <= dm.meta["mstep_preconditioner_builds"] <= n_m // 4


def test_options_are_checked():
    pr = _small()
    kw = pr.fit_kwargs()
    with pytest.raises(ValueError, match="precondition"):
        fit_map(pr.log_odds, pr.grid, solver="em", prior="fft", options={"precondition": True}, **kw)
    with pytest.raises(ValueError, match="precondition"):
        fit_map(pr.log_odds, pr.grid, solver="em", options={"precondition": "yes"}, **kw)
    for bad in (1.0, -1e-3, "1e-3", True):
        with pytest.raises(ValueError, match="mstep_rtol"):
            fit_map(pr.log_odds, pr.grid, solver="em", options={"mstep_rtol": bad}, **kw)
    # the FFT prior keeps the autograd M-step
    dm = fit_map(pr.log_odds, pr.grid, solver="em", prior="fft", max_iter=2, **kw)
    assert dm.meta["mstep_preconditioned"] is False and "mstep_iterations" not in dm.meta


def test_the_checkpoint_carries_the_preconditioner():
    pr = _small()
    kw = pr.fit_kwargs()
    states = []
    fit_map(pr.log_odds, pr.grid, solver="em", max_iter=3, tol=0.0, callback=states.append, **kw)
    s = states[-1]
    n = int(pr.observed.sum())
    D = s["accel"]["mstep_curvature"]
    assert D.shape == (2, n) and bool((D >= 0).all()) and float(D.max()) > 0
    assert isinstance(s["accel"]["mstep_last_iterations"], int)
    for bad in (D[:, :-1], -D, torch.full_like(D, float("nan"))):
        st = dict(s, accel=dict(s["accel"], mstep_curvature=bad))
        with pytest.raises(ValueError, match="mstep_curvature"):
            fit_map(pr.log_odds, pr.grid, solver="em", state=st, **kw)
    # a state without it (saved by the autograd M-step) resumes, building a fresh preconditioner
    st = dict(s, accel={k: v for k, v in s["accel"].items() if not k.startswith("mstep_")})
    dm = fit_map(pr.log_odds, pr.grid, solver="em", state=st, **kw)
    assert dm.meta["converged"] and dm.meta["mstep_preconditioner_builds"] >= 1
