"""Tests of torchmap.inference.tiles (the tiled fit) and Evidence.crop.

The oracle is the untiled ``fit_map`` on the same evidence. Both are run to a tight tolerance
(solver "map", tol 1e-14) so that the difference is the tiling's, not the optimiser's stopping
point. Measured on the problem below (24 x 36 cells, 30 loops, OU length-scale l = 1 cell, the
default overlap 5 l = 5 cells, 2 x 2 tiles): the largest logit difference decays as about
0.4 exp(-(distance to the tile's padded border) / l), as the OU correlation exp(-d / l) says:
2.4e-3 anywhere (every cell is >= 5 cells from its padded border) and 1.2e-5 at cells >= 5
cells from every seam (>= 10 from the padded border). The tolerances are 4x and 8x those.
"""

import math
import pickle

import numpy as np
import pytest
import torch

from bench import synthetic_problem
from torchmap.inference.fit import fit_map
from torchmap.prior import PRIORS
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.inference.tiles import OVERLAP_LENGTHSCALES, _fit_tile, border_distance, fit_tiled, local_client, plan_tiles

torch.set_num_threads(1)

H, W, T = 24, 36, 30
TILE = (12, 18)
TOL_ALL = 1e-2  # measured 2.4e-3 (logits, any cell)
TOL_FAR = 1e-4  # measured 1.2e-5 (logits, cells >= overlap from every seam)
FIT = dict(solver="map", tol=1e-14, max_iter=5000, emission="paper")


def _counts(lo, seed):
    """Hit / pass counts consistent with the log-odds' signs (1 + Poisson(2) readings per seen step)."""
    g = torch.Generator().manual_seed(seed)
    n = torch.where(lo != 0, 1 + torch.poisson(torch.full(lo.shape, 2.0, dtype=torch.float64), generator=g), torch.zeros_like(lo))
    p = torch.where(lo > 0, 0.7, 0.05).to(torch.float64)
    hits = torch.binomial(n, p, generator=g)
    return hits, n - hits


@pytest.fixture(scope="module")
def problem():
    grid, lo, kw = synthetic_problem(H, W, T, seed=3, lengthscale=1.0)
    hits, passes = _counts(lo, seed=5)
    ev = Evidence(grid, lo, hits, passes, {"source": "synthetic"})
    return ev, kw


@pytest.fixture(scope="module")
def untiled(problem):
    ev, kw = problem
    return fit_map(ev, ev.grid, **FIT, **kw)


@pytest.fixture(scope="module")
def tiled(problem):
    ev, kw = problem
    return fit_tiled(ev, ev.grid, tile_shape=TILE, **FIT, **kw)


def _dense_builder(grid, cells, kernel, dtype, device):
    return PRIORS["dense"](grid, cells, kernel, dtype, device)


def _logit_error(a, b) -> np.ndarray:
    return torch.maximum((a.logit_a11 - b.logit_a11).abs(), (a.logit_a22 - b.logit_a22).abs()).numpy()


def _far(overlap: int) -> np.ndarray:
    return border_distance(plan_tiles(Grid((0.0, 0.0), 1.0, (H, W)), TILE, overlap), (H, W)) >= overlap


# --------------------------------------------------------------------------------------
# plan_tiles, border_distance, Evidence.crop
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape,tile,overlap", [((17, 23), (5, 7), 3), ((9, 31), 4, (0, 6)), ((1, 1), 3, 2), ((13, 7), (13, 7), 4)])
def test_plan_tiles_covers_every_cell_once_by_cores(shape, tile, overlap):
    grid = Grid((0.0, 0.0), 0.5, shape)
    tiles = plan_tiles(grid, tile, overlap)
    th, tw = (tile, tile) if isinstance(tile, int) else tile
    oh, ow = (overlap, overlap) if isinstance(overlap, int) else overlap
    count = np.zeros(shape, dtype=int)
    for t in tiles:
        i0, i1, j0, j1 = t.core
        p0, p1, q0, q1 = t.padded
        count[i0:i1, j0:j1] += 1
        assert 1 <= i1 - i0 <= th and 1 <= j1 - j0 <= tw
        assert (p0, p1, q0, q1) == (max(0, i0 - oh), min(shape[0], i1 + oh), max(0, j0 - ow), min(shape[1], j1 + ow))
        a0, a1, b0, b1 = t.core_in_padded
        assert (a1 - a0, b1 - b0) == (i1 - i0, j1 - j0) and t.shape == (p1 - p0, q1 - q0)
    assert (count == 1).all()
    # balanced: along each axis the core sizes differ by at most one cell
    for axis in (0, 1):
        sizes = {t.core[2 * axis + 1] - t.core[2 * axis] for t in tiles}
        assert max(sizes) - min(sizes) <= 1
    assert [t.index for t in tiles] == sorted(t.index for t in tiles)  # row-major


def test_plan_tiles_rejects_bad_arguments():
    grid = Grid((0.0, 0.0), 1.0, (5, 5))
    for bad in (0, (2, 0), (2,), 1.5, True, "3"):
        with pytest.raises(ValueError, match="tile_shape"):
            plan_tiles(grid, bad, 1)
    with pytest.raises(ValueError, match="overlap"):
        plan_tiles(grid, 2, -1)
    with pytest.raises(ValueError, match="grid"):
        plan_tiles((5, 5), 2, 1)


def test_border_distance_counts_cells_to_the_nearest_seam():
    grid = Grid((0.0, 0.0), 1.0, (6, 9))
    d = border_distance(plan_tiles(grid, (6, 3), 1), (6, 9))  # three column tiles, seams after columns 2 and 5
    np.testing.assert_array_equal(d[0], [2, 1, 0, 0, 1, 0, 0, 1, 2])
    assert (d == d[0]).all()
    assert (border_distance(plan_tiles(grid, (6, 9), 2), (6, 9)) == 15).all()  # one tile: no seam


def test_evidence_crop_round_trip():
    g = torch.Generator().manual_seed(11)
    grid = Grid((0.3, -1.0 / 3.0), 0.05, (7, 9))
    hits = torch.poisson(torch.full((4, 7, 9), 0.7, dtype=torch.float64), generator=g)
    passes = torch.poisson(torch.full((4, 7, 9), 1.5, dtype=torch.float64), generator=g)
    ev = Evidence(grid, hits * 6.2 - passes * 4.8, hits, passes, {"source": "x"})
    c = ev.crop(2, 6, 3, 9)
    assert c.grid.shape == (4, 6) and c.grid.resolution == grid.resolution and c.meta == {"source": "x"}
    torch.testing.assert_close(torch.tensor(c.grid.origin), torch.tensor((0.3 + 3 * 0.05, -1.0 / 3.0 + 2 * 0.05)), rtol=0, atol=1e-15)
    # every cell keeps its world position: the centres of the crop are those of the cut-out cells
    centres = grid.centers().reshape(7, 9, 2)[2:6, 3:9].reshape(-1, 2)
    torch.testing.assert_close(c.grid.centers(), centres, rtol=0, atol=1e-14)
    for name in ("log_odds", "hits", "passes"):
        torch.testing.assert_close(getattr(c, name), getattr(ev, name)[:, 2:6, 3:9], rtol=0, atol=0)
    # tiles put back together give the evidence again
    back = torch.zeros_like(ev.log_odds)
    for t in plan_tiles(grid, (3, 4), 1):
        i0, i1, j0, j1 = t.core
        back[:, i0:i1, j0:j1] = ev.crop(*t.core).log_odds
    torch.testing.assert_close(back, ev.log_odds, rtol=0, atol=0)
    assert Evidence(grid, ev.log_odds).crop(0, 7, 0, 9).hits is None
    for bad in ((0, 0, 0, 9), (3, 2, 0, 9), (0, 8, 0, 9), (-1, 3, 0, 9), (0, 7, 4, 10)):
        with pytest.raises(ValueError, match="crop"):
            ev.crop(*bad)


# --------------------------------------------------------------------------------------
# The tiled fit against the untiled one
# --------------------------------------------------------------------------------------
def test_tiled_fit_equals_untiled_away_from_tile_borders(problem, untiled, tiled):
    ev, kw = problem
    overlap = math.ceil(OVERLAP_LENGTHSCALES * kw["lengthscale"])
    assert tiled.meta["tiled"]["overlap"] == [overlap, overlap] == [5, 5]
    err = _logit_error(tiled, untiled)
    far = _far(overlap)
    assert far.sum() > 100
    assert err.max() < TOL_ALL, err.max()
    assert err[far].max() < TOL_FAR, err[far].max()
    torch.testing.assert_close(tiled.observed, untiled.observed, rtol=0, atol=0)
    # the dense prior's GP variance at unobserved cells (0 at observed ones): measured 8e-7
    torch.testing.assert_close(tiled.logit_variance, untiled.logit_variance, rtol=0, atol=1e-5)
    # rho is gamma_0 where the first step was seen; elsewhere the objective hardly depends on it
    # (the untiled fit itself moves it by ~0.09 between tolerances), so it is compared there only
    seen0 = ev.seen[0]
    torch.testing.assert_close(tiled.rho[seen0], untiled.rho[seen0], rtol=0, atol=1e-4)
    m = tiled.meta
    assert m["n_observed"] == untiled.meta["n_observed"] and m["T"] == T and m["solver"] == "map"
    assert m["converged"] and m["tiled"]["n_tiles"] == 4 and m["tiled"]["blend"] == "core"
    assert [r["index"] for r in m["tiled"]["tiles"]] == [[0, 0], [0, 1], [1, 0], [1, 1]]
    assert all(r["converged"] and r["iterations"] > 0 for r in m["tiled"]["tiles"])
    assert m["iterations"] == max(r["iterations"] for r in m["tiled"]["tiles"])
    assert len(tiled.history["tiles"]) == 4 and len(tiled.history["tiles"][0]["passes"]) == 1
    assert m["kernel"]["lengthscale"] == kw["lengthscale"] and m["mean_a11"] == kw["mean_a11"]


def test_tiled_fit_on_a_local_dask_cluster_equals_the_serial_one(problem, tiled):
    pytest.importorskip("distributed")
    ev, kw = problem
    # LocalCluster(n_workers=2, threads_per_worker=1, processes=False): threads in one process,
    # ready in ~0.05 s (worker processes take ~2.5 s to start and import torch; the scaling
    # script uses those)
    client = local_client(2, processes=False)
    try:
        assert len(client.scheduler_info()["workers"]) == 2
        m = fit_tiled(ev, ev.grid, tile_shape=TILE, client=client, **FIT, **kw)
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()
    for name in ("logit_a11", "logit_a22", "rho", "logit_variance"):
        torch.testing.assert_close(getattr(m, name), getattr(tiled, name), rtol=0, atol=1e-12)
    assert m.meta["tiled"]["client"] is not None
    assert [r["iterations"] for r in m.meta["tiled"]["tiles"]] == [r["iterations"] for r in tiled.meta["tiled"]["tiles"]]
    assert torch.get_num_threads() == 1


def test_tile_payloads_and_results_are_plain_and_pickle(problem):
    ev, kw = problem
    sub = ev.crop(0, 10, 0, 12)
    payload = {"index": [0, 0], "core_local": (0, 5, 0, 6), "grid": sub.grid.to_dict(), "log_odds": sub.log_odds.numpy(),
               "hits": sub.hits.numpy(), "passes": sub.passes.numpy(), "meta": {}, "classes": None, "n_classes": 1,
               "fit_kwargs": {"solver": "map", "max_iter": 5, **kw}, "threads": None, "stats": False}
    back = pickle.loads(pickle.dumps(payload))
    out = pickle.loads(pickle.dumps(_fit_tile(back)))
    assert isinstance(out["logit_a11"], np.ndarray) and out["logit_a11"].shape == (10, 12)
    assert out["logit_variance"].shape == (2, 10, 12) and out["observed"].dtype == bool
    assert pickle.loads(pickle.dumps(ev)).grid == ev.grid  # Evidence pickles too, but is not what is sent


def test_smooth_blend_is_a_partition_of_unity_and_close(problem, untiled):
    ev, kw = problem
    m = fit_tiled(ev, ev.grid, tile_shape=TILE, blend="smooth", **FIT, **kw)
    err = _logit_error(m, untiled)
    # cells near a seam mix values from b/2 = 2.5 cells beyond a core: larger error than "core"
    assert err.max() < 5 * TOL_ALL, err.max()
    assert err[_far(5)].max() < TOL_FAR  # weight 1 from one tile there: the same values as "core"
    # a field that every tile fits alike (no evidence anywhere) comes back unchanged by the blend
    empty = Evidence(ev.grid, torch.zeros(2, H, W))
    with pytest.raises(ValueError, match="no observed cell"):
        fit_map(empty, ev.grid, **kw)
    prior = fit_tiled(empty, ev.grid, tile_shape=TILE, blend="smooth", **kw)
    torch.testing.assert_close(prior.a11, torch.full((H, W), kw["mean_a11"], dtype=torch.float64), rtol=0, atol=1e-12)
    assert prior.meta["tiled"]["n_empty"] == 4 and not bool(prior.observed.any())


def test_tile_without_observed_cell_gets_the_prior(problem):
    ev, kw = problem
    lo = ev.log_odds.clone()
    lo[:, :, 20:] = 0.0  # nothing observed right of column 20: the tile with core columns 27.. sees nothing
    ev2 = Evidence(ev.grid, lo)
    ref = fit_map(ev2, ev.grid, **FIT, **kw)
    m = fit_tiled(ev2, ev.grid, tile_shape=(12, 9), **FIT, **kw)
    rows = m.meta["tiled"]["tiles"]
    empty = [r for r in rows if r["empty"]]
    assert len(empty) == 2 and all(r["core"][2] == 27 and r["iterations"] == 0 and r["n_observed"] == 0 for r in empty)
    assert m.meta["tiled"]["n_empty"] == 2 and m.meta["converged"]
    mu = torch.tensor([math.log(kw["mean_a11"] / (1 - kw["mean_a11"])), math.log(kw["mean_a22"] / (1 - kw["mean_a22"]))])
    torch.testing.assert_close(m.logit_a11[:, 27:], torch.full((H, 9), float(mu[0]), dtype=torch.float64), rtol=0, atol=0)
    torch.testing.assert_close(m.logit_variance[:, :, 27:], torch.full((2, H, 9), kw["variance"], dtype=torch.float64), rtol=0, atol=0)
    # the untiled fit's GP prediction there, >= 7 length-scales from any observed cell, is the prior too
    torch.testing.assert_close(ref.logit_a11[:, 27:], m.logit_a11[:, 27:], rtol=0, atol=1e-2)
    torch.testing.assert_close(ref.logit_variance[:, :, 27:], m.logit_variance[:, :, 27:], rtol=0, atol=1e-2)
    assert _logit_error(m, ref)[:, :27].max() < TOL_ALL


# --------------------------------------------------------------------------------------
# Learned emission rates and the pass-through of fit_map's options
# --------------------------------------------------------------------------------------
def test_learned_rates_pooled_over_tiles(problem):
    """Pass 1 learns rates per tile; the pooled M-step gives one pair; pass 2 holds them there.

    The learned-rate objective has several local optima (a fit at fixed rates started cold lands
    0.8 logits away at a few cells from one warm-started at the learned fit), so the oracle
    follows the same path untiled: the learned fit, then the rates held at the pooled values,
    warm-started from it. Measured: 2.6e-3 anywhere, 7e-6 away from the seams; pooled rates
    6e-4 / 2e-4 from the untiled learned ones, while the per-tile rates spread over
    0.677-0.703 (q_occ) and 0.024-0.046 (q_free).
    """
    ev, kw = problem
    opts = dict(solver="map", max_iter=150, tol=1e-14)
    m = fit_tiled(ev, ev.grid, tile_shape=TILE, emission="learned", **opts, **kw)
    em = m.meta["emission"]
    assert em["name"] == "learned" and em["rates"] == "pooled" and em["n_classes"] == 1
    q = (em["q_occ"][0], em["q_free"][0])
    learned = fit_map(ev, ev.grid, emission="learned", **opts, **kw)
    ql = (learned.meta["emission"]["q_occ"][0], learned.meta["emission"]["q_free"][0])
    torch.testing.assert_close(torch.tensor(q), torch.tensor(ql), rtol=0, atol=3e-3)
    tiles = m.meta["tiled"]["tiles"]
    spread = em["tile_spread"]
    assert spread["q_occ_min"][0] == min(t["q_occ"][0] for t in tiles) < spread["q_occ_max"][0]
    assert spread["q_free_min"][0] <= q[1] <= spread["q_free_max"][0]
    assert spread["q_free_max"][0] - spread["q_free_min"][0] > 10 * abs(q[1] - ql[1])  # pooling matters
    assert all(len(h["passes"]) == 2 for h in m.history["tiles"])
    oracle = fit_map(ev, ev.grid, **{**FIT, "emission": "counts_fixed"}, emission_options={"init": q}, warm_start=learned, **kw)
    err = _logit_error(m, oracle)
    assert err.max() < TOL_ALL and err[_far(5)].max() < TOL_FAR, (err.max(), err[_far(5)].max())
    # one pass, each tile its own rates: the meta says so
    own = fit_tiled(ev, ev.grid, tile_shape=TILE, emission="learned", emission_rates="tile", solver="map", max_iter=30, **kw)
    assert own.meta["emission"]["rates"] == "tile" and all(len(h["passes"]) == 1 for h in own.history["tiles"])
    assert own.meta["tiled"]["tiles"][0]["q_occ"] != own.meta["tiled"]["tiles"][1]["q_occ"]


def test_options_pass_through_and_bad_arguments(problem):
    ev, kw = problem
    m = fit_tiled(ev, ev.grid, tile_shape=TILE, overlap=(2, 3), solver="em", max_iter=3, prior="fft", **kw)
    assert m.meta["solver"] == "em" and m.meta["prior"] == "fft" and m.meta["tiled"]["overlap"] == [2, 3]
    assert all(r["iterations"] == 3 for r in m.meta["tiled"]["tiles"])
    assert [r["padded"] for r in m.meta["tiled"]["tiles"]][0] == [0, 14, 0, 21]
    classes = torch.zeros(H, W, dtype=torch.int64)
    classes[:, 18:] = 1
    c = fit_tiled(ev, ev.grid, tile_shape=TILE, solver="map", max_iter=20, emission="counts_fixed",
                  emission_options={"classes": classes, "init": (0.6, 0.05)}, **kw)
    assert c.meta["emission"]["name"] == "counts_fixed" and c.meta["emission"]["q_occ"] == [0.6, 0.6]
    # a prior builder (the PRIORS signature) builds each tile's prior: the same as the name
    built = fit_tiled(ev, ev.grid, tile_shape=TILE, solver="map", max_iter=5, prior=_dense_builder, **kw)
    named = fit_tiled(ev, ev.grid, tile_shape=TILE, solver="map", max_iter=5, prior="dense", **kw)
    torch.testing.assert_close(built.logit_a11, named.logit_a11, rtol=0, atol=1e-12)
    lo_only = fit_tiled(ev.log_odds, ev.grid, tile_shape=TILE, solver="map", max_iter=5, **kw)  # a tensor of log-odds
    assert lo_only.shape == (H, W)
    for kwargs, match in ((dict(blend="feather"), "blend"), (dict(emission_rates="x"), "emission_rates"),
                          (dict(warm_start=m), "warm_start"), (dict(callback=print), "callback"), (dict(threads=0), "threads"),
                          (dict(prior=object()), "prior"), (dict(emission="learned", emission_rates="pooled", solver="paper"), "pooled")):
        with pytest.raises(ValueError, match=match):
            fit_tiled(ev, ev.grid, tile_shape=TILE, **kwargs)
    with pytest.raises(ValueError, match="grid"):
        fit_tiled(ev, Grid((0.0, 0.0), 1.0, (H, W + 1)), tile_shape=TILE)
