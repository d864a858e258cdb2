"""Held-out prediction on real data, without ground truth: how well does a map predict the future?

For every evaluation window t, each model predicts every cell's occupancy probability in
window t from windows ``0 .. t-1`` only, and the prediction is scored against window t's own
confident observations: the cells with ``|L_t| > threshold``, labelled 1 (occupied) where
``L_t > 0`` and 0 (free) where ``L_t < 0``.

Protocol (stated, and cheaper than a refit per t): the HMM parameters are fitted once on the
*training* windows ``0 .. n_train-1`` (default: the first half), then every window
``t >= n_train`` is predicted by forward filtering through windows ``0 .. t-1`` with those
fixed parameters and one transition: ``p(occ at t) = sum_i p(m_{t-1} = i | y_0..y_{t-1}) A[i, 0]``.
No parameter ever sees an evaluation window; the filter only sees the past.

Three models:

* ``static``: the classical occupancy grid of all earlier windows, ``p = sigmoid(sum_{s<t} L_s)``;
* ``independent``: per-cell HMM without prior (closed-form per-cell EM, eqs 18-19), via
  ``fit_map(solver="independent")``;
* ``grf``: torchmap's GRF-HMM, ``fit_map(solver=grf_solver)`` ("em" by default here,
  "map" in the CLI: the same optimum).

Two predictors for the HMM models (``predictor=``):

* ``"hmm"``: the one-step filter prediction above;
* ``"bma"``: Bayesian model averaging, per cell, of the fitted HMM with the static occupancy grid,
  which is itself an HMM (identity transitions, rho = 1/2; its filter is exactly
  ``sigmoid(sum L)``). With prior weight 1/2 each, the weight of a model after windows ``< t`` is
  proportional to its evidence ``prod_{s<t} p(y_s | y_<s)``, accumulated from the same
  one-step predictions (:func:`predict_bma`). It answers the fitted HMM's blind spot: a cell
  never observed in the training windows gets the prior mean for a11 and a22 (0.5 / 0.5 forgets
  everything in one step), so its prediction stays near 0.5 however often it is seen later,
  while the static grid keeps learning from the evaluation windows' past.

Scores are pooled over all (cell, window) pairs of the evaluation windows: ROC AUC (ties by
average ranks), log-loss and Brier score, with every prediction clipped to ``[eps, 1 - eps]``
(``eps = 1e-6`` by default) before the log-loss and Brier score so that an over-confident wrong
prediction costs ``-log(eps) = 13.8`` nats rather than infinity; the AUC ranks the unclipped
predictions.

The predictions are :mod:`torchmap.evaluation.predictors`, the scores
:mod:`torchmap.evaluation.scores`; the benchmark over the CARMEN logs
(``scripts/carmen_benchmark.py``) runs :data:`ALL_MODELS` (the baselines of
:mod:`torchmap.evaluation.baselines` beside these three, and the GRF-HMM scored online,
:func:`torchmap.evaluation.online.predict_online`) and puts intervals on the scores with
:mod:`torchmap.evaluation.bootstrap`; the per-window log-loss figure is
:func:`torchmap.pipeline.figures.plot_heldout_logloss`.
"""

from __future__ import annotations

import math
import time

import torch

from torchmap.evaluation.predictors import PREDICTORS, check_log_odds, predict_bma, predict_hmm, predict_static
from torchmap.evaluation.scores import log_loss, score_predictions
from torchmap.inference.fit import fit_map
from torchmap.inference.solvers import Solver
from torchmap.prior.base import GRFPrior
from torchmap.model.grid import Grid
from torchmap.prior.fft import AUTO_DENSE_MAX_CELLS, FFTGRFPrior
from torchmap.prior.kernel import OUKernel

__all__ = [
    "MODELS",
    "ALL_MODELS",
    "heldout_evaluation",
    "labelled_pairs",
]


#: The models compared, in report order.
MODELS = ("static", "independent", "grf")


#: Every model of the benchmark (scripts/carmen_benchmark.py), in report order.
ALL_MODELS = ("static", "octomap", "forgetting", "imac", "fremen", "independent", "grf", "grf_online")


def _default_grf_prior(log_odds_train: torch.Tensor, grid: Grid, fit_kwargs: dict):
    """The dense Cholesky prior for small maps, the matrix-free FFT prior for lidar-sized ones.

    Dense up to ``prior.fft.AUTO_DENSE_MAX_CELLS`` observed cells (the same rule as "auto"),
    otherwise a zero-mean ``FFTGRFPrior`` object (``fit_map``'s ``prior=`` accepts one) built
    with ``variance_samples=0``: held-out prediction needs only the MAP logits, and the
    pathwise predictive variance of a 100k-cell lidar map costs far more than the fit itself.
    """
    n_obs = int((log_odds_train != 0).any(dim=0).sum())
    if n_obs <= AUTO_DENSE_MAX_CELLS:
        return "dense"
    kernel = OUKernel(lengthscale=fit_kwargs.get("lengthscale", 3.0), variance=fit_kwargs.get("variance", 25.0))
    return FFTGRFPrior(grid, kernel, 0.0, variance_samples=0)


def heldout_evaluation(
    log_odds: torch.Tensor,
    grid: Grid,
    *,
    n_train: int | None = None,
    threshold: float = 2.0,
    eps: float = 1e-6,
    models: tuple[str, ...] = MODELS,
    fit_kwargs: dict | None = None,
    grf_options: dict | None = None,
    grf_solver: str | Solver = "em",
    model_kwargs: dict | None = None,
    predictor: str = "hmm",
    progress: bool = False,
) -> dict:
    """Fit on the training windows, predict every later window from its past, score all models.

    Args:
        log_odds: (T, H, W) per-window log-odds, T >= 2
        grid: the grid of ``log_odds``
        n_train: number of training windows (parameters are fitted on windows < n_train and
            windows n_train..T-1 are scored); default ``T // 2``, at least 1
        threshold: a cell is a confident observation of window t when ``|L_t| > threshold``
        eps: predictions are clipped to [eps, 1 - eps] before scoring
        models: which of :data:`MODELS` to run
        grf_options: ``options`` for the GRF fit only, e.g. ``{"mstep_max_iter": 20}``
        grf_solver: ``fit_map`` solver of the GRF model, "em" or "map" (same optimum), as a
            name or a Solver object (e.g. ``torchmap.pipeline.components.fit_components``'s)
        model_kwargs: ``{"independent": {...}, "grf": {...}}`` keyword arguments for one
            model's ``fit_map`` only, applied over ``fit_kwargs`` (e.g. a different max_iter)
        predictor: "hmm" (one-step filter) or "bma" (average with the static grid, see
            :func:`predict_bma`) for the HMM models
        progress: tqdm bars of the fits, each named by its model ("held-out grf fit (MAP)")
        fit_kwargs: extra keyword arguments for ``fit_map`` (lengthscale [m],
            variance, mean_a11, mean_a22, max_iter, tol, prior, ...), shared by both HMM models
            (a ``prior`` name or LogitPrior is given to the GRF model only, a GRFPrior's kernel
            and means to both; by default dense up to ``prior.fft.AUTO_DENSE_MAX_CELLS``
            observed cells, FFT above)
    Returns:
        dict: ``{"heldout": {model: {"auc", "logloss", "brier", "n"}}, "per_window": {"t": [...],
        "n": [...], model: [log-loss per window]}, "fit_seconds": {model: s}, "protocol": {...}}``
        and ``"maps"``: ``{model: DynamicMap}`` for the HMM models (not JSON: drop it to save).
    Raises:
        ValueError: on bad shapes or arguments.
    """
    L = check_log_odds(log_odds)
    T = L.shape[0]
    if tuple(grid.shape) != tuple(L.shape[1:]):
        raise ValueError(f"grid.shape {grid.shape} must equal log_odds.shape[1:] {tuple(L.shape[1:])}")
    if T < 2:
        raise ValueError(f"log_odds must hold at least 2 windows, got T = {T}")
    if n_train is None:
        n_train = max(1, T // 2)
    if int(n_train) != n_train or not (1 <= n_train < T):
        raise ValueError(f"n_train must be an integer in [1, T) = [1, {T}), got {n_train!r}")
    if not (threshold >= 0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a non-negative number, got {threshold!r}")
    unknown = [m for m in models if m not in MODELS]
    if unknown or not models:
        raise ValueError(f"models must be a non-empty subset of {MODELS}, got {models!r}")
    grf_name = grf_solver.name if isinstance(grf_solver, Solver) else grf_solver
    if grf_name not in ("em", "map"):
        raise ValueError(f'grf_solver must be "em" or "map", got {grf_solver!r}')
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    model_kwargs = dict(model_kwargs or {})
    if set(model_kwargs) - {"independent", "grf"}:
        raise ValueError(f'model_kwargs keys must be "independent" / "grf", got {sorted(model_kwargs)}')
    fit_kwargs = dict(fit_kwargs or {})
    p_static = predict_static(L)

    preds: dict[str, torch.Tensor] = {}
    fit_seconds: dict[str, float] = {}
    maps = {}
    for name in models:
        t0 = time.perf_counter()
        if name == "static":
            preds[name] = p_static
        else:
            solver = "independent" if name == "independent" else grf_solver
            kwargs = {**fit_kwargs, **model_kwargs.get(name, {}), "progress": f"held-out {name} fit" if progress else False}
            if solver != "independent":
                if "prior" not in kwargs:
                    kwargs["prior"] = _default_grf_prior(L[:n_train], grid, kwargs)
                if grf_options:
                    kwargs["options"] = dict(grf_options)
            elif not isinstance(kwargs.get("prior"), GRFPrior):
                kwargs.pop("prior", None)  # the independent solver has no prior (a GRFPrior's kernel and means apply)
            dm = fit_map(L[:n_train], grid, solver=solver, **kwargs)
            maps[name] = dm
            preds[name] = predict_hmm(L, dm.logit_a11, dm.logit_a22, dm.rho)
            if predictor == "bma":
                preds[name] = predict_bma(L, preds[name], p_static)
        fit_seconds[name] = time.perf_counter() - t0

    eval_t = list(range(int(n_train), T))
    mask = L[eval_t].abs() > threshold  # (T_eval, H, W) confident observations
    labels = (L[eval_t] > 0)[mask]
    heldout = {name: score_predictions(preds[name][eval_t][mask], labels, eps=eps) for name in models}
    per_window = {"t": eval_t, "n": [int(m.sum()) for m in mask]}
    for name in models:
        per_window[name] = [
            log_loss(preds[name][t][m], (L[t] > 0)[m], eps=eps) for t, m in zip(eval_t, mask)
        ]
    return {
        "heldout": heldout,
        "per_window": per_window,
        "fit_seconds": fit_seconds,
        "protocol": {"n_windows": T, "n_train": int(n_train), "threshold": float(threshold), "eps": float(eps),
                     "predictor": predictor, "grf_solver": grf_name},
        "maps": maps,
    }


def labelled_pairs(L: torch.Tensor, steps: list[int], threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask (len(steps), H, W) of the confident observations of the given steps and their labels."""
    mask = L[steps].abs() > threshold
    return mask, (L[steps] > 0)[mask]
