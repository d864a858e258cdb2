"""Tests for torchmap.model.forecast: k-step chain forecasts against matrix powers and the filter."""

import pytest
import torch

from torchmap.model.dynmap import DynamicMap
from torchmap.model.forecast import chain_forecast, forecast_map, hmm_forecasts, persistence_forecasts
from torchmap.model.grid import Grid
from torchmap.evaluation.predictors import predict_hmm


def test_chain_forecast_equals_matrix_power(seed):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(20, generator=g, dtype=torch.float64)
    a11 = torch.rand(20, generator=g, dtype=torch.float64)
    a22 = torch.rand(20, generator=g, dtype=torch.float64)
    A = torch.stack([torch.stack([a11, 1 - a11], -1), torch.stack([1 - a22, a22], -1)], -2)  # (20, 2, 2)
    for k in (0, 1, 2, 5, 17):
        row = torch.stack([p, 1 - p], -1)[:, None, :] @ torch.linalg.matrix_power(A, k)
        torch.testing.assert_close(chain_forecast(p, a11, a22, k), row[:, 0, 0], rtol=0, atol=1e-12)
    # Far ahead: the stationary occupancy (eq 6).
    pi = (1 - a22) / (2 - a11 - a22)
    torch.testing.assert_close(chain_forecast(p, a11, a22, 4000), pi, rtol=0, atol=1e-9)


def test_chain_forecast_absorbing_and_bad_input():
    p = torch.tensor([0.3, 0.9], dtype=torch.float64)
    one = torch.ones(2, dtype=torch.float64)
    torch.testing.assert_close(chain_forecast(p, one, one, 7), p, rtol=0, atol=0)  # identity chain
    with pytest.raises(ValueError, match="k"):
        chain_forecast(p, one, one, -1)
    with pytest.raises(ValueError, match="p_now"):
        chain_forecast(torch.tensor([1.5]), one[:1], one[:1], 1)


def test_hmm_forecasts_match_filtering_then_moving(seed):
    g = torch.Generator().manual_seed(seed)
    T, H, W = 7, 2, 3
    L = torch.randn(T, H, W, generator=g, dtype=torch.float64) * 2.0
    l11 = torch.randn(H, W, generator=g, dtype=torch.float64)
    l22 = torch.randn(H, W, generator=g, dtype=torch.float64)
    rho = torch.rand(H, W, generator=g, dtype=torch.float64)
    one = predict_hmm(L, l11, l22, rho)
    by_k = hmm_forecasts(one, torch.sigmoid(l11), torch.sigmoid(l22), 3)
    for k in (1, 2, 3):
        for t in range(k, T):
            # The prediction of t from steps <= t - k: zero the evidence of steps > t - k and
            # run the one-step predictor through t (unobserved steps only move the chain).
            L2 = L.clone()
            L2[t - k + 1 :] = 0.0
            ref = predict_hmm(L2, l11, l22, rho)[t]
            torch.testing.assert_close(by_k[k][t], ref, rtol=0, atol=1e-12)


def test_persistence_and_forecast_map():
    one = torch.arange(4, dtype=torch.float64).reshape(4, 1) / 4
    f = persistence_forecasts(one, 3)
    assert f[3].reshape(-1).tolist() == [0.5, 0.5, 0.0, 0.25]
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(1, 2))
    dm = DynamicMap(grid, torch.tensor([[0.0, 2.0]]), torch.tensor([[1.0, -1.0]]), torch.full((1, 2), 0.5),
                    torch.zeros(2, 1, 2), torch.ones(1, 2, dtype=torch.bool))
    p = torch.tensor([[0.2, 0.7]], dtype=torch.float64)
    torch.testing.assert_close(forecast_map(dm, p, 2), chain_forecast(p, dm.a11, dm.a22, 2), rtol=0, atol=0)
    torch.testing.assert_close(dm.forecast(p, 2), forecast_map(dm, p, 2), rtol=0, atol=0)
