"""evaluation.online.predict_online: online held-out predictions against the batch protocol, and no leakage."""

from __future__ import annotations

import math

import pytest
import torch

from reference_problems import make_reference_problem, random_counts, random_map
from torchmap.evaluation.online import predict_online
from torchmap.evaluation.predictors import emission_log_odds, hmm_horizon_predictions, predict_hmm
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid


def test_fixed_parameters_give_the_batch_protocols_predictions_paper_emission():
    p = make_reference_problem(H=9, W=11, T=20, seed=3)
    dm = random_map(p.grid, seed=4)
    out = predict_online(p.log_odds, grid=p.grid, horizons=3, emission="paper", refit_every=None, warm_start=dm)
    assert out["refit_steps"] == [] and len(out["step_seconds"]) == 20
    torch.testing.assert_close(out["p"][1], predict_hmm(p.log_odds, dm.logit_a11, dm.logit_a22, dm.rho),
                               rtol=0.0, atol=1e-10)
    want = hmm_horizon_predictions(p.log_odds, dm, "hmm", 3)  # the batch k-step forecasts
    for k in (2, 3):
        torch.testing.assert_close(out["p"][k], want[k], rtol=0.0, atol=1e-10)


def test_fixed_parameters_give_the_batch_protocols_predictions_learned_emission():
    grid = Grid((0.0, 0.0), 1.0, (7, 8))
    T = 15
    hits, passes = random_counts(T, 7, 8, seed=5)
    ev = Evidence(grid, 2.0 * hits - 0.5 * passes, hits, passes)
    state = {"name": "learned", "q_occ": [0.7], "q_free": [0.05]}
    dm = random_map(grid, seed=6, emission=state)
    out = predict_online(ev, horizons=2, emission="learned", refit_every=None, warm_start=dm)
    L_f = emission_log_odds(ev, state)  # the batch benchmark's filter input of a learned emission
    torch.testing.assert_close(out["p"][1], predict_hmm(L_f, dm.logit_a11, dm.logit_a22, dm.rho), rtol=0.0, atol=1e-10)
    torch.testing.assert_close(out["p"][2], hmm_horizon_predictions(L_f, dm, "hmm", 2)[2], rtol=0.0, atol=1e-10)


def test_without_refits_or_warm_start_the_prior_means_predict():
    p = make_reference_problem(H=6, W=5, T=8, seed=9)
    out = predict_online(p.log_odds, grid=p.grid, emission="paper", refit_every=None,
                         fit_options={"mean_a11": 0.8, "mean_a22": 0.9})
    full = lambda v: torch.full((6, 5), v, dtype=torch.float64)  # noqa: E731
    want = predict_hmm(p.log_odds, full(math.log(0.8 / 0.2)), full(math.log(0.9 / 0.1)), full(0.5))
    torch.testing.assert_close(out["p"][1], want, rtol=0.0, atol=1e-10)


@pytest.mark.parametrize("emission", ["paper", "learned"])
def test_a_prediction_does_not_see_its_own_step_or_later_ones(emission):
    seed = 11
    p = make_reference_problem(H=6, W=6, T=8, seed=seed)
    hits, passes = random_counts(8, 6, 6, seed=seed + 1)
    ev = Evidence(p.grid, p.log_odds, hits, passes)
    kw = dict(horizons=2, emission=emission, prior="dense", refit_every=1, refit_iter=5, fit_options=p.fit_kwargs())
    base = predict_online(ev, **kw)
    assert base["refit_steps"] == list(range(1, 8))  # a refit after every step from the second on
    g = torch.Generator().manual_seed(seed + 2)
    for t0 in (2, 5):
        # steps t0.. replaced by other evidence: every prediction made before step t0 was fed is unchanged
        L2, h2, m2 = p.log_odds.clone(), hits.clone(), passes.clone()
        L2[t0:] = 6.0 * torch.randn(L2[t0:].shape, generator=g, dtype=torch.float64)
        h2[t0:] = torch.randint(0, 4, h2[t0:].shape, generator=g).to(torch.float64)
        m2[t0:] = torch.randint(0, 4, m2[t0:].shape, generator=g).to(torch.float64)
        alt = predict_online(Evidence(p.grid, L2, h2, m2), **kw)
        torch.testing.assert_close(alt["p"][1][: t0 + 1], base["p"][1][: t0 + 1], rtol=0.0, atol=0.0)
        torch.testing.assert_close(alt["p"][2][: t0 + 2], base["p"][2][: t0 + 2], rtol=0.0, atol=0.0)
        # and the step after t0, predicted from the altered step, does change
        assert float((alt["p"][1][t0 + 1] - base["p"][1][t0 + 1]).abs().max()) > 1e-3


def test_bad_input_names_the_argument():
    p = make_reference_problem(H=4, W=4, T=3, seed=1)
    with pytest.raises(ValueError, match="horizons"):
        predict_online(p.log_odds, grid=p.grid, horizons=0)
    with pytest.raises(ValueError, match="grid"):
        predict_online(p.log_odds)
    with pytest.raises(ValueError, match="evidence"):
        predict_online(p.log_odds[0], grid=p.grid)
    with pytest.raises(ValueError, match="refit_every"):
        predict_online(p.log_odds, grid=p.grid, refit_every=0)
