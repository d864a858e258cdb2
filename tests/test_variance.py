"""Tests of an FFT prior's predictive variance (eq 67) against the dense one.

Oracles: ``kernel.predict`` (Cholesky) and a direct solve of eq 67 for the pathwise Monte Carlo
estimate (within its standard errors) and for local kriging (an upper bound within its stated
tolerance, on observed patterns of every kind).
"""

from __future__ import annotations

import math

import pytest
import torch

from torchmap.model.grid import Grid
from torchmap.prior.fft import FFTGRFPrior
from torchmap.prior.kernel import OUKernel, predict
from torchmap.prior.variance import LOCAL_VARIANCE_ATOL, local_posterior_variance, sample_posterior_variance

DT = torch.float64


def test_pathwise_variance_matches_dense_eq67_within_monte_carlo_error():
    gen = torch.Generator().manual_seed(67)
    grid = Grid((0.0, 0.0), 1.0, (8, 10))
    kernel = OUKernel(2.0, 25.0)
    fft = FFTGRFPrior(grid, kernel, math.log(9.0))
    observed = torch.rand(grid.shape, generator=gen, dtype=DT) < 0.3
    n_samples = 1500
    est = sample_posterior_variance(fft, observed, n_samples=n_samples, batch_size=750, generator=gen)
    c = grid.centers()
    obs = observed.reshape(-1)
    _, exact = predict(c[obs], torch.zeros(int(obs.sum()), dtype=DT), c, kernel, 0.0, 0.0)
    assert est.n_samples == n_samples and est.cg_max_relative_residual <= 1e-8
    # Per cell, within 5 standard errors (80 cells: a false alarm has probability ~1e-4).
    z = (est.variance - exact).abs() / (est.std_error + 1e-12)
    assert float(z.max()) < 5.0, float(z.max())
    # The standard error is honest: d ~ N(0, v) gives sd(d^2) = sqrt(2) v (averaged over cells,
    # since one cell's estimated sd has a ~7% relative error at 1500 samples).
    far = exact > 0.5 * kernel.variance
    ratio = est.std_error[far] / (exact[far] * math.sqrt(2.0 / n_samples))
    assert 0.9 < float(ratio.mean()) < 1.1
    # Observed cells have (jitter-level) zero variance.
    assert float(est.variance[obs].max()) < 1e-6


def test_pathwise_variance_without_observations_is_the_prior_variance():
    gen = torch.Generator().manual_seed(3)
    fft = FFTGRFPrior(Grid((0.0, 0.0), 1.0, (4, 5)), OUKernel(2.0, 4.0), 0.0)
    est = sample_posterior_variance(fft, torch.zeros(20, dtype=torch.bool), n_samples=2000, generator=gen)
    assert float(((est.variance - 4.0).abs() / est.std_error).max()) < 5.0



# --------------------------------------------------------------------------------------
def _exact_eq67(mask: torch.Tensor, kernel: OUKernel, resolution: float = 1.0) -> torch.Tensor:
    """diag(K - K_:I (K_II + 1e-10 sigma_f^2 I)^-1 K_I:) by a direct solve (the oracle), (H*W,)."""
    H, W = mask.shape
    c = Grid((0.0, 0.0), resolution, (H, W)).centers(dtype=DT)
    obs = mask.reshape(-1)
    K_II = kernel(c[obs], c[obs]) + 1e-10 * kernel.variance * torch.eye(int(obs.sum()), dtype=DT)
    K_xI = kernel(c, c[obs])
    return kernel.variance - (K_xI * torch.linalg.solve(K_II, K_xI.T).T).sum(-1)


def _pattern(name: str, H: int, W: int) -> torch.Tensor:
    """Observed masks: scattered, dense, holes, half-planes, the bench's coverage, a cross."""
    g = torch.Generator().manual_seed(13)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    if name == "sparse10":
        return torch.rand(H, W, generator=g) < 0.10
    if name == "dense80":
        return torch.rand(H, W, generator=g) < 0.80
    if name == "square_hole14":
        m = torch.ones(H, W, dtype=torch.bool)
        m[H // 2 - 7 : H // 2 + 7, W // 2 - 7 : W // 2 + 7] = False
        return m
    if name == "round_hole10":
        return (yy - H / 2) ** 2 + (xx - W / 2) ** 2 > 10**2
    if name == "halves":
        m = torch.zeros(H, W, dtype=torch.bool)
        m[:, : W // 3] = True
        m[H // 3 : 2 * H // 3, W // 2 :] = True
        return m
    if name == "bench_3_loops":  # the bench's coverage after 3 loops: bands, a hole, never-seen columns
        from bench import coverage_pattern

        return torch.rand(H, W, generator=g, dtype=DT) < 1 - (1 - coverage_pattern(H, W)) ** 3
    if name == "cross":
        m = torch.zeros(H, W, dtype=torch.bool)
        m[H // 2, :] = True
        m[:, W // 2] = True
        return m
    raise KeyError(name)


LOCAL_PATTERNS = ["sparse10", "dense80", "square_hole14", "round_hole10", "halves", "bench_3_loops", "cross"]


@pytest.mark.parametrize("pattern", LOCAL_PATTERNS)
def test_local_variance_is_an_upper_bound_within_its_stated_tolerance(pattern):
    """On a 30 x 30 grid (l = 3 cells, sigma_f^2 = 25): exact <= local <= exact + 2e-3 sigma_f^2.

    Measured on these patterns: at most 1.05e-3 sigma_f^2 above eq 67 (square hole; 6e-4 round
    hole, 4e-4 the bench's coverage, 3e-4 half-planes, 3e-5 cross, 6e-7 scattered), never
    below it; 15 patterns on 50 x 50 grids gave 1.1e-3 at most.
    """
    kernel = OUKernel(3.0, 25.0)
    grid = Grid((0.0, 0.0), 1.0, (30, 30))
    mask = _pattern(pattern, 30, 30)
    exact = _exact_eq67(mask, kernel)
    res = local_posterior_variance(FFTGRFPrior(grid, kernel, 0.0), mask)
    obs = mask.reshape(-1)
    assert res.variance.dtype == DT and res.variance.shape == (900,)
    assert float(res.variance[obs].abs().max()) == 0.0
    err = (res.variance - exact)[~obs]
    assert float(err.min()) >= -1e-9 * kernel.variance, float(err.min())
    assert float(err.max()) <= LOCAL_VARIANCE_ATOL * kernel.variance, float(err.max())
    assert res.atol == LOCAL_VARIANCE_ATOL * kernel.variance
    assert res.n_local + res.n_band + res.n_far == int((~obs).sum())


def test_local_variance_far_from_data_is_the_prior_variance():
    """Cells beyond 8 length-scales of every observed cell get sigma_f^2 exactly; eq 67 there is
    sigma_f^2 to 3e-7 relative (measured: 1.7e-7), inside the rigorous ``far_bound`` (measured
    1.2e-5 sigma_f^2: valid, 70x loose)."""
    kernel = OUKernel(3.0, 25.0)
    H, W = 21, 90
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[:, :20] = True  # observed columns 0..19; columns >= 44 are more than 24 cells away
    exact = _exact_eq67(mask, kernel)
    res = local_posterior_variance(FFTGRFPrior(Grid((0.0, 0.0), 1.0, (H, W)), kernel, 0.0), mask)
    v = res.variance.reshape(H, W)
    far = torch.zeros(H, W, dtype=torch.bool)
    far[:, 20 + res.far_radius_cells :] = True
    assert res.far_radius_cells == 24 and res.n_far == int(far.sum())
    assert bool((v[far] == kernel.variance).all())
    gap = kernel.variance - exact.reshape(H, W)[far]
    assert float(gap.min()) >= 0.0
    assert float(gap.max()) <= 3e-7 * kernel.variance, float(gap.max())
    assert float(gap.max()) <= res.far_bound  # the rigorous bound holds (and is not tight)
    # the rest within the stated tolerance, from above
    err = (res.variance - exact)[~mask.reshape(-1)]
    assert -1e-9 * kernel.variance <= float(err.min()) and float(err.max()) <= LOCAL_VARIANCE_ATOL * kernel.variance


def test_local_variance_without_observations_and_fully_observed():
    kernel = OUKernel(2.0, 4.0)
    prior = FFTGRFPrior(Grid((0.0, 0.0), 1.0, (6, 7)), kernel, 0.0)
    none = local_posterior_variance(prior, torch.zeros(6, 7, dtype=torch.bool))
    assert bool((none.variance == 4.0).all()) and none.n_far == 42 and none.far_bound < 1e-10 * 4.0
    full = local_posterior_variance(prior, torch.ones(42, dtype=torch.bool))
    assert bool((full.variance == 0.0).all()) and full.n_local + full.n_band + full.n_far == 0


def test_local_variance_more_neighbours_never_raise_it_and_chunking_changes_nothing():
    """Nested conditioning sets give non-increasing variances; the chunk size is invisible."""
    kernel = OUKernel(3.0, 25.0)
    grid = Grid((0.0, 0.0), 1.0, (30, 30))
    mask = _pattern("bench_3_loops", 30, 30)
    prior = FFTGRFPrior(grid, kernel, 0.0)
    exact = _exact_eq67(mask, kernel)
    prev = None
    for m in (4, 16, 64, 128):
        v = local_posterior_variance(prior, mask, neighbors=m, sectors=0).variance
        assert float((v - exact).min()) >= -1e-9 * kernel.variance
        if prev is not None:
            assert float((v - prev).max()) <= 1e-9 * kernel.variance
        prev = v
    ref = local_posterior_variance(prior, mask)
    tiny = local_posterior_variance(prior, mask, memory_bytes=1)  # one cell per chunk
    torch.testing.assert_close(tiny.variance, ref.variance, rtol=0, atol=1e-12)
    assert math.isnan(local_posterior_variance(prior, mask, neighbors=32).atol)  # stated only for the defaults


def test_local_variance_float32_prior_and_resolution():
    """A float32 prior gets the float64 answer rounded; a coarser resolution is the same field
    in other units (l = 3 cells either way)."""
    gen = torch.Generator().manual_seed(5)
    mask = torch.rand(20, 24, generator=gen) < 0.4
    mask[5:15, 6:16] = False
    k1 = OUKernel(3.0, 25.0)
    v64 = local_posterior_variance(FFTGRFPrior(Grid((0.0, 0.0), 1.0, (20, 24)), k1, 0.0), mask).variance
    v32 = local_posterior_variance(FFTGRFPrior(Grid((0.0, 0.0), 1.0, (20, 24)), k1, 0.0, dtype=torch.float32), mask).variance
    assert v32.dtype == torch.float32
    torch.testing.assert_close(v32.double(), v64, rtol=0, atol=2e-6)
    k2 = OUKernel(0.75, 25.0)  # 3 cells of 0.25
    v_res = local_posterior_variance(FFTGRFPrior(Grid((1.0, -2.0), 0.25, (20, 24)), k2, 0.0), mask).variance
    torch.testing.assert_close(v_res, v64, rtol=0, atol=1e-12)
    exact = _exact_eq67(mask, k2, resolution=0.25)
    err = (v_res - exact)[~mask.reshape(-1)]
    assert -1e-9 * 25 <= float(err.min()) and float(err.max()) <= LOCAL_VARIANCE_ATOL * 25


def test_predictive_variance_methods():
    grid = Grid((0.0, 0.0), 1.0, (8, 10))
    kernel = OUKernel(2.0, 25.0)
    mask = torch.rand(80, generator=torch.Generator().manual_seed(8)) < 0.3
    local = FFTGRFPrior(grid, kernel, 0.0)
    assert local.variance_method == "local"
    torch.testing.assert_close(local.predictive_variance(mask), local_posterior_variance(local, mask).variance,
                               rtol=0, atol=0)
    opts = FFTGRFPrior(grid, kernel, 0.0, variance_options={"neighbors": 8, "sectors": 0})
    torch.testing.assert_close(opts.predictive_variance(mask),
                               local_posterior_variance(opts, mask, neighbors=8, sectors=0).variance, rtol=0, atol=0)
    path = FFTGRFPrior(grid, kernel, 0.0, variance_method="pathwise", variance_samples=16, variance_seed=3)
    ref = sample_posterior_variance(path, mask, n_samples=16, batch_size=16,
                                    generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(path.predictive_variance(mask), ref.variance, rtol=0, atol=0)
    assert path.last_variance.n_samples == 16
    off = FFTGRFPrior(grid, kernel, 0.0, variance_samples=0)  # no variance, whatever the method
    assert bool(off.predictive_variance(mask).isnan().all())
    with pytest.raises(ValueError, match="variance_method"):
        FFTGRFPrior(grid, kernel, 0.0, variance_method="exact")
    with pytest.raises(ValueError, match="variance_options"):
        FFTGRFPrior(grid, kernel, 0.0, variance_options=[1])
    for bad in ({"neighbors": 0}, {"sectors": -1}, {"per_sector": 1.5}, {"radius": 0.0}, {"far_radius": 1.0},
                {"jitter": -1.0}):
        with pytest.raises(ValueError):
            local_posterior_variance(local, mask, **bad)
    with pytest.raises(ValueError, match="observed"):
        local_posterior_variance(local, torch.ones(79, dtype=torch.bool))
