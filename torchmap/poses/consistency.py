"""Is a pose estimate's covariance honest? NEES, ellipse coverage and loop-closure NIS.

For smoothed poses ``N(mean_k, cov_k)`` and the true poses ``P_k`` (a simulator's truth),
the normalised estimation error squared is

    NEES_k = r_k^T cov_k^{-1} r_k,        r_k = P_k - mean_k (heading wrapped to (-pi, pi]),

chi-square with 3 degrees of freedom when the estimate is consistent (mean 3), and with 2
for the position block alone (``cov_k[:2, :2]``; mean 2). The coverage of the p ellipse is the
fraction of steps with ``NEES_k <= chi2_p``: p for an honest covariance, less when it is
too small. (Steps along one loop are correlated, so the Monte Carlo error of a coverage is
larger than the binomial ``sqrt(p (1 - p) / n)`` of n independent steps; compare over many
loops.)

The loop closure gives a check that needs no truth, so a real robot can run it: the
innovation of the end mark ``nu = wrap(z_end - zbar)`` against its predicted covariance
``S = P_z`` (eqs 90-91) gives ``NIS = nu^T S^{-1} nu``, chi-square with 3 degrees of
freedom (mean 3) when the motion and mark noise are right.

Units: the poses' (cm, cm, rad); NEES and NIS are dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch

from torchmap.poses.motion import wrap_angle

__all__ = [
    "LEVELS",
    "chi2_quantile",
    "closure_nis",
    "closure_summary",
    "consistency_summary",
    "loop_consistency",
    "pose_nees",
    "pooled_consistency",
]

#: Ellipse probabilities reported by :func:`consistency_summary`.
LEVELS = (0.95, 0.99)


def chi2_quantile(p: float, df: int) -> float:
    """The p quantile of the chi-square distribution with ``df`` degrees of freedom.

    Bisection on the regularised lower incomplete gamma function
    (``P(chi2_df <= x) = gammainc(df / 2, x / 2)``), to float64 round-off; ``df = 2`` has the
    closed form ``-2 log(1 - p)``.

    Args:
        p: probability in (0, 1)
        df: degrees of freedom >= 1

    Returns:
        the quantile x with ``P(chi2_df <= x) = p``.
    """
    if not (0.0 < p < 1.0):
        raise ValueError(f"p must be in (0, 1), got {p!r}")
    if int(df) != df or df < 1:
        raise ValueError(f"df must be a positive integer, got {df!r}")
    if df == 2:
        return -2.0 * math.log1p(-p)
    a = torch.tensor(0.5 * df, dtype=torch.float64)
    lo, hi = 0.0, float(df)
    while float(torch.special.gammainc(a, torch.tensor(0.5 * hi, dtype=torch.float64))) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(torch.special.gammainc(a, torch.tensor(0.5 * mid, dtype=torch.float64))) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 4e-16 * hi:
            break
    return 0.5 * (lo + hi)


def _check(mean, cov, truth) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    mean = torch.as_tensor(mean, dtype=torch.float64)
    cov = torch.as_tensor(cov, dtype=torch.float64)
    truth = torch.as_tensor(truth, dtype=torch.float64)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"mean must have shape (K+1, 3), got {tuple(mean.shape)}")
    if cov.shape != (mean.shape[0], 3, 3):
        raise ValueError(f"cov must have shape ({mean.shape[0]}, 3, 3), got {tuple(cov.shape)}")
    if truth.shape != mean.shape:
        raise ValueError(f"truth must have shape {tuple(mean.shape)}, got {tuple(truth.shape)}")
    return mean, cov, truth


def pose_nees(mean, cov, truth) -> dict[str, torch.Tensor]:
    """Per-step errors of a pose estimate against the truth.

    Args:
        mean: (K+1, 3) estimated means ``(x, y, phi)``  # [unit, unit, rad]
        cov: (K+1, 3, 3) their covariances (positive definite)
        truth: (K+1, 3) true poses; headings in any branch (the residual is wrapped)

    Returns:
        dict of (K+1,) float64 tensors: ``nees3`` (3-D NEES), ``nees2`` (position NEES),
        ``position_error`` (``|r_xy|`` [unit]), and ``residual`` (K+1, 3) ``truth - mean``
        with the heading wrapped.
    """
    mean, cov, truth = _check(mean, cov, truth)
    r = truth - mean
    r = torch.cat([r[:, :2], wrap_angle(r[:, 2:])], dim=1)
    sym = 0.5 * (cov + cov.transpose(-1, -2))
    nees3 = (r * torch.linalg.solve(sym, r.unsqueeze(-1)).squeeze(-1)).sum(-1)
    r2 = r[:, :2]
    nees2 = (r2 * torch.linalg.solve(sym[:, :2, :2], r2.unsqueeze(-1)).squeeze(-1)).sum(-1)
    return {"nees3": nees3, "nees2": nees2, "position_error": r2.norm(dim=-1), "residual": r}


def consistency_summary(nees3, nees2, position_error, *, levels: Sequence[float] = LEVELS) -> dict[str, float]:
    """Means, ellipse coverages and the median position error of a set of steps.

    Args:
        nees3: (N,) 3-D NEES
        nees2: (N,) position NEES
        position_error: (N,) position errors  # [unit]
        levels: ellipse probabilities (default 0.95 and 0.99)

    Returns:
        dict with ``n``, ``mean_nees3`` (3 when consistent), ``mean_nees2`` (2),
        ``coverage{95,99}_{2d,3d}`` (fraction inside the ellipse of that probability),
        ``median_position_error`` [unit].
    """
    n3 = torch.as_tensor(nees3, dtype=torch.float64).reshape(-1)
    n2 = torch.as_tensor(nees2, dtype=torch.float64).reshape(-1)
    err = torch.as_tensor(position_error, dtype=torch.float64).reshape(-1)
    if not (n3.shape == n2.shape == err.shape) or n3.numel() == 0:
        raise ValueError("nees3, nees2 and position_error must be non-empty and of one length")
    out: dict[str, float] = {"n": int(n3.numel()), "mean_nees3": float(n3.mean()), "mean_nees2": float(n2.mean())}
    for p in levels:
        tag = f"{round(100 * p):d}"
        out[f"coverage{tag}_2d"] = float((n2 <= chi2_quantile(p, 2)).double().mean())
        out[f"coverage{tag}_3d"] = float((n3 <= chi2_quantile(p, 3)).double().mean())
    out["median_position_error"] = float(err.quantile(0.5))
    return out


def loop_consistency(mean, cov, truth, *, levels: Sequence[float] = LEVELS) -> dict:
    """:func:`consistency_summary` of one loop, plus its per-step NEES.

    Args:
        mean: (K+1, 3) smoothed means; cov: (K+1, 3, 3); truth: (K+1, 3)

    Returns:
        the summary dict with ``nees3`` and ``nees2`` (K+1,) tensors and ``position_error``.
    """
    e = pose_nees(mean, cov, truth)
    out = consistency_summary(e["nees3"], e["nees2"], e["position_error"], levels=levels)
    out.update(nees3=e["nees3"], nees2=e["nees2"], position_error=e["position_error"])
    return out


def closure_nis(innovation, innovation_cov) -> float:
    """Normalised innovation squared of a loop closure, ``nu^T S^{-1} nu`` (heading wrapped).

    Args:
        innovation: (3,) ``z_end - zbar`` (eq 95's innovation; wrapped here)
        innovation_cov: (3, 3) ``S = P_z`` (eq 91)

    Returns:
        NIS, chi-square with 3 degrees of freedom for a consistent model.
    """
    nu = torch.as_tensor(innovation, dtype=torch.float64).clone()
    s = torch.as_tensor(innovation_cov, dtype=torch.float64)
    if nu.shape != (3,) or s.shape != (3, 3):
        raise ValueError(f"innovation (3,) and innovation_cov (3, 3) expected, got {tuple(nu.shape)}, {tuple(s.shape)}")
    nu[2] = wrap_angle(nu[2])
    return float(nu @ torch.linalg.solve(0.5 * (s + s.T), nu))


def pooled_consistency(per_loop: Iterable[dict], *, levels: Sequence[float] = LEVELS) -> dict:
    """Pool :func:`loop_consistency` results over loops (JSON-ready: floats and lists).

    Args:
        per_loop: results of :func:`loop_consistency`, one per loop
        levels: ellipse probabilities

    Returns:
        ``{"pooled": summary over every step of every loop, "loops": T, "per_loop": {key:
        [one value per loop]}}`` for the keys mean_nees3, mean_nees2, coverage95_2d, ...,
        median_position_error.
    """
    loops = list(per_loop)
    if not loops:
        raise ValueError("per_loop must hold at least one loop")
    cat = {k: torch.cat([torch.as_tensor(r[k]).reshape(-1) for r in loops]) for k in ("nees3", "nees2", "position_error")}
    pooled = consistency_summary(cat["nees3"], cat["nees2"], cat["position_error"], levels=levels)
    keys = [k for k in pooled if k != "n"]
    return {"pooled": pooled, "loops": len(loops), "per_loop": {k: [float(r[k]) for r in loops] for k in keys}}


def closure_summary(nis: Sequence[float], innovations=None, innovation_covs=None) -> dict:
    """Loop-closure NIS and innovations over loops (needs no truth; JSON-ready).

    Args:
        nis: (T,) loop-closure NIS per loop (:func:`closure_nis`)
        innovations: optional (T, 3) innovations ``wrap(z_end - zbar)``  # [unit, unit, rad]
        innovation_covs: optional (T, 3, 3) their predicted covariances ``S``

    Returns:
        dict: ``mean_nis`` (3 when consistent), ``fraction_above_chi2_95`` (0.05 when
        consistent), ``nis`` (the list); with ``innovations`` their ``innovation_mean`` and
        ``innovation_sd`` per component, with ``innovation_covs`` the predicted
        ``innovation_sd_predicted = sqrt(mean_t S_t,ii)``.
    """
    v = torch.as_tensor(list(nis), dtype=torch.float64).reshape(-1)
    if v.numel() == 0:
        raise ValueError("nis must hold at least one loop")
    out: dict = {"loops": int(v.numel()), "mean_nis": float(v.mean()), "expected_mean_nis": 3.0,
                 "fraction_above_chi2_95": float((v > chi2_quantile(0.95, 3)).double().mean()), "nis": v.tolist()}
    if innovations is not None:
        nu = torch.as_tensor(innovations, dtype=torch.float64).reshape(-1, 3)
        out["innovation_mean"] = nu.mean(0).tolist()
        out["innovation_sd"] = (nu.std(0) if nu.shape[0] > 1 else torch.zeros(3)).tolist()
    if innovation_covs is not None:
        s = torch.as_tensor(innovation_covs, dtype=torch.float64).reshape(-1, 3, 3)
        out["innovation_sd_predicted"] = s.diagonal(dim1=-2, dim2=-1).mean(0).sqrt().tolist()
    return out
