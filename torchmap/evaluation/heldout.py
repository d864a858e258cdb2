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

The forward filter is :func:`torchmap.model.hmm.forward_filter` (normalised log-space forward messages).

The benchmark over the CARMEN logs (``scripts/carmen_benchmark.py``) adds, from this
module: :data:`ALL_MODELS` (the baselines of :mod:`torchmap.evaluation.baselines` beside these three),
:func:`emission_log_odds` (the filter's log-odds under a learned hit-rate emission),
:func:`hmm_horizon_predictions` (k-step predictions, k = 1..K, of a fitted map, plain or
averaged with its static chain; :mod:`torchmap.model.forecast`), and :func:`bootstrap_scores` /
:func:`bootstrap_winner`: paired block-bootstrap percentile intervals of AUC, log-loss and
Brier (groups = spatial blocks of cells or steps), a win marked only where the interval of the
difference to every other model excludes 0.
"""

from __future__ import annotations

import math
import time

import torch

from torchmap.inference.fit import fit_map
from torchmap.inference.solvers import Solver
from torchmap.prior.base import GRFPrior
from torchmap.model.forecast import hmm_forecasts, persistence_forecasts
from torchmap.model.grid import Grid
from torchmap.model.hmm import forward_filter, log_emission_from_log_odds, log_transition_from_logits
from torchmap.prior.fft import AUTO_DENSE_MAX_CELLS, FFTGRFPrior
from torchmap.prior.kernel import OUKernel

__all__ = [
    "MODELS",
    "roc_auc",
    "log_loss",
    "brier_score",
    "score_predictions",
    "predict_static",
    "predict_hmm",
    "predict_bma",
    "PREDICTORS",
    "heldout_evaluation",
    "plot_heldout_logloss",
    "ALL_MODELS",
    "METRICS",
    "emission_log_odds",
    "hmm_horizon_predictions",
    "block_groups",
    "bootstrap_scores",
    "bootstrap_winner",
    "labelled_pairs",
]

#: The models compared, in report order.
MODELS = ("static", "independent", "grf")

#: How the HMM models predict: the plain one-step filter or its average with the static grid.
PREDICTORS = ("hmm", "bma")


# --------------------------------------------------------------------------------------
# Scores
# --------------------------------------------------------------------------------------
def _check_scores_labels(scores, labels, name: str = "scores"):
    s = torch.as_tensor(scores, dtype=torch.float64).reshape(-1)
    y = torch.as_tensor(labels).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"{name} and labels must have the same number of elements, got {s.numel()} and {y.numel()}")
    if not bool(torch.isfinite(s).all()):
        raise ValueError(f"{name} must be finite")
    y = y.to(torch.float64)
    if not bool(((y == 0) | (y == 1)).all()):
        raise ValueError("labels must hold only 0 and 1 (or False / True)")
    return s, y


def roc_auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the ROC curve by the Mann-Whitney statistic, ties counted by average ranks.

    AUC = (R_1 - n_1 (n_1 + 1) / 2) / (n_1 n_0) where R_1 is the sum of the (average) ranks of
    the positives among all scores: a tie between a positive and a negative counts 1/2.

    Args:
        scores: (n,) any real scores (higher = more likely positive)
        labels: (n,) 0 / 1 (or bool)
    Returns:
        the AUC in [0, 1]; nan when one class is absent (the AUC is undefined then)
    Raises:
        ValueError: shapes differ, non-finite scores or labels other than 0 / 1.
    """
    s, y = _check_scores_labels(scores, labels)
    n1 = float(y.sum())
    n0 = float(y.numel()) - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    sorted_s, order = torch.sort(s)
    _, inverse, group_sizes = torch.unique_consecutive(sorted_s, return_inverse=True, return_counts=True)
    # 1-based rank of the last member of each tie group, minus half the group's spread.
    last = torch.cumsum(group_sizes, 0).to(torch.float64)
    avg_rank = last - (group_sizes.to(torch.float64) - 1.0) / 2.0  # (G,)
    ranks_sorted = avg_rank[inverse]  # (n,) ranks in sorted order
    r1 = float((ranks_sorted * y[order]).sum())
    return (r1 - n1 * (n1 + 1.0) / 2.0) / (n1 * n0)


def log_loss(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> float:
    """Mean negative log-likelihood of 0 / 1 labels under predictions clipped to [eps, 1 - eps].

    Args:
        p: (n,) predicted probabilities of label 1
        labels: (n,) 0 / 1
        eps: clipping  # in (0, 0.5)
    Returns:
        mean of ``-(y log p + (1 - y) log(1 - p))`` [nats]; nan for n = 0
    """
    if not (0.0 < eps < 0.5):
        raise ValueError(f"eps must be in (0, 0.5), got {eps!r}")
    q, y = _check_scores_labels(p, labels, "p")
    if q.numel() == 0:
        return float("nan")
    q = q.clamp(eps, 1.0 - eps)
    return float(-(y * torch.log(q) + (1.0 - y) * torch.log1p(-q)).mean())


def brier_score(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> float:
    """Mean squared error of predictions clipped to [eps, 1 - eps] against 0 / 1 labels.

    Args:
        p: (n,) predicted probabilities of label 1
        labels: (n,) 0 / 1
        eps: clipping, the same as for :func:`log_loss` so that both score the same numbers
    Returns:
        mean of ``(p - y)^2``; nan for n = 0
    """
    if not (0.0 < eps < 0.5):
        raise ValueError(f"eps must be in (0, 0.5), got {eps!r}")
    q, y = _check_scores_labels(p, labels, "p")
    if q.numel() == 0:
        return float("nan")
    return float(((q.clamp(eps, 1.0 - eps) - y) ** 2).mean())


def score_predictions(p: torch.Tensor, labels: torch.Tensor, *, eps: float = 1e-6) -> dict:
    """AUC, log-loss and Brier score of one set of predictions.

    Args:
        p: (n,) predicted probabilities of label 1 (occupied)
        labels: (n,) 0 / 1
        eps: clipping of the predictions
    Returns:
        ``{"auc", "logloss", "brier", "n"}``
    """
    return {
        # AUC only ranks, so it is taken on the unclipped predictions (clipping would create ties).
        "auc": roc_auc(p, labels),
        "logloss": log_loss(p, labels, eps=eps),
        "brier": brier_score(p, labels, eps=eps),
        "n": int(torch.as_tensor(labels).numel()),
    }


# --------------------------------------------------------------------------------------
# The models' one-step-ahead predictions
# --------------------------------------------------------------------------------------
def _check_log_odds(log_odds) -> torch.Tensor:
    L = torch.as_tensor(log_odds)
    if L.ndim != 3 or not L.is_floating_point():
        raise ValueError(f"log_odds must be a float (T, H, W) tensor, got {tuple(L.shape)} {L.dtype}")
    if not bool(torch.isfinite(L).all()):
        raise ValueError("log_odds must be finite (0 marks an unobserved cell)")
    return L


def predict_static(log_odds: torch.Tensor) -> torch.Tensor:
    """Static occupancy-grid prediction of every window from all earlier ones.

    Args:
        log_odds: (T, H, W) per-window log-odds
    Returns:
        (T, H, W) ``p[t] = sigmoid(sum_{s<t} L_s)`` (0.5 for t = 0), unclipped
    """
    L = _check_log_odds(log_odds)
    past = torch.cumsum(L, dim=0) - L  # exclusive cumulative sum: windows s < t
    return torch.sigmoid(past)


def predict_hmm(
    log_odds: torch.Tensor, logit_a11: torch.Tensor, logit_a22: torch.Tensor, rho: torch.Tensor
) -> torch.Tensor:
    """One-step-ahead HMM prediction of every window from all earlier ones, fixed parameters.

    ``p[0] = rho``; for t >= 1, ``p[t] = sum_i f_{t-1}(i) A[i, 0]`` where
    ``f_{t-1}(i) = p(m_{t-1} = i | y_0..y_{t-1})`` is the forward filter (normalised emissions
    ``logsigmoid(+-L)``, state 0 = occupied). Only windows before t enter ``p[t]``.

    Args:
        log_odds: (T, H, W) per-window log-odds
        logit_a11: (H, W) logit of P(occupied -> occupied)
        logit_a22: (H, W) logit of P(free -> free)
        rho: (H, W) initial occupancy probability P(m_0 = occupied), in [0, 1]
    Returns:
        (T, H, W) predicted P(occupied in window t | windows < t)
    """
    L = _check_log_odds(log_odds)
    T, H, W = L.shape
    for name, v in (("logit_a11", logit_a11), ("logit_a22", logit_a22), ("rho", rho)):
        if torch.as_tensor(v).shape != (H, W):
            raise ValueError(f"{name} must be (H, W) = {(H, W)}, got {tuple(torch.as_tensor(v).shape)}")
    rho = torch.as_tensor(rho, dtype=L.dtype)
    if not bool(((rho >= 0) & (rho <= 1)).all()):
        raise ValueError("rho must hold probabilities in [0, 1]")
    log_e = log_emission_from_log_odds(L.permute(1, 2, 0))  # (H, W, T, 2)
    log_A = log_transition_from_logits(torch.as_tensor(logit_a11, dtype=L.dtype), torch.as_tensor(logit_a22, dtype=L.dtype))  # (H, W, 2, 2)
    log_init = torch.stack([torch.log(rho), torch.log1p(-rho)], dim=-1)  # (H, W, 2)
    log_f = forward_filter(log_e, log_A, log_init)  # (H, W, T, 2)
    # log p(m_t = occ | y_<t) = logsumexp_i log f_{t-1}(i) + log A(i, 0)
    log_pred = torch.logsumexp(log_f[..., :-1, :] + log_A[..., None, :, 0], dim=-1)  # (H, W, T-1)
    pred = torch.cat([rho[..., None], torch.exp(log_pred)], dim=-1)  # (H, W, T)
    return pred.permute(2, 0, 1).contiguous()


def _log_one_step_evidence(p: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """log p(y_t | y_<t) up to a factor common to all models, from the predictions ``p``.

    With normalised emissions p(y_t | m) proportional to sigmoid(+-L_t) (the proportionality
    factor depends on y_t only, so it cancels in any ratio of two models' evidence), the
    one-step predictive is ``p_t sigmoid(L_t) + (1 - p_t) sigmoid(-L_t)``; 1 (log 0) where the
    window did not observe the cell (L_t = 0 gives 1/2 for every model; the constant cancels).
    """
    F = torch.nn.functional
    q = p.clamp(1e-12, 1.0 - 1e-12)  # a prediction of exactly 0 or 1 would give log 0 = -inf
    return torch.logaddexp(torch.log(q) + F.logsigmoid(L), torch.log1p(-q) + F.logsigmoid(-L))


def predict_bma(log_odds: torch.Tensor, p_model: torch.Tensor, p_static: torch.Tensor) -> torch.Tensor:
    """Per-cell Bayesian model average of an HMM's and the static grid's one-step predictions.

    ``w_t = P(model | y_<t) = sigmoid(E_model(t) - E_static(t))`` with prior odds 1 and
    ``E(t) = sum_{s<t} log p(y_s | y_<s)`` each model's log evidence of the windows before t
    (:func:`_log_one_step_evidence`); the prediction is ``w_t p_model[t] + (1 - w_t) p_static[t]``.
    Only windows before t enter, like the two predictions themselves.

    Args:
        log_odds: (T, H, W) per-window log-odds
        p_model: (T, H, W) the HMM's one-step predictions (:func:`predict_hmm`)
        p_static: (T, H, W) the static predictions (:func:`predict_static`)
    Returns:
        (T, H, W) averaged P(occupied in window t | windows < t)
    """
    L = _check_log_odds(log_odds)
    if p_model.shape != L.shape or p_static.shape != L.shape:
        raise ValueError(f"p_model and p_static must be {tuple(L.shape)}, got {tuple(p_model.shape)}, {tuple(p_static.shape)}")
    e_model = _log_one_step_evidence(p_model, L)
    e_static = _log_one_step_evidence(p_static, L)
    log_ratio = torch.cumsum(e_model - e_static, dim=0) - (e_model - e_static)  # windows s < t only
    w = torch.sigmoid(log_ratio)
    return w * p_model + (1.0 - w) * p_static


# --------------------------------------------------------------------------------------
# The evaluation
# --------------------------------------------------------------------------------------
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
    L = _check_log_odds(log_odds)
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


def plot_heldout_logloss(ax, per_window: dict, *, title: str | None = None):
    """Per-window held-out log-loss of each model (pure: draws on ``ax`` only).

    Args:
        ax: a matplotlib Axes
        per_window: the ``"per_window"`` entry of :func:`heldout_evaluation`
        title: optional axes title
    Returns:
        ax
    """
    t = per_window["t"]
    for name, marker in zip(MODELS, ("s", "o", "^")):
        if name in per_window:
            ax.plot(t, per_window[name], marker=marker, label=name)
    ax.set_xlabel("window t")
    ax.set_ylabel("held-out log-loss [nats]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return ax


# --------------------------------------------------------------------------------------
# Benchmark: baselines, k-step forecasts, bootstrap intervals, choices on a validation split
# --------------------------------------------------------------------------------------
#: Every model of the benchmark (scripts/carmen_benchmark.py), in report order.
ALL_MODELS = ("static", "octomap", "forgetting", "imac", "fremen", "independent", "grf")

#: Scores of :func:`bootstrap_scores`; for each, whether larger is better.
METRICS = {"auc": True, "logloss": False, "brier": False}


def emission_log_odds(evidence, state: dict | None) -> torch.Tensor:
    """The per-step log-odds a fitted emission model gives the filter: L for the paper's, else
    ``h log(q_o / q_f) + m log((1 - q_o) / (1 - q_f))`` with the fitted hit rates (one class).

    Args:
        evidence: a :class:`torchmap.model.evidence.Evidence` (or a (T, H, W) log-odds tensor)
        state: ``DynamicMap.meta["emission"]`` (None or name "paper" -> the evidence's log-odds)
    Returns:
        (T, H, W) float64
    """
    L = evidence if isinstance(evidence, torch.Tensor) else evidence.log_odds
    if state is None or state.get("name", "paper") == "paper":
        return L
    q_o = torch.as_tensor(state["q_occ"], dtype=torch.float64)
    q_f = torch.as_tensor(state["q_free"], dtype=torch.float64)
    if q_o.numel() != 1:
        raise ValueError("emission_log_odds handles one emission class")
    w_hit = float(torch.log(q_o) - torch.log(q_f))
    w_pass = float(torch.log1p(-q_o) - torch.log1p(-q_f))
    return evidence.hits * w_hit + evidence.passes * w_pass


def hmm_horizon_predictions(L_filter: torch.Tensor, dm, predictor: str, horizons: int) -> dict[int, torch.Tensor]:
    """k-step predictions (k = 1..K) of a fitted chain map, plain or averaged with its static chain.

    ``"hmm"``: the forward filter through the steps ``<= t - k`` moved k steps by the chain
    (:func:`torchmap.model.forecast.hmm_forecasts`). ``"bma"``: the per-cell model average of
    :func:`predict_bma` with the static chain of the same emission (``sigmoid(sum L)``), the
    weights from the steps ``< t - k + 1``; the static chain predicts the same for every k.

    Args:
        L_filter: (T, H, W) the emission's log-odds (:func:`emission_log_odds`)
        dm: the fitted DynamicMap
        predictor: "hmm" or "bma"
        horizons: K >= 1
    Returns:
        {k: (T, H, W)}
    """
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    one = predict_hmm(L_filter, dm.logit_a11, dm.logit_a22, dm.rho)
    by_k = hmm_forecasts(one, dm.a11.to(torch.float64), dm.a22.to(torch.float64), horizons)
    if predictor == "hmm":
        return by_k
    p_st = predict_static(L_filter)
    st_k = persistence_forecasts(p_st, horizons)
    e_model = _log_one_step_evidence(one, L_filter)
    e_static = _log_one_step_evidence(p_st, L_filter)
    log_ratio = torch.cumsum(e_model - e_static, dim=0) - (e_model - e_static)  # steps < t
    w1 = torch.sigmoid(log_ratio)
    w_k = persistence_forecasts(w1, horizons)  # the weight known at t - k + 1
    return {k: w_k[k] * by_k[k] + (1.0 - w_k[k]) * st_k[k] for k in by_k}


def block_groups(shape: tuple[int, int], block: int) -> torch.Tensor:
    """(H, W) int64 index of the ``block`` x ``block``-cell square each cell falls in (spatial blocks)."""
    if int(block) != block or block < 1:
        raise ValueError(f"block must be a positive integer number of cells, got {block!r}")
    H, W = shape
    i = torch.arange(H)[:, None] // block
    j = torch.arange(W)[None, :] // block
    return i * ((W + block - 1) // block) + j


def _weighted_scores(p: torch.Tensor, y: torch.Tensor, w: torch.Tensor, eps: float, tie_group: torch.Tensor,
                     order: torch.Tensor, n_groups: int) -> dict[str, torch.Tensor]:
    """AUC, log-loss, Brier of one set of predictions under R weight vectors w (R, n)."""
    q = p.clamp(eps, 1.0 - eps)
    ll = -(y * torch.log(q) + (1.0 - y) * torch.log1p(-q))
    br = (q - y) ** 2
    tot = w.sum(1)
    out = {"logloss": (w * ll).sum(1) / tot, "brier": (w * br).sum(1) / tot}
    # Weighted Mann-Whitney: sum over tie groups of W_pos(g) (W_neg(< g) + W_neg(g) / 2).
    ws, ys = w[:, order], y[order]
    R = w.shape[0]
    pos = torch.zeros(R, n_groups, dtype=w.dtype).index_add_(1, tie_group, ws * ys)
    neg = torch.zeros(R, n_groups, dtype=w.dtype).index_add_(1, tie_group, ws * (1.0 - ys))
    below = torch.cumsum(neg, 1) - neg
    num = (pos * (below + 0.5 * neg)).sum(1)
    den = pos.sum(1) * neg.sum(1)
    out["auc"] = torch.where(den > 0, num / den.clamp_min(1e-300), torch.full_like(num, float("nan")))
    return out


def bootstrap_scores(
    preds: dict[str, torch.Tensor],
    labels: torch.Tensor,
    groups: torch.Tensor,
    *,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    eps: float = 1e-6,
    batch: int = 50,
) -> dict:
    """Paired block-bootstrap intervals of AUC, log-loss and Brier, and of every pairwise difference.

    The scored (cell, step) pairs fall into G groups (spatial blocks, or steps); a bootstrap
    replicate draws G groups with replacement (each group's multiplicity ~ Multinomial(G, 1/G))
    and weighs every pair by its group's multiplicity. All models are scored on the same
    replicate (paired), so the interval of a difference accounts for their correlation.
    Intervals are percentile intervals at ``level``. A model's win on a score is marked by
    :func:`bootstrap_winner` only where the interval of its difference to every other model
    excludes 0.

    Args:
        preds: {model: (n,) predicted probabilities of the n scored pairs}
        labels: (n,) 0 / 1
        groups: (n,) int64 group of each pair (any integers)
        n_boot: replicates
        level: interval level in (0, 1)
        seed: seed of the replicate draws (torch.Generator)
        eps: clipping of the predictions (log-loss, Brier; the AUC is taken unclipped)
        batch: replicates per batch (memory: batch x n per model)
    Returns:
        dict: ``"scores"`` {model: {metric: {"value", "lo", "hi", "se"}}} (value = the full
        sample's score), ``"diff"`` {"a|b": {metric: {"value", "lo", "hi"}}} (a minus b),
        ``"n_groups"``, ``"n_boot"``, ``"level"``, ``"seed"``
    """
    names = list(preds)
    y = torch.as_tensor(labels).reshape(-1).to(torch.float64)
    g = torch.as_tensor(groups).reshape(-1)
    n = y.numel()
    for m in names:
        if torch.as_tensor(preds[m]).numel() != n:
            raise ValueError(f"preds[{m!r}] must have {n} entries, got {torch.as_tensor(preds[m]).numel()}")
    if g.numel() != n:
        raise ValueError(f"groups must have {n} entries, got {g.numel()}")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if int(n_boot) != n_boot or n_boot < 10:
        raise ValueError(f"n_boot must be an integer >= 10, got {n_boot!r}")
    _, gidx = torch.unique(g, return_inverse=True)
    G = int(gidx.max()) + 1 if n else 0
    P = {m: torch.as_tensor(preds[m], dtype=torch.float64).reshape(-1) for m in names}
    ties = {}
    for m in names:
        sorted_s, order = torch.sort(P[m])
        _, tg = torch.unique_consecutive(sorted_s, return_inverse=True)
        ties[m] = (order, tg, int(tg.max()) + 1 if n else 0)
    gen = torch.Generator().manual_seed(int(seed))
    reps = {m: {k: [] for k in METRICS} for m in names}
    done = 0
    while done < n_boot:
        r = min(batch, n_boot - done)
        draw = torch.randint(0, G, (r, G), generator=gen)
        mult = torch.zeros(r, G, dtype=torch.float64).scatter_add_(1, draw, torch.ones(r, G, dtype=torch.float64))
        w = mult[:, gidx]  # (r, n)
        for m in names:
            order, tg, ng = ties[m]
            sc = _weighted_scores(P[m], y, w, eps, tg, order, ng)
            for k in METRICS:
                reps[m][k].append(sc[k])
        done += r
    reps = {m: {k: torch.cat(v) for k, v in d.items()} for m, d in reps.items()}
    a = (1.0 - level) / 2.0
    full = {m: score_predictions(P[m], y, eps=eps) for m in names}

    def interval(x: torch.Tensor) -> tuple[float, float]:
        x = x[torch.isfinite(x)]
        if x.numel() == 0:
            return float("nan"), float("nan")
        return float(torch.quantile(x, a)), float(torch.quantile(x, 1.0 - a))

    scores = {}
    for m in names:
        scores[m] = {}
        for k in METRICS:
            lo, hi = interval(reps[m][k])
            scores[m][k] = {"value": full[m][k], "lo": lo, "hi": hi, "se": float(reps[m][k].std())}
    diff = {}
    for i, ma in enumerate(names):
        for mb in names[i + 1 :]:
            d = {}
            for k in METRICS:
                lo, hi = interval(reps[ma][k] - reps[mb][k])
                d[k] = {"value": full[ma][k] - full[mb][k], "lo": lo, "hi": hi}
            diff[f"{ma}|{mb}"] = d
    return {"scores": scores, "diff": diff, "n_groups": G, "n_boot": int(n_boot), "level": level, "seed": int(seed)}


def bootstrap_winner(boot: dict, metric: str) -> str | None:
    """The model whose score beats every other's with the difference's interval excluding 0, or None."""
    better_high = METRICS[metric]
    names = list(boot["scores"])
    vals = {m: boot["scores"][m][metric]["value"] for m in names}
    best = max(names, key=lambda m: vals[m] if better_high else -vals[m])
    for m in names:
        if m == best:
            continue
        key, sign = (f"{best}|{m}", 1.0) if f"{best}|{m}" in boot["diff"] else (f"{m}|{best}", -1.0)
        d = boot["diff"][key][metric]
        lo, hi = sorted((sign * d["lo"], sign * d["hi"]))
        if better_high and not lo > 0:
            return None
        if not better_high and not hi < 0:
            return None
    return best


def labelled_pairs(L: torch.Tensor, steps: list[int], threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask (len(steps), H, W) of the confident observations of the given steps and their labels."""
    mask = L[steps].abs() > threshold
    return mask, (L[steps] > 0)[mask]
