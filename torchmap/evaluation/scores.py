"""Scores of probabilistic occupancy predictions against observed labels: ROC AUC (ties by
average ranks), log-loss and Brier score, each prediction clipped to ``[eps, 1 - eps]`` before
the log-loss and Brier score (an over-confident wrong prediction costs ``-log(eps)`` nats, not
infinity); the AUC ranks the unclipped predictions."""

from __future__ import annotations

import torch

__all__ = [
    "METRICS",
    "roc_auc",
    "log_loss",
    "brier_score",
    "score_predictions",
]


#: Scores of :func:`bootstrap_scores`; for each, whether larger is better.
METRICS = {"auc": True, "logloss": False, "brier": False}


def _check_scores_labels(scores, labels, name: str = "scores"):
    s = torch.as_tensor(scores, dtype=torch.float64).reshape(-1)
    y = torch.as_tensor(labels).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"{name} and labels must have the same number of elements, got {s.numel()} and {y.numel()}")
    if not bool(torch.isfinite(s).all()):
        raise ValueError(f"{name} must be finite")
    y = y.to(torch.float64)
    if not bool(((y == 0) | (y == 1)).all()):
        raise ValueError("labels must hold only 0 and 1 (or False / True)")
    return s, y


def roc_auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the ROC curve by the Mann-Whitney statistic, ties counted by average ranks.

    AUC = (R_1 - n_1 (n_1 + 1) / 2) / (n_1 n_0) where R_1 is the sum of the (average) ranks of
    the positives among all scores: a tie between a positive and a negative counts 1/2.

    Args:
        scores: (n,) any real scores (higher = more likely positive)
        labels: (n,) 0 / 1 (or bool)
    Returns:
        the AUC in [0, 1]; nan when one class is absent (the AUC is undefined then)
    Raises:
        ValueError: shapes differ, non-finite scores or labels other than 0 / 1.
    """
    s, y = _check_scores_labels(scores, labels)
    n1 = float(y.sum())
    n0 = float(y.numel()) - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    sorted_s, order = torch.sort(s)
    _, inverse, group_sizes = torch.unique_consecutive(sorted_s, return_inverse=True, return_counts=True)
    # 1-based rank of the last member of each tie group, minus half the group's spread.
    last = torch.cumsum(group_sizes, 0).to(torch.float64)
    avg_rank = last - (group_sizes.to(torch.float64) - 1.0) / 2.0  # (G,)
    ranks_sorted = avg_rank[inverse]  # (n,) ranks in sorted order
    r1 = float((ranks_sorted * y[order]).sum())
    return (r1 - n1 * (n1 + 1.0) / 2.0) / (n1 * n0)


def log_loss(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> float:
    """Mean negative log-likelihood of 0 / 1 labels under predictions clipped to [eps, 1 - eps].

    Args:
        p: (n,) predicted probabilities of label 1
        labels: (n,) 0 / 1
        eps: clipping  # in (0, 0.5)
    Returns:
        mean of ``-(y log p + (1 - y) log(1 - p))`` [nats]; nan for n = 0
    """
    if not (0.0 < eps < 0.5):
        raise ValueError(f"eps must be in (0, 0.5), got {eps!r}")
    q, y = _check_scores_labels(p, labels, "p")
    if q.numel() == 0:
        return float("nan")
    q = q.clamp(eps, 1.0 - eps)
    return float(-(y * torch.log(q) + (1.0 - y) * torch.log1p(-q)).mean())


def brier_score(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> float:
    """Mean squared error of predictions clipped to [eps, 1 - eps] against 0 / 1 labels.

    Args:
        p: (n,) predicted probabilities of label 1
        labels: (n,) 0 / 1
        eps: clipping, the same as for :func:`log_loss` so that both score the same numbers
    Returns:
        mean of ``(p - y)^2``; nan for n = 0
    """
    if not (0.0 < eps < 0.5):
        raise ValueError(f"eps must be in (0, 0.5), got {eps!r}")
    q, y = _check_scores_labels(p, labels, "p")
    if q.numel() == 0:
        return float("nan")
    return float(((q.clamp(eps, 1.0 - eps) - y) ** 2).mean())


def score_predictions(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> dict:
    """AUC, log-loss and Brier score of one set of predictions.

    Args:
        p: (n,) predicted probabilities of label 1 (occupied)
        labels: (n,) 0 / 1
        eps: clipping of the predictions
    Returns:
        ``{"auc", "logloss", "brier", "n"}``
    """
    return {
        # AUC only ranks, so it is taken on the unclipped predictions (clipping would create ties).
        "auc": roc_auc(p, labels),
        "logloss": log_loss(p, labels, eps=eps),
        "brier": brier_score(p, labels, eps=eps),
        "n": int(torch.as_tensor(labels).numel()),
    }
