"""Tests of torchmap.model.dynmap: derived maps on hand-computed cases, Table 2 edges, npz round trip."""

import math
import os

import numpy as np
import pytest
import torch

from torchmap.model.dynmap import (
    FORMAT_VERSION,
    FREE,
    HIGH_DYNAMIC,
    LOW_DYNAMIC,
    OCCUPIED,
    STATE_COUNT_LAYERS,
    UNKNOWN,
    ClassThresholds,
    DynamicMap,
    box_probabilities,
    classify_probabilities,
    classify_record,
)
from torchmap.model.grid import Grid


def logit(p):
    p = torch.as_tensor(p, dtype=torch.float64)
    return torch.log(p) - torch.log1p(-p)


def make_map(l11, l22, grid=None, observed=None, meta=None):
    l11 = torch.as_tensor(l11, dtype=torch.float64)
    l22 = torch.as_tensor(l22, dtype=torch.float64)
    H, W = l11.shape
    grid = grid or Grid(origin=(0.0, 0.0), resolution=1.0, shape=(H, W))
    observed = torch.ones(H, W, dtype=torch.bool) if observed is None else observed
    return DynamicMap(
        grid=grid,
        logit_a11=l11,
        logit_a22=l22,
        rho=torch.full((H, W), 0.5),
        logit_variance=torch.zeros(2, H, W),
        observed=observed,
        history={},
        meta=meta or {},
    )


def test_stationary_hand_computed():
    a11 = torch.tensor([[0.9, 0.5, 0.2]])
    a22 = torch.tensor([[0.99, 0.5, 0.7]])
    m = make_map(logit(a11), logit(a22))
    # eq 6: G1 = (1 - a22) / (2 - a11 - a22)
    expected = torch.tensor([[0.01 / 0.11, 0.5, 0.3 / 1.1]])
    torch.testing.assert_close(m.stationary(), expected, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(m.a11, a11, rtol=1e-14, atol=0.0)


def test_stationary_limits_and_extreme_logits():
    inf = math.inf
    l11 = torch.tensor([[inf, inf, 800.0, 800.0, -inf]])
    l22 = torch.tensor([[inf, 0.0, 800.0, 810.0, -inf]])
    g = make_map(l11, l22).stationary()
    # both absorbing -> defined as 0.5; a11 = 1, a22 = 0.5 -> always occupied eventually;
    # equal huge logits -> 0.5 without 0/0; l22 = l11 + 10 -> 1 / (1 + e^10); a = 0 both -> 0.5
    expected = torch.tensor([[0.5, 1.0, 0.5, 1.0 / (1.0 + math.exp(10.0)), 0.5]])
    torch.testing.assert_close(g, expected, rtol=1e-12, atol=0.0)


def test_expected_duration_hand_computed():
    a11 = torch.tensor([[0.9, 0.5]])
    a22 = torch.tensor([[0.99, 0.5]])
    m = make_map(logit(a11), logit(a22))
    # eq 4: (1/11) * 10 + (10/11) * 100 = 1010/11; the fair coin chain: 0.5 * 2 + 0.5 * 2 = 2
    torch.testing.assert_close(m.expected_duration(), torch.tensor([[1010.0 / 11.0, 2.0]]), rtol=1e-12, atol=0.0)


def test_expected_duration_stable_at_large_logits():
    # equal logits l: G = 0.5 each and 1 / (1 - a) = 1 + e^l, so E = 1 + e^l
    l = torch.tensor([[50.0, 300.0]])
    e = make_map(l, l).expected_duration()
    torch.testing.assert_close(e, 1.0 + torch.exp(l), rtol=1e-12, atol=0.0)
    e_inf = make_map(torch.tensor([[math.inf]]), torch.tensor([[math.inf]])).expected_duration()
    assert math.isinf(e_inf.item())


def test_expected_duration_matches_monte_carlo_definition():
    # Independent check of eq 3/4: mean run length of a stationary chain, counted per
    # run-start and weighted by the state occupied at a random time (length-biased).
    a11, a22 = 0.8, 0.95
    rng = np.random.default_rng(7)
    n = 400_000
    s = np.empty(n, dtype=np.int8)
    s[0] = 0
    u = rng.random(n)
    for t in range(1, n):  # plain chain simulation: oracle, not the code under test
        stay = a11 if s[t - 1] == 0 else a22
        s[t] = s[t - 1] if u[t] < stay else 1 - s[t - 1]
    # E(d) = sum_i G_i / (1 - a_ii): expected run length of the state occupied at time t,
    # counted from t onward (geometric, memoryless) -> estimate by remaining run length
    change = np.flatnonzero(np.diff(s) != 0)
    ends = np.append(change, n - 1)
    # remaining length (including t) for each t = distance to the next end + 1
    idx = np.searchsorted(ends, np.arange(n))
    remaining = ends[np.minimum(idx, len(ends) - 1)] - np.arange(n) + 1
    mc = remaining[: n - 2000].mean()
    e = make_map(logit(torch.tensor([[a11]])), logit(torch.tensor([[a22]]))).expected_duration().item()
    assert abs(mc - e) / e < 0.03, (mc, e)


@pytest.mark.parametrize(
    "a11, a22, code",
    [
        (0.3, 0.95, 0),  # free
        (0.6, 0.95, 3),  # a11 == 0.6 is not < 0.6 -> not free; a11 < 0.85 -> not LD -> HD
        (0.3, 0.85, 3),  # a22 == 0.85 is not > 0.85 -> HD
        (0.95, 0.3, 1),  # occupied
        (0.85, 0.3, 3),  # a11 == 0.85 not > 0.85 -> HD
        (0.95, 0.6, 3),  # a22 == 0.6 not < 0.6 -> HD
        (0.9, 0.9, 2),  # low dynamic
        (0.85, 0.9, 3),  # edge of LD -> HD
        (0.9, 0.85, 3),
        (0.5, 0.5, 4),  # unknown
        (0.47, 0.5, 3),  # open interval: 0.47 excluded
        (0.5, 0.53, 3),  # 0.53 excluded
        (0.4701, 0.5299, 4),
        (0.2, 0.2, 3),  # fast switching -> HD
        (0.0, 1.0, 0),
        (1.0, 1.0, 2),
    ],
)
def test_classify_edges(a11, a22, code):
    got = classify_probabilities(torch.tensor([a11]), torch.tensor([a22]))
    assert got.tolist() == [code]


def test_classify_map_and_custom_thresholds():
    a11 = torch.tensor([[0.1, 0.99, 0.95, 0.5, 0.3]])
    a22 = torch.tensor([[0.99, 0.1, 0.97, 0.51, 0.4]])
    m = make_map(logit(a11), logit(a22))
    assert m.classify().tolist() == [[0, 1, 2, 4, 3]]
    # the order matters when regions overlap: with a very permissive "free" rule the first
    # rule wins over low dynamic
    t = ClassThresholds(free_a11_below=0.99, free_a22_above=0.9)
    assert m.classify(t).tolist() == [[0, 1, 0, 4, 3]]
    with pytest.raises(ValueError, match="unknown_low"):
        ClassThresholds(unknown_low=0.6, unknown_high=0.5)
    with pytest.raises(ValueError, match="free_a11_below"):
        ClassThresholds(free_a11_below=1.5)


def test_save_load_round_trip_without_pickle(tmp_path, seed):
    H, W = 3, 4
    g = Grid(origin=(1.5, -2.0), resolution=0.25, shape=(H, W))
    obs = torch.rand(H, W) > 0.3
    m = DynamicMap(
        grid=g,
        logit_a11=torch.randn(H, W),
        logit_a22=torch.randn(H, W) * 10,
        rho=torch.rand(H, W),
        logit_variance=torch.rand(2, H, W),
        observed=obs,
        history={"em": {"history": [-3.0, -2.0], "converged": True}},
        meta={"solver": "em", "kernel": {"name": "ou", "lengthscale": 3.0, "variance": 25.0},
              "iterations": 2, "vec": torch.tensor([1.0, 2.0])},
    )
    path = tmp_path / "map.npz"
    m.save(path)
    assert sorted(os.listdir(tmp_path)) == ["map.npz"]  # the temporary file was renamed away
    with np.load(path, allow_pickle=False) as z:  # must not need pickle
        assert int(z["format_version"]) == FORMAT_VERSION
        assert z["observed"].dtype == np.bool_
    m2 = DynamicMap.load(path)
    assert m2.grid == g
    for name in ("logit_a11", "logit_a22", "rho", "logit_variance"):
        torch.testing.assert_close(getattr(m2, name), getattr(m, name), rtol=0.0, atol=0.0)
    assert torch.equal(m2.observed, obs)
    assert m2.history == m.history
    assert m2.meta["vec"] == [1.0, 2.0] and m2.meta["kernel"]["lengthscale"] == 3.0


def test_load_rejects_other_versions(tmp_path):
    m = make_map(torch.zeros(2, 2), torch.zeros(2, 2))
    path = tmp_path / "m.npz"
    m.save(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(FORMAT_VERSION + 1)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(ValueError, match="format_version"):
        DynamicMap.load(bad)
    del arrays["format_version"]
    np.savez(tmp_path / "none.npz", **arrays)
    with pytest.raises(ValueError, match="format_version"):
        DynamicMap.load(tmp_path / "none.npz")


def test_save_rejects_non_json_meta(tmp_path):
    m = make_map(torch.zeros(1, 1), torch.zeros(1, 1), meta={"f": object()})
    with pytest.raises(ValueError, match="JSON"):
        m.save(tmp_path / "x.npz")
    assert os.listdir(tmp_path) == []


def _ou_gp_oracle(train_xy, train_y, test_xy, lengthscale, variance, mean):
    """Noise-free GP prediction in numpy (eqs 66-67), written independently of torchmap.prior.kernel."""
    def k(a, b):
        d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        return variance * np.exp(-d / lengthscale)
    K = k(train_xy, train_xy) + 1e-10 * np.eye(len(train_xy))
    Ks = k(test_xy, train_xy)
    mu = mean + Ks @ np.linalg.solve(K, train_y - mean)
    var = variance - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    return mu, var


def test_query_equals_gp_oracle(seed):
    H, W = 4, 5
    g = Grid(origin=(0.0, 0.0), resolution=2.0, shape=(H, W))
    obs = torch.rand(H, W) > 0.4
    obs[0, 0] = True
    l11, l22 = torch.randn(H, W) * 2 + 2, torch.randn(H, W) * 2 + 4
    meta = {"kernel": {"name": "ou", "lengthscale": 3.0, "variance": 25.0},
            "mean_logit_a11": math.log(9.0), "mean_logit_a22": math.log(99.0)}
    m = make_map(l11, l22, grid=g, observed=obs, meta=meta)
    xy = torch.rand(7, 2) * torch.tensor([10.0, 8.0])
    xy[0] = torch.tensor([1.0, 1.0])  # centre of the observed cell (0, 0)
    q = m.query(xy)
    train_xy = g.centers()[obs.reshape(-1)].numpy()
    for key, l, mu in (("a11", l11, math.log(9.0)), ("a22", l22, math.log(99.0))):
        mean, var = _ou_gp_oracle(train_xy, l.reshape(-1)[obs.reshape(-1)].numpy(), xy.numpy(), 3.0, 25.0, mu)
        torch.testing.assert_close(q[f"logit_{key}"], torch.from_numpy(mean), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(q[key], torch.sigmoid(torch.from_numpy(mean)), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(q["logit_variance"], torch.from_numpy(var), rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(q["logit_a11"][0], l11[0, 0], rtol=0.0, atol=1e-5)


def test_query_bad_input():
    m = make_map(torch.zeros(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="kernel"):
        m.query(torch.zeros(3, 2))
    m.meta.update({"kernel": {"name": "ou", "lengthscale": 1.0, "variance": 1.0},
                   "mean_logit_a11": 0.0, "mean_logit_a22": 0.0})
    with pytest.raises(ValueError, match="xy"):
        m.query(torch.zeros(3, 3))


@pytest.mark.parametrize("field, value", [
    ("logit_a11", torch.zeros(2, 3)),
    ("rho", torch.zeros(3, 2, dtype=torch.int64)),
    ("logit_variance", torch.zeros(3, 2)),
    ("observed", torch.ones(3, 2)),
])
def test_constructor_shape_checks(field, value):
    kwargs = dict(grid=Grid((0.0, 0.0), 1.0, (3, 2)), logit_a11=torch.zeros(3, 2), logit_a22=torch.zeros(3, 2),
                  rho=torch.zeros(3, 2), logit_variance=torch.zeros(2, 3, 2),
                  observed=torch.ones(3, 2, dtype=torch.bool))
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        DynamicMap(**kwargs)


def _table2_first_rule(a11, a22, t):
    """Table 2 as the paper writes it: the first rule that holds, one cell at a time (oracle)."""
    if a11 < t.free_a11_below and a22 > t.free_a22_above:
        return 0
    if a11 > t.occ_a11_above and a22 < t.occ_a22_below:
        return 1
    if a11 > t.ld_above and a22 > t.ld_above:
        return 2
    if t.unknown_low < a11 < t.unknown_high and t.unknown_low < a22 < t.unknown_high:
        return 4
    return 3


@pytest.mark.parametrize("thresholds", [
    ClassThresholds(),  # the paper's: regions disjoint but for the rule order
    ClassThresholds(occ_a22_below=0.95, ld_above=0.8),  # occupied and low dynamic overlap
    ClassThresholds(free_a11_below=0.95, free_a22_above=0.4, occ_a11_above=0.3, occ_a22_below=0.9,
                    ld_above=0.35, unknown_low=0.2, unknown_high=0.99),  # every pair overlaps
])
def test_classify_equals_first_matching_rule_on_a_lattice_with_the_edges(thresholds):
    t = thresholds
    box = [getattr(t, name) for name in ("free_a11_below", "free_a22_above", "occ_a11_above", "occ_a22_below",
                                          "ld_above", "unknown_low", "unknown_high")]  # Table 2's thresholds
    edges = sorted({0.0, 1.0, 0.5, 0.93, 0.07, *box, *(np.nextafter(v, 2.0) for v in box),
                    *(np.nextafter(v, -1.0) for v in box)})
    a11, a22 = torch.meshgrid(torch.tensor(edges, dtype=torch.float64), torch.tensor(edges, dtype=torch.float64),
                              indexing="ij")
    got = classify_probabilities(a11, a22, t)
    want = torch.tensor([[_table2_first_rule(float(x), float(y), t) for x, y in zip(r1, r2)]
                         for r1, r2 in zip(a11, a22)])
    assert torch.equal(got, want)
    assert len(set(want.reshape(-1).tolist())) == 5  # every class occurs


def test_save_honours_the_umask(tmp_path):
    # map.npz is read by other users' tools (a map_server): not mkstemp's 0600.
    import os
    import stat

    from torchmap.model.grid import Grid

    grid = Grid((0.0, 0.0), 1.0, (2, 3))
    z = torch.zeros(2, 3, dtype=torch.float64)
    dm = DynamicMap(grid=grid, logit_a11=z, logit_a22=z, rho=z + 0.5, logit_variance=torch.zeros(2, 2, 3),
                    observed=torch.ones(2, 3, dtype=torch.bool), history={}, meta={})
    old = os.umask(0o022)
    try:
        dm.save(tmp_path / "m.npz")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.npz").stat().st_mode) == 0o644
    torch.testing.assert_close(DynamicMap.load(tmp_path / "m.npz").rho, dm.rho, rtol=0.0, atol=0.0)


# --------------------------------------------------------------------------------------
# Classes the data decide (the record rule)
# --------------------------------------------------------------------------------------
def _counts(occ_steps, free_steps, n_oo, n_of, n_fo, n_ff, observed_steps=None):
    """(7, 1, n) state counts of n cells from per-layer lists."""
    layers = [occ_steps, free_steps, n_oo, n_of, n_fo, n_ff,
              observed_steps if observed_steps is not None else [o + f for o, f in zip(occ_steps, free_steps)]]
    return torch.tensor(layers, dtype=torch.float64)[:, None, :]


def test_a_cell_never_seen_free_is_occupied_whatever_its_a22():
    # a wall seen in 60 steps, always occupied: its a22 is the prior field's (here its free
    # neighbours' 0.99), which Table 2 reads as low dynamic
    sc = _counts([60.0], [0.0], [99.0], [0.0], [0.0], [0.0])
    assert int(classify_record(sc)[0, 0]) == OCCUPIED
    assert int(classify_probabilities(torch.tensor([0.999]), torch.tensor([0.99]))[0]) == LOW_DYNAMIC
    grid_map = DynamicMap(grid=Grid((0.0, 0.0), 1.0, (1, 1)), logit_a11=torch.logit(torch.tensor([[0.999]])),
                          logit_a22=torch.logit(torch.tensor([[0.99]])), rho=torch.full((1, 1), 0.5),
                          logit_variance=torch.zeros(2, 1, 1), observed=torch.ones(1, 1, dtype=torch.bool),
                          state_counts=sc)
    assert int(grid_map.classify()[0, 0]) == OCCUPIED
    assert int(grid_map.classify(ClassThresholds(rule="table2"))[0, 0]) == LOW_DYNAMIC


def test_a_cell_never_seen_occupied_is_free_whatever_its_a11():
    sc = _counts([0.2], [45.0], [0.0], [0.2], [0.2], [98.0])
    assert int(classify_record(sc)[0, 0]) == FREE


def test_record_classes_follow_the_record_s_transitions():
    # switching every step (high dynamic), every 25 steps (low dynamic), a glimpse of both (unknown)
    sc = _counts([50.0, 50.0, 1.2], [50.0, 50.0, 1.3], [0.0, 48.0, 0.5], [50.0, 2.0, 0.6], [49.0, 2.0, 0.6],
                 [0.0, 47.0, 0.5])
    got = classify_record(sc)[0].tolist()
    assert got == [HIGH_DYNAMIC, LOW_DYNAMIC, UNKNOWN]


@pytest.mark.parametrize("counts", [(3.0, 1.0, 40.0, 4.0), (10.0, 10.0, 10.0, 10.0), (0.5, 5.0, 20.0, 1.5),
                                    (30.0, 2.0, 1.0, 6.0)])
def test_box_probabilities_match_the_beta_posteriors(counts):
    # the exact class probabilities of independent Beta posteriors (scipy), against the logits'
    # Gaussian with the exact logit-Beta moments that box_probabilities is given
    from scipy import stats

    n_oo, n_of, n_ff, n_fo = counts
    b11, b22 = stats.beta(1 + n_oo, 1 + n_of), stats.beta(1 + n_ff, 1 + n_fo)
    t = ClassThresholds()
    exact = {
        "free": b11.cdf(t.free_a11_below) * b22.sf(t.free_a22_above),
        "occupied": b11.sf(t.occ_a11_above) * b22.cdf(t.occ_a22_below),
        "low_dynamic": b11.sf(t.ld_above) * b22.sf(t.ld_above),
    }
    from torchmap.model.dynmap import _logit_beta_moments

    m11, v11 = _logit_beta_moments(torch.tensor(1 + n_oo), torch.tensor(1 + n_of))
    m22, v22 = _logit_beta_moments(torch.tensor(1 + n_ff), torch.tensor(1 + n_fo))
    # the moments themselves: Monte Carlo of logit(Beta) samples
    g = np.random.default_rng(3)
    x = b11.rvs(size=400_000, random_state=g)
    lx = np.log(x) - np.log1p(-x)
    assert float(m11) == pytest.approx(lx.mean(), abs=4 * lx.std() / 600)
    assert float(v11) == pytest.approx(lx.var(), rel=0.02)
    probs = box_probabilities(torch.stack([m11, m22]), torch.stack([v11, v22]), t)
    for k, name in ((0, "free"), (1, "occupied"), (2, "low_dynamic")):
        assert float(probs[k]) == pytest.approx(exact[name], abs=0.05), (name, float(probs[k]), exact[name])
    assert float(probs.sum()) == pytest.approx(1.0, abs=1e-12)


def test_unobserved_cells_are_unknown_far_from_the_data():
    sc = torch.full((len(STATE_COUNT_LAYERS), 1, 2), math.nan, dtype=torch.float64)
    # near the data a confident free prediction (a11 0.05, a22 0.98); far from it the prior itself
    mean = torch.tensor([[[-3.0, 0.0]], [[4.0, 0.0]]])
    var = torch.tensor([[[0.1, 25.0]], [[0.1, 25.0]]])
    got = classify_record(sc, predicted=(mean, var))[0].tolist()
    assert got == [FREE, UNKNOWN]
    assert classify_record(sc)[0].tolist() == [UNKNOWN, UNKNOWN]


def test_state_counts_are_saved_and_checked(tmp_path):
    grid = Grid((0.0, 0.0), 1.0, (2, 3))
    z = torch.zeros(2, 3, dtype=torch.float64)
    sc = torch.rand(7, 2, 3, dtype=torch.float64)
    dm = DynamicMap(grid=grid, logit_a11=z, logit_a22=z, rho=z + 0.5, logit_variance=torch.zeros(2, 2, 3),
                    observed=torch.ones(2, 3, dtype=torch.bool), state_counts=sc)
    dm.save(tmp_path / "m.npz")
    back = DynamicMap.load(tmp_path / "m.npz")
    assert torch.equal(back.state_counts, sc)
    with pytest.raises(ValueError, match="state_counts"):
        DynamicMap(grid=grid, logit_a11=z, logit_a22=z, rho=z + 0.5, logit_variance=torch.zeros(2, 2, 3),
                   observed=torch.ones(2, 3, dtype=torch.bool), state_counts=torch.zeros(6, 2, 3))
    with pytest.raises(ValueError, match="rule"):
        ClassThresholds(rule="table3")
