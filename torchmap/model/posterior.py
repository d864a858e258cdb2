"""Per-step state posteriors of a fitted map on its evidence.

A :class:`~torchmap.model.dynmap.DynamicMap` holds each cell's chain (a11, a22, rho) and, in
``meta["emission"]``, the observation model it was fitted with. Run over the evidence again,
the chains give for every step t and cell c

- ``"smoothed"``: p(m_t = occupied | all steps) (gamma, eq 24),
- ``"leave_one_out"``: p(m_t = occupied | every step but t), what the map predicts for step t
  without that step's own evidence (used to align a loop's poses to the map, torchmap.poses.align,
  without aligning it to itself),
- ``"filtered"``: p(m_t = occupied | steps 0..t).

Unobserved cells have no chain evidence; they get their stationary occupancy (eq 6).
"""

from __future__ import annotations

import torch

from torchmap.model import hmm
from torchmap.model.dynmap import DynamicMap
from torchmap.model.emission import FixedLogOdds, LearnedHitRate
from torchmap.model.evidence import Evidence

__all__ = ["KINDS", "emission_for", "step_log_odds", "step_posteriors"]

KINDS = ("smoothed", "leave_one_out", "filtered")


def emission_for(dynmap: DynamicMap, evidence: Evidence, cells: torch.Tensor, dtype=torch.float64):
    """The map's fitted emission model over ``cells`` (flat indices) of ``evidence``."""
    state = dict(dynmap.meta.get("emission") or {"name": "paper"})
    T = evidence.T
    name = state.get("name", "paper")
    if name == "paper":
        return FixedLogOdds(evidence.log_odds.reshape(T, -1)[:, cells].T.to(dtype))
    if not evidence.has_counts:
        raise ValueError(f"the map was fitted with a {name!r} emission, which needs evidence with hits and passes")
    if int(state.get("n_classes", 1)) != 1:
        raise ValueError("maps fitted with several emission classes are not supported here yet")
    hits = evidence.hits.reshape(T, -1)[:, cells].T.to(dtype)
    passes = evidence.passes.reshape(T, -1)[:, cells].T.to(dtype)
    model = LearnedHitRate(hits, passes, fixed=True, init=(0.5, 0.01))
    model.load_state(state)
    return model


def step_posteriors(dynmap: DynamicMap, evidence: Evidence, kind: str = "smoothed") -> torch.Tensor:
    """(T, H, W) float64 p(m_t = occupied | ...) for every step and cell (module docstring).

    Raises:
        ValueError: an unknown ``kind``, or evidence on another grid.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if evidence.grid.shape != dynmap.shape:
        raise ValueError(f"evidence is on a {evidence.grid.shape} grid, the map on {dynmap.shape}")
    T = evidence.T
    obs = evidence.observed.reshape(-1).nonzero().squeeze(-1)
    out = dynmap.stationary().detach().cpu().to(torch.float64).reshape(1, -1).repeat(T, 1)
    if obs.numel() == 0:
        return out.reshape(T, *dynmap.shape)
    log_em = emission_for(dynmap, evidence, obs).log_emission()
    l11 = dynmap.logit_a11.detach().cpu().to(torch.float64).reshape(-1)[obs]
    l22 = dynmap.logit_a22.detach().cpu().to(torch.float64).reshape(-1)[obs]
    rho = dynmap.rho.detach().cpu().to(torch.float64).reshape(-1)[obs]
    log_a = hmm.log_transition_from_logits(l11, l22)
    log_init = torch.stack([torch.log(rho), torch.log1p(-rho)], dim=-1)
    if kind == "smoothed":
        post = hmm.forward_backward(log_em, log_a, log_init).gamma[..., 0]  # (n, T)
    elif kind == "leave_one_out":
        post = hmm.leave_one_out(log_em, log_a, log_init)[..., 0].exp()
    else:
        post = hmm.forward_filter(log_em, log_a, log_init)[..., 0].exp()
    out[:, obs] = post.T
    return out.reshape(T, *dynmap.shape)


def step_log_odds(dynmap: DynamicMap, evidence: Evidence) -> torch.Tensor:
    """(T, H, W) float64 log p(y_t | occupied) - log p(y_t | free) under the map's fitted
    emission: what each step's evidence says on its own (0 where the step saw nothing)."""
    T = evidence.T
    obs = evidence.observed.reshape(-1).nonzero().squeeze(-1)
    out = torch.zeros(T, evidence.grid.n_cells, dtype=torch.float64)
    if obs.numel():
        le = emission_for(dynmap, evidence, obs).log_emission()  # (n, T, 2)
        out[:, obs] = (le[..., 0] - le[..., 1]).T
    return out.reshape(T, *evidence.grid.shape)
