"""The kernel of the Gaussian random field on the logits of a11 and a22, and GP prediction (Section 4).

Two independent fields, logit(a11) ~ N(mu1, K) and logit(a22) ~ N(mu2, K), share the
Ornstein-Uhlenbeck kernel K(c, c') = sigma_f^2 exp(-|c - c'| / l) (eq 38) on cell centres.
``predict`` is the noise-free GP predictive distribution (eqs 66-67, 71). The priors built on
the kernel are :mod:`torchmap.prior.dense` and :mod:`torchmap.prior.fft`.
"""

from __future__ import annotations

import math

import torch

__all__ = ["OUKernel", "predict", "mean_vector"]


class OUKernel:
    """Ornstein-Uhlenbeck (exponential, Matern-1/2) kernel, eq 38.

    Args:
        lengthscale: l  # [unit of the coordinates]
        variance: sigma_f^2  # [logit^2]
    """

    def __init__(self, lengthscale: float, variance: float) -> None:
        if not (float(lengthscale) > 0 and math.isfinite(float(lengthscale))):
            raise ValueError(f"lengthscale must be a positive number, got {lengthscale!r}")
        if not (float(variance) > 0 and math.isfinite(float(variance))):
            raise ValueError(f"variance must be a positive number, got {variance!r}")
        self.lengthscale = float(lengthscale)
        self.variance = float(variance)

    def __call__(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """Covariance matrix between two point sets.

        Args:
            x1: (n, d) points; x2: (m, d) points
        Returns:
            (n, m) sigma_f^2 exp(-|x1_i - x2_j| / l)
        """
        x1 = torch.as_tensor(x1)
        x2 = torch.as_tensor(x2, dtype=x1.dtype, device=x1.device)
        if x1.ndim != 2 or x2.ndim != 2 or x1.shape[-1] != x2.shape[-1]:
            raise ValueError(f"x1, x2 must be (n, d) and (m, d), got {tuple(x1.shape)}, {tuple(x2.shape)}")
        # The exact (non-matmul) distance: the matmul shortcut loses digits for near points.
        d = torch.cdist(x1, x2, compute_mode="donot_use_mm_for_euclid_dist")
        return self.variance * torch.exp(-d / self.lengthscale)

    def __repr__(self) -> str:
        return f"OUKernel(lengthscale={self.lengthscale}, variance={self.variance})"


def mean_vector(mean, n: int, like: torch.Tensor, name: str) -> torch.Tensor:
    """A scalar or (n,) prior mean as an (n,) tensor of ``like``'s dtype and device; ValueError naming ``name``."""
    m = torch.as_tensor(mean, dtype=like.dtype, device=like.device)
    if m.ndim == 0:
        return m.expand(n)
    if m.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {tuple(m.shape)}")
    return m


def predict(
    train_xy: torch.Tensor,
    train_logit: torch.Tensor,
    test_xy: torch.Tensor,
    kernel: OUKernel,
    train_mean,
    test_mean,
    *,
    jitter: float = 1e-10,
    chunk: int = 4096,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise-free GP prediction of logits at test points (eqs 66-67, 71).

    mean_* = mu_* + K_*I K_II^-1 (l - mu),   var_* = diag(K_** - K_*I K_II^-1 K_I*).

    Args:
        train_xy: (n, 2) training point coordinates (the estimated cells)
        train_logit: (..., n) their logits (a leading dim of 2 predicts both fields at once)
        test_xy: (m, 2) query coordinates
        kernel: the ``OUKernel``
        train_mean: scalar or (n,) prior mean at the training points
        test_mean: scalar or (m,) prior mean at the test points
        jitter: added to K_II's diagonal, relative to the kernel variance (noise-free
            conditioning needs only a round-off guard; sklearn's ``alpha`` is the absolute
            counterpart: alpha = jitter * variance)
        chunk: test points per block (memory O(n * chunk))
    Returns:
        (mean (..., m), variance (m,)); the variance is the same for both fields
    """
    train_xy = torch.as_tensor(train_xy)
    if not torch.is_floating_point(train_xy):
        train_xy = train_xy.to(torch.get_default_dtype())
    test_xy = torch.as_tensor(test_xy, dtype=train_xy.dtype, device=train_xy.device)
    train_logit = torch.as_tensor(train_logit, dtype=train_xy.dtype, device=train_xy.device)
    if train_xy.ndim != 2 or test_xy.ndim != 2:
        raise ValueError(f"train_xy and test_xy must be (n, 2) and (m, 2), got {tuple(train_xy.shape)}, {tuple(test_xy.shape)}")
    n, m = train_xy.shape[0], test_xy.shape[0]
    if train_logit.shape[-1] != n:
        raise ValueError(f"train_logit must have shape (..., {n}), got {tuple(train_logit.shape)}")
    if not torch.isfinite(train_logit).all():
        raise ValueError("train_logit must be finite")
    mu = mean_vector(train_mean, n, train_xy, "train_mean")
    mu_star = mean_vector(test_mean, m, train_xy, "test_mean")
    K = kernel(train_xy, train_xy)
    K.diagonal().add_(jitter * kernel.variance)
    L = torch.linalg.cholesky(K)
    resid = (train_logit - mu).unsqueeze(-1)  # (..., n, 1)
    weights = torch.cholesky_solve(resid, L).squeeze(-1)  # (..., n) = K^-1 (l - mu)
    means, variances = [], []
    for s in range(0, m, chunk):
        Ks = kernel(test_xy[s : s + chunk], train_xy)  # (c, n)
        means.append(weights @ Ks.T)  # (..., c)
        v = torch.linalg.solve_triangular(L, Ks.T, upper=False)  # (n, c)
        variances.append(kernel.variance - (v * v).sum(dim=0))
    mean = mu_star + torch.cat(means, dim=-1)
    var = torch.cat(variances).clamp_min(0.0)
    return mean, var
