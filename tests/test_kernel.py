"""The OU kernel and GP prediction against scikit-learn and closed-form Gaussian algebra."""

import math

import numpy as np
import pytest
import torch

from torchmap.prior.kernel import OUKernel, predict


def test_ou_kernel_values():
    k = OUKernel(lengthscale=3.0, variance=25.0)
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    K = k(x, x)
    torch.testing.assert_close(K, torch.tensor([[25.0, 25 * math.exp(-5 / 3)], [25 * math.exp(-5 / 3), 25.0]]), rtol=1e-14, atol=0)
    with pytest.raises(ValueError, match="lengthscale"):
        OUKernel(0.0, 1.0)
    with pytest.raises(ValueError, match="variance"):
        OUKernel(1.0, -1.0)


def test_predict_equals_sklearn_gaussian_process_regressor():
    sk_gp = pytest.importorskip("sklearn.gaussian_process")
    kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
    rng = np.random.default_rng(42)
    X = rng.uniform(0, 20, size=(40, 2))
    Xs = rng.uniform(-5, 25, size=(30, 2))
    y = rng.normal(0, 3, size=40)
    lengthscale, variance, mu = 3.0, 25.0, math.log(9)
    sk_kernel = kernels.ConstantKernel(variance, "fixed") * kernels.Matern(lengthscale, "fixed", nu=0.5)
    jitter = 1e-10
    gp = sk_gp.GaussianProcessRegressor(sk_kernel, alpha=jitter * variance, optimizer=None, normalize_y=False)
    gp.fit(X, y - mu)
    m_sk, s_sk = gp.predict(Xs, return_std=True)
    mean, var = predict(torch.from_numpy(X), torch.from_numpy(y), torch.from_numpy(Xs),
                        OUKernel(lengthscale, variance), mu, mu, jitter=jitter)
    torch.testing.assert_close(mean, torch.from_numpy(m_sk + mu), rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(var, torch.from_numpy(s_sk**2), rtol=1e-6, atol=1e-7)


def test_predict_both_fields_at_once_and_interpolates_training_points():
    gen = torch.Generator().manual_seed(1)
    X = torch.rand(25, 2, generator=gen) * 10
    y = torch.randn(2, 25, generator=gen)
    k = OUKernel(2.0, 4.0)
    mean, var = predict(X, y, X, k, 0.5, 0.5, chunk=7)
    torch.testing.assert_close(mean, y, rtol=0, atol=1e-6)  # noise-free: passes through the data
    torch.testing.assert_close(var, torch.zeros(25), rtol=0, atol=1e-6)
    far_mean, far_var = predict(X, y, torch.tensor([[1e4, 1e4]]), k, 0.5, 0.5)
    torch.testing.assert_close(far_mean, torch.full((2, 1), 0.5), rtol=0, atol=1e-9)
    torch.testing.assert_close(far_var, torch.tensor([4.0]), rtol=0, atol=1e-9)


def test_predict_bad_input():
    X = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="train_logit"):
        predict(X, torch.zeros(4), X, OUKernel(1, 1), 0.0, 0.0)
    with pytest.raises(ValueError, match="train_logit"):
        predict(X + torch.arange(3.0)[:, None], torch.tensor([0.0, float("inf"), 0.0]), X, OUKernel(1, 1), 0.0, 0.0)
