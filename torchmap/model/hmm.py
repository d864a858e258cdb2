"""Two-state hidden Markov chains, one per cell, in log space (paper Section 3).

State 0 = occupied (the paper's s1), state 1 = free (s2). Every function is batched over any
leading dimensions (one chain per cell), works in float32 and float64, and is differentiable
by autograd. The only Python loop is over time.

Emissions are *normalised*: for cell c in loop t the grid builder gives one log-odds number
L = log p(y_t | occ) - log p(y_t | free), and the emission pair is
``(log sigmoid(L), log sigmoid(-L))`` (eqs 26-31). L = 0 (not observed) is the 0.5/0.5 pair,
which leaves the posterior unchanged, exactly as the paper's "emission = 1" (end of Sec. 3.2).
The normalising constants cancel in gamma and xi; ``log_likelihood`` is therefore the
likelihood of the normalised emissions, which differs from log p(O) by a constant that does
not depend on the chain's parameters, so it can be maximised in their place.

:class:`ScaledEmission` is the same emissions in the compact form the compiled E-step
(:mod:`torchmap.model.native`) reads: one signed likelihood ratio per cell-step and one log scale
per cell. A fit builds it once per emission model (:func:`scale_log_odds`,
:func:`scale_emission`, or the model's ``scaled()``) and passes it to :func:`log_likelihood`
and :func:`forward_backward` in place of the (..., T, 2) pairs.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from torchmap.model import native

__all__ = [
    "FBResult",
    "ScaledEmission",
    "scale_emission",
    "scale_log_odds",
    "forward_backward",
    "log_likelihood",
    "forward_filter",
    "leave_one_out",
    "log_emission_from_log_odds",
    "log_transition_from_logits",
    "baum_welch_update",
    "record_statistics",
]


class FBResult(NamedTuple):
    """Result of :func:`forward_backward`.

    Attributes:
        gamma: (..., T, 2) posterior state probabilities p(m_t = s | y_0..y_{T-1}) (eq 24/30);
            (..., 1, 2) holding only t = 0 when called with ``full_gamma=False``
        xi: (..., 2, 2) expected transition counts summed over the T - 1 transitions,
            xi[..., i, j] = sum_t p(m_t = i, m_{t+1} = j | y) (eq 25/31, summed over t)
        log_likelihood: (...) log p(y_0..y_{T-1}) of the given emissions
    """

    gamma: torch.Tensor
    xi: torch.Tensor
    log_likelihood: torch.Tensor


def log_emission_from_log_odds(log_odds: torch.Tensor) -> torch.Tensor:
    """Normalised log emissions from per-loop log-odds.

    Args:
        log_odds: (..., T) log p(y_t|occ) - log p(y_t|free); 0 = not observed in loop t
    Returns:
        (..., T, 2) with [..., 0] = log sigmoid(L) (occupied) and [..., 1] = log sigmoid(-L)
    """
    log_odds = torch.as_tensor(log_odds)
    if not torch.is_floating_point(log_odds):
        log_odds = log_odds.to(torch.get_default_dtype())
    return torch.stack([F.logsigmoid(log_odds), F.logsigmoid(-log_odds)], dim=-1)


class ScaledEmission(NamedTuple):
    """Emissions in the compact form the compiled E-step reads: one signed ratio per step.

    For cell n and step t with log emissions (e0, e1) = (occupied, free), only the ratio of
    the two enters gamma and xi; their larger one is a per-cell constant of the likelihood:

    - ``ratio[n, t] = exp(e1 - e0) >= +0`` where e0 >= e1 (occupied the likelier state; the
      emission pair is (1, ratio) times exp(e0)), ``-exp(e0 - e1) <= -0`` (sign bit set) where
      e0 < e1 (pair (-ratio, 1) times exp(e1)). An unobserved step is +1 (the pair (1, 1)).
    - ``log_scale[n] = sum_t max(e0, e1)``, added back to the log-likelihood.

    The same chain as the log-emission pairs, to round-off of the ratio (float64: exact to
    1e-16 relative; float32: 6e-8 relative per step, i.e. the likelihood of emissions that
    differ from the given ones by that much). Built once per emission and read at every
    E-step of a fit: 8 or 4 bytes per cell-step against 16 (or 32) for the pairs, and no
    ``exp`` per step. Made by :func:`scale_emission` or :func:`scale_log_odds`; accepted by
    :func:`forward_backward` and :func:`log_likelihood` in place of ``log_emission``
    (not differentiable with respect to the emission). The compiled pass runs in the
    precision of the transition matrices it is given (float32 ones: float32 messages with
    float64 sums).

    Attributes:
        ratio: (..., T) float32 or float64
        log_scale: (...) float64 (or the dtype of the emissions it came from)
    """

    ratio: torch.Tensor
    log_scale: torch.Tensor


#: Cells per block when scaling: the temporaries stay at a few (block, T) tensors.
_SCALE_BLOCK = 1 << 16


def scale_log_odds(log_odds: torch.Tensor, log_free: torch.Tensor | None = None, *,
                   dtype: torch.dtype | None = None) -> ScaledEmission:
    """Scaled emissions from per-step log-odds L = e0 - e1 (and optionally e1 itself).

    Args:
        log_odds: (..., T) L = log p(y_t | occ) - log p(y_t | free); 0 = not observed
        log_free: (..., T) e1 = log p(y_t | free), or None for the normalised pair
            (e0, e1) = (log sigmoid(L), log sigmoid(-L)) of :func:`log_emission_from_log_odds`
        dtype: the ratio's dtype (default: that of ``log_odds``); the log_scale keeps
            ``log_odds``'s dtype
    Returns:
        :class:`ScaledEmission` with ratio (..., T) and log_scale (...)
    Raises:
        ValueError: NaN in the inputs, or shapes that differ.
    """
    L = torch.as_tensor(log_odds)
    if not torch.is_floating_point(L):
        L = L.to(torch.get_default_dtype())
    if L.ndim < 1 or L.shape[-1] < 1:
        raise ValueError(f"log_odds must have shape (..., T) with T >= 1, got {tuple(L.shape)}")
    if log_free is not None and tuple(torch.as_tensor(log_free).shape) != tuple(L.shape):
        raise ValueError(f"log_free must have the shape of log_odds {tuple(L.shape)}, got {tuple(log_free.shape)}")
    rdtype = L.dtype if dtype is None else dtype
    batch, T = L.shape[:-1], L.shape[-1]
    # a 2-D input is read block by block as it is (a transposed view is not copied whole)
    Lf = L if L.ndim == 2 else L.reshape(-1, T)
    Ef = None if log_free is None else torch.as_tensor(log_free).to(L.dtype)
    Ef = None if Ef is None else (Ef if Ef.ndim == 2 else Ef.reshape(-1, T))
    ratio = torch.empty(Lf.shape, dtype=rdtype, device=L.device)
    scale = torch.empty(Lf.shape[0], dtype=L.dtype, device=L.device)
    for i in range(0, Lf.shape[0], _SCALE_BLOCK):
        x = Lf[i : i + _SCALE_BLOCK]
        if bool(torch.isnan(x).any()) or (Ef is not None and bool(torch.isnan(Ef[i : i + _SCALE_BLOCK]).any())):
            raise ValueError("log_odds (or log_free) contains NaN")
        q = torch.exp(-x.abs())  # the smaller pair member over the larger
        # -q, not -1 * q: a q that underflowed must keep its sign bit (-0.0 = "occupied impossible")
        ratio[i : i + _SCALE_BLOCK] = torch.where(x >= 0, q, -q).to(rdtype)
        if Ef is None:
            top = -F.softplus(-x.abs())  # max(log sigmoid(L), log sigmoid(-L))
        else:
            top = Ef[i : i + _SCALE_BLOCK] + x.clamp_min(0.0)  # max(e0, e1) = e1 + max(L, 0)
        scale[i : i + _SCALE_BLOCK] = top.sum(dim=-1)
    return ScaledEmission(ratio.reshape(*batch, T), scale.reshape(batch))


def scale_emission(log_emission: torch.Tensor, *, dtype: torch.dtype | None = None) -> ScaledEmission:
    """Scaled emissions of (..., T, 2) log-emission pairs (see :class:`ScaledEmission`).

    A state with log emission -inf gets ratio +0 (free impossible) or -0 (occupied impossible).

    Raises:
        ValueError: a wrong shape, NaN, or a step where both states are impossible.
    """
    le = torch.as_tensor(log_emission)
    if le.ndim < 2 or le.shape[-1] != 2:
        raise ValueError(f"log_emission must have shape (..., T, 2), got {tuple(le.shape)}")
    if _use_native(le) and le.numel() > 0:  # one pass of C; the same numbers as below
        try:
            ratio, scale = native.scale_pairs(le.reshape(-1, le.shape[-2], 2))
        except ValueError:
            ratio = None  # let the checks below say which
        if ratio is not None:
            out_dtype = le.dtype if dtype is None else dtype
            return ScaledEmission(ratio.to(out_dtype).reshape(le.shape[:-1]), scale.to(le.dtype).reshape(le.shape[:-2]))
    if bool(torch.isnan(le).any()):
        raise ValueError("log_emission contains NaN")
    e0, e1 = le[..., 0], le[..., 1]
    top = torch.maximum(e0, e1)
    if bool(torch.isneginf(top).any()):
        raise ValueError("log_emission has a step where both states are impossible (-inf, -inf)")
    q = torch.exp(torch.minimum(e0, e1) - top)
    ratio = torch.where(e0 >= e1, q, -q).to(le.dtype if dtype is None else dtype)
    return ScaledEmission(ratio, top.sum(dim=-1))


def log_transition_from_logits(logit_a11: torch.Tensor, logit_a22: torch.Tensor) -> torch.Tensor:
    """Log transition matrices from the logits of a11 and a22.

    Args:
        logit_a11: (...) log(a11 / (1 - a11)), a11 = p(occupied -> occupied)
        logit_a22: (...) log(a22 / (1 - a22)), a22 = p(free -> free)
    Returns:
        (..., 2, 2) log A with rows = from-state: [[log a11, log(1-a11)], [log(1-a22), log a22]]
    """
    l11, l22 = torch.broadcast_tensors(torch.as_tensor(logit_a11), torch.as_tensor(logit_a22))
    row0 = torch.stack([F.logsigmoid(l11), F.logsigmoid(-l11)], dim=-1)
    row1 = torch.stack([F.logsigmoid(-l22), F.logsigmoid(l22)], dim=-1)
    return torch.stack([row0, row1], dim=-2)


def _check(log_emission, log_transition, log_initial, *, nan: bool = True):
    """Shapes broadcast to one batch; ``nan=False`` leaves the NaN check to the caller (the
    compiled kernel finds NaN in the pass it makes anyway, without a pass of its own)."""
    log_emission = torch.as_tensor(log_emission)
    log_transition = torch.as_tensor(log_transition)
    log_initial = torch.as_tensor(log_initial)
    if log_emission.ndim < 2 or log_emission.shape[-1] != 2:
        raise ValueError(f"log_emission must have shape (..., T, 2), got {tuple(log_emission.shape)}")
    if log_emission.shape[-2] < 1:
        raise ValueError("log_emission must hold at least one time step (T >= 1)")
    if log_transition.ndim < 2 or log_transition.shape[-2:] != (2, 2):
        raise ValueError(f"log_transition must have shape (..., 2, 2), got {tuple(log_transition.shape)}")
    if log_initial.ndim < 1 or log_initial.shape[-1] != 2:
        raise ValueError(f"log_initial must have shape (..., 2), got {tuple(log_initial.shape)}")
    if nan and torch.isnan(log_emission).any():
        raise ValueError("log_emission contains NaN")
    batch = torch.broadcast_shapes(
        log_emission.shape[:-2], log_transition.shape[:-2], log_initial.shape[:-1]
    )
    T = log_emission.shape[-2]
    log_emission = log_emission.expand(*batch, T, 2)
    log_transition = log_transition.expand(*batch, 2, 2)
    log_initial = log_initial.expand(*batch, 2)
    return log_emission, log_transition, log_initial


def _split(log_emission, log_transition, log_initial):
    """Time-major emission columns and the four transition entries, as contiguous tensors.

    Two states make every logsumexp a single ``logaddexp`` of two terms; writing the
    recursions on (...)-shaped tensors instead of (..., 2, 2) blocks runs several times faster
    (fewer, larger, contiguous operations per time step).
    """
    e = log_emission.movedim(-2, 0)  # (T, ..., 2)
    e0, e1 = e[..., 0].contiguous(), e[..., 1].contiguous()  # (T, ...) occupied / free
    A = log_transition
    return e0, e1, A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1], log_initial[..., 0], log_initial[..., 1]


def _forward(log_emission, log_transition, log_initial):
    """Log forward messages alpha_t(j) = log p(y_0..y_t, m_t = j): two (T, ...) tensors."""
    e0, e1, A00, A01, A10, A11, p0, p1 = _split(log_emission, log_transition, log_initial)
    T = e0.shape[0]
    f0, f1 = [p0 + e0[0]], [p1 + e1[0]]
    for t in range(1, T):
        # alpha_t(j) = logsumexp_i alpha_{t-1}(i) + log A(i, j), then the emission of t (eq 21)
        a0, a1 = f0[-1], f1[-1]
        f0.append(torch.logaddexp(a0 + A00, a1 + A10) + e0[t])
        f1.append(torch.logaddexp(a0 + A01, a1 + A11) + e1[t])
    return torch.stack(f0), torch.stack(f1)


def _forward_backward(log_emission, log_transition, log_initial, full_gamma: bool):
    """The two passes; returns (gamma (..., T or 1, 2), xi (..., 2, 2), loglik (...))."""
    e0, e1, A00, A01, A10, A11, _, _ = _split(log_emission, log_transition, log_initial)
    f0, f1 = _forward(log_emission, log_transition, log_initial)  # (T, ...) each
    T = f0.shape[0]
    loglik = torch.logaddexp(f0[-1], f1[-1])  # (...)
    # Backward pass (eq 23) with gamma and xi accumulated on the fly; beta is never stored.
    b0 = torch.zeros_like(loglik)
    b1 = torch.zeros_like(loglik)
    x00 = torch.zeros_like(loglik)
    x01, x10, x11 = x00.clone(), x00.clone(), x00.clone()
    g_occ = [None] * T if full_gamma else None
    for t in range(T - 1, -1, -1):
        # Normalise per t rather than dividing by the likelihood: the same value in exact
        # arithmetic, but the two states then sum to one to the last ulp (so log(1 - gamma)
        # never meets a gamma that round-off pushed above 1).
        g0 = torch.sigmoid((f0[t] + b0) - (f1[t] + b1))  # gamma_occ(t)
        if full_gamma:
            g_occ[t] = g0
        if t == 0:
            break
        # log xi_{t-1}(i, j) = alpha_{t-1}(i) + log A(i,j) + e_t(j) + beta_t(j) - log L (eq 25)
        eb0, eb1 = e0[t] + b0, e1[t] + b1
        fa0, fa1 = f0[t - 1] - loglik, f1[t - 1] - loglik
        x00 = x00 + torch.exp(fa0 + A00 + eb0)
        x01 = x01 + torch.exp(fa0 + A01 + eb1)
        x10 = x10 + torch.exp(fa1 + A10 + eb0)
        x11 = x11 + torch.exp(fa1 + A11 + eb1)
        b0, b1 = torch.logaddexp(A00 + eb0, A01 + eb1), torch.logaddexp(A10 + eb0, A11 + eb1)
    if full_gamma:
        occ = torch.stack(g_occ, dim=-1)  # (..., T)
    else:
        occ = g0.unsqueeze(-1)  # (..., 1)
    gamma = torch.stack([occ, 1.0 - occ], dim=-1)
    xi = torch.stack([torch.stack([x00, x01], -1), torch.stack([x10, x11], -1)], -2)
    return gamma, xi, loglik


def _use_native(*tensors) -> bool:
    """The compiled kernel applies: CPU float32/float64, nothing to differentiate through."""
    if any(t.requires_grad for t in tensors) and torch.is_grad_enabled():
        return False
    if any(t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64) for t in tensors):
        return False

    return native.available()


def _fb(log_emission, log_transition, log_initial, full_gamma: bool):
    """(gamma, xi, loglik) of broadcast inputs: the compiled kernel where it applies, else torch."""
    if not _use_native(log_emission, log_transition, log_initial):
        if torch.isnan(log_emission).any():
            raise ValueError("log_emission contains NaN")
        return _forward_backward(log_emission, log_transition, log_initial, full_gamma)

    batch = log_emission.shape[:-2]
    T = log_emission.shape[-2]
    dtype = log_emission.dtype
    gam, xi, ll = native.forward_backward(log_emission.reshape(-1, T, 2), log_transition.to(dtype).reshape(-1, 2, 2),
                                          log_initial.to(dtype).reshape(-1, 2), full_gamma, both_states=True)
    gamma = gam.reshape(*batch, T, 2) if full_gamma else torch.stack([gam, 1.0 - gam], dim=-1).reshape(*batch, 1, 2)
    return gamma, xi.reshape(*batch, 2, 2), ll.reshape(batch)


def _check_scaled(emission: ScaledEmission, log_transition, log_initial):
    """Shapes of a scaled emission and the chain parameters, broadcast to one batch."""
    ratio, scale = torch.as_tensor(emission.ratio), torch.as_tensor(emission.log_scale)
    log_transition = torch.as_tensor(log_transition)
    log_initial = torch.as_tensor(log_initial)
    if ratio.ndim < 1 or ratio.shape[-1] < 1:
        raise ValueError(f"ScaledEmission.ratio must have shape (..., T) with T >= 1, got {tuple(ratio.shape)}")
    if tuple(scale.shape) != tuple(ratio.shape[:-1]):
        raise ValueError(f"ScaledEmission.log_scale must have shape {tuple(ratio.shape[:-1])}, got {tuple(scale.shape)}")
    if ratio.requires_grad:
        raise ValueError("a ScaledEmission is not differentiable; pass the log emissions to differentiate them")
    if log_transition.ndim < 2 or log_transition.shape[-2:] != (2, 2):
        raise ValueError(f"log_transition must have shape (..., 2, 2), got {tuple(log_transition.shape)}")
    if log_initial.ndim < 1 or log_initial.shape[-1] != 2:
        raise ValueError(f"log_initial must have shape (..., 2), got {tuple(log_initial.shape)}")
    batch = torch.broadcast_shapes(ratio.shape[:-1], log_transition.shape[:-2], log_initial.shape[:-1])
    T = ratio.shape[-1]
    return (ratio.expand(*batch, T), scale.expand(batch), log_transition.expand(*batch, 2, 2),
            log_initial.expand(*batch, 2))


def _fb_scaled(ratio, scale, log_transition, log_initial, full_gamma: bool):
    """(gamma, xi, loglik) of broadcast scaled inputs, in the transition's dtype."""
    batch, T = ratio.shape[:-1], ratio.shape[-1]
    dtype = log_transition.dtype
    if _use_native(ratio, log_transition, log_initial):
        gam, xi, ll = native.forward_backward_scaled(ratio.reshape(-1, T), log_transition.reshape(-1, 2, 2),
                                                     log_initial.to(dtype).reshape(-1, 2), full_gamma, both_states=True)
        xi, ll = xi.reshape(*batch, 2, 2), ll.reshape(batch)
        gamma = (gam.reshape(*batch, T, 2) if full_gamma
                 else torch.stack([gam, 1.0 - gam], dim=-1).reshape(*batch, 1, 2))
    else:  # the pairs (log q_occ, log q_free) of the ratio, through the torch recursions
        r = ratio.to(dtype)
        neg = torch.signbit(r)
        zero = torch.zeros((), dtype=dtype, device=r.device)
        le = torch.stack([torch.where(neg, torch.log(-r), zero), torch.where(neg, zero, torch.log(r))], dim=-1)
        gamma, xi, ll = _forward_backward(le, log_transition, log_initial.to(dtype), full_gamma)
    return gamma, xi, ll + scale.to(dtype)


class _ScaledLogLikelihood(torch.autograd.Function):
    """log p(y) of scaled emissions, with the gradient of :class:`_LogLikelihood` (no emission grad)."""

    @staticmethod
    def forward(ctx, ratio, scale, log_transition, log_initial):
        gamma, xi, loglik = _fb_scaled(ratio, scale, log_transition, log_initial, full_gamma=False)
        ctx.save_for_backward(gamma, xi)
        return loglik

    @staticmethod
    def backward(ctx, grad):
        gamma, xi = ctx.saved_tensors
        g_s = grad if ctx.needs_input_grad[1] else None
        g_a = grad[..., None, None] * xi if ctx.needs_input_grad[2] else None
        g_p = grad[..., None] * gamma[..., 0, :] if ctx.needs_input_grad[3] else None
        return None, g_s, g_a, g_p


class _LogLikelihood(torch.autograd.Function):
    """log p(y) with its exact gradient from one forward-backward pass.

    For log-space inputs, d log p / d log_emission[t, i] = gamma_i(t),
    d log p / d log_transition[i, j] = xi_ij and d log p / d log_initial[i] = gamma_i(0)
    (the path sum is a sum of exponentials of those entries). Using them avoids recording an
    autograd tape over T time steps: one backward costs one backward pass of the recursion.
    """

    @staticmethod
    def forward(ctx, log_emission, log_transition, log_initial):
        need_e = ctx.needs_input_grad[0]
        gamma, xi, loglik = _fb(log_emission, log_transition, log_initial, full_gamma=need_e)
        ctx.save_for_backward(gamma, xi)
        return loglik

    @staticmethod
    def backward(ctx, grad):
        gamma, xi = ctx.saved_tensors
        g_e = grad[..., None, None] * gamma if ctx.needs_input_grad[0] else None
        g_a = grad[..., None, None] * xi if ctx.needs_input_grad[1] else None
        g_p = grad[..., None] * gamma[..., 0, :] if ctx.needs_input_grad[2] else None
        return g_e, g_a, g_p


def log_likelihood(log_emission, log_transition, log_initial) -> torch.Tensor:
    """Log-likelihood of the emissions, differentiable with an exact, cheap gradient.

    The value is the forward algorithm's; the gradient comes from the posterior (gamma, xi)
    of one forward-backward pass (Fisher's identity), not from a tape over time steps.
    Double backward is not supported.

    Args:
        log_emission: (..., T, 2), or a :class:`ScaledEmission` (the compiled kernel's compact
            input; no gradient with respect to it); log_transition: (..., 2, 2) rows =
            from-state; log_initial: (..., 2) log rho
    Returns:
        (...) log p(y_0..y_{T-1})
    """
    if isinstance(log_emission, ScaledEmission):
        args = _check_scaled(log_emission, log_transition, log_initial)
        if not torch.is_grad_enabled() or not any(x.requires_grad for x in args):
            return _fb_scaled(*args, full_gamma=False)[2]
        return _ScaledLogLikelihood.apply(*args)
    log_emission, log_transition, log_initial = _check(log_emission, log_transition, log_initial)
    if not torch.is_grad_enabled() or not any(x.requires_grad for x in (log_emission, log_transition, log_initial)):
        f0, f1 = _forward(log_emission, log_transition, log_initial)
        return torch.logaddexp(f0[-1], f1[-1])
    # _check's expand() views are ordinary autograd ops: the (broadcast-shaped) gradients of
    # _LogLikelihood are summed back to each input's own shape by them.
    return _LogLikelihood.apply(log_emission, log_transition, log_initial)


def forward_filter(log_emission, log_transition, log_initial) -> torch.Tensor:
    """Filtered log posteriors log p(m_t | y_0..y_t), normalised per t.

    Returns:
        (..., T, 2)
    """
    log_emission, log_transition, log_initial = _check(log_emission, log_transition, log_initial)
    f0, f1 = _forward(log_emission, log_transition, log_initial)
    alpha = torch.stack([f0, f1], dim=-1).movedim(0, -2)  # (..., T, 2)
    return alpha - torch.logsumexp(alpha, dim=-1, keepdim=True)


def leave_one_out(log_emission, log_transition, log_initial) -> torch.Tensor:
    """Log posterior of each step's state given every *other* step's observation.

    ``p(m_t | y_0..y_{t-1}, y_{t+1}..y_{T-1})`` is proportional to the one-step prediction
    from the forward message of t - 1 (the initial distribution for t = 0) times the backward
    message of t (which already excludes y_t): the "cavity" distribution of step t. It is what
    the chain says about step t without that step's own evidence, e.g. to check or align the
    evidence of step t against the map without aligning it to itself.

    Args:
        log_emission: (..., T, 2); log_transition: (..., 2, 2) rows = from-state;
        log_initial: (..., 2)
    Returns:
        (..., T, 2) normalised log posteriors
    """
    log_emission, log_transition, log_initial = _check(log_emission, log_transition, log_initial)
    e0, e1, A00, A01, A10, A11, p0, p1 = _split(log_emission, log_transition, log_initial)
    f0, f1 = _forward(log_emission, log_transition, log_initial)  # (T, ...)
    T = f0.shape[0]
    b0, b1 = torch.zeros_like(f0[0]), torch.zeros_like(f0[0])
    out0, out1 = [None] * T, [None] * T
    for t in range(T - 1, -1, -1):
        if t == 0:
            c0, c1 = p0 + b0, p1 + b1
        else:
            c0 = torch.logaddexp(f0[t - 1] + A00, f1[t - 1] + A10) + b0
            c1 = torch.logaddexp(f0[t - 1] + A01, f1[t - 1] + A11) + b1
        norm = torch.logaddexp(c0, c1)
        out0[t], out1[t] = c0 - norm, c1 - norm
        eb0, eb1 = e0[t] + b0, e1[t] + b1
        b0, b1 = torch.logaddexp(A00 + eb0, A01 + eb1), torch.logaddexp(A10 + eb0, A11 + eb1)
    return torch.stack([torch.stack(out0, dim=-1), torch.stack(out1, dim=-1)], dim=-1)


def forward_backward(log_emission, log_transition, log_initial, *, full_gamma: bool = True) -> FBResult:
    """Posterior state probabilities and expected transition counts (E-step, eqs 20-31).

    Args:
        log_emission: (..., T, 2) log emission probabilities (normalised or not), or a
            :class:`ScaledEmission` of them (read by the kernel as it is; no autograd)
        log_transition: (..., 2, 2) log transition matrix, rows = from-state
        log_initial: (..., 2) log initial state probabilities rho
        full_gamma: return gamma for every t (True) or for t = 0 only (False, saves the
            (..., T, 2) output when only rho = gamma(0) is needed)
    Returns:
        FBResult(gamma, xi, log_likelihood); see its docstring for shapes. Differentiable
        by autograd (through the torch recursions) when an input requires grad; otherwise, on
        the CPU, the compiled kernel of :mod:`torchmap.model.native` computes the same quantities
        (scaled recursions in the input's precision, float64 sums; equal to round-off) when it
        is available.
    """
    if isinstance(log_emission, ScaledEmission):
        args = _check_scaled(log_emission, log_transition, log_initial)
        if torch.is_grad_enabled() and any(x.requires_grad for x in args):
            raise ValueError("forward_backward on a ScaledEmission does not record gradients; use log_likelihood")
        gamma, xi, loglik = _fb_scaled(*args, full_gamma)
        return FBResult(gamma=gamma, xi=xi, log_likelihood=loglik)
    log_emission, log_transition, log_initial = _check(log_emission, log_transition, log_initial, nan=False)
    gamma, xi, loglik = _fb(log_emission, log_transition, log_initial, full_gamma)  # _fb checks NaN
    return FBResult(gamma=gamma, xi=xi, log_likelihood=loglik)


def baum_welch_update(fb: FBResult) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closed-form per-cell M-step without prior (eqs 18-19 and 62).

    a_ii = xi_ii / (xi_i0 + xi_i1), where the row sum equals sum_{t=0}^{T-2} gamma_i(t);
    rho_1 = gamma_0(0). A row whose expected count is exactly zero (the state is never
    visited, which needs T = 1 or emissions that exclude it) has no information: 0.5.

    Returns:
        (a11 (...), a22 (...), rho1 (...)) probabilities; rho1 = p(m_0 = occupied)
    """
    xi = fb.xi
    row = xi.sum(dim=-1)  # (..., 2)
    safe = torch.where(row > 0, row, torch.ones_like(row))
    a11 = torch.where(row[..., 0] > 0, xi[..., 0, 0] / safe[..., 0], torch.full_like(safe[..., 0], 0.5))
    a22 = torch.where(row[..., 1] > 0, xi[..., 1, 1] / safe[..., 1], torch.full_like(safe[..., 1], 0.5))
    rho1 = fb.gamma[..., 0, 0]
    return a11, a22, rho1


def record_statistics(emission: ScaledEmission, logit_a11: torch.Tensor, logit_a22: torch.Tensor,
                      rho: torch.Tensor, seen: torch.Tensor, *, block: int = _SCALE_BLOCK) -> torch.Tensor:
    """What each chain's smoothed posterior says of its record (the classes' evidence).

    Args:
        emission: (n, T) scaled emissions of n cells
        logit_a11, logit_a22: (n,) transition logits
        rho: (n,) p(m_0 = occupied)
        seen: (n, T) bool, the steps in which each cell was observed
        block: cells per forward-backward call (memory: a few (block, T) tensors)
    Returns:
        (7, n) float64: expected observed steps spent occupied and free (sum of gamma over
        the observed steps), expected transition counts occ->occ, occ->free, free->occ,
        free->free (xi summed over all T - 1 transitions), and the number of observed steps
    """
    n = int(logit_a11.shape[0])
    out = torch.empty(7, n, dtype=torch.float64, device=logit_a11.device)
    f64 = torch.float64  # the statistics in float64 whatever the fit's precision
    rho = torch.as_tensor(rho).to(f64)
    log_init = torch.stack([torch.log(rho), torch.log1p(-rho)], dim=-1)  # (n, 2); -inf allowed
    log_a = log_transition_from_logits(logit_a11.to(f64), logit_a22.to(f64))  # (n, 2, 2)
    emission = ScaledEmission(emission.ratio.to(f64), emission.log_scale.to(f64))
    for i in range(0, n, block):
        j = min(n, i + block)
        part = ScaledEmission(emission.ratio[i:j], emission.log_scale[i:j])
        fb = forward_backward(part, log_a[i:j], log_init[i:j])
        g = fb.gamma[..., 0].to(torch.float64)  # (b, T) p(occupied)
        s = seen[i:j].to(torch.float64)
        out[0, i:j] = (g * s).sum(dim=1)
        out[1, i:j] = ((1.0 - g) * s).sum(dim=1)
        xi = fb.xi.to(torch.float64)
        out[2, i:j], out[3, i:j], out[4, i:j], out[5, i:j] = xi[:, 0, 0], xi[:, 0, 1], xi[:, 1, 0], xi[:, 1, 1]
        out[6, i:j] = s.sum(dim=1)
    return out

