"""Tests of torchmap.inference.fit: objective and gradients, EM = direct MAP, recovery vs baseline."""

import itertools
import math
import warnings

import pytest
import torch

from reference_problems import make_reference_problem
from torchmap.model import hmm
from torchmap.inference.fit import fit_map
from torchmap.inference.solvers import SOLVERS, fake_unknown_mask, map_objective
from torchmap.model.grid import Grid
from torchmap.inference.monitor import ObjectiveDecreaseWarning


def _brute_force_loglik(L, a11, a22, rho):
    """log p(y) of one two-state chain with normalised emissions, by summing all 2^T paths."""
    T = len(L)
    A = [[a11, 1 - a11], [1 - a22, a22]]
    e = [[1 / (1 + math.exp(-l)), 1 / (1 + math.exp(l))] for l in L]  # sigmoid(+-L)
    total = 0.0
    for path in itertools.product((0, 1), repeat=T):
        p = (rho if path[0] == 0 else 1 - rho) * e[0][path[0]]
        for t in range(1, T):
            p *= A[path[t - 1]][path[t]] * e[t][path[t]]
        total += p
    return math.log(total)


def test_objective_equals_brute_force_and_gradcheck(seed):
    n, T = 3, 6
    L = torch.randn(n, T) * 3
    L[1, 2] = 0.0  # one unobserved loop
    le = hmm.log_emission_from_log_odds(L)
    l11, l22, lr = torch.randn(n), torch.randn(n) + 1, torch.randn(n)
    w = torch.randn(2, n)
    got = map_objective(le, l11, l22, lr, w)
    expected = sum(
        _brute_force_loglik(L[c].tolist(), torch.sigmoid(l11[c]).item(), torch.sigmoid(l22[c]).item(),
                            torch.sigmoid(lr[c]).item())
        for c in range(n)
    ) - 0.5 * float((w * w).sum())
    torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-12, atol=1e-12)
    # autograd through the forward algorithm and a whitened prior (l = mu + chol w) vs finite differences
    pts = torch.randn(n, 2)
    chol = torch.linalg.cholesky(2.0 * torch.exp(-torch.cdist(pts, pts) / 3.0))
    mu = torch.tensor([2.0, 3.0])

    def f(w_, lr_):
        l_ = mu[:, None] + w_ @ chol.T
        return map_objective(le, l_[0], l_[1], lr_, w_)

    assert torch.autograd.gradcheck(f, (w.clone().requires_grad_(), lr.clone().requires_grad_()), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_marginal_gradient_equals_em_q_gradient(seed):
    # Fisher's identity: d/dl log p(O | l) = d/dl Q(l; l_k) at l = l_k, with Q built from the
    # E-step's expected counts. Independent check of both the E-step and the autograd path.
    n, T = 4, 12
    L = torch.randn(n, T) * 2
    le = hmm.log_emission_from_log_odds(L)
    l11 = torch.randn(n).requires_grad_()
    l22 = torch.randn(n).requires_grad_()
    log_init = torch.log(torch.tensor([0.3, 0.7])).expand(n, 2)
    ll = hmm.log_likelihood(le, hmm.log_transition_from_logits(l11, l22), log_init).sum()
    g11, g22 = torch.autograd.grad(ll, (l11, l22))
    with torch.no_grad():
        fb = hmm.forward_backward(le, hmm.log_transition_from_logits(l11, l22), log_init)
        a11, a22 = torch.sigmoid(l11), torch.sigmoid(l22)
        # dQ/dl = xi_ii (1 - a) - xi_ij a  (derivative of xi_ii log a + xi_ij log(1-a) in logit space)
        q11 = fb.xi[:, 0, 0] * (1 - a11) - fb.xi[:, 0, 1] * a11
        q22 = fb.xi[:, 1, 1] * (1 - a22) - fb.xi[:, 1, 0] * a22
    torch.testing.assert_close(g11, q11, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(g22, q22, rtol=1e-9, atol=1e-10)


def _small_problem():
    return make_reference_problem(6, 6, T=40, seed=1, coverage=torch.full((6, 6), 0.7),
                                  variance=1.0, mean_a11=0.7, mean_a22=0.8)


def test_em_and_map_reach_the_same_optimum_and_em_never_decreases():
    pr = _small_problem()
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectiveDecreaseWarning)  # a decrease would fail the test
        m_em = fit_map(pr.log_odds, pr.grid, solver="em", max_iter=3000, tol=1e-13, **pr.fit_kwargs())
    m_map = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2000, tol=1e-14, **pr.fit_kwargs())
    f_em = m_em.history["em"]["history"][-1]
    f_map = m_map.history["map"]["history"][-1]
    assert abs(f_em - f_map) / abs(f_map) < 1e-6, (f_em, f_map)
    h = torch.tensor(m_em.history["em"]["history"])
    assert bool((h[1:] - h[:-1] >= -1e-9 * h[:-1].abs()).all())
    assert m_em.history["em"]["n_wrong_way"] == 0
    torch.testing.assert_close(m_em.logit_a11, m_map.logit_a11, rtol=0.0, atol=1e-3)
    torch.testing.assert_close(m_em.logit_a22, m_map.logit_a22, rtol=0.0, atol=1e-3)
    # all cells observed: nothing predicted, variance 0 everywhere
    assert bool(m_em.observed.all()) and float(m_em.logit_variance.abs().max()) == 0.0


def test_map_converged_means_a_small_gradient():
    """The map solver's converged flag needs the RMS gradient <= gtol, not only a flat objective."""
    from torchmap.inference.solvers.map import DEFAULT_GTOL

    pr = _small_problem()
    m = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2000, **pr.fit_kwargs())
    h = m.history["map"]
    assert m.meta["converged"] and h["gtol"] == DEFAULT_GTOL and len(h["grad_norms"]) == h["iter"]
    assert h["grad_norms"][-1] <= DEFAULT_GTOL
    # with gtol off, the relative change alone stops it earlier, at a larger gradient
    loose = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2000, tol=1e-4, options={"gtol": None},
                    **pr.fit_kwargs())
    strict = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2000, tol=1e-4, **pr.fit_kwargs())
    assert loose.meta["converged"] and strict.meta["converged"]
    assert loose.meta["iterations"] < strict.meta["iterations"]
    assert loose.history["map"]["grad_norms"][-1] > DEFAULT_GTOL >= strict.history["map"]["grad_norms"][-1]


def test_map_history_size_is_validated_and_used():
    from torchmap.inference.solvers.map import DEFAULT_HISTORY, HISTORY_BUDGET_BYTES, MIN_HISTORY, auto_history

    # None (the default): DEFAULT_HISTORY pairs unless they would pass the memory budget
    assert auto_history(10**4) == DEFAULT_HISTORY == 30
    assert auto_history(2_677_228) == 12  # 10^6 synthetic cells: 2 x 10^6 + 677,228 parameters
    assert auto_history(10**9) == MIN_HISTORY
    n = HISTORY_BUDGET_BYTES // (2 * 8 * 20)
    assert auto_history(n) == 20 and 2 * 8 * n * auto_history(n) <= HISTORY_BUDGET_BYTES < 2 * 8 * n * 21
    pr = _small_problem()
    for bad in (0, -3, 2.5, True, "30"):
        with pytest.raises(ValueError, match="history_size"):
            fit_map(pr.log_odds, pr.grid, solver="map", max_iter=3, options={"history_size": bad}, **pr.fit_kwargs())
    # a one-pair memory is a worse quasi-Newton model: more iterations to the same optimum
    short = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=3000, options={"history_size": 1}, **pr.fit_kwargs())
    full = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=3000, **pr.fit_kwargs())
    assert short.meta["converged"] and full.meta["converged"]
    assert short.meta["iterations"] > full.meta["iterations"]
    torch.testing.assert_close(short.logit_a11, full.logit_a11, rtol=0.0, atol=1e-2)


def _rmse(est, truth, mask):
    return float(((est - truth)[mask] ** 2).mean().sqrt())


def test_grf_solver_beats_independent_most_on_sparse_cells():
    """RMSE in probability space (a11 and a22 pooled), on data drawn from the model itself."""
    pr = make_reference_problem(12, 12, T=50, seed=2)
    kw = pr.fit_kwargs()
    m_ind = fit_map(pr.log_odds, pr.grid, solver="independent", max_iter=50, **kw)
    m_em = fit_map(pr.log_odds, pr.grid, solver="em", max_iter=40, **kw)
    truth = torch.stack([torch.sigmoid(pr.true_logit_a11), torch.sigmoid(pr.true_logit_a22)])
    n_obs = pr.n_obs.expand(2, -1, -1)
    dense, sparse = n_obs >= 20, (n_obs >= 1) & (n_obs < 8)
    assert int(sparse[0].sum()) >= 10 and int(dense[0].sum()) >= 10
    err = {}
    for name, m in (("ind", m_ind), ("em", m_em)):
        est = torch.stack([m.a11, m.a22])
        err[name] = {g: _rmse(est, truth, mask) for g, mask in (("dense", dense), ("sparse", sparse))}
    print(err)
    assert err["em"]["sparse"] < err["ind"]["sparse"]
    assert err["em"]["dense"] < err["ind"]["dense"] + 0.02
    gain_sparse = err["ind"]["sparse"] - err["em"]["sparse"]
    gain_dense = err["ind"]["dense"] - err["em"]["dense"]
    assert gain_sparse > gain_dense
    # unobserved cells: GP prediction beats the prior mean (in logit space, both fields)
    unobs = ~pr.observed
    true_l = torch.stack([pr.true_logit_a11, pr.true_logit_a22])
    est_l = torch.stack([m_em.logit_a11, m_em.logit_a22])
    mean_l = torch.tensor([math.log(kw["mean_a11"] / (1 - kw["mean_a11"])),
                           math.log(kw["mean_a22"] / (1 - kw["mean_a22"]))])[:, None, None].expand(2, 12, 12)
    mask = unobs.expand(2, -1, -1)
    assert _rmse(est_l, true_l, mask) < _rmse(mean_l, true_l, mask)
    # variances: 0 where estimated, positive and below the prior variance where predicted
    assert float(m_em.logit_variance[:, pr.observed].abs().max()) == 0.0
    v = m_em.logit_variance[:, unobs]
    assert bool((v > 0).all()) and bool((v <= kw["variance"] * (1 + 1e-9)).all())
    # the independent baseline leaves unobserved cells at the prior mean
    torch.testing.assert_close(m_ind.logit_a11[unobs], mean_l[0][unobs], rtol=0.0, atol=0.0)


def test_fake_unknown_mask_hand_case():
    L = torch.tensor([-1.0, 2.0, -1.0, -1.0, -1.0, 0.0, -1.0])[:, None]  # 5 free observations
    m = fake_unknown_mask(L, more_than=4, n_fake=2)
    # free ranks 0..4 at times 0,2,3,4,6; chosen ranks r with floor((r+1)*2/5) > floor(r*2/5): r = 2, 4
    assert m[:, 0].tolist() == [False, False, False, True, False, False, True]
    assert not fake_unknown_mask(L, more_than=5, n_fake=2).any()  # 5 is not more than 5
    big = -torch.ones(100, 3)
    assert fake_unknown_mask(big).sum(dim=0).tolist() == [45, 45, 45]


def test_paper_solver_moves_toward_the_truth():
    H, W, T = 4, 4, 30
    grid = Grid((0.0, 0.0), 1.0, (H, W))
    L = torch.zeros(T, H, W)
    L[:, :, :2] = -4.0  # always seen free
    L[:, :, 2] = 4.0  # always seen occupied (static)
    m = fit_map(L, grid, solver="paper", max_iter=60, options={"trace_cells": [0, 2]})
    tr = m.history["paper_trace"]
    assert tr["cells"] == [0, 2] and len(tr["a22"][0]) == m.meta["iterations"]
    assert tr["a22"][0][0] == 0.5 and tr["a22"][0][-1] > 0.8  # free cell: a22 rises toward 1
    assert tr["a11"][1][-1] > 0.8  # occupied cell: a11 rises toward 1
    assert tr["dq_da22"][0][0] > 0  # the gradient points up at the start
    assert float(m.a22[:, :2].mean()) > 0.8 and float(m.a11[:, 2].mean()) > 0.8
    h = m.history["paper"]["history"]
    assert h[-1] > h[0]
    assert not m.observed[:, 3].any() and bool((m.logit_variance[:, :, 3] > 0).all())


def test_paper_fake_unknowns_are_applied():
    grid = Grid((0.0, 0.0), 1.0, (1, 2))
    L = torch.zeros(100, 1, 2)
    L[:, 0, 0] = -3.0  # 100 free observations: > 95, 45 replaced
    L[:50, 0, 1] = -3.0
    m = fit_map(L, grid, solver="paper", max_iter=3)
    assert m.meta["n_faked_cells"] == 1


def test_callback_and_resume_equal_an_uninterrupted_run():
    pr = _small_problem()
    states = []
    fit_map(pr.log_odds, pr.grid, solver="em", max_iter=3, tol=0.0, callback=states.append, **pr.fit_kwargs())
    resumed = fit_map(pr.log_odds, pr.grid, solver="em", max_iter=6, tol=0.0, state=states[-1], **pr.fit_kwargs())
    straight = fit_map(pr.log_odds, pr.grid, solver="em", max_iter=6, tol=0.0, **pr.fit_kwargs())
    torch.testing.assert_close(torch.tensor(resumed.history["em"]["history"]),
                               torch.tensor(straight.history["em"]["history"]), rtol=1e-12, atol=0.0)
    torch.testing.assert_close(resumed.logit_a11, straight.logit_a11, rtol=1e-12, atol=1e-12)
    s = states[-1]
    # "accel": the em solver's step control and counters (SQUAREM; tests/test_em_accel.py)
    assert set(s) == {"solver", "iteration", "w", "rho", "log_rho", "history", "emission", "accel"} and s["w"].shape[0] == 2


def test_progress_bar_and_meta():
    pr = _small_problem()
    m = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=3, progress=True, **pr.fit_kwargs())
    assert m.meta["solver"] == "map" and m.meta["iterations"] == 3
    assert set(m.meta["timings"]) >= {"solve_s", "total_s"}


def test_progress_label_names_the_stage(capsys):
    """progress="<stage>" puts the stage before the solver on the bar ("fit (MAP)"); True keeps the solver alone."""
    pr = _small_problem()
    fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2, progress="held-out grf fit", **pr.fit_kwargs())
    assert "held-out grf fit (MAP):" in capsys.readouterr().err
    fit_map(pr.log_odds, pr.grid, solver="em", max_iter=2, progress=True, **pr.fit_kwargs())
    err = capsys.readouterr().err
    assert "EM:" in err and "(EM)" not in err
    fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2, progress=False, **pr.fit_kwargs())
    assert capsys.readouterr().err == ""


def _ok_inputs():
    grid = Grid((0.0, 0.0), 1.0, (3, 4))
    L = torch.zeros(5, 3, 4)
    L[:, 0, 0] = -2.0
    return L, grid


@pytest.mark.parametrize("kwargs, match", [
    ({"solver": "nope"}, "solver must be one of"),
    ({"lengthscale": 0.0}, "lengthscale"),
    ({"variance": -1.0}, "variance"),
    ({"mean_a11": 1.0}, "mean_a11"),
    ({"mean_a22": 0.0}, "mean_a22"),
    ({"init_a": 1.5}, "init_a"),
    ({"max_iter": 0}, "max_iter"),
    ({"tol": -1.0}, "tol"),
    ({"prior": "fancy"}, "prior"),
    ({"options": {"bogus": 1}}, "options"),
    ({"solver": "paper", "options": {"trace_cells": [5]}}, "trace_cells"),
])
def test_bad_arguments(kwargs, match):
    L, grid = _ok_inputs()
    with pytest.raises(ValueError, match=match):
        fit_map(L, grid, **kwargs)


def test_bad_log_odds():
    L, grid = _ok_inputs()
    with pytest.raises(ValueError, match=r"log_odds must have shape \(T, H, W\)"):
        fit_map(L[:, :2], grid)
    with pytest.raises(ValueError, match="log_odds must have shape"):
        fit_map(L[0], grid)
    bad = L.clone()
    bad[1, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fit_map(bad, grid)
    bad[1, 1, 1] = float("inf")
    with pytest.raises(ValueError, match="finite"):
        fit_map(bad, grid)
    with pytest.raises(ValueError, match="no observed cell"):
        fit_map(torch.zeros_like(L), grid)
    with pytest.raises(ValueError, match="grid"):
        fit_map(L, (3, 4))


def test_registry_names():
    assert set(SOLVERS) >= {"em", "map", "paper", "independent"}


def test_prior_over_all_cells_gives_the_two_step_answer():
    """Joint MAP over every cell = MAP of the observed cells + GP conditional mean of the rest."""
    from torchmap.prior.dense import DenseGRFPrior
    from torchmap.prior.kernel import OUKernel

    pr = make_reference_problem(5, 5, T=20, seed=4)
    kw = pr.fit_kwargs()
    assert 0 < int(pr.observed.sum()) < 25
    two_step = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=500, tol=1e-10, **kw)
    everywhere = DenseGRFPrior.on_cells(pr.grid, torch.arange(25), OUKernel(kw["lengthscale"], kw["variance"]),
                                        torch.float64, torch.device("cpu"))
    joint = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=500, tol=1e-10, prior=everywhere, **kw)
    torch.testing.assert_close(joint.logit_a11, two_step.logit_a11, rtol=0.0, atol=1e-4)
    torch.testing.assert_close(joint.logit_a22, two_step.logit_a22, rtol=0.0, atol=1e-4)
    # this prior object has no predictive_variance: covered unobserved cells say NaN, not 0
    assert bool(torch.isnan(joint.logit_variance[:, ~pr.observed]).all())
    assert float(joint.logit_variance[:, pr.observed].abs().max()) == 0.0


def test_predict_variance_false_skips_only_the_variance():
    """predict_variance=False: the same logits, rho and record statistics, bit for bit; the
    covered, unobserved cells' variance is NaN instead of the prior's predictive variance."""
    pr = make_reference_problem(12, 12, T=20, seed=5)
    kw = dict(solver="map", max_iter=15, prior="fft", **pr.fit_kwargs())
    with_var = fit_map(pr.log_odds, pr.grid, **kw)
    without = fit_map(pr.log_odds, pr.grid, predict_variance=False, **kw)
    for name in ("logit_a11", "logit_a22", "rho", "state_counts"):
        torch.testing.assert_close(getattr(without, name), getattr(with_var, name), rtol=0.0, atol=0.0, equal_nan=True)
    unobs = ~pr.observed
    assert bool(unobs.any())
    assert bool((with_var.logit_variance[:, unobs] > 0).all())
    assert bool(torch.isnan(without.logit_variance[:, unobs]).all())
    assert float(without.logit_variance[:, pr.observed].abs().max()) == 0.0


def test_map_solver_trims_the_heap_only_for_large_parameters(monkeypatch):
    """The malloc_trim every TRIM_EVERY iterations runs only from TRIM_MIN_BYTES of parameters
    on; the iterates do not depend on it."""
    import torchmap.inference.solvers.map as map_solver

    calls = []
    monkeypatch.setattr(map_solver, "release_freed_memory", lambda: calls.append(1))
    pr = make_reference_problem(8, 8, T=20, seed=6)
    kw = dict(solver="map", max_iter=25, tol=0.0, **pr.fit_kwargs())
    small = fit_map(pr.log_odds, pr.grid, **kw)
    assert calls == []
    monkeypatch.setattr(map_solver, "TRIM_MIN_BYTES", 0)
    trimmed = fit_map(pr.log_odds, pr.grid, **kw)
    assert len(calls) == 25 // map_solver.TRIM_EVERY
    for name in ("logit_a11", "logit_a22", "rho"):
        torch.testing.assert_close(getattr(trimmed, name), getattr(small, name), rtol=0.0, atol=0.0)


def test_paper_solver_halt_at_freezes_the_cells_that_reach_it():
    """options["halt_at"]: a cell's a11 (a22) stops being searched once it reaches halt_at.

    Oracles: the traces (the value after the iteration that reaches halt_at never changes),
    the meta counts (the observed cells whose final estimate is >= halt_at), and the same run
    with halt_at = 1 (never reached, a <= 1 - a_min), in which those cells keep moving.
    """
    H, W, T = 4, 4, 30
    grid = Grid((0.0, 0.0), 1.0, (H, W))
    L = torch.zeros(T, H, W)
    L[:, :, :2] = -4.0  # always seen free
    L[:, :, 2] = 4.0  # always seen occupied (static)
    L[::3, 1, 1] = 4.0  # cell 5: occupied one loop in three (dynamic)
    traced = [0, 2, 5]
    halt = 0.9
    runs = {h: fit_map(L, grid, solver="paper", max_iter=40, options={"trace_cells": traced, "halt_at": h})
            for h in (halt, 1.0)}
    m, free_run = runs[halt], runs[1.0]
    tr, tr_free = m.history["paper_trace"], free_run.history["paper_trace"]
    reached = {}
    for field in ("a11", "a22"):
        for k, cell in enumerate(traced):
            seq = tr[field][k]
            first = next((i for i, a in enumerate(seq) if a >= halt), None)
            reached[field, cell] = first
            if first is not None:
                assert all(a == seq[first] for a in seq[first:]), (field, cell)
                assert len(set(tr_free[field][k][first:])) > 1, (field, cell)  # the free run moves on
    assert reached["a22", 0] is not None and reached["a11", 2] is not None  # free and static cells halt
    assert reached["a11", 5] is None and reached["a22", 5] is None  # the dynamic cell is searched to the end
    assert m.meta["iterations"] == 40
    obs = m.observed
    assert m.meta["n_halted_a11"] == int((m.a11[obs] >= halt).sum()) > 0
    assert m.meta["n_halted_a22"] == int((m.a22[obs] >= halt).sum()) > 0
    assert free_run.meta["n_halted_a11"] == free_run.meta["n_halted_a22"] == 0
    assert float(free_run.a22[obs].max()) >= halt  # it is halting, not the data, that freezes them


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fit_map_on_cuda_matches_cpu(dtype):
    """The same fit on a CUDA device against float64 on the CPU (tolerances: float64 1e-6 in a
    logit, the float32 ones of tests/test_fft.py)."""
    pr = _small_problem()
    kw = pr.fit_kwargs()
    cpu = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=2000, tol=1e-14, **kw)
    for prior in ("dense", "fft"):
        gpu = fit_map(pr.log_odds.cuda(), pr.grid, solver="map", prior=prior, device="cuda", dtype=dtype,
                      max_iter=2000, tol=1e-14 if dtype == torch.float64 else None, **kw)
        assert gpu.logit_a11.device.type == "cuda" and gpu.logit_a11.dtype == dtype
        atol = 1e-5 if dtype == torch.float64 else 1e-2
        torch.testing.assert_close(gpu.logit_a11.cpu().double(), cpu.logit_a11, rtol=0, atol=atol, msg=prior)
        torch.testing.assert_close(gpu.logit_a22.cpu().double(), cpu.logit_a22, rtol=0, atol=atol, msg=prior)


def test_warm_start_from_the_optimum_stays_there():
    # A map fitted to convergence is a fixed point: warm-starting from it converges at once to
    # the same map (within the solver's tolerance), with a fresh monitor.
    pr = _small_problem()
    kw = dict(solver="map", tol=1e-12, **pr.fit_kwargs())
    first = fit_map(pr.log_odds, pr.grid, max_iter=400, **kw)
    again = fit_map(pr.log_odds, pr.grid, max_iter=400, warm_start=first, **kw)
    assert again.meta["iterations"] < first.meta["iterations"] / 4
    torch.testing.assert_close(again.logit_a11, first.logit_a11, rtol=0.0, atol=1e-4)
    torch.testing.assert_close(again.logit_a22, first.logit_a22, rtol=0.0, atol=1e-4)
    with pytest.raises(ValueError, match="warm_start"):
        fit_map(pr.log_odds, pr.grid, solver="independent", warm_start=first, **pr.fit_kwargs())


# --------------------------------------------------------------------------------------
# The composed front door: emission, prior, solver objects
# --------------------------------------------------------------------------------------
def test_composed_components_equal_the_string_and_keyword_call():
    from torchmap.inference.solvers import EMSolver, MapSolver, PaperSolver
    from torchmap.model.emission import PaperLogOdds
    from torchmap.prior.base import GRFPrior
    from torchmap.prior.kernel import OUKernel

    pr = make_reference_problem(6, 7, T=12, seed=4)
    kw = pr.fit_kwargs()
    prior = GRFPrior(kind="dense", kernel=OUKernel(lengthscale=kw["lengthscale"], variance=kw["variance"]),
                     mean_a11=kw["mean_a11"], mean_a22=kw["mean_a22"])
    cases = [("map", MapSolver(max_iter=20, tol=1e-9, emission_every=5), {"max_iter": 20, "tol": 1e-9,
                                                                          "options": {"emission_every": 5}}),
             ("em", EMSolver(max_iter=4, mstep_max_iter=10), {"max_iter": 4, "options": {"mstep_max_iter": 10}}),
             ("paper", PaperSolver(max_iter=5, fake_more_than=3, fake_n=2), {"max_iter": 5,
                                                                             "options": {"fake_more_than": 3, "fake_n": 2}})]
    for name, solver, shortcuts in cases:
        composed = fit_map(pr.log_odds, pr.grid, emission=PaperLogOdds(), prior=prior, solver=solver)
        old = fit_map(pr.log_odds, pr.grid, solver=name, emission="paper", **kw, **shortcuts)
        torch.testing.assert_close(composed.logit_a11, old.logit_a11, rtol=0.0, atol=0.0)
        torch.testing.assert_close(composed.logit_a22, old.logit_a22, rtol=0.0, atol=0.0)
        torch.testing.assert_close(composed.rho, old.rho, rtol=0.0, atol=0.0)
        keep = lambda m: {k: v for k, v in m.meta.items() if k != "timings"}  # noqa: E731
        assert keep(composed) == keep(old), name
        assert composed.meta["solver"] == name and composed.meta["options"] == solver.options()
    # the paper's fake observations come from its solver's hook: the same count as the mask gives
    faked = fake_unknown_mask(pr.log_odds.to(torch.float64), more_than=3, n_fake=2).any(dim=0).sum()
    assert old.meta["n_faked_cells"] == int(faked) > 0
    # the keyword shortcut replaces one setting of a given component
    short = fit_map(pr.log_odds, pr.grid, prior=prior, solver=MapSolver(max_iter=50), max_iter=3)
    assert short.meta["iterations"] <= 3


def test_solver_objects_check_their_settings_and_hooks():
    from torchmap.inference.solvers import IndependentSolver, MapSolver, PaperSolver, make_solver

    with pytest.raises(ValueError, match="max_iter must be an integer >= 1"):
        MapSolver(max_iter=0)
    with pytest.raises(ValueError, match=r"options: unknown key\(s\) \['bogus'\] for solver 'map'"):
        make_solver(MapSolver(), options={"bogus": 1})
    with pytest.raises(ValueError, match="trace_cells"):
        PaperSolver(trace_cells=(1, 2, 3, 4, 5))
    assert PaperSolver().prior_kind("auto") == "dense"
    with pytest.raises(ValueError, match='the "paper" solver needs the dense prior'):
        PaperSolver().prior_kind("fft")
    assert not IndependentSolver.requires_prior and MapSolver.requires_prior
    L = torch.zeros(3, 2, 2)
    assert IndependentSolver().prepare(L)[0] is L and IndependentSolver().prepare(L)[1] == {}
    L[:, 0, 0] = -1.0  # three free observations in one cell: more than 2, one of them faked
    out, meta = PaperSolver(fake_more_than=2, fake_n=1).prepare(L)
    assert meta == {"n_faked_cells": 1} and int((out[:, 0, 0] == 0).sum()) == 1
    pr = make_reference_problem(4, 4, T=6, seed=1)
    m = fit_map(pr.log_odds, pr.grid, solver=IndependentSolver(max_iter=3), prior="fft")
    assert m.meta["prior"] is None and m.meta["solver"] == "independent"


def test_a_warm_start_of_the_same_prior_starts_from_its_own_whitened_parameters(monkeypatch):
    # The warm map carries the solver's whitened parameters: a refit with the same FFT prior
    # starts exactly where the first fit stopped (its first objective is the first fit's last),
    # with no conjugate-gradient whitening; a map without them, or another prior, is whitened.
    import dataclasses
    from torchmap.prior.fft import FFTGRFPrior

    pr = make_reference_problem(10, 12, T=15, seed=5)
    kw = dict(solver="map", prior="fft", emission="paper", **pr.fit_kwargs())
    first = fit_map(pr.log_odds, pr.grid, max_iter=20, **kw)
    assert first.whitened is not None and first.whitened.shape[0] == 2
    solves = []
    whiten = FFTGRFPrior._whiten_solve
    monkeypatch.setattr(FFTGRFPrior, "_whiten_solve", lambda self, *a, **k: solves.append(1) or whiten(self, *a, **k))
    again = fit_map(pr.log_odds, pr.grid, max_iter=3, warm_start=first, **kw)
    assert not solves
    f_end, f_start = first.history["map"]["history"][-1], again.history["map"]["history"][0]
    assert f_start == pytest.approx(f_end, rel=1e-12, abs=0.0)
    fit_map(pr.log_odds, pr.grid, max_iter=3, warm_start=dataclasses.replace(first, whitened=None), **kw)
    assert len(solves) == 1
    other = {**kw, "lengthscale": 2.0 * kw["lengthscale"]}
    fit_map(pr.log_odds, pr.grid, max_iter=3, warm_start=first, **other)
    assert len(solves) == 2


def test_seen_steps_matches_the_dense_mask():
    """fit_map's per-cell record of observed steps, built a step at a time, against the
    (T, H, W) mask indexed at once; with counts, a step with a hit or a pass is observed."""
    from torchmap.inference.fit import _seen_steps

    g = torch.Generator().manual_seed(3)
    T, H, W = 7, 5, 6
    L = torch.randn(T, H, W, generator=g, dtype=torch.float64) * (torch.rand(T, H, W, generator=g) < 0.4)
    hits = (torch.rand(T, H, W, generator=g) < 0.2).to(torch.float64)
    passes = (torch.rand(T, H, W, generator=g) < 0.2).to(torch.float64)
    cells = torch.tensor([0, 3, 4, 11, 29], dtype=torch.int64)
    dense = (L != 0).reshape(T, -1)[:, cells].T
    assert torch.equal(_seen_steps(L, None, cells), dense)
    with_counts = ((L != 0) | (hits + passes > 0)).reshape(T, -1)[:, cells].T
    assert torch.equal(_seen_steps(L, (hits, passes), cells), with_counts)
    assert not torch.equal(with_counts, dense)  # the counts mark steps the log-odds do not
