"""The dense GRF prior against closed-form Gaussian algebra (torch's multivariate normal)."""

import math

import torch

from torchmap.prior.dense import DenseGRFPrior
from torchmap.prior.kernel import OUKernel


def test_dense_prior_whitening_and_log_density_match_multivariate_normal():
    gen = torch.Generator().manual_seed(2)
    pts = torch.rand(15, 2, generator=gen) * 8
    k = OUKernel(3.0, 25.0)
    prior = DenseGRFPrior(pts, k, math.log(99))
    w = torch.randn(4, 15, generator=gen)
    l = prior.to_logit(w)
    torch.testing.assert_close(prior.whiten(l), w, rtol=1e-9, atol=1e-9)
    mvn = torch.distributions.MultivariateNormal(torch.full((15,), math.log(99)), covariance_matrix=k(pts, pts))
    torch.testing.assert_close(prior.log_prob(l), mvn.log_prob(l), rtol=1e-8, atol=1e-7)
    torch.testing.assert_close(prior.quad(l), (w**2).sum(-1), rtol=1e-9, atol=1e-9)
