"""One-step-ahead (and k-step) occupancy predictions of every window from its past.

* :func:`predict_static`: the classical occupancy grid of all earlier windows, ``sigmoid(sum_{s<t} L_s)``;
* :func:`predict_hmm`: a fitted map's forward filter through windows ``0 .. t-1`` and one transition;
* :func:`predict_bma`: per-cell Bayesian model averaging of the fitted HMM with the static grid
  (itself an HMM with identity transitions), weighted by each model's one-step evidence;
* :func:`hmm_horizon_predictions`: k-step predictions, k = 1..K (:mod:`torchmap.model.forecast`);
* :func:`emission_log_odds`: the per-step log-odds a fitted emission model gives the filter.

The forward filter is :func:`torchmap.model.hmm.forward_filter`. Only windows before t enter the
prediction of window t.
"""

from __future__ import annotations

import torch

from torchmap.model.forecast import hmm_forecasts, persistence_forecasts
from torchmap.model.hmm import forward_filter, log_emission_from_log_odds, log_transition_from_logits

__all__ = [
    "check_log_odds",
    "PREDICTORS",
    "predict_static",
    "predict_hmm",
    "predict_bma",
    "emission_log_odds",
    "hmm_horizon_predictions",
    "hmm_predictor_set",
]


#: How the HMM models predict: the plain one-step filter or its average with the static grid.
PREDICTORS = ("hmm", "bma")


def check_log_odds(log_odds) -> torch.Tensor:
    """``log_odds`` as a float (T, H, W) tensor, checked finite (0 marks an unobserved cell)."""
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
    L = check_log_odds(log_odds)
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
    L = check_log_odds(log_odds)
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
    L = check_log_odds(log_odds)
    if p_model.shape != L.shape or p_static.shape != L.shape:
        raise ValueError(f"p_model and p_static must be {tuple(L.shape)}, got {tuple(p_model.shape)}, {tuple(p_static.shape)}")
    e_model = _log_one_step_evidence(p_model, L)
    e_static = _log_one_step_evidence(p_static, L)
    log_ratio = torch.cumsum(e_model - e_static, dim=0) - (e_model - e_static)  # windows s < t only
    w = torch.sigmoid(log_ratio)
    return w * p_model + (1.0 - w) * p_static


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
    return hmm_predictor_set(L_filter, dm, (predictor,), horizons)[predictor]


def hmm_predictor_set(L_filter: torch.Tensor, dm, predictors, horizons: int) -> dict[str, dict[int, torch.Tensor]]:
    """:func:`hmm_horizon_predictions` of several predictors from one forward filter.

    Args:
        L_filter, dm, horizons: as :func:`hmm_horizon_predictions`
        predictors: names from ``PREDICTORS``
    Returns:
        {predictor: {k: (T, H, W)}}
    """
    predictors = tuple(predictors)
    for predictor in predictors:
        if predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    one = predict_hmm(L_filter, dm.logit_a11, dm.logit_a22, dm.rho)
    by_k = hmm_forecasts(one, dm.a11.to(torch.float64), dm.a22.to(torch.float64), horizons)
    out = {}
    if "hmm" in predictors:
        out["hmm"] = by_k
    if "bma" in predictors:
        p_st = predict_static(L_filter)
        st_k = persistence_forecasts(p_st, horizons)
        e_model = _log_one_step_evidence(one, L_filter)
        e_static = _log_one_step_evidence(p_st, L_filter)
        log_ratio = torch.cumsum(e_model - e_static, dim=0) - (e_model - e_static)  # steps < t
        w1 = torch.sigmoid(log_ratio)
        w_k = persistence_forecasts(w1, horizons)  # the weight known at t - k + 1
        out["bma"] = {k: w_k[k] * by_k[k] + (1.0 - w_k[k]) * st_k[k] for k in by_k}
    return {predictor: out[predictor] for predictor in predictors}
