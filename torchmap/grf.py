"""Gaussian random field on the logits of a11 and a22 (paper Section 4).

Two independent fields, logit(a11) ~ N(mu1, K) and logit(a22) ~ N(mu2, K), share the
Ornstein-Uhlenbeck kernel K(c, c') = sigma_f^2 exp(-|c - c'| / l) (eq 38) on cell centres.

``DenseGRFPrior`` is the reference prior over an arbitrary point set: it factorises
K = L L^T once, so that the optimiser works on whitened parameters w with l = mu + L w
(prior term |w|^2 / 2; the standard cure for slow, ill-conditioned GP-prior optimisation).
``predict`` is the noise-free GP predictive distribution (eqs 66-67, 71).
"""

from __future__ import annotations

import math

import torch

__all__ = ["OUKernel", "DenseGRFPrior", "predict"]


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


def _mean_vector(mean, n: int, like: torch.Tensor, name: str) -> torch.Tensor:
    m = torch.as_tensor(mean, dtype=like.dtype, device=like.device)
    if m.ndim == 0:
        return m.expand(n)
    if m.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {tuple(m.shape)}")
    return m


class DenseGRFPrior:
    """GRF prior N(mean, K) over a point set, with its Cholesky factor (eqs 37-43).

    Args:
        points: (n, 2) coordinates of the points the field is defined on  # [unit]
        kernel: an ``OUKernel``
        mean: scalar or (n,) prior mean of the logits
        jitter: added to the diagonal, relative to the kernel variance (round-off guard)
    """

    def __init__(self, points: torch.Tensor, kernel: OUKernel, mean, *, jitter: float = 1e-10) -> None:
        points = torch.as_tensor(points)
        if not torch.is_floating_point(points):
            points = points.to(torch.get_default_dtype())
        if points.ndim != 2 or points.shape[0] < 1:
            raise ValueError(f"points must be (n, d) with n >= 1, got {tuple(points.shape)}")
        self.points = points
        self.kernel = kernel
        self.n = points.shape[0]
        self.mean = _mean_vector(mean, self.n, points, "mean")
        K = kernel(points, points)
        K.diagonal().add_(jitter * kernel.variance)
        self.chol = torch.linalg.cholesky(K)  # (n, n) lower

    def to_logit(self, w: torch.Tensor) -> torch.Tensor:
        """Logits from whitened parameters: l = mean + L w.  w: (..., n) -> (..., n)."""
        return self.mean + w @ self.chol.T

    def whiten(self, logit: torch.Tensor) -> torch.Tensor:
        """Inverse of ``to_logit``: w = L^-1 (l - mean).  (..., n) -> (..., n)."""
        r = (torch.as_tensor(logit, dtype=self.chol.dtype) - self.mean).unsqueeze(-1)
        return torch.linalg.solve_triangular(self.chol, r, upper=False).squeeze(-1)

    def quad(self, logit: torch.Tensor) -> torch.Tensor:
        """U = (l - mu)^T K^-1 (l - mu) (eq 40/43).  (..., n) -> (...)."""
        return (self.whiten(logit) ** 2).sum(dim=-1)

    def log_prob(self, logit: torch.Tensor) -> torch.Tensor:
        """log N(l; mu, K) (eq 39/42, as a density of the logits).  (..., n) -> (...)."""
        half_logdet = torch.log(torch.diagonal(self.chol)).sum()
        return -0.5 * self.quad(logit) - half_logdet - 0.5 * self.n * math.log(2 * math.pi)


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
    mu = _mean_vector(train_mean, n, train_xy, "train_mean")
    mu_star = _mean_vector(test_mean, m, train_xy, "test_mean")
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
