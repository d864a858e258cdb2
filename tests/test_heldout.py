"""Tests for torchmap.evaluation.heldout: the scores, the one-step predictions, the evaluation protocol."""

import itertools
import math

import numpy as np
import pytest
import torch

from torchmap.evaluation.scores import brier_score, log_loss, roc_auc, score_predictions
from torchmap.evaluation.heldout import heldout_evaluation
from torchmap.pipeline.figures import plot_heldout_logloss
from torchmap.evaluation.predictors import predict_hmm, predict_static


# --------------------------------------------------------------------------------------
# Scores: hand-computed
# --------------------------------------------------------------------------------------
def test_auc_hand_no_ties():
    # Positive-negative pairs: (0.35, 0.1) yes, (0.35, 0.4) no, (0.8, *) yes, yes -> 3 / 4.
    assert roc_auc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75, abs=1e-15)


def test_auc_hand_ties_count_half():
    # pos {0.5, 0.9}, neg {0.5, 0.2}: pairs 0.5-0.5 tie (1/2), 0.5-0.2, 0.9-0.5, 0.9-0.2 -> 3.5 / 4.
    assert roc_auc(torch.tensor([0.5, 0.5, 0.2, 0.9]), torch.tensor([1, 0, 0, 1])) == pytest.approx(0.875, abs=1e-15)
    # All scores equal: every pair is a tie.
    assert roc_auc(torch.full((5,), 0.3), torch.tensor([1, 0, 1, 0, 0])) == pytest.approx(0.5, abs=1e-15)
    # Perfectly inverted ranking.
    assert roc_auc(torch.tensor([0.9, 0.8, 0.1]), torch.tensor([0, 0, 1])) == pytest.approx(0.0, abs=1e-15)


def test_auc_one_class_is_nan():
    assert math.isnan(roc_auc(torch.tensor([0.1, 0.2]), torch.tensor([1, 1])))


def test_logloss_and_brier_hand():
    p = torch.tensor([0.8, 0.3])
    y = torch.tensor([1, 0])
    assert log_loss(p, y) == pytest.approx(-(math.log(0.8) + math.log(0.7)) / 2, rel=1e-14)
    assert brier_score(p, y) == pytest.approx((0.2**2 + 0.3**2) / 2, rel=1e-14)
    # Clipping: certain and wrong costs -log(eps), certain and right costs -log(1 - eps).
    eps = 1e-6
    q = torch.tensor([0.0, 1.0])
    yy = torch.tensor([1, 1])
    assert log_loss(q, yy, eps=eps) == pytest.approx(-(math.log(eps) + math.log(1 - eps)) / 2, rel=1e-14)
    assert brier_score(q, yy, eps=eps) == pytest.approx(((1 - eps) ** 2 + eps**2) / 2, rel=1e-14)


def test_scores_bad_input():
    with pytest.raises(ValueError, match="labels"):
        roc_auc(torch.tensor([0.1, 0.2]), torch.tensor([0, 2]))
    with pytest.raises(ValueError, match="same number"):
        log_loss(torch.tensor([0.1, 0.2]), torch.tensor([0]))
    with pytest.raises(ValueError, match="eps"):
        brier_score(torch.tensor([0.1]), torch.tensor([0]), eps=0.0)


# --------------------------------------------------------------------------------------
# Scores: scikit-learn as the oracle
# --------------------------------------------------------------------------------------
def test_scores_match_sklearn_random(seed):
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(seed)
    for n in (7, 100, 5000):
        y = rng.integers(0, 2, n)
        y[0], y[1] = 0, 1  # both classes present
        # Rounded scores make many ties; the labels depend on the scores so AUC != 0.5.
        p = np.clip(np.round(0.3 * y + 0.7 * rng.random(n), 2), 0.0, 1.0)
        p[2] = 0.0  # exercise the clipping
        eps = 1e-6
        pc = np.clip(p, eps, 1 - eps)
        ours = score_predictions(torch.from_numpy(p), torch.from_numpy(y), eps=eps)
        assert ours["n"] == n
        assert ours["auc"] == pytest.approx(metrics.roc_auc_score(y, p), rel=1e-12, abs=1e-12)
        assert ours["logloss"] == pytest.approx(metrics.log_loss(y, pc, labels=[0, 1]), rel=1e-10)
        assert ours["brier"] == pytest.approx(metrics.brier_score_loss(y, pc), rel=1e-10)


# --------------------------------------------------------------------------------------
# Predictions
# --------------------------------------------------------------------------------------
def test_predict_static_is_sigmoid_of_past_sum():
    L = torch.tensor([[[1.0]], [[-3.0]], [[0.5]], [[2.0]]])  # (T=4, 1, 1)
    p = predict_static(L)
    expect = torch.sigmoid(torch.tensor([0.0, 1.0, -2.0, -1.5])).reshape(4, 1, 1)
    torch.testing.assert_close(p, expect, rtol=1e-14, atol=1e-15)


def _brute_force_prediction(L, a11, a22, rho):
    """p(m_t = occ | y_0..y_{t-1}) by summing over all state paths of length t + 1."""
    T = len(L)
    A = np.array([[a11, 1 - a11], [1 - a22, a22]])
    e = np.stack([1 / (1 + np.exp(-L)), 1 / (1 + np.exp(L))], axis=-1)  # normalised emissions (T, 2)
    init = np.array([rho, 1 - rho])
    out = [rho]
    for t in range(1, T):
        num = 0.0
        den = 0.0
        for path in itertools.product((0, 1), repeat=t + 1):
            w = init[path[0]]
            for s in range(1, t + 1):
                w *= A[path[s - 1], path[s]]
            for s in range(t):  # emissions of the past windows only
                w *= e[s, path[s]]
            den += w
            if path[t] == 0:
                num += w
        out.append(num / den)
    return np.array(out)


def test_predict_hmm_against_path_enumeration(seed):
    g = torch.Generator().manual_seed(seed)
    T, H, W = 5, 2, 3
    L = torch.randn(T, H, W, generator=g, dtype=torch.float64) * 3.0
    L[2, 0, 0] = 0.0  # an unobserved window
    l11 = torch.randn(H, W, generator=g, dtype=torch.float64) * 2.0
    l22 = torch.randn(H, W, generator=g, dtype=torch.float64) * 2.0
    rho = torch.rand(H, W, generator=g, dtype=torch.float64)
    p = predict_hmm(L, l11, l22, rho)
    assert p.shape == (T, H, W)
    for i in range(H):
        for j in range(W):
            ref = _brute_force_prediction(
                L[:, i, j].numpy(), float(torch.sigmoid(l11[i, j])), float(torch.sigmoid(l22[i, j])), float(rho[i, j])
            )
            torch.testing.assert_close(p[:, i, j], torch.from_numpy(ref), rtol=1e-10, atol=1e-12)


def test_predict_hmm_uses_only_the_past(seed):
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(6, 2, 2, generator=g, dtype=torch.float64)
    args = (torch.zeros(2, 2), torch.ones(2, 2), torch.full((2, 2), 0.3))
    p = predict_hmm(L, *args)
    L2 = L.clone()
    L2[3:] = 50.0 * torch.randn(3, 2, 2, generator=g, dtype=torch.float64)  # change the future
    p2 = predict_hmm(L2, *args)
    torch.testing.assert_close(p[:4], p2[:4], rtol=0.0, atol=0.0)
    with pytest.raises(ValueError, match="rho"):
        predict_hmm(L, torch.zeros(2, 2), torch.zeros(2, 2), torch.zeros(3, 2))


def test_plot_heldout_logloss_draws_three_lines():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    pw = {"t": [3, 4], "n": [10, 12], "static": [1.0, 2.0], "independent": [0.5, 0.6], "grf": [0.4, 0.5]}
    plot_heldout_logloss(ax, pw, title="x")
    assert len(ax.lines) == 3
    np.testing.assert_allclose(ax.lines[2].get_ydata(), [0.4, 0.5], rtol=0, atol=0)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# End to end: synthetic scans -> window grids -> held-out table
# --------------------------------------------------------------------------------------
def _door_world_log_odds():
    """A robot looking down a corridor at a door that opens and closes every window.

    The robot sits at (1.0, 3.0) facing +x with 9 beams over +-0.2 rad. Even windows: the
    door (a wall at x = 4) is closed; odd windows: it is open and the beams reach the end
    wall at x = 8. Three scans per 10 s window, 10 windows.
    """
    from torchmap.sensing.beam import BeamModel
    from torchmap.readers.carmen import LaserScans
    from torchmap.readers.steps import window_indices
    from torchmap.sensing.scan_evidence import build_window_grids
    from torchmap.model.grid import Grid

    angles = torch.linspace(-0.2, 0.2, 9, dtype=torch.float64)
    T, per = 10, 3
    t = (torch.arange(T * per, dtype=torch.float64) // per) * 10.0 + (torch.arange(T * per) % per) * 2.0
    closed = ((t // 10.0) % 2 == 0)[:, None]
    wall_x = torch.where(closed, torch.tensor(4.05), torch.tensor(8.05))  # (N, 1)
    ranges = (wall_x - 1.0) / torch.cos(angles)[None, :]  # (N, 9)
    pose = torch.tensor([1.0, 3.0, 0.0], dtype=torch.float64).expand(T * per, 3).clone()
    scans = LaserScans(t=t, pose=pose, ranges=ranges, angles=angles, max_reading=50.0)
    grid = Grid(origin=(0.0, 1.0), resolution=0.5, shape=(8, 20))
    model = BeamModel(p_occ_hit=0.7, p_free_hit=0.3, p_occ_pass=0.4, p_free_pass=0.6, min_range=0.05, max_range=9.0)
    L, _ = build_window_grids(scans, window_indices(t, 10.0), grid, model)
    return L, grid


# A short EM keeps this test at a few seconds; the ordering it checks holds well before convergence.
FIT = {"lengthscale": 1.0, "max_iter": 10, "tol": 1e-6}


def test_end_to_end_door_world():
    pytest.importorskip("torchmap.inference.fit")
    L, grid = _door_world_log_odds()
    assert L.shape == (10, 8, 20)
    res = heldout_evaluation(L, grid, n_train=5, threshold=1.0, fit_kwargs=FIT)
    table = res["heldout"]
    assert set(table) == {"static", "independent", "grf"}
    n = table["static"]["n"]
    assert n > 0 and all(table[m]["n"] == n for m in table)
    for m in table:
        for k in ("auc", "logloss", "brier"):
            assert math.isfinite(table[m][k]), (m, k)
    assert res["per_window"]["t"] == [5, 6, 7, 8, 9]
    # The door flips every window: a static grid cannot predict it, a per-cell HMM learns
    # a11, a22 near 0 on the door cells and predicts the flip.
    assert table["independent"]["logloss"] < table["static"]["logloss"]
    assert table["grf"]["logloss"] < table["static"]["logloss"]
    # The evaluation is not fitted on the future: changing windows > n_train leaves the
    # fitted parameters and the score of window n_train (labels and past unchanged) as they were.
    L2 = L.clone()
    L2[6:] = -L2[6:]
    res2 = heldout_evaluation(L2, grid, n_train=5, threshold=1.0, fit_kwargs=FIT, models=("independent",))
    torch.testing.assert_close(res2["maps"]["independent"].logit_a11, res["maps"]["independent"].logit_a11, rtol=0, atol=0)
    # ... and the first evaluated window's prediction does not depend on it either.
    torch.testing.assert_close(res2["per_window"]["independent"][0], res["per_window"]["independent"][0], rtol=0, atol=0)


def test_heldout_bad_arguments():
    from torchmap.model.grid import Grid

    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(2, 2))
    with pytest.raises(ValueError, match="n_train"):
        heldout_evaluation(torch.zeros(4, 2, 2), grid, n_train=4, models=("static",))
    with pytest.raises(ValueError, match="grid.shape"):
        heldout_evaluation(torch.zeros(4, 3, 2), grid, models=("static",))
    with pytest.raises(ValueError, match="models"):
        heldout_evaluation(torch.zeros(4, 2, 2), grid, models=("bogus",))


# --------------------------------------------------------------------------------------
# Benchmark: bootstrap intervals, win marks, k-step HMM predictions
# --------------------------------------------------------------------------------------
def test_bootstrap_matches_the_known_sampling_distribution(seed):
    """Constant predictions q: Brier and log-loss are linear in the label mean, whose
    bootstrap distribution (one group per pair) is Binomial(n, ybar) / n: known SE."""
    from torchmap.evaluation.bootstrap import bootstrap_scores

    g = torch.Generator().manual_seed(seed)
    n = 400
    y = (torch.rand(n, generator=g, dtype=torch.float64) < 0.3).to(torch.float64)
    ybar = float(y.mean())
    q = 0.2
    pred = torch.full((n,), q, dtype=torch.float64)
    # A second model whose scores differ from the first by a known constant (its Brier is
    # (q2 - y)^2): the paired difference is again linear in ybar.
    q2 = 0.4
    boot = bootstrap_scores({"a": pred, "b": torch.full((n,), q2, dtype=torch.float64)}, y, torch.arange(n),
                            n_boot=4000, seed=seed, batch=500)
    se_ybar = math.sqrt(ybar * (1 - ybar) / n)
    se_brier = abs((1 - q) ** 2 - q**2) * se_ybar
    se_ll = abs(-math.log(q) + math.log(1 - q)) * se_ybar
    sa = boot["scores"]["a"]
    assert sa["brier"]["se"] == pytest.approx(se_brier, rel=0.06)
    assert sa["logloss"]["se"] == pytest.approx(se_ll, rel=0.06)
    assert sa["brier"]["value"] == pytest.approx((1 - q) ** 2 * ybar + q**2 * (1 - ybar), rel=1e-12)
    # The 95 % percentile interval is about value +- 1.96 SE (normal approximation of the binomial).
    half = (sa["brier"]["hi"] - sa["brier"]["lo"]) / 2
    assert half == pytest.approx(1.96 * se_brier, rel=0.1)
    # Difference a - b in Brier: ((1-q)^2 - (1-q2)^2) ybar + (q^2 - q2^2)(1 - ybar), slope known.
    slope = ((1 - q) ** 2 - (1 - q2) ** 2) - (q**2 - q2**2)
    d = boot["diff"]["a|b"]["brier"]
    assert (d["hi"] - d["lo"]) / 2 == pytest.approx(1.96 * abs(slope) * se_ybar, rel=0.1)
    assert math.isnan(sa["auc"]["value"]) or 0.0 <= sa["auc"]["value"] <= 1.0


def _expanded_weight_scores(p, y, w, eps=1e-6):
    """Oracle: scores under per-pair weights w (R, n), the weighted Mann-Whitney pair by pair."""
    q = p.clamp(eps, 1.0 - eps)
    ll = -(y * torch.log(q) + (1.0 - y) * torch.log1p(-q))
    tot = w.sum(1)
    pos, neg = w * y, w * (1.0 - y)
    gt = (p[:, None] > p[None, :]).to(torch.float64) + 0.5 * (p[:, None] == p[None, :]).to(torch.float64)
    num = torch.einsum("ri,ij,rj->r", pos, gt, neg)
    return {"logloss": (w * ll).sum(1) / tot, "brier": (w * (q - y) ** 2).sum(1) / tot,
            "auc": num / (pos.sum(1) * neg.sum(1))}


def test_bootstrap_weighted_auc_equals_plain_auc_without_resampling(seed):
    """With every weight 1 the group scores of the bootstrap are roc_auc etc. (ties included)."""
    from torchmap.evaluation.bootstrap import _group_stats, _replicate_scores

    g = torch.Generator().manual_seed(seed)
    n = 300
    y = (torch.rand(n, generator=g) < 0.4).to(torch.float64)
    p = torch.round(torch.rand(n, generator=g, dtype=torch.float64) * 10) / 10  # many ties
    gidx = torch.arange(n)
    k = torch.randint(0, 3, (n,), generator=g).to(torch.float64)
    k[0] = 1.0
    rep = torch.repeat_interleave(torch.arange(n), k.long())
    for pair_matrix in (True, False):
        st = _group_stats(p, y, gidx, n, 1e-6, pair_matrix=pair_matrix)
        out = _replicate_scores(st, torch.ones(2, n, dtype=torch.float64))
        assert float(out["auc"][0]) == pytest.approx(roc_auc(p, y), abs=1e-13)
        assert float(out["logloss"][1]) == pytest.approx(log_loss(p, y), abs=1e-13)
        assert float(out["brier"][0]) == pytest.approx(brier_score(p, y), abs=1e-13)
        # Integer weights = repeating the pairs.
        out = _replicate_scores(st, k[None, :])
        assert float(out["auc"][0]) == pytest.approx(roc_auc(p[rep], y[rep]), abs=1e-12)


@pytest.mark.parametrize("pair_matrix", [True, False])
def test_bootstrap_group_scores_match_pair_weights(seed, pair_matrix):
    """Per-group sums (either AUC route, the pair counts built in several chunks) equal the
    scores with the group multiplicities expanded to every pair."""
    from torchmap.evaluation.bootstrap import _group_stats, _replicate_scores

    g = torch.Generator().manual_seed(seed)
    n, G = 500, 37
    y = (torch.rand(n, generator=g) < 0.35).to(torch.float64)
    p = torch.round(torch.rand(n, generator=g, dtype=torch.float64) * 40) / 40  # ties within and across groups
    gidx = torch.randint(0, G, (n,), generator=g)
    mult = torch.randint(0, 4, (7, G), generator=g).to(torch.float64)
    mult[:, 0] += 1.0
    st = _group_stats(p, y, gidx, G, 1e-6, pair_matrix=pair_matrix, chunk_elems=5 * G)
    got = _replicate_scores(st, mult, batch=3)
    want = _expanded_weight_scores(p, y, mult[:, gidx])
    for key in ("auc", "logloss", "brier"):
        torch.testing.assert_close(got[key], want[key], rtol=1e-12, atol=1e-14)


def test_bootstrap_winner_needs_the_interval_to_exclude_zero(seed):
    from torchmap.evaluation.bootstrap import bootstrap_scores, bootstrap_winner

    g = torch.Generator().manual_seed(seed)
    n = 2000
    y = (torch.rand(n, generator=g) < 0.5).to(torch.float64)
    good = torch.where(y > 0, 0.8, 0.2).to(torch.float64)
    noisy = (good + 0.3 * torch.randn(n, generator=g, dtype=torch.float64)).clamp(0.01, 0.99)
    same = good.clone()
    same[0] = 0.5  # almost identical to "good": no win can be claimed between them
    groups = torch.arange(n) // 20
    boot = bootstrap_scores({"good": good, "noisy": noisy}, y, groups, n_boot=300, seed=seed)
    assert bootstrap_winner(boot, "logloss") == "good" and bootstrap_winner(boot, "auc") == "good"
    boot = bootstrap_scores({"good": good, "same": same, "noisy": noisy}, y, groups, n_boot=300, seed=seed)
    assert bootstrap_winner(boot, "logloss") is None


def test_hmm_horizon_predictions_bma_weights_lag_with_k(seed):
    from torchmap.model.dynmap import DynamicMap
    from torchmap.model.grid import Grid
    from torchmap.evaluation.predictors import hmm_horizon_predictions, predict_bma

    g = torch.Generator().manual_seed(seed)
    T, H, W = 6, 2, 2
    L = torch.randn(T, H, W, generator=g, dtype=torch.float64) * 2.0
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(H, W))
    dm = DynamicMap(grid, torch.randn(H, W, generator=g, dtype=torch.float64), torch.randn(H, W, generator=g, dtype=torch.float64),
                    torch.rand(H, W, generator=g, dtype=torch.float64), torch.zeros(2, H, W), torch.ones(H, W, dtype=torch.bool))
    one = predict_hmm(L, dm.logit_a11, dm.logit_a22, dm.rho)
    out = hmm_horizon_predictions(L, dm, "bma", 2)
    torch.testing.assert_close(out[1], predict_bma(L, one, predict_static(L)), rtol=0, atol=1e-14)
    plain = hmm_horizon_predictions(L, dm, "hmm", 2)
    torch.testing.assert_close(plain[1], one, rtol=0, atol=0)
    assert out[2].shape == (T, H, W) and bool(((out[2] >= 0) & (out[2] <= 1)).all())
    # Both predictors from one filter: the same numbers as one call each.
    from torchmap.evaluation.predictors import hmm_predictor_set

    both = hmm_predictor_set(L, dm, ("bma", "hmm"), 2)
    assert list(both) == ["bma", "hmm"]
    for k in (1, 2):
        torch.testing.assert_close(both["bma"][k], out[k], rtol=0, atol=0)
        torch.testing.assert_close(both["hmm"][k], plain[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="predictor"):
        hmm_predictor_set(L, dm, ("hmm", "bogus"), 2)


def test_emission_log_odds_of_learned_hit_rates_by_hand():
    from torchmap.model.evidence import Evidence
    from torchmap.model.grid import Grid
    from torchmap.evaluation.predictors import emission_log_odds

    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(1, 2))
    hits = torch.tensor([[[2.0, 0.0]], [[0.0, 1.0]]], dtype=torch.float64)
    passes = torch.tensor([[[1.0, 3.0]], [[0.0, 1.0]]], dtype=torch.float64)
    ev = Evidence(grid, torch.zeros(2, 1, 2, dtype=torch.float64), hits, passes)
    q_o, q_f = 0.6, 0.05
    got = emission_log_odds(ev, {"name": "learned", "q_occ": [q_o], "q_free": [q_f]})
    wh, wp = math.log(q_o / q_f), math.log((1 - q_o) / (1 - q_f))
    want = torch.tensor([[[2 * wh + wp, 3 * wp]], [[0.0, wh + wp]]], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-14)
    assert emission_log_odds(ev, {"name": "paper"}) is ev.log_odds


def test_each_heldout_fit_names_itself_on_its_bar(capsys):
    """The held-out fits' bars say which model they fit, not just "MAP:" like the main fit."""
    from torchmap.model.grid import Grid

    g = torch.Generator().manual_seed(4)
    L = torch.randn(6, 3, 4, generator=g, dtype=torch.float64) * 2.0
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(3, 4))
    heldout_evaluation(L, grid, n_train=4, threshold=0.5, fit_kwargs={"lengthscale": 1.0, "max_iter": 2},
                       grf_solver="map", progress=True)
    err = capsys.readouterr().err
    assert "held-out independent fit (independent EM):" in err and "held-out grf fit (MAP):" in err
    assert "\rMAP:" not in err and not err.startswith("MAP:")
