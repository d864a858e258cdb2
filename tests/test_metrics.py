"""Evaluation: Table 3 counts on hand-made grids, a brute-force confusion oracle, Table 1 choice,
and the per-cell EM traces against enumeration of all state sequences."""

import itertools
import math

import numpy as np
import pytest
import torch

from torchmap.model.dynmap import ClassThresholds, DynamicMap
from torchmap.evaluation.metrics import (
    TABLE3_KEYS,
    confusion,
    evaluate_map,
    free_point_traces,
    observation_counts,
    table1_free_points,
)
from torchmap.model.grid import Grid

# 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown
PRED = torch.tensor([[0, 0, 1], [2, 3, 4], [0, 2, 3]])
TRUTH = torch.tensor([[0, 1, 1], [2, 0, 3], [3, 0, 3]])


def test_hand_made_3x3_all_cells():
    c = confusion(PRED, TRUTH)
    # Cell by cell: (0,0) F/F -> TF; (0,1) F/O -> FF; (0,2) O/O -> TO; (1,0) LD/LD -> TLD;
    # (1,1) HD/F -> FHD; (1,2) UN; (2,0) F/HD -> FF; (2,1) LD/F -> FLD; (2,2) HD/HD -> THD.
    expected = {"TF": 1, "FF": 2, "TO": 1, "FO": 0, "TLD": 1, "FLD": 1, "THD": 1, "FHD": 1, "UN": 1}
    assert {k: c[k] for k in TABLE3_KEYS} == expected
    assert c["cells"] == 9
    assert c["accuracy"] == pytest.approx(4 / 9, abs=1e-15)
    # truth free cells: (0,0) TF, (1,1) HD, (2,1) LD -> recall 1/3; occupied (0,1), (0,2): 1/2;
    # low dynamic (1,0): 1; high dynamic (1,2) UN, (2,0) F, (2,2) HD: 1/3.
    assert c["recall"] == pytest.approx(
        {"free": 1 / 3, "occupied": 1 / 2, "low_dynamic": 1.0, "high_dynamic": 1 / 3}, abs=1e-15
    )
    assert c["matrix"] == [[1, 0, 1, 1, 0], [1, 1, 0, 0, 0], [0, 0, 1, 0, 0], [1, 0, 0, 1, 1]]


def test_hand_made_3x3_precision_f1_and_dynamic_share():
    c = confusion(PRED, TRUTH)
    # predicted free (0,0), (0,1), (2,0): one truly free -> 1/3; occupied (0,2): 1/1; low
    # dynamic (1,0) LD, (2,1) F -> 1/2; high dynamic (1,1) F, (2,2) HD -> 1/2.
    assert c["precision"] == pytest.approx(
        {"free": 1 / 3, "occupied": 1.0, "low_dynamic": 1 / 2, "high_dynamic": 1 / 2}, abs=1e-15)
    f1 = lambda p, r: 2 * p * r / (p + r)  # noqa: E731
    assert c["f1"] == pytest.approx({"free": f1(1 / 3, 1 / 3), "occupied": f1(1.0, 0.5), "low_dynamic": f1(0.5, 1.0),
                                     "high_dynamic": f1(0.5, 1 / 3)}, abs=1e-15)
    assert c["dynamic_share"] == pytest.approx(4 / 9, abs=1e-15)  # (1,0), (1,1), (2,1), (2,2)
    assert c["true_dynamic_share"] == pytest.approx(4 / 9, abs=1e-15)  # (1,0), (1,2), (2,0), (2,2)
    none = confusion(torch.zeros(3, 3, dtype=torch.int64), TRUTH)
    assert none["precision"]["occupied"] is None and none["f1"]["occupied"] is None


def test_false_dynamic_calls_by_distance_to_the_nearest_face():
    from torchmap.evaluation.metrics import false_dynamic_block

    truth = torch.zeros(9, 9, dtype=torch.int64)
    truth[4, 4] = 1  # one static object cell
    pred = torch.zeros(9, 9, dtype=torch.int64)
    pred[4, 5] = 3  # next to it (distance 1)
    pred[2, 2] = 2  # two cells away diagonally (chessboard distance 2)
    pred[0, 8] = 3  # four cells away
    pred[4, 4] = 3  # the object cell itself, called dynamic
    out = false_dynamic_block(pred, truth, max_distance=3)
    assert out["free"] == {"cells": 3, "distance": {"1": 1, "2": 1, "3": 0, ">3": 1}}
    assert out["occupied"] == {"cells": 1, "distance": {"1": 1, "2": 0, "3": 0, ">3": 0}}
    masked = false_dynamic_block(pred, truth, torch.ones(9, 9, dtype=torch.bool).index_put_((torch.tensor([0]),
                                 torch.tensor([8])), torch.tensor(False)), max_distance=3)
    assert masked["free"]["cells"] == 2


def test_hand_made_3x3_masked_blocks_add_up():
    mask = torch.tensor([[True, True, False], [False, True, True], [False, False, False]])
    inside, outside = confusion(PRED, TRUTH, mask), confusion(PRED, TRUTH, ~mask)
    assert {k: inside[k] for k in TABLE3_KEYS} == {
        "TF": 1, "FF": 1, "TO": 0, "FO": 0, "TLD": 0, "FLD": 0, "THD": 0, "FHD": 1, "UN": 1
    }
    assert inside["cells"] == 4 and outside["cells"] == 5
    assert inside["accuracy"] == pytest.approx(1 / 4, abs=1e-15)
    assert inside["recall"]["low_dynamic"] is None  # no true low-dynamic cell inside the mask
    full = confusion(PRED, TRUTH)
    for k in TABLE3_KEYS:
        assert inside[k] + outside[k] == full[k]


def test_empty_block():
    c = confusion(PRED, TRUTH, torch.zeros(3, 3, dtype=torch.bool))
    assert c["cells"] == 0 and c["accuracy"] is None
    assert all(c[k] == 0 for k in TABLE3_KEYS)


def test_random_grid_against_brute_force():
    g = torch.Generator().manual_seed(4)
    pred = torch.randint(0, 5, (13, 17), generator=g)
    truth = torch.randint(0, 4, (13, 17), generator=g)
    mask = torch.rand(13, 17, generator=g) < 0.6
    c = confusion(pred, truth, mask)
    letters = {0: "F", 1: "O", 2: "LD", 3: "HD"}
    counts = dict.fromkeys(TABLE3_KEYS, 0)
    matrix = np.zeros((4, 5), dtype=int)
    for i in range(13):  # the oracle is a plain loop over cells
        for j in range(17):
            if not mask[i, j]:
                continue
            p, t = int(pred[i, j]), int(truth[i, j])
            matrix[t, p] += 1
            if p == 4:
                counts["UN"] += 1
            else:
                counts[("T" if p == t else "F") + letters[p]] += 1
    assert {k: c[k] for k in TABLE3_KEYS} == counts
    assert sum(counts.values()) == c["cells"] == int(mask.sum())
    assert c["matrix"] == matrix.tolist()
    assert c["accuracy"] == pytest.approx(np.trace(matrix[:, :4]) / matrix.sum(), abs=1e-15)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="pred"):
        confusion(PRED.double(), TRUTH)
    with pytest.raises(ValueError, match="truth"):
        confusion(PRED, TRUTH[:2])
    with pytest.raises(ValueError, match="truth"):
        confusion(PRED, torch.full((3, 3), 4))
    with pytest.raises(ValueError, match="mask"):
        confusion(PRED, TRUTH, torch.ones(3, 3))


def test_evaluate_map_blocks():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(3, 3))
    # Pick a11 / a22 that Table 2 maps to PRED (free, occupied, LD, HD, unknown).
    a_for = {0: (0.1, 0.95), 1: (0.95, 0.1), 2: (0.95, 0.95), 3: (0.7, 0.7), 4: (0.5, 0.5)}
    a11 = torch.tensor([[a_for[int(p)][0] for p in row] for row in PRED], dtype=torch.float64)
    a22 = torch.tensor([[a_for[int(p)][1] for p in row] for row in PRED], dtype=torch.float64)
    logit = lambda a: torch.log(a) - torch.log1p(-a)  # noqa: E731
    observed = torch.tensor([[True, False, True], [True, True, False], [False, False, True]])
    dm = DynamicMap(grid, logit(a11), logit(a22), torch.full((3, 3), 0.5, dtype=torch.float64),
                    torch.zeros(2, 3, 3, dtype=torch.float64), observed)
    ev = evaluate_map(dm, TRUTH, ClassThresholds())
    assert ev["observed"]["cells"] == 5 and ev["unobserved"]["cells"] == 4 and ev["all"]["cells"] == 9
    assert {k: ev["all"][k] for k in TABLE3_KEYS} == {k: confusion(PRED, TRUTH)[k] for k in TABLE3_KEYS}
    assert ev["observed"] == confusion(PRED, TRUTH, observed)


def test_observation_counts():
    L = torch.tensor([[[1.0, -2.0, 0.0]], [[3.0, -1.0, 0.0]], [[-0.5, 0.0, 0.0]]])  # (T=3, H=1, W=3)
    free, occ = observation_counts(L)
    assert free.tolist() == [[1, 2, 0]] and occ.tolist() == [[2, 0, 0]]


def test_table1_free_points_choice():
    free = torch.tensor([[18, 20, 55, 0], [90, 88, 100, 100], [19, 7, 3, 101]])
    occ = torch.tensor([[0, 0, 1, 0], [0, 0, 0, 0], [2, 0, 0, 0]])
    pts = table1_free_points(free, occ)
    # 19: (2,0) has an occupied observation; 18 and 20 tie at distance 1 -> lowest flat index (0,0).
    # 55: (0,2) has an occupied observation; nearest other is 88 (distance 33) vs 20 (35) -> (1,1).
    # 89: 90 at (1,0). 100: (1,2) before (1,3) by flat index.
    assert [p["ij"] for p in pts] == [[0, 0], [1, 1], [1, 0], [1, 2]]
    assert [p["free"] for p in pts] == [18, 88, 90, 100]
    assert all(p["occupied"] == 0 for p in pts)
    assert pts == table1_free_points(free, occ)  # deterministic
    only = torch.zeros(3, 4, dtype=torch.bool)
    only[0, 1] = True
    assert [p["ij"] for p in table1_free_points(free, occ, candidates=only)] == [[0, 1]]


def _brute_force_xi(L, a11, a22, rho0):
    """xi summed over t and the likelihood, by enumerating all 2^T state sequences (0 = occupied)."""
    T = len(L)
    em = np.stack([1 / (1 + np.exp(-L)), 1 / (1 + np.exp(L))], axis=1)  # p(s | y_t) normalised
    A = np.array([[a11, 1 - a11], [1 - a22, a22]])
    rho = np.array([rho0, 1 - rho0])
    xi = np.zeros((2, 2))
    total = 0.0
    for seq in itertools.product((0, 1), repeat=T):
        p = rho[seq[0]] * em[0, seq[0]]
        for t in range(1, T):
            p *= A[seq[t - 1], seq[t]] * em[t, seq[t]]
        total += p
        for t in range(T - 1):
            xi[seq[t], seq[t + 1]] += p
    return xi / total, total


def test_free_point_traces_against_enumeration():
    rng = np.random.default_rng(7)
    L = rng.normal(-2.0, 2.0, size=(7, 3))  # T = 7 loops, 3 cells
    L[2, 1] = 0.0  # an unobserved loop
    tr = free_point_traces(torch.tensor(L), init_a=0.5, iterations=3)
    assert tr["a11"].shape == (4, 3)
    for p in range(3):
        xi, like = _brute_force_xi(L[:, p], 0.5, 0.5, 0.5)
        np.testing.assert_allclose(tr["log_likelihood"][0, p], math.log(like), rtol=1e-12, atol=0)
        np.testing.assert_allclose(tr["dq_da11"][0, p], xi[0, 0] / 0.5 - xi[0, 1] / 0.5, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(tr["dq_da22"][0, p], xi[1, 1] / 0.5 - xi[1, 0] / 0.5, rtol=1e-10, atol=1e-12)
        # One EM step: a_ii = xi_ii / row sum (eqs 18-19).
        np.testing.assert_allclose(tr["a11"][1, p], xi[0, 0] / xi[0].sum(), rtol=1e-10, atol=0)
        np.testing.assert_allclose(tr["a22"][1, p], xi[1, 1] / xi[1].sum(), rtol=1e-10, atol=0)
    # EM never decreases the likelihood.
    assert np.all(np.diff(tr["log_likelihood"], axis=0) >= -1e-10)


def test_free_point_traces_all_free_cell_goes_to_one():
    # A cell observed free in every loop: a22 -> 1 and dQ/da22 stays positive (the paper's Fig 19).
    L = torch.full((50, 1), -4.8, dtype=torch.float64)
    tr = free_point_traces(L, iterations=60)
    assert tr["a22"][-1, 0] > 0.999
    assert tr["dq_da22"][-1, 0] > 0
    with pytest.raises(ValueError, match="log_odds"):
        free_point_traces(torch.zeros(5))


def test_identifiable_cells_hand_case():
    from torchmap.evaluation.metrics import identifiable_cells

    # 1 x 3 cells over 3 loops: a free cell seen once, an object cell seen only while its
    # object is absent, an object cell seen once while present
    L = torch.tensor([[[-2.0, -3.0, 0.0]], [[0.0, 0.0, 4.0]], [[0.0, -1.0, 0.0]]])
    occ = torch.tensor([[[False, False, True]], [[False, True, True]], [[False, False, False]]])
    truth = torch.tensor([[0, 3, 3]])
    assert identifiable_cells(L, occ, truth).tolist() == [[True, False, True]]
    with pytest.raises(ValueError, match="same"):
        identifiable_cells(L[:2], occ, truth)
