"""Tests of the matrix-free FFT prior against dense oracles.

Oracles: the OU kernel matrix from pairwise distances (``OUKernel`` via cdist), eigenvalues of an
explicitly built dense circulant matrix (numpy ``eigvalsh``), ``DenseGRFPrior`` + ``kernel.predict``
(Cholesky), and ``torch.linalg.solve``. Its predictive variance: tests/test_variance.py.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchmap.model.grid import Grid
from torchmap.prior.dense import DenseGRFPrior
from torchmap.prior.fft import AUTO_DENSE_MAX_CELLS, FFTGRFPrior, conjugate_gradient, make_prior, next_fast_len
from torchmap.prior.kernel import OUKernel, predict
from torchmap.prior.variance import sample_posterior_variance

DT = torch.float64


def _dense_circulant_eigs(P: int, Q: int, resolution: float, kernel: OUKernel) -> np.ndarray:
    """Eigenvalues of the P*Q x P*Q matrix of the kernel at wrapped torus distances (oracle)."""
    a, b = np.meshgrid(np.arange(P), np.arange(Q), indexing="ij")
    a, b = a.ravel(), b.ravel()
    da = np.abs(a[:, None] - a[None, :])
    db = np.abs(b[:, None] - b[None, :])
    dy = np.minimum(da, P - da) * resolution
    dx = np.minimum(db, Q - db) * resolution
    C = kernel.variance * np.exp(-np.hypot(dy, dx) / kernel.lengthscale)
    return np.linalg.eigvalsh(C)


def _embedding_matrix(prior: FFTGRFPrior) -> torch.Tensor:
    """A = restrict o C^(1/2) as an (n_cells, M) matrix, column by column through to_logit."""
    eye = torch.eye(prior.n, dtype=DT)
    return (prior.to_logit(eye) - prior.mean).T


def _embedding_gram(prior: FFTGRFPrior) -> torch.Tensor:
    """A A^T without forming A: rows of A are C^(1/2) (embedded unit vectors), since C^(1/2) is symmetric."""
    rows = prior._apply_spectrum(prior._embed(torch.eye(prior.grid.n_cells, dtype=DT)), prior._sqrt_lam)
    return prior.to_logit(rows.reshape(prior.grid.n_cells, prior.n)) - prior.mean


@pytest.mark.parametrize(
    "shape,resolution,lengthscale,pad",
    [((7, 9), 1.0, 3.0, None), ((6, 5), 2.5, 4.0, 0), ((1, 8), 1.0, 2.0, None), ((5, 4), 0.5, 0.3, 0)],
)
def test_embedding_reproduces_kernel_exactly(shape, resolution, lengthscale, pad):
    grid = Grid((-3.0, 1.0), resolution, shape)
    kernel = OUKernel(lengthscale, 25.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prior = FFTGRFPrior(grid, kernel, 0.7, pad=pad)
    P, Q = prior.torus_shape
    H, W = shape
    assert P >= 2 * H - 2 and Q >= 2 * W - 2
    K = kernel(grid.centers(), grid.centers())
    torch.testing.assert_close(_embedding_gram(prior), K, rtol=0.0, atol=1e-11 * kernel.variance)


def test_a_large_grid_gets_the_short_torus_and_still_reproduces_the_kernel():
    """H + 36 l < 2H - 2 here: pairs whose offsets wrap lie >= 36 l apart on the torus, so the
    embedding equals K to float64 round-off (EXACT_PAD_LENGTHSCALES), not exactly."""
    from torchmap.prior.fft import EXACT_PAD_LENGTHSCALES

    grid = Grid((0.0, 0.0), 1.0, (60, 45))
    kernel = OUKernel(0.5, 25.0)
    prior = FFTGRFPrior(grid, kernel, 0.0)
    P, Q = prior.torus_shape
    assert P < 2 * 60 - 2 and Q < 2 * 45 - 2  # the short torus, not the exact one
    assert P >= 60 + EXACT_PAD_LENGTHSCALES * 0.5 and Q >= 45 + EXACT_PAD_LENGTHSCALES * 0.5
    K = kernel(grid.centers(), grid.centers())
    # every in-grid pair, the wrapping ones included (offsets up to 59 rows > P / 2)
    torch.testing.assert_close(_embedding_gram(prior), K, rtol=0.0, atol=1e-14 * kernel.variance)


def test_eigenvalues_match_dense_circulant_and_are_positive():
    grid = Grid((0.0, 0.0), 1.0, (5, 6))
    kernel = OUKernel(2.0, 25.0)
    prior = FFTGRFPrior(grid, kernel, 0.0, pad=3)
    P, Q = prior.torus_shape
    oracle = _dense_circulant_eigs(P, Q, 1.0, kernel)
    # The full spectrum is the half-spectrum plus its mirror: rebuild it by a full FFT.
    first_row = torch.fft.irfft2(prior.eigenvalues, s=(P, Q))
    full = torch.fft.fft2(first_row).real.reshape(-1).sort().values.numpy()
    np.testing.assert_allclose(full, oracle, rtol=0.0, atol=1e-10 * kernel.variance * P * Q)
    assert oracle.min() > 0
    assert prior.min_eigenvalue_ratio == pytest.approx(oracle.min() / oracle.max(), rel=1e-8)


def test_automatic_padding_fixes_a_non_positive_embedding():
    grid = Grid((0.0, 0.0), 1.0, (7, 9))
    kernel = OUKernel(10.0, 25.0)
    P0, Q0 = next_fast_len(2 * 7 - 2), next_fast_len(2 * 9 - 2)
    # The minimal embedding really is indefinite here (so the check has something to catch).
    assert _dense_circulant_eigs(P0, Q0, 1.0, kernel).min() < 0
    with pytest.warns(UserWarning, match="padded by"):
        prior = FFTGRFPrior(grid, kernel, 0.0, pad=0)
    assert prior.extra_pad[0] > 0 and prior.extra_pad[1] > 0
    assert prior.torus_shape == (P0 + prior.extra_pad[0], Q0 + prior.extra_pad[1])
    assert float(prior.eigenvalues.min()) > 0
    torch.testing.assert_close(_embedding_gram(prior), kernel(grid.centers(), grid.centers()), rtol=0.0, atol=1e-10)


@pytest.mark.parametrize("lengthscale", [3.0, 10.0, 30.0])
def test_default_padding_is_positive_for_design_lengthscales(lengthscale):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default pad must not need the automatic fix
        prior = FFTGRFPrior(Grid((0.0, 0.0), 1.0, (40, 30)), OUKernel(lengthscale, 25.0), 0.0)
    assert prior.extra_pad == (0, 0)
    assert prior.min_eigenvalue_ratio > 1e-10


def test_to_logit_batch_mean_and_autograd():
    torch.manual_seed(0)
    grid = Grid((0.0, 0.0), 1.0, (3, 4))
    kernel = OUKernel(1.5, 4.0)
    mean = torch.tensor([[math.log(9.0)], [math.log(99.0)]], dtype=DT)  # two fields, (2, 1)
    prior = FFTGRFPrior(grid, kernel, mean, pad=1)
    w = torch.randn(5, 2, prior.n, dtype=DT, requires_grad=True)
    out = prior.to_logit(w)
    assert out.shape == (5, 2, 12)
    A = _embedding_matrix(FFTGRFPrior(grid, kernel, 0.0, pad=1))
    torch.testing.assert_close(out, mean + w @ A.T, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda v: prior.to_logit(v).sin().sum(), (w[:1, :1].detach().requires_grad_(),))
    # the backward is the operator's adjoint, A^T g, in closed form (the dense embedding matrix)
    g = torch.randn(5, 2, 12, dtype=DT)
    (grad,) = torch.autograd.grad(out, w, g)
    torch.testing.assert_close(grad, g @ A, rtol=1e-12, atol=1e-12)


def _data_term(logit, xi11, xi12):
    """EM M-step data term of one field: sum xi11 log a + xi12 log(1 - a), a = sigmoid(l)."""
    return (xi11 * F.logsigmoid(logit) + xi12 * F.logsigmoid(-logit)).sum(dim=-1)


def _maximise(objective, n):
    w = torch.zeros(n, dtype=DT, requires_grad=True)
    opt = torch.optim.LBFGS(
        [w], lr=1.0, max_iter=2000, history_size=50, tolerance_grad=1e-13, tolerance_change=1e-16,
        line_search_fn="strong_wolfe",
    )

    def closure():
        opt.zero_grad()
        loss = -objective(w)
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach()


def test_joint_map_equals_dense_map_plus_conditional_mean():
    gen = torch.Generator().manual_seed(6)
    grid = Grid((0.0, 0.0), 1.0, (8, 10))
    kernel = OUKernel(2.0, 25.0)
    mu = math.log(9.0)
    observed = torch.rand(grid.n_cells, generator=gen, dtype=DT) < 0.45
    obs = torch.nonzero(observed).squeeze(-1)
    unobs = torch.nonzero(~observed).squeeze(-1)
    xi11 = 30.0 * torch.rand(obs.numel(), generator=gen, dtype=DT)
    xi12 = 5.0 * torch.rand(obs.numel(), generator=gen, dtype=DT)
    centers = grid.centers()

    dense = DenseGRFPrior(centers[obs], kernel, mu)
    w_d = _maximise(lambda w: _data_term(dense.to_logit(w), xi11, xi12) - 0.5 * (w * w).sum(), dense.n)
    l_d = dense.to_logit(w_d)
    J_d = float(_data_term(l_d, xi11, xi12) - 0.5 * (w_d * w_d).sum())

    fft = FFTGRFPrior(grid, kernel, mu)
    w_f = _maximise(lambda w: _data_term(fft.to_logit(w)[obs], xi11, xi12) - 0.5 * (w * w).sum(), fft.n)
    l_f = fft.to_logit(w_f)
    J_f = float(_data_term(l_f[obs], xi11, xi12) - 0.5 * (w_f * w_f).sum())

    assert J_f == pytest.approx(J_d, rel=1e-9)
    torch.testing.assert_close(l_f[obs], l_d, rtol=0.0, atol=1e-6)
    pred_mean, _ = predict(centers[obs], l_d, centers[unobs], kernel, mu, mu)
    torch.testing.assert_close(l_f[unobs], pred_mean, rtol=0.0, atol=1e-6)
    # The optimum w is the minimum-norm preimage of its logits.
    torch.testing.assert_close(fft.whiten(l_f), w_f, rtol=0.0, atol=1e-6)


def test_whiten_and_quad_against_dense():
    gen = torch.Generator().manual_seed(1)
    grid = Grid((0.0, 0.0), 2.0, (6, 7))
    kernel = OUKernel(5.0, 9.0)
    fft = FFTGRFPrior(grid, kernel, -0.3)
    dense = DenseGRFPrior(grid.centers(), kernel, -0.3, jitter=0.0)
    logit = torch.randn(3, grid.n_cells, generator=gen, dtype=DT) * 3.0
    w = fft.whiten(logit)
    torch.testing.assert_close(fft.to_logit(w), logit, rtol=0.0, atol=1e-8)
    torch.testing.assert_close(fft.quad(logit), dense.quad(logit), rtol=1e-8, atol=0.0)
    torch.testing.assert_close((w * w).sum(-1), dense.quad(logit), rtol=1e-8, atol=0.0)


def test_whiten_of_a_constant_field_is_solved_once():
    """Constant rows (a fit's cold start away from the mean): the first call solves, a repeat
    returns the same numbers from the cache; the solution is the dense prior's minimum-norm
    whitening, and an all-zero field is w = 0 without a solve."""
    grid = Grid((0.0, 0.0), 1.0, (6, 9))
    kernel = OUKernel(3.0, 16.0)
    fft = FFTGRFPrior(grid, kernel, 0.4)
    dense = DenseGRFPrior(grid.centers(), kernel, 0.4, jitter=0.0)
    c = torch.tensor([[-2.2], [4.6]], dtype=DT)
    logit = 0.4 + c.expand(2, grid.n_cells)
    w = fft.whiten(logit)
    torch.testing.assert_close(w, fft._whiten_solve(logit - 0.4, 1e-10, None), rtol=0.0, atol=0.0)
    torch.testing.assert_close(fft.to_logit(w), logit, rtol=0.0, atol=1e-8)
    torch.testing.assert_close((w * w).sum(-1), dense.quad(logit), rtol=1e-8, atol=1e-12)
    again = fft.whiten(logit.clone())
    torch.testing.assert_close(again, w, rtol=0.0, atol=0.0)
    again += 1.0  # the caller's copy: the cached solution stays as it was
    torch.testing.assert_close(fft.whiten(logit), w, rtol=0.0, atol=0.0)
    assert len(fft._whiten_cache) == 1
    fft.whiten(logit[:1])  # other constants (or shape): a solve of their own
    assert len(fft._whiten_cache) == 2
    zero = fft.whiten(torch.full((2, grid.n_cells), 0.4, dtype=DT))
    assert zero.shape == (2, fft.n) and bool((zero == 0).all()) and len(fft._whiten_cache) == 2


def test_cov_matvec_and_conjugate_gradient():
    gen = torch.Generator().manual_seed(2)
    grid = Grid((0.0, 0.0), 1.0, (5, 8))
    kernel = OUKernel(2.0, 25.0)
    fft = FFTGRFPrior(grid, kernel, 0.0)
    K = kernel(grid.centers(), grid.centers())
    v = torch.randn(4, grid.n_cells, generator=gen, dtype=DT)
    torch.testing.assert_close(fft.cov_matvec(v), v @ K, rtol=1e-12, atol=1e-10)
    sub_in, sub_out = torch.tensor([0, 3, 17, 39]), torch.tensor([5, 3, 22])
    torch.testing.assert_close(
        fft.cov_matvec(v[:, :4], sub_in, sub_out), v[:, :4] @ K[sub_out][:, sub_in].T, rtol=1e-12, atol=1e-10
    )
    b = torch.randn(3, grid.n_cells, generator=gen, dtype=DT)
    b[1] = 0.0  # a zero right-hand side must stay finite
    res = conjugate_gradient(fft.cov_matvec, b, tol=1e-12)
    assert bool(res.converged.all())
    torch.testing.assert_close(res.solution, torch.linalg.solve(K, b.T).T, rtol=0.0, atol=1e-8)


def test_preconditioned_conjugate_gradient_against_a_dense_solve():
    """CG preconditioned with the torus inverse (restrict C^-1 embed) solves K u = b as plain CG
    does, in a fraction of the products with K (the whitening of every cold start)."""
    gen = torch.Generator().manual_seed(4)
    grid = Grid((0.0, 0.0), 1.0, (24, 31))
    kernel = OUKernel(3.0, 25.0)
    fft = FFTGRFPrior(grid, kernel, 0.0)
    K = kernel(grid.centers(), grid.centers())
    b = torch.randn(3, grid.n_cells, generator=gen, dtype=DT)
    b[1] = 2.0  # a constant field: the cold start
    b[2] = 0.0  # a zero right-hand side must stay finite
    exact = torch.linalg.solve(K, b.T).T
    plain = conjugate_gradient(fft.cov_matvec, b, tol=1e-11)
    pre = conjugate_gradient(fft.cov_matvec, b, tol=1e-11, precondition=fft.inverse_matvec_approx)
    assert bool(plain.converged.all()) and bool(pre.converged.all())
    for res in (plain, pre):
        torch.testing.assert_close(res.solution, exact, rtol=0.0, atol=1e-6 * float(exact.abs().max()))
    assert pre.iterations * 3 < plain.iterations, (pre.iterations, plain.iterations)
    # the minimum-norm whitening it serves: A w = l exactly, |w|^2 = l^T K^-1 l
    w = fft.whiten(b)
    torch.testing.assert_close(fft.to_logit(w), b, rtol=0.0, atol=1e-9)
    torch.testing.assert_close((w * w).sum(-1), (b * exact).sum(-1), rtol=1e-8, atol=1e-12)


def test_make_prior_kinds():
    grid = Grid((0.0, 0.0), 1.0, (6, 6))
    kernel = OUKernel(3.0, 25.0)
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[1:4, 2:5] = True
    dense = make_prior("dense", grid, mask, kernel, 2.0)
    assert isinstance(dense, DenseGRFPrior) and dense.n == 9
    assert dense.cells.tolist() == torch.nonzero(mask.reshape(-1)).squeeze(-1).tolist()
    torch.testing.assert_close(dense.points, grid.centers()[dense.cells], rtol=0.0, atol=0.0)
    per_cell = torch.arange(36, dtype=DT)
    torch.testing.assert_close(make_prior("dense", grid, mask, kernel, per_cell).mean, per_cell[dense.cells], rtol=0.0, atol=0.0)
    fft = make_prior("fft", grid, mask, kernel, 2.0)
    assert isinstance(fft, FFTGRFPrior) and fft.cells.tolist() == list(range(36))
    assert isinstance(make_prior("auto", grid, mask, kernel, 2.0), DenseGRFPrior)
    big = Grid((0.0, 0.0), 1.0, (50, 50))
    big_mask = torch.ones(big.shape, dtype=torch.bool)
    assert big.n_cells > AUTO_DENSE_MAX_CELLS
    assert isinstance(make_prior("auto", big, big_mask, kernel, 2.0), FFTGRFPrior)


def test_bad_arguments_raise_value_error():
    grid = Grid((0.0, 0.0), 1.0, (4, 4))
    kernel = OUKernel(2.0, 1.0)
    with pytest.raises(ValueError, match="prior"):
        make_prior("sparse", grid, torch.ones(4, 4, dtype=torch.bool), kernel, 0.0)
    with pytest.raises(ValueError, match="observed_mask"):
        make_prior("dense", grid, torch.ones(3, 3, dtype=torch.bool), kernel, 0.0)
    with pytest.raises(ValueError, match="no observed cell"):
        make_prior("dense", grid, torch.zeros(4, 4, dtype=torch.bool), kernel, 0.0)
    with pytest.raises(ValueError, match="pad"):
        FFTGRFPrior(grid, kernel, 0.0, pad=-1)
    with pytest.raises(ValueError, match="pad"):
        FFTGRFPrior(grid, kernel, 0.0, pad=(1, 2, 3))
    with pytest.raises(ValueError, match="mean"):
        FFTGRFPrior(grid, kernel, torch.zeros(5))
    with pytest.raises(ValueError, match="kernel"):
        FFTGRFPrior(grid, lambda a, b: a, 0.0)
    prior = FFTGRFPrior(grid, kernel, 0.0)
    with pytest.raises(ValueError, match="w must have shape"):
        prior.to_logit(torch.zeros(16, dtype=DT))
    with pytest.raises(ValueError, match="observed"):
        sample_posterior_variance(prior, torch.ones(16))
    with pytest.raises(ValueError, match="n_samples"):
        sample_posterior_variance(prior, torch.ones(16, dtype=torch.bool), n_samples=1)


def test_next_fast_len():
    assert [next_fast_len(n) for n in (0, 1, 7, 11, 13, 17, 97, 1998)] == [1, 1, 8, 12, 15, 18, 100, 2000]


def test_float32_prior_matches_float64():
    gen = torch.Generator().manual_seed(32)
    grid = Grid((0.0, 0.0), 1.0, (9, 7))
    kernel = OUKernel(30.0, 25.0)  # long length-scale: smallest eigenvalue ~2e-6 of the largest
    p64 = FFTGRFPrior(grid, kernel, 1.5)
    p32 = FFTGRFPrior(grid, kernel, 1.5, dtype=torch.float32)
    assert p32.torus_shape == p64.torus_shape
    w = torch.randn(2, p64.n, generator=gen, dtype=DT)
    out32 = p32.to_logit(w.to(torch.float32))
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.to(DT), p64.to_logit(w), rtol=0.0, atol=1e-4 * math.sqrt(kernel.variance) * 10)


# --------------------------------------------------------------------------------------
# fit_map with the FFT prior against the dense prior's map, float32 against float64
# --------------------------------------------------------------------------------------
# Measured on this problem (6 x 8 cells, 27 observed, 25 loops, solver "map", tol 1e-14): the
# converged FFT and dense maps differ by at most 5.7e-7 in a logit (observed and predicted cells)
# and by 4.7e-12 relative in the log posterior. Errors that matter are far larger: a 1 %
# change of the kernel's length-scale or variance moves the map by 4e-3..6e-3 in a logit, a
# 2e-4 relative error in the FFT spectrum by 1.8e-4..2.6e-4. LOGIT_ATOL = 1e-5 sits 17x above the
# measured difference and 18x below the smallest of those.
LOGIT_ATOL = 1e-5


@pytest.fixture(scope="module")
def converged_pair():
    """(problem, dense map, FFT map) of one small problem, both solved to convergence in float64."""
    from reference_problems import make_reference_problem
    from torchmap.inference.fit import fit_map

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # module fixtures run before the per-test default
    try:
        pr = make_reference_problem(6, 8, T=25, seed=1)
        kw = pr.fit_kwargs()
        dense = fit_map(pr.log_odds, pr.grid, solver="map", prior="dense", max_iter=3000, tol=1e-14, **kw)
        fft = fit_map(pr.log_odds, pr.grid, solver="map", prior="fft", max_iter=3000, tol=1e-14, **kw)
    finally:
        torch.set_default_dtype(old)
    return pr, dense, fft


def test_fit_map_fft_prior_equals_the_dense_map_at_convergence(converged_pair):
    pr, dense, fft = converged_pair
    obs = pr.observed
    assert 0 < int(obs.sum()) < obs.numel()  # some cells are predicted, not estimated
    assert dense.meta["converged"] and fft.meta["converged"] and fft.meta["prior"] == "fft"
    # estimated (observed) and predicted (unobserved) cells alike: the joint MAP is the two-step answer
    for name in ("logit_a11", "logit_a22"):
        torch.testing.assert_close(getattr(fft, name), getattr(dense, name), rtol=0.0, atol=LOGIT_ATOL, msg=name)
    # the maps really are fitted: far from the prior mean and from each other's complement
    assert float((dense.logit_a11 - fft.meta["mean_logit_a11"]).abs().max()) > 0.5
    f_d, f_f = dense.history["map"]["history"][-1], fft.history["map"]["history"][-1]
    assert abs(f_f - f_d) / abs(f_d) < 1e-10, (f_f, f_d)
    torch.testing.assert_close(fft.classify(), dense.classify(), rtol=0, atol=0)
    # variance: 0 where estimated; elsewhere the prior's own local-kriging estimate. Its 27
    # observed cells all lie in every conditioning set (64 nearest), so here it is the dense
    # eq 67 itself, to round-off (no Monte Carlo error to allow for).
    assert float(fft.logit_variance[:, obs].abs().max()) == 0.0
    prior = FFTGRFPrior(pr.grid, OUKernel(pr.lengthscale, pr.variance), 0.0)  # what prior="fft" builds
    v = prior.predictive_variance(obs.reshape(-1)).reshape(pr.grid.shape)
    torch.testing.assert_close(fft.logit_variance[0][~obs], v[~obs], rtol=0, atol=0)
    torch.testing.assert_close(fft.logit_variance[1], fft.logit_variance[0], rtol=0, atol=0)
    assert prior.last_variance.max_neighbors == int(obs.sum()) == 27
    diff = (fft.logit_variance[0] - dense.logit_variance[0])[~obs]
    assert float(diff.abs().max()) <= 1e-9 * pr.variance, float(diff.abs().max())


# float32 against float64 on the same problem, same solver: measured at most 2.0e-3 (dense) and
# 1.4e-3 (FFT) in a logit, 4.4e-4 / 3.0e-4 in a11 or a22, 8e-7 relative in the log posterior, and
# (dense) 2.3e-7 in the predictive variance. Tolerances: 5x the measured error.
F32_LOGIT_ATOL, F32_PROB_ATOL, F32_OBJECTIVE_RTOL, F32_VARIANCE_ATOL = 1e-2, 2e-3, 5e-6, 1.2e-6


@pytest.mark.parametrize("prior", ["dense", "fft"])
def test_fit_map_float32_matches_float64(converged_pair, prior):
    from torchmap.inference.fit import fit_map

    pr, dense, fft = converged_pair
    ref = {"dense": dense, "fft": fft}[prior]
    m32 = fit_map(pr.log_odds, pr.grid, solver="map", prior=prior, dtype=torch.float32, max_iter=3000,
                  **pr.fit_kwargs())
    assert m32.meta["dtype"] == "float32" and m32.meta["converged"]
    for name in ("logit_a11", "logit_a22", "rho", "logit_variance"):
        assert getattr(m32, name).dtype == torch.float32, name
    for name in ("logit_a11", "logit_a22"):
        torch.testing.assert_close(getattr(m32, name).double(), getattr(ref, name), rtol=0, atol=F32_LOGIT_ATOL, msg=name)
    torch.testing.assert_close(m32.a11.double(), ref.a11, rtol=0, atol=F32_PROB_ATOL)
    torch.testing.assert_close(m32.a22.double(), ref.a22, rtol=0, atol=F32_PROB_ATOL)
    f64, f32 = ref.history["map"]["history"][-1], m32.history["map"]["history"][-1]
    assert abs(f32 - f64) / abs(f64) < F32_OBJECTIVE_RTOL, (f32, f64)
    # (the FFT prior's local variance is computed in float64 whatever the dtype: the same to
    # float32 rounding when the observed cells are the same)
    torch.testing.assert_close(m32.logit_variance.double(), ref.logit_variance, rtol=0, atol=F32_VARIANCE_ATOL)


def test_float32_spectrum_is_float64_to_float32_round_off():
    """The float32 prior's spectrum and its two products (to_logit, cov_matvec) against float64.

    Measured: 1.7e-6 absolute in to_logit (1.9e-7 of the largest |field|), 1.9e-7 relative in
    cov_matvec, for l = 30 and l = 3 cells. Tolerance 2e-6 relative (10x): an error of 2e-4 in the
    spectrum fails it by a factor 100.
    """
    rtol = 2e-6
    gen = torch.Generator().manual_seed(33)
    grid = Grid((0.0, 0.0), 1.0, (9, 7))
    for lengthscale in (30.0, 3.0):
        kernel = OUKernel(lengthscale, 25.0)
        p64 = FFTGRFPrior(grid, kernel, 1.5)
        p32 = FFTGRFPrior(grid, kernel, 1.5, dtype=torch.float32)
        assert p32.torus_shape == p64.torus_shape and p32.eigenvalues.dtype == torch.float32
        lam = p64.eigenvalues
        torch.testing.assert_close(p32.eigenvalues.double(), lam, rtol=0, atol=1.2e-7 * float(lam.abs().max()))
        torch.testing.assert_close(p32._sqrt_lam.double(), lam.sqrt(), rtol=0, atol=1.2e-7 * float(lam.sqrt().max()))
        w = torch.randn(2, p64.n, generator=gen, dtype=DT)
        f64 = p64.to_logit(w) - 1.5
        out32 = p32.to_logit(w.to(torch.float32))
        assert out32.dtype == torch.float32
        torch.testing.assert_close(out32.double() - 1.5, f64, rtol=0, atol=rtol * float(f64.abs().max()))
        v = torch.randn(3, grid.n_cells, generator=gen, dtype=DT)
        c64 = p64.cov_matvec(v)
        torch.testing.assert_close(p32.cov_matvec(v.float()).double(), c64, rtol=0, atol=rtol * float(c64.abs().max()))


# --------------------------------------------------------------------------------------
# Local-kriging predictive variance against the exact eq 67
