"""OnlineMapper: the filter step by step against the batch filter, warm refits against the batch fit."""

from __future__ import annotations

import math

import pytest
import torch

from reference_problems import make_reference_problem, random_counts, random_map
from torchmap.evaluation.predictors import predict_hmm
from torchmap.inference.fit import fit_map
from torchmap.inference.online import OnlineMapper
from torchmap.inference.solvers import MapSolver
from torchmap.model import hmm
from torchmap.model.dynmap import DynamicMap
from torchmap.model.emission import LearnedRates
from torchmap.model.evidence import Evidence
from torchmap.model.forecast import chain_forecast
from torchmap.model.grid import Grid


def _batch_filter(dynmap: DynamicMap, log_emission: torch.Tensor) -> torch.Tensor:
    """(T, H, W) log p(m_t = occ | y_0..y_t) by hmm.forward_filter over the whole sequence; log_emission (H, W, T, 2)."""
    log_A = hmm.log_transition_from_logits(dynmap.logit_a11, dynmap.logit_a22)
    log_init = torch.stack([torch.log(dynmap.rho), torch.log1p(-dynmap.rho)], dim=-1)
    return hmm.forward_filter(log_emission, log_A, log_init)[..., 0].permute(2, 0, 1)


# --- (a) the filter, parameters fixed: the batch forward filter ----------------------------------
def test_filter_with_fixed_parameters_is_the_batch_forward_filter_paper_emission():
    p = make_reference_problem(H=9, W=11, T=30, seed=3)
    dm = random_map(p.grid, seed=4)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=None, warm_start=dm)
    online = []
    for t in range(p.log_odds.shape[0]):
        mapper.update(p.log_odds[t])
        online.append(mapper.log_filtered()[0])
    want = _batch_filter(dm, hmm.log_emission_from_log_odds(p.log_odds.permute(1, 2, 0)))
    torch.testing.assert_close(torch.stack(online), want, rtol=0.0, atol=1e-12)
    assert mapper.refits == 0 and mapper.parameters_from == "warm_start"


def test_filter_with_fixed_parameters_is_the_batch_forward_filter_learned_emission():
    grid = Grid((0.0, 0.0), 1.0, (7, 8))
    T = 25
    hits, passes = random_counts(T, 7, 8, seed=5)
    log_odds = 2.0 * hits - 0.5 * passes
    q_occ, q_free = 0.7, 0.05
    dm = random_map(grid, seed=6, emission={"name": "learned", "q_occ": [q_occ], "q_free": [q_free]})
    mapper = OnlineMapper(grid, emission="learned", refit_every=None, warm_start=dm)
    ev = Evidence(grid, log_odds, hits, passes)
    mapper.extend(ev)
    # the Bernoulli emission written out: h log q_s + m log(1 - q_s)
    e_occ = hits * math.log(q_occ) + passes * math.log1p(-q_occ)
    e_free = hits * math.log(q_free) + passes * math.log1p(-q_free)
    log_e = torch.stack([e_occ, e_free], dim=-1).permute(1, 2, 0, 3)  # (H, W, T, 2)
    want = _batch_filter(dm, log_e)[-1]
    torch.testing.assert_close(mapper.log_filtered()[0], want, rtol=0.0, atol=1e-12)


def test_before_the_first_fit_the_prior_means_are_used():
    p = make_reference_problem(H=6, W=7, T=3, seed=7)
    mapper = OnlineMapper(p.grid, emission="paper", prior="dense", fit_options={"mean_a11": 0.8, "mean_a22": 0.9})
    assert mapper.map is None and mapper.parameters_from == "prior mean"
    torch.testing.assert_close(mapper.predict_next(), torch.full((6, 7), 0.5, dtype=torch.float64), rtol=0.0, atol=0.0)
    assert mapper.update(p.log_odds[0]) is False  # one step: no fit yet
    assert mapper.map is None
    prior_map = DynamicMap(p.grid, torch.full((6, 7), math.log(0.8 / 0.2), dtype=torch.float64),
                           torch.full((6, 7), math.log(0.9 / 0.1), dtype=torch.float64),
                           torch.full((6, 7), 0.5, dtype=torch.float64), torch.zeros(2, 6, 7, dtype=torch.float64),
                           torch.ones(6, 7, dtype=torch.bool))
    want = _batch_filter(prior_map, hmm.log_emission_from_log_odds(p.log_odds[:1].permute(1, 2, 0)))[0]
    torch.testing.assert_close(mapper.log_filtered()[0], want, rtol=0.0, atol=1e-12)
    assert mapper.update(p.log_odds[1]) is True  # the second step: the first refit
    assert mapper.map is not None and mapper.parameters_from == "fit" and mapper.map.meta["T"] == 2


def test_after_a_refit_the_filtered_state_is_the_batch_filter_of_the_new_parameters():
    p = make_reference_problem(H=10, W=10, T=24, seed=8)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=6, refit_iter=5, fit_options=p.fit_kwargs())
    refitted = [mapper.update(p.log_odds[t]) for t in range(24)]
    assert [t + 1 for t, r in enumerate(refitted) if r] == [6, 12, 18, 24]
    assert mapper.map.meta["iterations"] <= 5 and mapper.map.meta["T"] == 24
    want = _batch_filter(mapper.map, hmm.log_emission_from_log_odds(p.log_odds.permute(1, 2, 0)))[-1]
    torch.testing.assert_close(mapper.log_filtered()[0], want, rtol=0.0, atol=1e-12)


def test_after_a_refit_learned_rates_per_class_filter_as_the_batch_filter():
    grid = Grid((0.0, 0.0), 1.0, (8, 8))
    T = 12
    hits, passes = random_counts(T, 8, 8, seed=16)
    ev = Evidence(grid, 2.0 * hits - 0.5 * passes, hits, passes)
    classes = (torch.arange(64) % 2).reshape(8, 8)  # two emission classes, a checkerboard of columns
    mapper = OnlineMapper(grid, emission=LearnedRates(classes=classes), refit_every=6, refit_iter=5)
    mapper.extend(ev)
    state = mapper.map.meta["emission"]
    assert state["n_classes"] == 2 and state["q_occ"][0] != state["q_occ"][1]
    q = torch.tensor([state["q_occ"], state["q_free"]], dtype=torch.float64).T[classes]  # (H, W, 2)
    log_e = (hits[..., None] * torch.log(q) + passes[..., None] * torch.log1p(-q)).permute(1, 2, 0, 3)
    want = _batch_filter(mapper.map, log_e)[-1]
    torch.testing.assert_close(mapper.log_filtered()[0], want, rtol=0.0, atol=1e-12)


def test_short_refits_learn_the_hit_rates():
    # two-state chains with known a11 = 0.9, a22 = 0.95, read by Bernoulli hits at q = (0.8, 0.05)
    g = torch.Generator().manual_seed(18)
    H, W, T = 10, 10, 20
    occ = torch.rand(H, W, generator=g) < 1.0 / 3.0
    hits, passes = [], []
    for _ in range(T):
        stay = torch.where(occ, 0.9, 0.95)
        occ = torch.where(torch.rand(H, W, generator=g) < stay, occ, ~occ)
        n = torch.randint(1, 5, (H, W), generator=g).to(torch.float64)
        h = (torch.rand(H, W, 4, generator=g) < torch.where(occ, 0.8, 0.05)[..., None]).to(torch.float64)
        h = (h * (torch.arange(4) < n[..., None])).sum(-1)
        hits.append(h)
        passes.append(n - h)
    hits, passes = torch.stack(hits), torch.stack(passes)
    ev = Evidence(Grid((0.0, 0.0), 1.0, (H, W)), 2.0 * hits - 0.5 * passes, hits, passes)
    mapper = OnlineMapper(ev.grid, emission="learned", refit_every=5, refit_iter=10)  # the map solver's emission_every is 10
    mapper.extend(ev)
    q = mapper.map.meta["emission"]
    assert abs(q["q_occ"][0] - 0.8) < 0.1 and abs(q["q_free"][0] - 0.05) < 0.03


def test_a_ring_of_fixed_capacity_refits_and_filters_the_last_steps():
    p = make_reference_problem(H=9, W=9, T=20, seed=17)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=4, refit_iter=5, capacity=8, fit_options=p.fit_kwargs())
    for t in range(20):
        mapper.update(p.log_odds[t])
    assert (mapper.T, mapper.stored, mapper.refits, mapper.map.meta["T"]) == (20, 8, 5, 8)
    torch.testing.assert_close(mapper.evidence().log_odds, p.log_odds[12:], rtol=0.0, atol=0.0)
    # the state after the refit: the batch filter of the 8 stored steps from the fitted rho
    want = _batch_filter(mapper.map, hmm.log_emission_from_log_odds(p.log_odds[12:].permute(1, 2, 0)))[-1]
    torch.testing.assert_close(mapper.log_filtered()[0], want, rtol=0.0, atol=1e-12)
    again = OnlineMapper.restore(mapper.state())
    assert (again.T, again.stored, again.capacity) == (20, 8, 8)


# --- (b) warm refits, then a full one: the batch fit ---------------------------------------------
def test_final_full_refit_is_the_batch_fit():
    p = make_reference_problem(H=12, W=12, T=40, seed=1)
    solver = MapSolver(max_iter=1000, tol=1e-14)  # both fits run to the optimum, not to a loose tolerance
    mapper = OnlineMapper(p.grid, emission="paper", prior="dense", solver=solver, refit_every=5, refit_iter=10,
                          fit_options=p.fit_kwargs())
    for t in range(40):
        mapper.update(p.log_odds[t])
    final = mapper.refit(0)  # warm from the last scheduled refit, to the solver's tolerance
    batch = fit_map(p.log_odds, p.grid, emission="paper", prior="dense", solver=solver, **p.fit_kwargs())
    assert final.meta["converged"] and batch.meta["converged"]
    # the same optimum from two starting points: logits to 1e-4 (the posterior is flat along a few
    # directions of poorly observed cells; measured 1.3e-5), rho to 1e-6
    torch.testing.assert_close(final.logit_a11, batch.logit_a11, rtol=0.0, atol=1e-4)
    torch.testing.assert_close(final.logit_a22, batch.logit_a22, rtol=0.0, atol=1e-4)
    torch.testing.assert_close(final.rho, batch.rho, rtol=0.0, atol=1e-6)


def test_refits_may_leave_the_variance_to_a_later_refit():
    # fit_options predict_variance=False: the FFT prior's never-observed cells keep a NaN
    # variance ("unknown"); refit(predict_variance=True) computes it, the logits unchanged
    p = make_reference_problem(H=14, W=16, T=12, seed=3)
    L = p.log_odds.clone()
    L[:, :, :4] = 0.0  # four columns never observed
    kw = dict(emission="paper", prior="fft", solver=MapSolver(max_iter=5), refit_every=4, refit_iter=5)
    mapper = OnlineMapper(p.grid, fit_options={**p.fit_kwargs(), "predict_variance": False}, **kw)
    for t in range(12):
        mapper.update(L[t])
    unseen = ~mapper.map.observed
    assert bool(unseen[:, :4].all()) and bool(torch.isnan(mapper.map.logit_variance[:, unseen]).all())
    before = mapper.map
    after = mapper.refit(0, warm=False, predict_variance=True)
    assert bool(torch.isfinite(after.logit_variance).all()) and bool((after.logit_variance[:, unseen] > 0).all())
    again = OnlineMapper(p.grid, fit_options=p.fit_kwargs(), **kw)
    for t in range(12):
        again.update(L[t])
    torch.testing.assert_close(again.map.logit_a11, before.logit_a11, rtol=0.0, atol=0.0)
    assert bool(torch.isfinite(again.map.logit_variance).all())


def test_online_classes_agree_with_the_batch_fit_default_solver():
    p = make_reference_problem(H=14, W=14, T=50, seed=2)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=10, refit_iter=10, fit_options=p.fit_kwargs())
    for t in range(50):
        mapper.update(p.log_odds[t])
    final = mapper.refit(0)
    batch = fit_map(p.log_odds, p.grid, emission="paper", **p.fit_kwargs())
    obs = batch.observed
    agree = (final.classify()[obs] == batch.classify()[obs]).double().mean()
    assert agree >= 0.98


# --- (c) forecasts --------------------------------------------------------------------------------
def test_forecast_is_chain_forecast_of_the_filtered_state_and_tends_to_stationary():
    p = make_reference_problem(H=8, W=9, T=12, seed=9)
    dm = random_map(p.grid, seed=10)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=None, warm_start=dm)
    for t in range(12):
        mapper.update(p.log_odds[t])
    for k in (0, 1, 3, 10):
        torch.testing.assert_close(mapper.forecast(k), chain_forecast(mapper.filtered(), dm.a11, dm.a22, k),
                                   rtol=0.0, atol=1e-15)
    # |a11 + a22 - 1| <= 0.95 here: after 2000 steps lambda^k < 1e-40
    torch.testing.assert_close(mapper.forecast(2000), dm.stationary(), rtol=0.0, atol=1e-12)
    # one step ahead of the filtered state is the one-step prediction
    torch.testing.assert_close(mapper.forecast(1), mapper.predict_next(), rtol=0.0, atol=1e-13)


# --- (d) the one-step prediction ------------------------------------------------------------------
def test_predict_next_is_the_filters_one_step_prediction():
    p = make_reference_problem(H=9, W=10, T=20, seed=11)
    dm = random_map(p.grid, seed=12)
    mapper = OnlineMapper(p.grid, emission="paper", refit_every=None, warm_start=dm)
    online = []
    for t in range(20):
        online.append(mapper.predict_next())
        mapper.update(p.log_odds[t])
    want = predict_hmm(p.log_odds, dm.logit_a11, dm.logit_a22, dm.rho)  # (T, H, W) from steps < t
    torch.testing.assert_close(torch.stack(online), want, rtol=0.0, atol=1e-12)


# --- (e) resume -----------------------------------------------------------------------------------
def test_state_restore_round_trip_continues_identically(tmp_path):
    grid = Grid((0.0, 0.0), 1.0, (8, 9))
    T = 16
    hits, passes = random_counts(T, 8, 9, seed=13)
    ev = Evidence(grid, 2.0 * hits - 0.5 * passes, hits, passes, meta={"source": "test"})
    a = OnlineMapper(grid, emission="learned", refit_every=3, refit_iter=4)
    a.extend(ev.steps(slice(0, 7)))
    path = tmp_path / "online.pt"
    torch.save(a.state(), path)
    b = OnlineMapper.restore(torch.load(path, weights_only=False))
    assert (b.T, b.refits, b.parameters_from) == (a.T, a.refits, a.parameters_from)
    torch.testing.assert_close(b.log_filtered(), a.log_filtered(), rtol=0.0, atol=0.0)
    for t in range(7, T):
        torch.testing.assert_close(b.predict_next(), a.predict_next(), rtol=0.0, atol=0.0)
        assert a.update(ev.steps(slice(t, t + 1))) == b.update(ev.steps(slice(t, t + 1)))
        torch.testing.assert_close(b.log_filtered(), a.log_filtered(), rtol=0.0, atol=0.0)
    assert a.refits == b.refits == 5
    torch.testing.assert_close(b.map.logit_a11, a.map.logit_a11, rtol=0.0, atol=0.0)
    assert b.map.meta["emission"]["q_occ"] == a.map.meta["emission"]["q_occ"]
    assert b.evidence().meta == {"source": "test"}


def test_state_is_a_snapshot():
    p = make_reference_problem(H=5, W=6, T=6, seed=14)
    m = OnlineMapper(p.grid, emission="paper", refit_every=2, refit_iter=3)
    for t in range(3):
        m.update(p.log_odds[t])
    s = m.state()
    before = s["log_filtered"].clone()
    for t in range(3, 6):
        m.update(p.log_odds[t])
    assert s["log_odds"].shape[0] == 3 and torch.equal(s["log_filtered"], before)
    assert OnlineMapper.restore(s).T == 3


# --- (f) bad input --------------------------------------------------------------------------------
def test_bad_input_names_the_argument():
    p = make_reference_problem(H=5, W=6, T=3, seed=15)
    m = OnlineMapper(p.grid, emission="paper", refit_every=None)
    with pytest.raises(ValueError, match="step"):
        m.update(torch.zeros(6, 5, dtype=torch.float64))
    bad = p.log_odds[0].clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="step.*finite"):
        m.update(bad)
    with pytest.raises(ValueError, match="step.*grid"):
        m.update(Evidence(Grid((0.0, 0.0), 1.0, (4, 4)), torch.zeros(1, 4, 4)))
    with pytest.raises(ValueError, match="T = 1"):
        m.update(Evidence(p.grid, p.log_odds[:2]))
    hits = torch.ones(5, 6, dtype=torch.float64)
    hits[0, 0] = float("inf")
    with pytest.raises(ValueError, match="hits"):
        m.update(p.log_odds[0], hits=hits, passes=torch.ones(5, 6))
    with pytest.raises(ValueError, match="passes"):
        m.update(p.log_odds[0], hits=torch.ones(5, 6), passes=-torch.ones(5, 6))
    assert m.T == 0  # nothing bad was stored
    m.update(p.log_odds[0])
    with pytest.raises(ValueError, match="hits/passes"):
        m.update(p.log_odds[1], hits=torch.ones(5, 6), passes=torch.ones(5, 6))
    with pytest.raises(ValueError, match="refit needs at least two stored steps"):
        m.refit()
    with pytest.raises(ValueError, match="needs hits and passes"):
        OnlineMapper(p.grid, emission="learned").update(p.log_odds[0])
    for kw, name in (({"refit_every": 0}, "refit_every"), ({"refit_iter": 0}, "refit_iter"),
                     ({"capacity": 1}, "capacity"), ({"refit_every": "2"}, "refit_every"), ({"fit_options": {"max_iter": 3}}, "fit_options"), ({"solver": "nope"}, "solver"),
                     ({"warm_start": "map"}, "warm_start")):
        with pytest.raises(ValueError, match=name):
            OnlineMapper(p.grid, **kw)
    with pytest.raises(ValueError, match="grid"):
        OnlineMapper((5, 6))
    with pytest.raises(ValueError, match="state"):
        OnlineMapper.restore({"format": 99})
