"""Tests of torchmap.pipeline.components: the config as fit_map's emission, prior and solver."""

import pytest

from torchmap.config import ConfigError, load_config
from torchmap.inference.solvers import EMSolver, IndependentSolver, MapSolver, PaperSolver
from torchmap.model.emission import LearnedRates, PaperLogOdds
from torchmap.pipeline.components import fit_components, solver_from_config
from torchmap.prior.base import GRFPrior


def test_the_default_config_gives_the_map_solver_learned_rates_and_its_prior():
    cfg = load_config(None)
    emission, prior, solver = fit_components(cfg, emission="learned")
    assert solver == MapSolver(max_iter=cfg.fit.map_max_iter, tol=cfg.fit.map_tol, emission_every=cfg.emission.every,
                               history_size=None, keep_curvature=cfg.fit.map_keep_curvature, init_a=cfg.prior.init_a)
    assert emission == LearnedRates(init=(cfg.emission.init_q_occ, cfg.emission.init_q_free),
                                    prior_occ=cfg.emission.prior_occ, prior_free=cfg.emission.prior_free)
    assert isinstance(prior, GRFPrior) and prior.kind == cfg.prior.kind == "auto"
    assert (prior.kernel.lengthscale, prior.kernel.variance) == (cfg.prior.lengthscale, cfg.prior.variance)
    assert fit_components(cfg)[0] is None  # "forward": no single fit_map emission
    assert fit_components(cfg, emission="paper")[0] == PaperLogOdds()
    assert fit_components(cfg, emission="counts_fixed")[0].fixed


def test_each_solver_takes_its_own_config_keys():
    cfg = load_config(None, ['fit.solver="paper"', 'emission.model="paper"', "fit.paper_fake_n=7", "fit.max_iter=9"])
    emission, prior, solver = fit_components(cfg)
    assert solver == PaperSolver(max_iter=9, halt_at=cfg.fit.paper_halt_at, fake_more_than=cfg.fit.paper_fake_more_than,
                                 fake_n=7)
    assert prior.kind == "dense"  # the paper solver reads "auto" as its dense prior
    assert isinstance(emission, PaperLogOdds)
    em = solver_from_config(load_config(None, ['fit.solver="em"', "fit.em_mstep_max_iter=5", "fit.tol=0.001"]))
    assert em == EMSolver(mstep_max_iter=5, tol=0.001)  # max_iter = 0: the solver's own default
    ind = fit_components(load_config(None, ['fit.solver="independent"']))[2]
    assert ind == IndependentSolver()
    with pytest.raises(ConfigError, match=r'prior\.kind: the "paper" solver needs the dense prior'):
        fit_components(load_config(None, ['fit.solver="paper"', 'emission.model="paper"', 'prior.kind="fft"']))
