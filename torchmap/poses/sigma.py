"""Scaled (van der Merwe) sigma points and the unscented transform (paper eqs 83-87).

The point set of an n-dimensional Gaussian ``N(mean, cov)`` is ``2n + 1`` points

    X_0 = mean,   X_i = mean + S_i,   X_{n+i} = mean - S_i,   i = 1..n          (eq 83)

where ``S_i`` is column i of the lower Cholesky factor of ``(n + lambda) cov`` and
``lambda = alpha^2 (n + kappa) - n``. The weights are eq 84:

    Wm_0 = lambda / (n + lambda),   Wc_0 = Wm_0 + 1 - alpha^2 + beta,
    Wm_i = Wc_i = 1 / (2 (n + lambda)),   i = 1..2n.

This is the same set as filterpy's ``MerweScaledSigmaPoints`` (its upper Cholesky rows are
our lower Cholesky columns).

Numerics with tiny alpha. The paper uses alpha = 1e-5: ``n + lambda = 3e-10``, the points
sit 1.7e-5 standard deviations from the mean and ``Wm_0 ~ -1e10``. A weighted sum of absolute
points would then cancel ten digits. :func:`unscented_transform` therefore works with
offsets ``d_i = X_i - X_0`` from the central point (``d_0 = 0``, so ``Wm_0`` and ``Wc_0``
never multiply a point) and expands the covariance algebraically so that only
``sum(Wc) ~ 3`` multiplies the mean offset. What remains is the rounding of the points
themselves: an absolute point ``mean + S_i`` keeps only ``eps * |mean| / |S_i|`` relative
precision of its offset. Code that needs full accuracy at tiny alpha (the pose smoother)
propagates offsets directly (:meth:`MerweSigmaPoints.offsets`,
:func:`torchmap.poses.motion.diff_drive_step_delta`, :func:`weighted_moments`).

Angles. Dimensions listed in ``angle_dims`` (the heading of an ``(x, y, phi)`` pose) have
their offsets wrapped to ``(-pi, pi]``; the mean heading is the circular mean taken in the
tangent space at the central point, ``phi_0 + sum_i Wm_i wrap(phi_i - phi_0)``. It is
returned in the branch of ``phi_0`` (not wrapped), so a heading that has turned to ``-3 pi``
stays continuous; apply :func:`torchmap.poses.motion.wrap_angle` when ``(-pi, pi]`` is wanted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from torchmap.poses.motion import wrap_angle

__all__ = [
    "MerweSigmaPoints",
    "check_covariance",
    "residual",
    "weighted_moments",
    "unscented_transform",
    "PSD_TOL",
]

#: Relative tolerance of the PSD check: a symmetric matrix passes when its smallest
#: eigenvalue is >= -PSD_TOL * (its largest absolute eigenvalue) and its asymmetry is
#: <= PSD_TOL * (its largest absolute entry). 1e-9 is far above float64 round-off of a
#: covariance built by sums of products (~1e-15 relative) and far below any real error.
PSD_TOL = 1e-9


def check_covariance(cov: torch.Tensor, name: str = "cov", *, tol: float = PSD_TOL) -> torch.Tensor:
    """Raise ValueError unless ``cov`` is a batch of symmetric positive semi-definite matrices.

    Singular matrices (e.g. all zeros) pass. Tiny negative eigenvalues from round-off are
    allowed up to ``tol`` times the largest absolute eigenvalue of the same matrix.

    Args:
        cov: (..., n, n) matrices.
        name: the argument name used in the error message.
        tol: relative tolerance, see :data:`PSD_TOL`.

    Returns:
        (..., n, n) the symmetrised matrices ``(cov + cov^T) / 2``.
    """
    cov = torch.as_tensor(cov)
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"{name} must have shape (..., n, n), got {tuple(cov.shape)}")
    if not bool(torch.all(torch.isfinite(cov))):
        raise ValueError(f"{name} must be finite")
    scale = cov.abs().amax(dim=(-2, -1))  # (...)
    asym = (cov - cov.transpose(-1, -2)).abs().amax(dim=(-2, -1))
    if bool(torch.any(asym > tol * scale)):
        raise ValueError(f"{name} must be symmetric (asymmetry {asym.max().item():.3g})")
    sym = 0.5 * (cov + cov.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(sym)  # (..., n) ascending
    big = eig.abs().amax(dim=-1)
    if bool(torch.any(eig[..., 0] < -tol * big)):
        raise ValueError(
            f"{name} must be positive semi-definite (smallest eigenvalue {eig[..., 0].min().item():.3g})"
        )
    return sym


def _psd_sqrt(sym: torch.Tensor) -> torch.Tensor:
    """A factor S with S S^T = sym: lower Cholesky, or V sqrt(max(L, 0)) V^T where that fails."""
    chol, info = torch.linalg.cholesky_ex(sym)
    if bool(torch.all(info == 0)):
        return chol
    # Singular (or round-off indefinite) matrices: the symmetric square root from the
    # eigendecomposition. It gives different points but the same mean and covariance.
    eig, vec = torch.linalg.eigh(sym)
    root = (vec * eig.clamp_min(0.0).sqrt().unsqueeze(-2)) @ vec.transpose(-1, -2)
    return torch.where((info == 0)[..., None, None], chol, root)


class MerweSigmaPoints:
    """Scaled sigma points of van der Merwe (eqs 83-84).

    Args:
        n: dimension of the state (3 for a pose).
        alpha: spread, > 0 (the paper's smoother: 1e-5; alpha = 1, kappa = 0 gives
            ``Wm_0 = 0`` and 2n positive weights ``1 / (2n)``, the positive set the beam
            mixture of eq 97 should use).
        beta: prior knowledge of the distribution, 2 is optimal for a Gaussian.
        kappa: secondary scaling, ``n + kappa > 0`` (usually 0).

    Attributes:
        lam: lambda = alpha^2 (n + kappa) - n.
        Wm: (2n+1,) float64 mean weights (sum to 1).
        Wc: (2n+1,) float64 covariance weights.
    """

    def __init__(self, n: int, alpha: float, beta: float, kappa: float) -> None:
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        alpha, beta, kappa = float(alpha), float(beta), float(kappa)
        if not (math.isfinite(alpha) and alpha > 0.0):
            raise ValueError(f"alpha must be a positive finite number, got {alpha!r}")
        if not math.isfinite(beta):
            raise ValueError(f"beta must be finite, got {beta!r}")
        if not (math.isfinite(kappa) and n + kappa > 0.0):
            raise ValueError(f"kappa must be finite with n + kappa > 0, got {kappa!r}")
        self.n = int(n)
        self.alpha, self.beta, self.kappa = alpha, beta, kappa
        self.lam = alpha**2 * (self.n + kappa) - self.n
        # n + lambda computed as alpha^2 (n + kappa), not as n + (lambda), which would
        # cancel catastrophically for alpha = 1e-5.
        self.scale = alpha**2 * (self.n + kappa)  # n + lambda
        w = 1.0 / (2.0 * self.scale)
        wm = torch.full((2 * self.n + 1,), w, dtype=torch.float64)
        wm[0] = self.lam / self.scale
        wc = wm.clone()
        wc[0] = wm[0] + 1.0 - alpha**2 + beta
        self.Wm = wm
        self.Wc = wc

    @property
    def num_points(self) -> int:
        """2n + 1."""
        return 2 * self.n + 1

    def __repr__(self) -> str:
        return f"MerweSigmaPoints(n={self.n}, alpha={self.alpha}, beta={self.beta}, kappa={self.kappa})"

    def offsets(self, cov: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        """Offsets of the sigma points from the mean: 0, +S_i, -S_i.

        Args:
            cov: (..., n, n) symmetric positive semi-definite covariances.
            check: validate ``cov`` (see :func:`check_covariance`); internal callers that
                built ``cov`` themselves may skip it.

        Returns:
            (..., 2n+1, n) offsets, ``S S^T = (n + lambda) cov``.
        """
        cov = torch.as_tensor(cov)
        if cov.ndim < 2 or cov.shape[-2:] != (self.n, self.n):
            raise ValueError(f"cov must have shape (..., {self.n}, {self.n}), got {tuple(cov.shape)}")
        sym = check_covariance(cov, "cov") if check else 0.5 * (cov + cov.transpose(-1, -2))
        root = _psd_sqrt(self.scale * sym)  # (..., n, n), columns are S_i
        cols = root.transpose(-1, -2)  # (..., n, n), row i is S_i
        zero = torch.zeros_like(cols[..., :1, :])
        return torch.cat([zero, cols, -cols], dim=-2)

    def points(self, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        """The sigma points of eq 83.

        Args:
            mean: (..., n) means.
            cov: (..., n, n) covariances (symmetric PSD; singular allowed), broadcast
                against ``mean``.

        Returns:
            (..., 2n+1, n) points, point 0 the mean.

        Raises:
            ValueError: on wrong shapes or a covariance that is not symmetric PSD.
        """
        mean = torch.as_tensor(mean)
        if mean.ndim < 1 or mean.shape[-1] != self.n:
            raise ValueError(f"mean must have shape (..., {self.n}), got {tuple(mean.shape)}")
        if not bool(torch.all(torch.isfinite(mean))):
            raise ValueError("mean must be finite")
        cov = torch.as_tensor(cov, dtype=mean.dtype, device=mean.device)
        return mean.unsqueeze(-2) + self.offsets(cov)


def residual(a: torch.Tensor, b: torch.Tensor, *, angle_dims: Sequence[int] = (2,)) -> torch.Tensor:
    """``a - b`` with the angle dimensions wrapped to ``(-pi, pi]``.

    Args:
        a, b: (..., n) vectors (broadcast), e.g. poses ``(x, y, phi)``.
        angle_dims: indices of the last dimension that are angles  # [rad]

    Returns:
        (..., n) the residuals.
    """
    d = torch.as_tensor(a) - torch.as_tensor(b)
    return _wrap_dims(d, angle_dims)


def _wrap_dims(d: torch.Tensor, angle_dims: Sequence[int]) -> torch.Tensor:
    if len(angle_dims) == 0:
        return d
    idx = list(angle_dims)
    out = d.clone()
    out[..., idx] = wrap_angle(d[..., idx])
    return out


def weighted_moments(
    delta: torch.Tensor, Wm: torch.Tensor, Wc: torch.Tensor  # noqa: N803 - eq 84's names
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean offset and covariance of points given as offsets from their central point.

    With ``d_0 = 0`` and ``m = sum_i Wm_i d_i``, the unscented covariance
    ``sum_i Wc_i (d_i - m)(d_i - m)^T`` expands exactly to
    ``sum_i Wc_i d_i d_i^T - m c^T - c m^T + (sum_i Wc_i) m m^T`` with ``c = sum_i Wc_i d_i``.
    No term multiplies ``Wc_0`` (~ -1e10 for alpha = 1e-5) by anything but ``d_0 = 0`` or
    inside ``sum(Wc)``, so nothing cancels.

    Args:
        delta: (..., P, n) offsets ``X_i - X_0``; ``delta[..., 0, :]`` must be zero (it is
            ignored).
        Wm: (P,) mean weights.
        Wc: (P,) covariance weights.

    Returns:
        ``(m, cov)``: (..., n) mean offset (add ``X_0`` for the mean) and (..., n, n)
        covariance.
    """
    wm = Wm.to(delta)[1:]
    wc = Wc.to(delta)[1:]
    d = delta[..., 1:, :]  # (..., P-1, n)
    m = torch.einsum("p,...pn->...n", wm, d)
    c = torch.einsum("p,...pn->...n", wc, d)
    cov = torch.einsum("p,...pi,...pj->...ij", wc, d, d)
    cov = cov - m.unsqueeze(-1) * c.unsqueeze(-2) - c.unsqueeze(-1) * m.unsqueeze(-2)
    cov = cov + Wc.to(delta).sum() * m.unsqueeze(-1) * m.unsqueeze(-2)
    return m, 0.5 * (cov + cov.transpose(-1, -2))


def unscented_transform(
    points: torch.Tensor,
    Wm: torch.Tensor,  # noqa: N803
    Wc: torch.Tensor,  # noqa: N803
    *,
    angle_dims: Sequence[int] = (2,),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and covariance of (transformed) sigma points, eqs 86-87 without noise.

    Offsets are taken from point 0 (the central point) with angles wrapped, so the result is
    accurate for alpha = 1e-5 and for headings near +-pi. Add the process noise covariance
    to ``cov`` for an additive-noise prediction.

    Args:
        points: (..., P, n) points, point 0 the central one (P = 2n + 1 for Merwe points).
        Wm: (P,) mean weights.
        Wc: (P,) covariance weights.
        angle_dims: indices of the angle dimensions (default: the heading of a pose).
            Pass ``()`` for a plain vector.

    Returns:
        ``(mean, cov)``: (..., n) mean (angles in the branch of point 0, not wrapped) and
        (..., n, n) covariance.
    """
    points = torch.as_tensor(points)
    if points.ndim < 2:
        raise ValueError(f"points must have shape (..., P, n), got {tuple(points.shape)}")
    n_pts, n = points.shape[-2:]
    Wm = torch.as_tensor(Wm, dtype=points.dtype, device=points.device)  # noqa: N806
    Wc = torch.as_tensor(Wc, dtype=points.dtype, device=points.device)  # noqa: N806
    if Wm.shape != (n_pts,) or Wc.shape != (n_pts,):
        raise ValueError(
            f"Wm and Wc must have shape ({n_pts},) to match points, got {tuple(Wm.shape)}, {tuple(Wc.shape)}"
        )
    if any(not (-n <= a < n) for a in angle_dims):
        raise ValueError(f"angle_dims must index the last dimension (size {n}), got {tuple(angle_dims)}")
    ref = points[..., 0, :]
    delta = _wrap_dims(points - ref.unsqueeze(-2), angle_dims)
    m, cov = weighted_moments(delta, Wm, Wc)
    return ref + m, cov
