"""Forecasts: a cell's occupancy probability k steps ahead from its filtered state.

A two-state chain (state 0 = occupied) with ``a11 = P(occ -> occ)``, ``a22 = P(free -> free)``
moves an occupancy probability p one step as ``p' = p a11 + (1 - p)(1 - a22)``, an affine map
with fixed point pi = (1 - a22) / (2 - a11 - a22) (the stationary occupancy, eq 6) and slope
lambda = a11 + a22 - 1 (the chain's second eigenvalue), so

    P(occupied at t + k | y_0..y_t) = pi + (p_t - pi) lambda^k,     p_t = p(m_t = occ | y_0..y_t),

which tends to pi as k grows, geometrically at rate |lambda| (with oscillation for lambda < 0, a
cell that tends to flip every step). For a11 = a22 = 1 (lambda = 1) the map is the identity.
IMAC's chains forecast the same way with a11 = 1 - lambda_exit, a22 = 1 - lambda_entry.

:func:`chain_forecast` applies it to any tensors, :func:`forecast_map` to a whole
:class:`~torchmap.model.dynmap.DynamicMap`, :func:`hmm_forecasts` to the held-out test: the prediction
of every step t from the steps ``<= t - k`` for k = 1..K (k = 1 is the one-step prediction of
:func:`torchmap.evaluation.heldout.predict_hmm`), and :func:`persistence_forecasts` to models without
dynamics (a static grid predicts the same for every k, from older evidence).
"""

from __future__ import annotations

import torch

__all__ = ["chain_forecast", "forecast_map", "hmm_forecasts", "persistence_forecasts"]


def chain_forecast(p_now: torch.Tensor, a11: torch.Tensor, a22: torch.Tensor, k: int) -> torch.Tensor:
    """P(occupied k steps ahead) from P(occupied now) by the closed form ``pi + (p - pi) lambda^k``.

    Args:
        p_now: (...) probability that the cell is occupied now (the filtered state)
        a11: (...) P(occupied -> occupied), broadcastable to ``p_now``
        a22: (...) P(free -> free)
        k: steps ahead, an integer >= 0 (0 returns ``p_now``)
    Returns:
        (...) float probabilities in [0, 1]
    Raises:
        ValueError: k not an integer >= 0, or probabilities outside [0, 1].
    """
    if int(k) != k or k < 0:
        raise ValueError(f"k must be an integer >= 0, got {k!r}")
    p = torch.as_tensor(p_now, dtype=torch.float64)
    a11 = torch.as_tensor(a11, dtype=torch.float64)
    a22 = torch.as_tensor(a22, dtype=torch.float64)
    for name, v in (("p_now", p), ("a11", a11), ("a22", a22)):
        if not bool(((v >= 0) & (v <= 1)).all()):
            raise ValueError(f"{name} must hold probabilities in [0, 1]")
    if k == 0:
        return p.clone()
    s1, s2 = 1.0 - a11, 1.0 - a22  # leave probabilities
    lam = a11 + a22 - 1.0
    denom = s1 + s2
    pi = torch.where(denom > 0, s2 / denom.clamp_min(1e-300), p)  # a11 = a22 = 1: every p is fixed
    out = pi + (p - pi) * lam ** int(k)
    return out.clamp(0.0, 1.0)


def forecast_map(dynmap, p_now: torch.Tensor, k: int) -> torch.Tensor:
    """The whole map's occupancy k steps ahead of a filtered state ``p_now`` (H, W).

    Args:
        dynmap: a :class:`torchmap.model.dynmap.DynamicMap`
        p_now: (H, W) P(occupied now) of every cell (e.g. the last forward-filter posterior)
        k: steps ahead >= 0
    Returns:
        (H, W) probabilities
    """
    p = torch.as_tensor(p_now, dtype=torch.float64)
    if tuple(p.shape) != tuple(dynmap.grid.shape):
        raise ValueError(f"p_now must be (H, W) = {dynmap.grid.shape}, got {tuple(p.shape)}")
    return chain_forecast(p, dynmap.a11.to(torch.float64), dynmap.a22.to(torch.float64), k)


def hmm_forecasts(one_step: torch.Tensor, a11: torch.Tensor, a22: torch.Tensor, horizons: int) -> dict[int, torch.Tensor]:
    """k-step predictions of every step from the one-step predictions of a chain, k = 1..K.

    ``one_step[s] = P(occ at s | steps < s)`` is the filtered state of step s - 1 moved one step;
    so the prediction of t from steps ``<= t - k`` is ``one_step[t - k + 1]`` moved k - 1 more steps.
    For t < k - 1 the forecast starts from ``one_step[0]`` (the initial distribution) and moves
    t steps.

    Args:
        one_step: (T, ...) one-step predictions
        a11, a22: (...) the chain's transition probabilities
        horizons: K >= 1
    Returns:
        {k: (T, ...)} for k = 1..K (k = 1 is ``one_step`` itself)
    """
    if int(horizons) != horizons or horizons < 1:
        raise ValueError(f"horizons must be an integer >= 1, got {horizons!r}")
    T = one_step.shape[0]
    out = {1: one_step}
    one_step = one_step.clamp(0.0, 1.0)  # exp(logsumexp) may round a hair above 1
    for k in range(2, int(horizons) + 1):
        p = torch.empty_like(one_step)
        for t in range(T):
            src = max(0, t - k + 1)
            p[t] = chain_forecast(one_step[src], a11, a22, t - src)
        out[k] = p
    return out


def persistence_forecasts(one_step: torch.Tensor, horizons: int, *, fill: float = 0.5) -> dict[int, torch.Tensor]:
    """k-step predictions of a model without dynamics: the one-step prediction made k - 1 steps earlier.

    Args:
        one_step: (T, ...) one-step predictions
        horizons: K >= 1
        fill: prediction of the first k - 1 steps (nothing seen yet)
    Returns:
        {k: (T, ...)}
    """
    if int(horizons) != horizons or horizons < 1:
        raise ValueError(f"horizons must be an integer >= 1, got {horizons!r}")
    out = {1: one_step}
    for k in range(2, int(horizons) + 1):
        p = torch.full_like(one_step, fill)
        p[k - 1 :] = one_step[: one_step.shape[0] - k + 1]
        out[k] = p
    return out
