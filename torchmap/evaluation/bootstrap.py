"""Paired block-bootstrap percentile intervals of the held-out scores (AUC, log-loss, Brier):
groups are spatial blocks of cells or steps, every model is scored on the same replicate, and
a model wins only where the interval of its difference to every other model excludes 0."""

from __future__ import annotations

import torch

from torchmap.evaluation.scores import METRICS, score_predictions

__all__ = [
    "block_groups",
    "bootstrap_scores",
    "bootstrap_winner",
]


def block_groups(shape: tuple[int, int], block: int) -> torch.Tensor:
    """(H, W) int64 index of the ``block`` x ``block``-cell square each cell falls in (spatial blocks)."""
    if int(block) != block or block < 1:
        raise ValueError(f"block must be a positive integer number of cells, got {block!r}")
    H, W = shape
    i = torch.arange(H)[:, None] // block
    j = torch.arange(W)[None, :] // block
    return i * ((W + block - 1) // block) + j


def _weighted_scores(p: torch.Tensor, y: torch.Tensor, w: torch.Tensor, eps: float, tie_group: torch.Tensor,
                     order: torch.Tensor, n_groups: int) -> dict[str, torch.Tensor]:
    """AUC, log-loss, Brier of one set of predictions under R weight vectors w (R, n)."""
    q = p.clamp(eps, 1.0 - eps)
    ll = -(y * torch.log(q) + (1.0 - y) * torch.log1p(-q))
    br = (q - y) ** 2
    tot = w.sum(1)
    out = {"logloss": (w * ll).sum(1) / tot, "brier": (w * br).sum(1) / tot}
    # Weighted Mann-Whitney: sum over tie groups of W_pos(g) (W_neg(< g) + W_neg(g) / 2).
    ws, ys = w[:, order], y[order]
    R = w.shape[0]
    pos = torch.zeros(R, n_groups, dtype=w.dtype).index_add_(1, tie_group, ws * ys)
    neg = torch.zeros(R, n_groups, dtype=w.dtype).index_add_(1, tie_group, ws * (1.0 - ys))
    below = torch.cumsum(neg, 1) - neg
    num = (pos * (below + 0.5 * neg)).sum(1)
    den = pos.sum(1) * neg.sum(1)
    out["auc"] = torch.where(den > 0, num / den.clamp_min(1e-300), torch.full_like(num, float("nan")))
    return out


def bootstrap_scores(
    preds: dict[str, torch.Tensor],
    labels: torch.Tensor,
    groups: torch.Tensor,
    *,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    eps: float = 1e-6,
    batch: int = 50,
) -> dict:
    """Paired block-bootstrap intervals of AUC, log-loss and Brier, and of every pairwise difference.

    The scored (cell, step) pairs fall into G groups (spatial blocks, or steps); a bootstrap
    replicate draws G groups with replacement (each group's multiplicity ~ Multinomial(G, 1/G))
    and weighs every pair by its group's multiplicity. All models are scored on the same
    replicate (paired), so the interval of a difference accounts for their correlation.
    Intervals are percentile intervals at ``level``. A model's win on a score is marked by
    :func:`bootstrap_winner` only where the interval of its difference to every other model
    excludes 0.

    Args:
        preds: {model: (n,) predicted probabilities of the n scored pairs}
        labels: (n,) 0 / 1
        groups: (n,) int64 group of each pair (any integers)
        n_boot: replicates
        level: interval level in (0, 1)
        seed: seed of the replicate draws (torch.Generator)
        eps: clipping of the predictions (log-loss, Brier; the AUC is taken unclipped)
        batch: replicates per batch (memory: batch x n per model)
    Returns:
        dict: ``"scores"`` {model: {metric: {"value", "lo", "hi", "se"}}} (value = the full
        sample's score), ``"diff"`` {"a|b": {metric: {"value", "lo", "hi"}}} (a minus b),
        ``"n_groups"``, ``"n_boot"``, ``"level"``, ``"seed"``
    """
    names = list(preds)
    y = torch.as_tensor(labels).reshape(-1).to(torch.float64)
    g = torch.as_tensor(groups).reshape(-1)
    n = y.numel()
    for m in names:
        if torch.as_tensor(preds[m]).numel() != n:
            raise ValueError(f"preds[{m!r}] must have {n} entries, got {torch.as_tensor(preds[m]).numel()}")
    if g.numel() != n:
        raise ValueError(f"groups must have {n} entries, got {g.numel()}")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if int(n_boot) != n_boot or n_boot < 10:
        raise ValueError(f"n_boot must be an integer >= 10, got {n_boot!r}")
    _, gidx = torch.unique(g, return_inverse=True)
    G = int(gidx.max()) + 1 if n else 0
    P = {m: torch.as_tensor(preds[m], dtype=torch.float64).reshape(-1) for m in names}
    ties = {}
    for m in names:
        sorted_s, order = torch.sort(P[m])
        _, tg = torch.unique_consecutive(sorted_s, return_inverse=True)
        ties[m] = (order, tg, int(tg.max()) + 1 if n else 0)
    gen = torch.Generator().manual_seed(int(seed))
    reps = {m: {k: [] for k in METRICS} for m in names}
    done = 0
    while done < n_boot:
        r = min(batch, n_boot - done)
        draw = torch.randint(0, G, (r, G), generator=gen)
        mult = torch.zeros(r, G, dtype=torch.float64).scatter_add_(1, draw, torch.ones(r, G, dtype=torch.float64))
        w = mult[:, gidx]  # (r, n)
        for m in names:
            order, tg, ng = ties[m]
            sc = _weighted_scores(P[m], y, w, eps, tg, order, ng)
            for k in METRICS:
                reps[m][k].append(sc[k])
        done += r
    reps = {m: {k: torch.cat(v) for k, v in d.items()} for m, d in reps.items()}
    a = (1.0 - level) / 2.0
    full = {m: score_predictions(P[m], y, eps=eps) for m in names}

    def interval(x: torch.Tensor) -> tuple[float, float]:
        x = x[torch.isfinite(x)]
        if x.numel() == 0:
            return float("nan"), float("nan")
        return float(torch.quantile(x, a)), float(torch.quantile(x, 1.0 - a))

    scores = {}
    for m in names:
        scores[m] = {}
        for k in METRICS:
            lo, hi = interval(reps[m][k])
            scores[m][k] = {"value": full[m][k], "lo": lo, "hi": hi, "se": float(reps[m][k].std())}
    diff = {}
    for i, ma in enumerate(names):
        for mb in names[i + 1 :]:
            d = {}
            for k in METRICS:
                lo, hi = interval(reps[ma][k] - reps[mb][k])
                d[k] = {"value": full[ma][k] - full[mb][k], "lo": lo, "hi": hi}
            diff[f"{ma}|{mb}"] = d
    return {"scores": scores, "diff": diff, "n_groups": G, "n_boot": int(n_boot), "level": level, "seed": int(seed)}


def bootstrap_winner(boot: dict, metric: str) -> str | None:
    """The model whose score beats every other's with the difference's interval excluding 0, or None."""
    better_high = METRICS[metric]
    names = list(boot["scores"])
    vals = {m: boot["scores"][m][metric]["value"] for m in names}
    best = max(names, key=lambda m: vals[m] if better_high else -vals[m])
    for m in names:
        if m == best:
            continue
        key, sign = (f"{best}|{m}", 1.0) if f"{best}|{m}" in boot["diff"] else (f"{m}|{best}", -1.0)
        d = boot["diff"][key][metric]
        lo, hi = sorted((sign * d["lo"], sign * d["hi"]))
        if better_high and not lo > 0:
            return None
        if not better_high and not hi < 0:
            return None
    return best
