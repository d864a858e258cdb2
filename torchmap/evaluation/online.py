"""Held-out prediction online: every step predicted before it is fed, the parameters refitted as steps arrive.

:func:`predict_online` feeds the steps of a record in order into an
:class:`~torchmap.inference.online.OnlineMapper` and keeps, before each step t is fed, the
mapper's prediction of it: ``OnlineMapper.predict_next()`` (P(occupied at t | steps < t) under
the parameters of the last refit, which saw steps < t only) for k = 1, and
``OnlineMapper.forecast(k)`` taken before step ``t - k + 1`` is fed for the k-step forecast of t.
Unlike the batch protocol of :mod:`torchmap.evaluation.heldout` (parameters fitted once on the
training steps, then fixed), the parameters here go on learning from every step before the one
predicted, as they would on a robot; no prediction ever sees its own step or a later one.

With refits disabled (``refit_every=None``) the mapper filters with fixed parameters (its
``warm_start`` map, or the prior means), and the one-step predictions equal
:func:`torchmap.evaluation.predictors.predict_hmm` of the same parameters.
"""

from __future__ import annotations

import time

import torch

from torchmap.inference.online import OnlineMapper
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid

__all__ = ["predict_online"]


def predict_online(evidence, *, grid: Grid | None = None, horizons: int = 1, **mapper_kwargs) -> dict:
    """k-step predictions of every step of a record by an OnlineMapper fed the steps in order.

    Args:
        evidence: an :class:`~torchmap.model.evidence.Evidence` (T steps; its hits and passes are
            fed when it carries them), or a (T, H, W) float tensor of per-step log-odds (then
            ``grid`` is needed), T >= 1
        grid: the Grid of a log-odds tensor (an Evidence brings its own; if given, it must match)
        horizons: K >= 1, the forecast horizons k = 1..K returned
        **mapper_kwargs: :class:`~torchmap.inference.online.OnlineMapper`'s keywords (emission,
            prior, solver, refit_every, refit_iter, capacity, warm_start, fit_options, dtype)
    Returns:
        dict with
          ``"p"``: {k: (T, H, W)} P(occupied at step t | steps <= t - k) (k = 1: ``predict_next()``
          before step t is fed; k >= 2: ``forecast(k)`` before step t - k + 1 is fed; the steps
          s < k, which have no step t - k to start from, get ``rho`` moved s steps, as
          :func:`torchmap.model.forecast.hmm_forecasts` gives them),
          ``"step_seconds"``: (T,) list, wall-clock seconds of each step (its predictions, its
          update and the refit it triggered) [s],
          ``"refit_steps"``: the steps whose update triggered a refit,
          ``"mapper"``: the OnlineMapper after the last step.
    Raises:
        ValueError: a bad evidence, grid or horizon (naming it), or the mapper's own errors.
    """
    if int(horizons) != horizons or horizons < 1:
        raise ValueError(f"horizons must be an integer >= 1, got {horizons!r}")
    horizons = int(horizons)
    if isinstance(evidence, Evidence):
        if grid is not None and tuple(grid.shape) != tuple(evidence.grid.shape):
            raise ValueError(f"grid is {grid.shape}, the evidence's grid is {evidence.grid.shape}")
        grid = evidence.grid
        T = evidence.T
        step = lambda t: evidence.steps(slice(t, t + 1))  # noqa: E731
    else:
        L = torch.as_tensor(evidence)
        if L.ndim != 3 or not L.is_floating_point():
            raise ValueError(f"evidence must be an Evidence or a float (T, H, W) log-odds tensor, got "
                             f"{tuple(L.shape)} {L.dtype}")
        if not isinstance(grid, Grid) or tuple(grid.shape) != tuple(L.shape[1:]):
            raise ValueError(f"grid must be the Grid of the (T, H, W) = {tuple(L.shape)} log-odds, got {grid!r}")
        T = L.shape[0]
        step = lambda t: L[t]  # noqa: E731
    if T < 1:
        raise ValueError("evidence must hold at least one step")
    mapper = OnlineMapper(grid, **mapper_kwargs)
    H, W = grid.shape
    p = {k: torch.empty((T, H, W), dtype=mapper.dtype) for k in range(1, horizons + 1)}
    step_seconds, refit_steps = [], []
    for t in range(T):
        t0 = time.perf_counter()
        p[1][t] = mapper.predict_next()
        for k in range(2, horizons + 1):
            if not t:  # no step fed yet: steps 0..k-1 are rho moved s steps (the batch convention)
                for s in range(min(k, T)):
                    p[k][s] = mapper.forecast(s)
            elif t + k - 1 < T:  # after steps 0..t-1, k steps past the last one fed is step t - 1 + k
                p[k][t + k - 1] = mapper.forecast(k)
        if mapper.update(step(t)):
            refit_steps.append(t)
        step_seconds.append(time.perf_counter() - t0)
    return {"p": p, "step_seconds": step_seconds, "refit_steps": refit_steps, "mapper": mapper}
