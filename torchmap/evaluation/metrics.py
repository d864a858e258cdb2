"""Evaluation of a dynamic map against the truth: the paper's Tables 1 and 3.

Label codes (as in :mod:`torchmap.model.dynmap`): 0 free, 1 occupied, 2 low dynamic, 3 high
dynamic, 4 unknown. Truth labels use 0-3 only (a simulated cell always has a true class).

Table 3's names read "letter + predicted class": ``TF`` counts cells predicted free whose truth
is free, ``FF`` cells predicted free whose truth is anything else, and likewise ``TO FO``,
``TLD FLD``, ``THD FHD``; ``UN`` counts cells predicted unknown (never right, since no truth
is unknown). So the nine counts add up to the number of cells in the block, and
accuracy = (TF + TO + TLD + THD) / cells.

Table 1 and Figures 16-19: four free cells with no occupied observation and different numbers
of free observations, each estimated on its own by plain per-cell EM (Section 3), with the
trace of a11, a22 and of the Q-function's derivatives per iteration.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from torchmap.model.dynmap import CLASS_NAMES, FREE, HIGH_DYNAMIC, LOW_DYNAMIC, OCCUPIED, UNKNOWN, ClassThresholds
from torchmap.model.hmm import forward_backward, log_emission_from_log_odds, log_transition_from_logits

__all__ = [
    "TABLE3_KEYS",
    "TRUTH_CLASSES",
    "PAPER_TABLE3",
    "PAPER_TABLE1",
    "confusion",
    "evaluate_map",
    "observation_counts",
    "table1_free_points",
    "free_point_traces",
    "identifiable_cells",
    "evidence_block",
    "false_dynamic_block",
]

TABLE3_KEYS = ("TF", "FF", "TO", "FO", "TLD", "FLD", "THD", "FHD", "UN")
TRUTH_CLASSES = ("free", "occupied", "low_dynamic", "high_dynamic")
# The paper's Table 3 (its experiment, all 6300 cells of its grid) and its stated 96% accuracy
# on observed space; reported beside ours, never used in a computation.
PAPER_TABLE3 = {"TF": 4648, "FF": 146, "TO": 16, "FO": 11, "TLD": 0, "FLD": 752, "THD": 2, "FHD": 725, "UN": 0}
PAPER_ACCURACY_OBSERVED = 0.96
PAPER_TABLE1 = (19, 55, 89, 100)

_PRED_NAMES = (("F", FREE), ("O", OCCUPIED), ("LD", LOW_DYNAMIC), ("HD", HIGH_DYNAMIC))


def _as_long(name: str, x, shape=None) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer label array (0 free .. 4 unknown), got dtype {t.dtype}")
    if t.ndim != 2 or (shape is not None and tuple(t.shape) != tuple(shape)):
        want = "(H, W)" if shape is None else str(tuple(shape))
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    return t.to(torch.int64).cpu()


def confusion(pred, truth, mask=None) -> dict:
    """Table 3 counts, accuracy, per-class recall and the full confusion matrix of one block.

    Args:
        pred: (H, W) int predicted labels in 0..4
        truth: (H, W) int true labels in 0..3
        mask: (H, W) bool, the cells of the block; None = all cells
    Returns:
        dict with the nine Table 3 keys (int), ``cells`` (int), ``accuracy`` (float, None for an
        empty block), ``recall`` {truth class name: float or None when the class is absent},
        ``precision`` {class name: float or None when no cell was given the class}, ``f1``
        {class name: harmonic mean of the two, None when either is}, ``dynamic_share`` (share of
        the block's cells called low or high dynamic) and ``true_dynamic_share`` (share truly so),
        ``matrix`` 4 x 5 nested list [truth 0..3][pred 0..4] of counts, and ``labels``
        {"truth": [...], "pred": [...]} naming the rows and columns.
    Raises:
        ValueError: wrong shapes or dtypes, or labels outside their ranges.
    """
    p = _as_long("pred", pred)
    t = _as_long("truth", truth, p.shape)
    if mask is None:
        m = torch.ones_like(p, dtype=torch.bool)
    else:
        m = torch.as_tensor(mask).cpu()
        if m.dtype != torch.bool or tuple(m.shape) != tuple(p.shape):
            raise ValueError(f"mask must be a bool array of shape {tuple(p.shape)}, got {m.dtype} {tuple(m.shape)}")
    if p.numel() and (int(p.min()) < 0 or int(p.max()) > UNKNOWN):
        raise ValueError("pred must hold labels in 0..4 (free, occupied, low dynamic, high dynamic, unknown)")
    if t.numel() and (int(t.min()) < 0 or int(t.max()) > HIGH_DYNAMIC):
        raise ValueError("truth must hold labels in 0..3 (free, occupied, low dynamic, high dynamic)")
    p, t = p[m], t[m]
    cells = int(m.sum())
    # Full matrix by one bincount over (truth, pred) pairs.
    matrix = torch.bincount(t * 5 + p, minlength=20).reshape(4, 5)  # (4 truth, 5 pred)
    out: dict = {}
    for letter, code in _PRED_NAMES:
        out[f"T{letter}"] = int(matrix[code, code])
        out[f"F{letter}"] = int(matrix[:, code].sum() - matrix[code, code])
    out["UN"] = int(matrix[:, UNKNOWN].sum())
    out["cells"] = cells
    correct = out["TF"] + out["TO"] + out["TLD"] + out["THD"]
    out["accuracy"] = correct / cells if cells else None
    row = matrix.sum(dim=1)
    col = matrix.sum(dim=0)
    out["recall"] = {
        name: (int(matrix[k, k]) / int(row[k]) if int(row[k]) else None) for k, name in enumerate(TRUTH_CLASSES)
    }
    # Precision: of the cells given a class, the share truly of it (None when no cell got it).
    out["precision"] = {
        name: (int(matrix[k, k]) / int(col[k]) if int(col[k]) else None) for k, name in enumerate(TRUTH_CLASSES)
    }
    out["f1"] = {}
    for name in TRUTH_CLASSES:
        p_, r_ = out["precision"][name], out["recall"][name]
        out["f1"][name] = None if p_ is None or r_ is None else (0.0 if p_ + r_ == 0 else 2 * p_ * r_ / (p_ + r_))
    # The share of the block called dynamic (low or high): on a static scene this is the false alarm rate.
    out["dynamic_share"] = (int(col[LOW_DYNAMIC]) + int(col[HIGH_DYNAMIC])) / cells if cells else None
    out["true_dynamic_share"] = (int(row[LOW_DYNAMIC]) + int(row[HIGH_DYNAMIC])) / cells if cells else None
    out["matrix"] = matrix.tolist()
    out["labels"] = {"truth": list(TRUTH_CLASSES), "pred": [n.replace(" ", "_") for n in CLASS_NAMES]}
    return out


def evaluate_map(dynmap, truth_labels, thresholds: ClassThresholds | None = None, *, identifiable=None) -> dict:
    """Confusion blocks of a fitted map: observed cells, unobserved cells and all cells.

    Args:
        dynmap: a :class:`torchmap.model.dynmap.DynamicMap`; a cell is observed when at least one
            loop had L != 0 there (``dynmap.observed``)
        truth_labels: (H, W) int true labels in 0..3
        thresholds: Table 2 thresholds; the paper's by default
        identifiable: optional (H, W) bool, the observed cells whose true class the data can
            reveal at all (see :func:`identifiable_cells`); adds the block "identifiable"
    Returns:
        {"observed": confusion, "unobserved": confusion, "all": confusion} (+ "identifiable")
    """
    pred = dynmap.classify(thresholds).cpu()
    observed = torch.as_tensor(dynmap.observed).cpu().to(torch.bool)
    blocks = {
        "observed": confusion(pred, truth_labels, observed),
        "unobserved": confusion(pred, truth_labels, ~observed),
        "all": confusion(pred, truth_labels, None),
    }
    if identifiable is not None:
        blocks["identifiable"] = confusion(pred, truth_labels, torch.as_tensor(identifiable).cpu().to(torch.bool) & observed)
    return blocks


def identifiable_cells(log_odds, true_occupancy, truth_labels) -> torch.Tensor:
    """Observed cells whose true class the observations can reveal at all.

    A cell of an object (truth label != free) that is observed only in loops where its object
    is absent (typically: behind the object's face, which stops the beam whenever the object is
    there) looks exactly like free space to any estimator. This mask keeps free cells observed
    at least once and object cells observed at least once *while occupied*.

    Args:
        log_odds: (T, H, W) per-loop log-odds (0 = not observed), or the (T, H, W) bool mask of
            cells reached in each loop (``Evidence.seen``)
        true_occupancy: (T, H, W) bool true occupancy per loop (the simulator's truth)
        truth_labels: (H, W) int true labels (0 = free)
    Returns:
        (H, W) bool
    """
    L = torch.as_tensor(log_odds)
    occ = torch.as_tensor(true_occupancy).to(torch.bool)
    if L.shape != occ.shape:
        raise ValueError(f"log_odds and true_occupancy must have the same (T, H, W) shape, got {tuple(L.shape)} and {tuple(occ.shape)}")
    seen = L != 0
    truth = torch.as_tensor(truth_labels)
    return torch.where(truth == 0, seen.any(0), (seen & occ).any(0))


def observation_counts(log_odds) -> tuple[torch.Tensor, torch.Tensor]:
    """Free and occupied observation counts per cell (the paper's Figures 12-13).

    A loop observes a cell free when its posterior occupancy is below 0.5 (L < 0) and occupied
    when above 0.5 (L > 0); L = 0 is not an observation.

    Args:
        log_odds: (T, H, W) per-loop log-odds
    Returns:
        (counts_free (H, W) int64, counts_occ (H, W) int64)
    """
    L = torch.as_tensor(log_odds)
    if L.ndim != 3:
        raise ValueError(f"log_odds must have shape (T, H, W), got {tuple(L.shape)}")
    return (L < 0).sum(dim=0).to(torch.int64), (L > 0).sum(dim=0).to(torch.int64)


def table1_free_points(
    counts_free,
    counts_occ,
    targets: Sequence[int] = PAPER_TABLE1,
    candidates=None,
) -> list[dict]:
    """Choose free cells as the paper's Table 1 did: no occupied observation, free counts near targets.

    For each target in order, the candidate cell (zero occupied observations, at least one
    free observation, inside ``candidates``, not yet chosen) whose free count is nearest the
    target; ties go to the lowest flat index, so the choice is deterministic.

    Args:
        counts_free: (H, W) int free observation counts
        counts_occ: (H, W) int occupied observation counts
        targets: free-observation counts to match (the paper's 19, 55, 89, 100)
        candidates: (H, W) bool, cells allowed (e.g. truly free cells); None = all
    Returns:
        One dict per target that could be matched: ``point`` (1-based), ``ij`` [row, col],
        ``flat`` index, ``free`` and ``occupied`` counts, ``target``. Fewer than
        ``len(targets)`` entries when there are fewer candidate cells.
    """
    f = np.asarray(torch.as_tensor(counts_free).cpu()).astype(np.int64)
    o = np.asarray(torch.as_tensor(counts_occ).cpu()).astype(np.int64)
    if f.ndim != 2 or f.shape != o.shape:
        raise ValueError(f"counts_free and counts_occ must be (H, W) of one shape, got {f.shape} and {o.shape}")
    ok = (o == 0) & (f > 0)
    if candidates is not None:
        c = np.asarray(torch.as_tensor(candidates).cpu())
        if c.dtype != bool or c.shape != f.shape:
            raise ValueError(f"candidates must be a bool array of shape {f.shape}, got {c.dtype} {c.shape}")
        ok &= c
    ok = ok.reshape(-1)
    flat_f = f.reshape(-1)
    chosen: list[dict] = []
    for k, target in enumerate(targets):
        distance = np.where(ok, np.abs(flat_f - int(target)), np.iinfo(np.int64).max)
        if not ok.any():
            break
        idx = int(np.argmin(distance))  # first minimum = lowest flat index among ties
        ok[idx] = False
        i, j = divmod(idx, f.shape[1])
        chosen.append(
            {"point": k + 1, "ij": [i, j], "flat": idx, "free": int(flat_f[idx]), "occupied": int(o.reshape(-1)[idx]),
             "target": int(target)}
        )
    return chosen


def free_point_traces(log_odds, *, init_a: float = 0.5, iterations: int = 100) -> dict:
    """Per-cell EM (Section 3, eqs 18-19) of a few cells, with the traces of Figures 16-19.

    Each cell is estimated on its own, without the GRF prior, from a = (init_a, init_a) and
    rho = (0.5, 0.5). At every iteration k the E-step at theta^(k) gives xi; the recorded
    derivatives are those of Q(theta, theta^(k)) = sum_ij xi_ij log a_ij at theta = theta^(k):
    dQ/da11 = xi_00 / a11 - xi_01 / (1 - a11), dQ/da22 = xi_11 / a22 - xi_10 / (1 - a22).
    The update sets logit a_ii = log xi_ii - log xi_ij directly (no rounding of a near 1).

    Args:
        log_odds: (T, P) per-loop log-odds of the P cells
        init_a: initial a11 and a22 (the paper's 0.5)
        iterations: number of EM iterations K (fixed, so that traces have one length)
    Returns:
        dict of float64 numpy arrays ``a11``, ``a22``, ``dq_da11``, ``dq_da22`` and
        ``log_likelihood``, each (K + 1, P): row k holds theta^(k) and the E-step at it.
    """
    L = torch.as_tensor(log_odds, dtype=torch.float64)
    if L.ndim != 2 or L.shape[0] < 2:
        raise ValueError(f"log_odds must have shape (T, P) with T >= 2, got {tuple(L.shape)}")
    if not (0.0 < init_a < 1.0):
        raise ValueError(f"init_a must be in (0, 1), got {init_a!r}")
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    P = L.shape[1]
    log_em = log_emission_from_log_odds(L.T.contiguous())  # (P, T, 2)
    logit0 = torch.full((P,), float(np.log(init_a / (1 - init_a))), dtype=torch.float64)
    l11, l22 = logit0.clone(), logit0.clone()
    log_rho = torch.full((P, 2), float(np.log(0.5)), dtype=torch.float64)
    rows = {k: [] for k in ("a11", "a22", "dq_da11", "dq_da22", "log_likelihood")}
    for _ in range(int(iterations) + 1):
        fb = forward_backward(log_em, log_transition_from_logits(l11, l22), log_rho, full_gamma=False)
        xi = fb.xi  # (P, 2, 2)
        a11, a22 = torch.sigmoid(l11), torch.sigmoid(l22)
        rows["a11"].append(a11)
        rows["a22"].append(a22)
        # (1 - a) = sigmoid(-l) keeps precision when a is close to 1.
        rows["dq_da11"].append(xi[:, 0, 0] / a11 - xi[:, 0, 1] / torch.sigmoid(-l11))
        rows["dq_da22"].append(xi[:, 1, 1] / a22 - xi[:, 1, 0] / torch.sigmoid(-l22))
        rows["log_likelihood"].append(fb.log_likelihood)
        # M-step; a count that underflows to 0 would give an infinite logit: +-50 is a = 1 - 2e-22.
        l11 = (torch.log(xi[:, 0, 0]) - torch.log(xi[:, 0, 1])).nan_to_num(0.0).clamp(-50.0, 50.0)
        l22 = (torch.log(xi[:, 1, 1]) - torch.log(xi[:, 1, 0])).nan_to_num(0.0).clamp(-50.0, 50.0)
        log_rho = torch.log(fb.gamma[:, 0, :].clamp_min(1e-300))
    return {k: torch.stack(v).numpy() for k, v in rows.items()}


def evidence_block(step_log_odds, seen, true_occupancy, truth_labels, cells=None, hits=None) -> dict:
    """What the per-step evidence says, per true class, while the object is there and while not.

    For the cells of each true class (free, occupied, low / high dynamic; within ``cells``), and
    separately for the steps in which the cell is truly occupied ("present") and truly free
    ("absent"), the share of those (cell, step) pairs that the step's own evidence reads
    occupied (log-odds > 0), free (< 0) or not at all (not seen), and, with ``hits``, the share
    with at least one hit. This is the evidence the chains get: no estimator can find an object
    whose present steps mostly read free.

    Args:
        step_log_odds: (T, H, W) per-step log-odds under the fitted emission
        seen: (T, H, W) bool, the step reached the cell
        true_occupancy: (T, H, W) bool (the simulator's truth)
        truth_labels: (H, W) int codes 0..3
        cells: (H, W) bool cells to count (default all)
        hits: (T, H, W) hit counts or None
    Returns:
        {class name: {"present": {...}, "absent": {...}}} with ``pairs``, ``occupied``, ``free``,
        ``unseen`` (and ``any_hit``) shares; a state with no pair is left out.
    """
    lo = torch.as_tensor(step_log_odds)
    seen = torch.as_tensor(seen).to(torch.bool)
    occ = torch.as_tensor(true_occupancy).to(torch.bool)
    lab = torch.as_tensor(truth_labels)
    mask = torch.ones_like(lab, dtype=torch.bool) if cells is None else torch.as_tensor(cells).to(torch.bool)
    out = {}
    for code, name in enumerate(("free", "occupied", "low_dynamic", "high_dynamic")):
        sel = (lab == code) & mask  # (H, W)
        if not bool(sel.any()):
            continue
        block = {}
        for state, when in (("present", occ), ("absent", ~occ)):
            pair = when & sel[None]
            n = int(pair.sum())
            if n == 0:
                continue
            s_ = pair & seen
            entry = {"pairs": n, "occupied": float((s_ & (lo > 0)).sum()) / n, "free": float((s_ & (lo < 0)).sum()) / n,
                     "unseen": float((pair & ~seen).sum()) / n}
            if hits is not None:
                entry["any_hit"] = float((pair & (torch.as_tensor(hits) > 0)).sum()) / n
            block[state] = entry
        out[name] = block
    return out


def false_dynamic_block(pred, truth_labels, cells=None, *, max_distance: int = 5) -> dict:
    """Where the false "dynamic" calls sit: their distance to the nearest true face.

    A cell truly free or occupied (static) but called low or high dynamic is a false alarm.
    Each is binned by its chessboard distance, in cells, to the nearest cell of the other kind
    (for a free cell the nearest object cell, for an object cell the nearest free cell): 1 =
    right at a face, where range noise and pose error put stray readings.

    Args:
        pred: (H, W) int predicted labels
        truth_labels: (H, W) int true labels
        cells: (H, W) bool the cells to count (e.g. the identifiable block); None = all
        max_distance: the last bin (farther cells are counted as ``> max_distance``)
    Returns:
        {"free": {...}, "occupied": {...}}, each {"cells": n called dynamic, "distance": {"1": n1,
        ..., "<max>": n, ">max": n}}
    """
    p = _as_long("pred", pred)
    t = _as_long("truth", truth_labels, p.shape)
    mask = torch.ones_like(p, dtype=torch.bool) if cells is None else torch.as_tensor(cells).to(torch.bool).cpu()
    dynamic = (p == LOW_DYNAMIC) | (p == HIGH_DYNAMIC)
    out = {}
    for code, name in ((FREE, "free"), (OCCUPIED, "occupied")):
        other = (t != FREE) if code == FREE else (t == FREE)
        # chessboard distance to `other` by repeated 3 x 3 dilation (truth grids are small)
        dist = torch.full(p.shape, max_distance + 1, dtype=torch.int64)
        reach = other.clone()
        for d in range(1, max_distance + 1):
            reach = torch.nn.functional.max_pool2d(reach[None, None].double(), 3, stride=1, padding=1)[0, 0] > 0
            dist = torch.where(reach & (dist > max_distance), torch.full_like(dist, d), dist)
        sel = mask & dynamic & (t == code)
        d = dist[sel]
        bins = {str(k): int((d == k).sum()) for k in range(1, max_distance + 1)}
        bins[f">{max_distance}"] = int((d > max_distance).sum())
        out[name] = {"cells": int(sel.sum()), "distance": bins}
    return out

