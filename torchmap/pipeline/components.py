"""The config's fit as fit_map's three components: emission, prior, solver (one place).

:func:`fit_components` turns a resolved :class:`~torchmap.config.Config` into the objects that
:func:`torchmap.inference.fit.fit_map` composes: the emission spec of the ``[emission]``
section, the :class:`~torchmap.prior.base.GRFPrior` of ``[prior]`` and the
:class:`~torchmap.inference.solvers.base.Solver` of ``[fit]``. The pipeline's fits, the
held-out fits and every script that fits a config's way call it, so the mapping is written once:

    dynmap = fit_map(evidence, evidence.grid, emission=emission, prior=prior, solver=solver)
"""

from __future__ import annotations

import dataclasses

import torch

from torchmap.config import Config, ConfigError
from torchmap.inference.solvers import SOLVERS, Solver
from torchmap.model.emission import LearnedRates, PaperLogOdds
from torchmap.prior import PRIORS
from torchmap.prior.base import GRFPrior
from torchmap.prior.fft import AUTO_DENSE_MAX_CELLS, FFTGRFPrior
from torchmap.prior.kernel import OUKernel

__all__ = ["fit_components", "solver_from_config", "prior_from_config", "emission_from_config", "lean_prior"]


def solver_from_config(cfg: Config, name: str | None = None) -> Solver:
    """The ``[fit]`` section's Solver (``name`` overrides ``fit.solver``; its settings still come
    from the config): ``fit.max_iter`` / ``fit.tol`` when set (> 0 / >= 0), else the map solver's
    ``fit.map_max_iter`` / ``fit.map_tol`` or the other solvers' own defaults; ``prior.init_a``."""
    f = cfg.fit
    name = f.solver if name is None else name
    if name not in SOLVERS:
        raise ConfigError(f"fit.solver must be one of {sorted(SOLVERS)}, got {name!r}")
    settings: dict = {"init_a": cfg.prior.init_a}
    if f.max_iter or name == "map":
        settings["max_iter"] = f.max_iter or f.map_max_iter
    if f.tol >= 0 or name == "map":
        settings["tol"] = f.tol if f.tol >= 0 else f.map_tol
    if name == "em":
        settings["mstep_max_iter"] = f.em_mstep_max_iter
    elif name == "paper":
        settings.update(halt_at=f.paper_halt_at, fake_more_than=f.paper_fake_more_than, fake_n=f.paper_fake_n)
    elif name == "map":
        settings.update(emission_every=cfg.emission.every, history_size=f.map_history_size or None,
                        keep_curvature=f.map_keep_curvature)
    try:
        return SOLVERS[name](**settings)
    except ValueError as err:
        raise ConfigError(f"fit: {err}") from None


def prior_from_config(cfg: Config, solver: Solver) -> GRFPrior:
    """The ``[prior]`` section's GRFPrior, its kind as ``solver`` fits it (``Solver.prior_kind``:
    the paper solver reads "auto" as "dense")."""
    q = cfg.prior
    if q.kind not in PRIORS:
        raise ConfigError(f"prior.kind: {q.kind!r} is not a prior of fit_map (known: {sorted(PRIORS)})")
    kind = q.kind
    if solver.requires_prior:
        try:
            kind = solver.prior_kind(kind)
        except ValueError as err:
            raise ConfigError(f"prior.kind: {err}") from None
    return GRFPrior(kind=kind, kernel=OUKernel(lengthscale=q.lengthscale, variance=q.variance), mean_a11=q.mean_a11,
                    mean_a22=q.mean_a22)


def emission_from_config(cfg: Config, model: str | None = None):
    """The ``[emission]`` section's spec (``model`` overrides ``emission.model``: the forward
    model's sweeps fit their messages with "paper" and their first beliefs with "learned")."""
    e = cfg.emission
    model = e.model if model is None else model
    if model == "forward":
        raise ConfigError('emission.model: "forward" needs the rays of the readings (torchmap.inference.forward_sweeps), '
                          "which this input does not provide")
    if model == "paper":
        return PaperLogOdds()
    if model not in ("learned", "counts_fixed"):
        raise ConfigError(f'emission.model must be "paper", "learned", "counts_fixed" or "forward", got {model!r}')
    return LearnedRates(init=(e.init_q_occ, e.init_q_free), prior_occ=tuple(e.prior_occ), prior_free=tuple(e.prior_free),
                        fixed=(model == "counts_fixed"))


def fit_components(cfg: Config, *, emission: str | None = None, solver: str | None = None):
    """(emission spec, GRFPrior, Solver) of a config: ``fit_map(..., emission=, prior=, solver=)``.

    Args:
        cfg: a resolved config
        emission: an emission model name overriding ``emission.model`` (None: the config's; a
            "forward" config then has no single fit_map emission and gives None)
        solver: a solver name overriding ``fit.solver`` (e.g. the held-out GRF fit's "map")
    Raises:
        ConfigError: a prior kind or setting the solver cannot take, naming the key.
    """
    s = solver_from_config(cfg, solver)
    p = prior_from_config(cfg, s)
    model = cfg.emission.model if emission is None else emission
    e = None if model == "forward" else emission_from_config(cfg, model)
    return e, p, s


def lean_prior(prior: GRFPrior, log_odds: torch.Tensor, grid) -> GRFPrior:
    """``prior`` for a map that needs no predictive variance (``SourceRun.map_variance`` false:
    lidar): the same prior, but never the pathwise variance.

    With "auto" / "fft" on a lidar-sized map (tens of thousands of observed cells) the FFT
    prior's pathwise predictive variance (64 posterior samples) costs several times the fit;
    the map's variance layer is then NaN, which no output of this run uses.

    Args:
        prior: the config's GRFPrior; log_odds: (T, H, W) the evidence to be fitted; grid: its Grid
    Returns:
        a GRFPrior of the same kernel and means: kind "dense" for "auto" up to
        ``AUTO_DENSE_MAX_CELLS`` observed cells, else a zero-mean ``FFTGRFPrior`` object without
        variance samples; ``prior`` itself for "dense" or a built prior.
    """
    if prior.kind not in ("auto", "fft"):
        return prior
    n_obs = int((log_odds != 0).any(dim=0).sum())
    if prior.kind == "auto" and n_obs <= AUTO_DENSE_MAX_CELLS:
        return dataclasses.replace(prior, kind="dense")
    return dataclasses.replace(prior, kind=FFTGRFPrior(grid, prior.kernel, 0.0, variance_samples=0))
