"""Tests of the scaled sigma points and the unscented transform."""

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import MerweScaledSigmaPoints

from torchmap.poses.sigma import MerweSigmaPoints, check_covariance, residual, unscented_transform, weighted_moments


def _random_spd(batch, n, scale=1.0):
    a = torch.randn(*batch, n, n)
    return scale * (a @ a.transpose(-1, -2) / n + 0.05 * torch.eye(n))


@pytest.mark.parametrize("alpha", [1e-5, 1e-3, 0.5, 1.0])
def test_points_reproduce_mean_and_covariance(seed, alpha):
    sp = MerweSigmaPoints(3, alpha=alpha, beta=2.0, kappa=0.0)
    mean = torch.cat([torch.randn(8, 2) * 30.0, (torch.rand(8, 1) * 2 - 1) * 3.0], dim=-1)
    cov = _random_spd((8,), 3, scale=0.01)  # heading spread small: no wrap ambiguity
    pts = sp.points(mean, cov)
    assert pts.shape == (8, 7, 3)
    got_mean, got_cov = unscented_transform(pts, sp.Wm, sp.Wc)
    # Absolute points at alpha = 1e-5 keep eps * |mean| / (1.7e-5 sigma) of their offsets.
    # Measured: ~1e-10 relative at alpha = 1e-5, ~1e-12 at alpha = 1e-3.
    tol = {1e-5: 1e-8, 1e-3: 1e-10}.get(alpha, 1e-12)
    torch.testing.assert_close(got_mean, mean, rtol=0.0, atol=tol)
    torch.testing.assert_close(got_cov, cov, rtol=0.0, atol=tol * float(cov.abs().max()))
    # Offsets (the route the smoother uses) are exact for any alpha.
    m, c = weighted_moments(sp.offsets(cov), sp.Wm, sp.Wc)
    torch.testing.assert_close(m, torch.zeros_like(m), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(c, cov, rtol=1e-12, atol=1e-15)


def test_weights_closed_form():
    for alpha, beta, kappa in [(1e-5, 2.0, 0.0), (0.3, 2.0, 1.0), (1.0, 0.0, 0.0)]:
        sp = MerweSigmaPoints(3, alpha, beta, kappa)
        lam = alpha**2 * (3 + kappa) - 3
        assert sp.Wm.dtype == torch.float64 and sp.Wm.shape == (7,)
        # Summing weights of size |Wm_0| (1.7e10 at alpha = 1e-5) rounds at eps |Wm_0|.
        torch.testing.assert_close(sp.Wm.sum(), torch.tensor(1.0), rtol=0.0, atol=8 * 2.2e-16 * float(sp.Wm[0].abs() + 1))
        torch.testing.assert_close(sp.Wm[1:], torch.full((6,), 0.5 / (alpha**2 * (3 + kappa))), rtol=1e-14, atol=0.0)
        torch.testing.assert_close(sp.Wc[0], sp.Wm[0] + 1 - alpha**2 + beta, rtol=1e-14, atol=0.0)
        torch.testing.assert_close(sp.Wm[0], torch.tensor(lam / (alpha**2 * (3 + kappa))), rtol=1e-9, atol=0.0)
    positive = MerweSigmaPoints(3, alpha=1.0, beta=0.0, kappa=0.0)
    torch.testing.assert_close(positive.Wm, torch.tensor([0.0] + [1 / 6] * 6), rtol=0.0, atol=1e-15)


@pytest.mark.parametrize("alpha, beta, kappa", [(1e-3, 2.0, 0.0), (0.5, 2.0, 0.0), (1.0, 0.0, 0.0), (0.8, 2.0, 1.5)])
def test_matches_filterpy(seed, alpha, beta, kappa):
    sp = MerweSigmaPoints(3, alpha, beta, kappa)
    ref = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
    mean = np.random.randn(3) * 10
    cov = _random_spd((), 3).numpy()
    pts = sp.points(torch.from_numpy(mean), torch.from_numpy(cov))
    torch.testing.assert_close(pts, torch.from_numpy(ref.sigma_points(mean, cov)), rtol=1e-12, atol=1e-12)
    # filterpy forms n + lambda as n + (alpha^2 n - n), which cancels for small alpha:
    # about 1e-10 relative at alpha = 1e-3, hence the tolerance; we form alpha^2 (n + kappa).
    torch.testing.assert_close(sp.Wm, torch.from_numpy(ref.Wm), rtol=1e-9, atol=0.0)
    torch.testing.assert_close(sp.Wc, torch.from_numpy(ref.Wc), rtol=1e-9, atol=0.0)


def test_unscented_transform_of_a_quadratic_is_exact(seed):
    """E[x x^T] = m m^T + P: the unscented mean is exact for quadratics at any alpha."""
    for alpha in (1e-3, 0.5, 1.0):
        sp = MerweSigmaPoints(2, alpha, 2.0, 0.0)
        mean = torch.tensor([0.7, -1.3])
        cov = _random_spd((), 2)
        pts = sp.points(mean, cov)
        y = torch.stack([pts[:, 0] ** 2, pts[:, 0] * pts[:, 1]], dim=-1)
        got, _ = unscented_transform(y, sp.Wm, sp.Wc, angle_dims=())
        exact = torch.stack([mean[0] ** 2 + cov[0, 0], mean[0] * mean[1] + cov[0, 1]])
        torch.testing.assert_close(got, exact, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("heading", [math.pi - 0.01, -math.pi + 0.005, math.pi])
def test_heading_across_the_wrap(seed, heading):
    sp = MerweSigmaPoints(3, 0.5, 2.0, 0.0)
    mean = torch.tensor([1.0, 2.0, heading])
    cov = torch.diag(torch.tensor([0.1, 0.2, 0.05**2]))
    pts = sp.points(mean, cov)
    wrapped = pts.clone()
    wrapped[..., 2] = torch.remainder(pts[..., 2] + math.pi, 2 * math.pi) - math.pi  # some cross
    got_mean, got_cov = unscented_transform(wrapped, sp.Wm, sp.Wc)
    torch.testing.assert_close(torch.cos(got_mean[2]), torch.cos(mean[2]), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(torch.sin(got_mean[2]), torch.sin(mean[2]), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(got_mean[:2], mean[:2], rtol=0.0, atol=1e-12)
    torch.testing.assert_close(got_cov, cov, rtol=0.0, atol=1e-12)
    # Without angle handling the same points give a wrong covariance: the test can fail.
    _, naive_cov = unscented_transform(wrapped, sp.Wm, sp.Wc, angle_dims=())
    assert (naive_cov[2, 2] - cov[2, 2]).abs() > 0.1


def test_residual_wraps_heading_only():
    a = torch.tensor([1.0, 2.0, math.pi - 0.1])
    b = torch.tensor([0.5, 3.0, -math.pi + 0.1])
    torch.testing.assert_close(residual(a, b), torch.tensor([0.5, -1.0, -0.2]), rtol=0.0, atol=1e-12)


def test_singular_and_zero_covariances(seed):
    sp = MerweSigmaPoints(3, 1.0, 0.0, 0.0)
    mean = torch.tensor([45.0, 25.0, -math.pi])
    pts = sp.points(mean, torch.zeros(3, 3))
    torch.testing.assert_close(pts, mean.expand(7, 3), rtol=0.0, atol=0.0)
    v = torch.tensor([1.0, -2.0, 0.5])
    rank1 = torch.outer(v, v) * 0.01
    m, c = unscented_transform(sp.points(mean, rank1), sp.Wm, sp.Wc)
    torch.testing.assert_close(c, rank1, rtol=0.0, atol=1e-14)
    # A batch mixing regular and singular covariances.
    covs = torch.stack([_random_spd((), 3), torch.zeros(3, 3), rank1])
    _, c = unscented_transform(sp.points(mean.expand(3, 3), covs), sp.Wm, sp.Wc)
    torch.testing.assert_close(c, covs, rtol=0.0, atol=1e-13)


def test_psd_check():
    tiny_negative = torch.diag(torch.tensor([1.0, 1e-3, -1e-14]))
    check_covariance(tiny_negative)  # round-off level: accepted
    with pytest.raises(ValueError, match="positive semi-definite"):
        check_covariance(torch.diag(torch.tensor([1.0, 1e-3, -1e-6])))
    with pytest.raises(ValueError, match="symmetric"):
        check_covariance(torch.tensor([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="finite"):
        check_covariance(torch.tensor([[1.0, float("nan")], [float("nan"), 1.0]]))
    sp = MerweSigmaPoints(3, 1e-5, 2.0, 0.0)
    with pytest.raises(ValueError, match="cov"):
        sp.points(torch.zeros(3), -torch.eye(3))
    with pytest.raises(ValueError, match="cov"):
        sp.points(torch.zeros(3), torch.eye(2))
    with pytest.raises(ValueError, match="mean"):
        sp.points(torch.zeros(2), torch.eye(3))


def test_batched_points_broadcast(seed):
    sp = MerweSigmaPoints(3, 0.5, 2.0, 0.0)
    mean = torch.randn(2, 4, 3)
    cov = _random_spd((4,), 3)
    pts = sp.points(mean, cov)
    assert pts.shape == (2, 4, 7, 3)
    torch.testing.assert_close(pts[1, 2], sp.points(mean[1, 2], cov[2]), rtol=0.0, atol=0.0)


@pytest.mark.parametrize(
    "args, match",
    [((0, 1.0, 2.0, 0.0), "n"), ((3, 0.0, 2.0, 0.0), "alpha"), ((3, 1.0, float("nan"), 0.0), "beta"), ((3, 1.0, 2.0, -3.0), "kappa")],
)
def test_constructor_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        MerweSigmaPoints(*args)


@pytest.mark.parametrize("alpha, beta, kappa", [(0.5, 2.0, 0.0), (1.0, 0.0, 0.0), (0.8, 2.0, 1.0)])
def test_unscented_transform_of_nonlinear_points_equals_filterpy(seed, alpha, beta, kappa):
    """Mean and covariance of transformed points (the mean offset is far from 0) against
    filterpy's unscented_transform, the textbook sum of Wc (y - mean)(y - mean)^T."""
    from filterpy.kalman import unscented_transform as ut_filterpy

    sp = MerweSigmaPoints(3, alpha, beta, kappa)
    mean = torch.tensor([2.0, -1.0, 0.4])
    cov = _random_spd((), 3, scale=0.5)
    x = sp.points(mean, cov)
    y = torch.stack([x[:, 0] ** 2 + x[:, 1], torch.exp(0.5 * x[:, 1]) * x[:, 2], x[:, 0] * x[:, 2]], dim=-1)
    got_mean, got_cov = unscented_transform(y, sp.Wm, sp.Wc, angle_dims=())
    ref_mean, ref_cov = ut_filterpy(y.numpy(), sp.Wm.numpy(), sp.Wc.numpy())
    assert float((got_mean - y[0]).abs().max()) > 0.1  # the mean offset the rewrite must handle
    torch.testing.assert_close(got_mean, torch.from_numpy(ref_mean), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got_cov, torch.from_numpy(ref_cov), rtol=1e-10, atol=1e-12)
