"""Paired block-bootstrap percentile intervals of the held-out scores (AUC, log-loss, Brier):
groups are spatial blocks of cells or steps, every model is scored on the same replicate, and
a model wins only where the interval of its difference to every other model excludes 0."""

from __future__ import annotations

from typing import NamedTuple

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


# Above this many groups the AUC's (G, G) pair-count matrix would outgrow the pairs themselves:
# the replicates then sum their weights per tie group instead (memory: batch x tie groups).
PAIR_MATRIX_MAX_GROUPS = 2048


class _GroupStats(NamedTuple):
    """Per-group sufficient statistics of one model's scores; every replicate's scores follow
    from its (R, G) group multiplicities m alone (log-loss and Brier are linear in m, the AUC
    is a quadratic form in m)."""

    ll: torch.Tensor  # (G,) sum of the pairs' log-losses per group
    br: torch.Tensor  # (G,) sum of the pairs' squared errors per group
    count: torch.Tensor  # (G,) pairs per group
    n_pos: torch.Tensor  # (G,) positive pairs per group
    n_neg: torch.Tensor  # (G,) negative pairs per group
    pairs: torch.Tensor | None  # (G, G) Mann-Whitney counts of (positive in g, negative in h), or None
    ties: tuple | None  # (positive, negative) sparse (G, n_tie) counts per tie group, when pairs is None


def _group_stats(p: torch.Tensor, y: torch.Tensor, gidx: torch.Tensor, n_groups: int, eps: float,
                 *, pair_matrix: bool | None = None, chunk_elems: int = 1 << 22) -> _GroupStats:
    """Per-group sums of one model's scored pairs.

    Args:
        p: (n,) predictions; y: (n,) 0 / 1 labels; gidx: (n,) int64 group in [0, n_groups)
        eps: clipping of p for log-loss and Brier (the AUC uses p unclipped)
        pair_matrix: build the (G, G) pair counts (default: G <= ``PAIR_MATRIX_MAX_GROUPS``)
        chunk_elems: memory bound of the pair-count construction (tie levels x G per chunk)
    """
    G = n_groups
    dt = torch.float64
    q = p.clamp(eps, 1.0 - eps)
    ll = -(y * torch.log(q) + (1.0 - y) * torch.log1p(-q))
    br = (q - y) ** 2
    zeros = torch.zeros(G, dtype=dt)
    count = zeros.index_add(0, gidx, torch.ones_like(y))
    n_pos = zeros.index_add(0, gidx, y)
    sorted_s, order = torch.sort(p)
    _, tg = torch.unique_consecutive(sorted_s, return_inverse=True)  # tie level of each sorted pair
    n_tie = int(tg.max()) + 1 if p.numel() else 0
    gs, ys = gidx[order], y[order]
    pos = ys > 0
    if pair_matrix is None:
        pair_matrix = G <= PAIR_MATRIX_MAX_GROUPS
    if not pair_matrix:
        def counts(sel):
            idx = torch.stack([gs[sel], tg[sel]])
            return torch.sparse_coo_tensor(idx, torch.ones(int(sel.sum()), dtype=dt), (G, n_tie), check_invariants=True).coalesce()
        return _GroupStats(zeros.index_add(0, gidx, ll), zeros.index_add(0, gidx, br), count, n_pos,
                           count - n_pos, None, (counts(pos), counts(~pos)))
    # pairs[g, h] = sum over positives i in g of (#negatives of h below p_i + half those tied with it):
    # tie levels in chunks, the negatives' running counts per group (G,) carried between chunks.
    pairs = torch.zeros(G, G, dtype=dt)
    below = torch.zeros(G, dtype=dt)
    step = max(1, chunk_elems // max(G, 1))
    bounds = torch.searchsorted(tg, torch.arange(0, n_tie + step, step).clamp_max(n_tie))
    for t0, a, b in zip(range(0, n_tie, step), bounds[:-1].tolist(), bounds[1:].tolist()):
        c = min(step, n_tie - t0)
        t, g_, pp = tg[a:b] - t0, gs[a:b], pos[a:b]
        neg = torch.zeros(c * G, dtype=dt).index_add_(0, (t * G + g_)[~pp], torch.ones(int((~pp).sum()), dtype=dt))
        neg = neg.reshape(c, G)
        cum = torch.cumsum(neg, 0)
        level = below + cum - 0.5 * neg  # (c, G): negatives strictly below, plus half the tied ones
        below = below + cum[-1]
        if bool(pp.any()):
            pairs.index_add_(0, g_[pp], level[t[pp]])
    return _GroupStats(zeros.index_add(0, gidx, ll), zeros.index_add(0, gidx, br), count, n_pos,
                       count - n_pos, pairs, None)


def _replicate_scores(st: _GroupStats, mult: torch.Tensor, batch: int = 50) -> dict[str, torch.Tensor]:
    """AUC, log-loss, Brier (each (R,)) of the replicates with group multiplicities mult (R, G)."""
    tot = mult @ st.count
    out = {"logloss": (mult @ st.ll) / tot, "brier": (mult @ st.br) / tot}
    den = (mult @ st.n_pos) * (mult @ st.n_neg)
    if st.pairs is not None:
        num = ((mult @ st.pairs) * mult).sum(1)
    else:
        cpos, cneg = st.ties
        parts = []
        for i in range(0, mult.shape[0], batch):
            m = mult[i : i + batch]
            pos = torch.sparse.mm(cpos.t(), m.t()).t()  # (r, n_tie) positive weight per tie level
            neg = torch.sparse.mm(cneg.t(), m.t()).t()
            parts.append((pos * (torch.cumsum(neg, 1) - 0.5 * neg)).sum(1))
        num = torch.cat(parts) if parts else mult.new_zeros(0)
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
    A replicate's scores are computed from per-group sums (log-loss and Brier are linear in
    the multiplicities, the AUC's Mann-Whitney sum a quadratic form in them), so the cost per
    replicate grows with G, not with the n pairs.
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
        batch: replicates per batch of the draws (and of the AUC's tie-level sums above
            ``PAIR_MATRIX_MAX_GROUPS`` groups: memory batch x tie levels)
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
    gen = torch.Generator().manual_seed(int(seed))
    mults = []
    done = 0
    while done < n_boot:  # the draws in batches of ``batch`` (the replicates do not depend on the model count)
        r = min(batch, n_boot - done)
        draw = torch.randint(0, G, (r, G), generator=gen)
        mults.append(torch.zeros(r, G, dtype=torch.float64).scatter_add_(1, draw, torch.ones(r, G, dtype=torch.float64)))
        done += r
    mult = torch.cat(mults)  # (n_boot, G) multiplicity of every group in every replicate
    # Every score of a replicate is a function of its group multiplicities: per-group sums, no (R, n) weights.
    reps = {m: _replicate_scores(_group_stats(P[m], y, gidx, G, eps), mult, batch) for m in names}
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
