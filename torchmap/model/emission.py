"""Observation models: how the evidence of one step depends on a cell's state (paper Sec. 3.2).

An emission model turns a cell's per-step evidence into log p(y_t | m_t = s) for the two
states (0 = occupied, 1 = free), the (n, T, 2) tensor the forward-backward recursions take.

- :class:`FixedLogOdds` is the paper's: one log-odds number L per step from its fixed
  inverse sensor model, used as the normalised pair (log sigmoid(L), log sigmoid(-L))
  (eqs 26-31); L = 0 leaves the posterior unchanged. Nothing is learned.
- :class:`LearnedHitRate` (ours) models each reading that reached the cell in step t as a
  Bernoulli trial "its obstacle was attributed here" (a hit) or "it went on" (a pass), with
  a hit probability q_s that depends on the state s and on the cell's emission class k:

      log p(h, m | s) = h log q_{k,s} + m log(1 - q_{k,s})        (h hits, m passes)

  The q are shared by all cells of a class, so the thousands of cells that share them
  identify them, and they are estimated in the same objective as the chains: each EM /
  block step sets them to their MAP value under a Beta prior given the state posteriors,

      q_{k,s} = (sum_{c in k, t} gamma_s(c, t) h + a_s - 1) / (sum gamma_s (h + m) + a_s + b_s - 2),

  which cannot decrease the log posterior (it is an exact M-step). Its log-odds per step,
  h log(q_o / q_f) + m log((1 - q_o) / (1 - q_f)), is the paper's L with learned weights per
  hit and per pass: a pass no longer cancels a hit five times over when passes are what pose
  and range noise produce at a real surface. The paper's values correspond to q_o = 0.992,
  q_f = 0.00199 (:func:`paper_hit_rates`).

Both share one interface (:class:`Emission`): ``log_emission()`` at the current parameters,
``scaled()`` (the same emissions as :class:`torchmap.model.hmm.ScaledEmission`, the compiled
E-step's compact input, built without the (n, T, 2) pairs), ``update(gamma_occ)`` (the
closed-form M-step; a no-op for the fixed model), ``log_prior()``
(the emission parameters' prior term of the log posterior) and ``state()`` for checkpoints.
A learned model also exposes its parameters as one tensor, ``get_rates()`` / ``set_rates(q)``
(the "em" solver's SQUAREM acceleration extrapolates them; ``update(..., record=False)`` and
``set_rates(..., record=False)`` leave the rate history alone for such trial steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch

from torchmap.model import hmm

__all__ = ["Emission", "FixedLogOdds", "LearnedHitRate", "paper_hit_rates", "EMISSIONS", "PaperLogOdds",
           "LearnedRates", "emission_spec"]

#: Starting hit rates (q_occ, q_free) of the learned models (ours).
DEFAULT_INIT_RATES = (0.5, 0.01)
#: The flat Beta (a, b) prior of a hit rate.
FLAT_BETA = (1.0, 1.0)


@runtime_checkable
class Emission(Protocol):
    """What a solver needs from an observation model over n cells and T steps."""

    #: True when ``update`` changes the model (the solvers then need full gamma).
    learned: bool

    def log_emission(self) -> torch.Tensor:
        """(n, T, 2) log p(y_t | s) (or a normalised version with the same ratios)."""
        ...

    def scaled(self) -> hmm.ScaledEmission:
        """The emissions at the current parameters as :class:`torchmap.model.hmm.ScaledEmission`."""
        ...

    def update(self, gamma_occ: torch.Tensor) -> None:
        """M-step of the emission parameters given (n, T) posteriors p(m_t = occupied | y)."""
        ...

    def log_prior(self) -> torch.Tensor:
        """0-d log prior density of the emission parameters (0 for a fixed model)."""
        ...

    def state(self) -> dict:
        """JSON-able parameters (for the report and checkpoints)."""
        ...


def _scaled_by_blocks(n: int, T: int, like: torch.Tensor, part) -> hmm.ScaledEmission:
    """(n, T) scaled emissions assembled from ``part(i, j)`` = the ScaledEmission of rows i:j.

    Blocks of ``hmm._SCALE_BLOCK`` rows, so no (n, T) temporary other than the result exists.
    """
    ratio = torch.empty((n, T), dtype=like.dtype, device=like.device)
    scale = torch.empty((n,), dtype=like.dtype, device=like.device)
    for i in range(0, n, hmm._SCALE_BLOCK):
        j = min(n, i + hmm._SCALE_BLOCK)
        block = part(i, j)
        ratio[i:j], scale[i:j] = block.ratio, block.log_scale
    return hmm.ScaledEmission(ratio, scale)


class FixedLogOdds:
    """The paper's emission: normalised pairs from per-step log-odds (eqs 26-31).

    Args:
        log_odds: (n, T) per-step log-odds of the cells, 0 = not observed; or, with ``cells``,
            (T, N) log-odds of a whole grid of which the model's n cells are ``cells``
        cells: (n,) int64 column indices into a (T, N) ``log_odds``, or None. The columns
            are gathered on demand, block by block, so a fit that only needs :meth:`scaled`
            never holds an (n, T) copy of the evidence.
    """

    learned = False

    def __init__(self, log_odds: torch.Tensor, cells: torch.Tensor | None = None) -> None:
        L = torch.as_tensor(log_odds)
        if not torch.is_floating_point(L):
            L = L.to(torch.get_default_dtype())
        if L.ndim != 2:
            raise ValueError(f"log_odds must be 2-D ((n, T), or (T, N) with cells), got {tuple(L.shape)}")
        if cells is not None:
            cells = torch.as_tensor(cells, device=L.device).to(torch.int64)
            if cells.ndim != 1 or (cells.numel() and (int(cells.min()) < 0 or int(cells.max()) >= L.shape[1])):
                raise ValueError(f"cells must be (n,) indices into the {L.shape[1]} columns of log_odds")
        self._source, self._cells = L, cells
        # Both forms are built on first use: a fit with the compiled E-step never needs the
        # (n, T, 2) pairs (twice the log-odds' memory).
        self._log_odds: torch.Tensor | None = None if cells is not None else L
        self._log_emission: torch.Tensor | None = None
        self._scaled: hmm.ScaledEmission | None = None

    @property
    def log_odds(self) -> torch.Tensor:
        """(n, T) log-odds of the model's cells (gathered and kept on first access)."""
        if self._log_odds is None:
            self._log_odds = self._source[:, self._cells].T
        return self._log_odds

    def log_emission(self) -> torch.Tensor:
        if self._log_emission is None:
            self._log_emission = hmm.log_emission_from_log_odds(self.log_odds)  # (n, T, 2)
        return self._log_emission

    def scaled(self) -> hmm.ScaledEmission:
        if self._scaled is None:
            if self._log_odds is not None:
                self._scaled = hmm.scale_log_odds(self._log_odds)
            else:  # block by block from the source's columns
                src, cells = self._source, self._cells
                self._scaled = _scaled_by_blocks(cells.numel(), src.shape[0], src,
                                                 lambda i, j: hmm.scale_log_odds(src[:, cells[i:j]].T))
        return self._scaled

    def update(self, gamma_occ: torch.Tensor) -> None:
        return None

    def log_prior(self) -> torch.Tensor:
        return torch.zeros((), dtype=self._source.dtype, device=self._source.device)

    def state(self) -> dict:
        return {"name": "paper"}

    def load_state(self, state: dict) -> None:
        return None


def paper_hit_rates(p_occ_hit: float = 0.998, p_free_hit: float = 0.002, p_occ_pass: float = 0.008,
                    p_free_pass: float = 0.992) -> tuple[float, float]:
    """The hit rates (q_occ, q_free) whose per-hit and per-pass log-odds are the paper's.

    Solves q_o / q_f = p_occ_hit / p_free_hit and (1 - q_o) / (1 - q_f) = p_occ_pass / p_free_pass.

    Returns:
        (q_occ, q_free); (0.991952, 0.001988) for the paper's model.
    """
    r_hit = p_occ_hit / p_free_hit
    r_pass = p_occ_pass / p_free_pass
    if not (r_hit > 1.0 > r_pass):
        raise ValueError("the model must make a hit favour occupied and a pass favour free")
    q_free = (1.0 - r_pass) / (r_hit - r_pass)
    return r_hit * q_free, q_free


class LearnedHitRate:
    """Bernoulli hit/pass emission with hit rates learned per (emission class, state).

    Args:
        hits: (n, T) pose-weighted hit counts >= 0 of the n cells
        passes: (n, T) pose-weighted pass counts >= 0
        classes: (n,) int64 emission class of each cell in [0, n_classes), or None (one class)
        n_classes: number of classes (default: classes.max() + 1)
        init: (q_occ, q_free) starting values, 0 < q_free < q_occ < 1
        prior_occ: Beta (a, b) prior of q_occ; a = b = 1 is flat
        prior_free: Beta (a, b) prior of q_free
        fixed: do not learn (keep ``init``): the ablation "hit/pass counts, fixed rates"
    Raises:
        ValueError: shapes that disagree, negative or non-finite counts, bad rates or priors.
    """

    def __init__(
        self,
        hits: torch.Tensor,
        passes: torch.Tensor,
        classes: torch.Tensor | None = None,
        *,
        n_classes: int | None = None,
        init: tuple[float, float] = DEFAULT_INIT_RATES,
        prior_occ: tuple[float, float] = FLAT_BETA,
        prior_free: tuple[float, float] = FLAT_BETA,
        fixed: bool = False,
    ) -> None:
        h = torch.as_tensor(hits)
        m = torch.as_tensor(passes)
        if h.ndim != 2 or h.shape != m.shape:
            raise ValueError(f"hits and passes must both be (n, T), got {tuple(h.shape)} and {tuple(m.shape)}")
        if not (bool(torch.isfinite(h).all()) and bool(torch.isfinite(m).all())):
            raise ValueError("hits and passes must be finite")
        if bool((h < 0).any()) or bool((m < 0).any()):
            raise ValueError("hits and passes must be counts >= 0")
        n = h.shape[0]
        if classes is None:
            classes = torch.zeros(n, dtype=torch.int64, device=h.device)
        classes = torch.as_tensor(classes, device=h.device).to(torch.int64)
        if classes.shape != (n,):
            raise ValueError(f"classes must be (n,) = ({n},), got {tuple(classes.shape)}")
        k = int(classes.max()) + 1 if n else 1
        n_classes = k if n_classes is None else int(n_classes)
        if n and (int(classes.min()) < 0 or k > n_classes):
            raise ValueError(f"classes must lie in [0, {n_classes})")
        q_occ, q_free = (float(v) for v in init)
        if not (0.0 < q_free < q_occ < 1.0):
            raise ValueError(f"init must satisfy 0 < q_free < q_occ < 1, got {init!r}")
        for name, (a, b) in (("prior_occ", prior_occ), ("prior_free", prior_free)):
            if not (a >= 1.0 and b >= 1.0 and math.isfinite(a) and math.isfinite(b)):
                raise ValueError(f"{name} must be Beta parameters (a, b) >= 1 (a mode exists), got {(a, b)!r}")
        self.hits, self.passes, self.classes, self.n_classes = h, m, classes, n_classes
        self.prior = torch.tensor([prior_occ, prior_free], dtype=h.dtype, device=h.device)  # (2 states, [a, b])
        self.q = torch.tensor([[q_occ, q_free]] * n_classes, dtype=h.dtype, device=h.device)  # (K, 2)
        self.learned = not fixed
        self.history: list[list[list[float]]] = [self.q.tolist()]
        self._scaled_cache: tuple[torch.Tensor, hmm.ScaledEmission] | None = None  # (rates, scaled()) at them

    def log_emission(self) -> torch.Tensor:
        q = self.q[self.classes]  # (n, 2)
        return self.hits[..., None] * torch.log(q)[:, None, :] + self.passes[..., None] * torch.log1p(-q)[:, None, :]

    def scaled(self) -> hmm.ScaledEmission:
        """The current emissions as :class:`torchmap.model.hmm.ScaledEmission`, block by block.

        L = h log(q_o / q_f) + m log((1 - q_o) / (1 - q_f)) and e_free = h log q_f + m log(1 - q_f)
        per step; cached until the rates change.
        """
        cached = self._scaled_cache
        if cached is not None and torch.equal(cached[0], self.q):
            return cached[1]
        lq, l1q = torch.log(self.q), torch.log1p(-self.q)  # (K, 2)
        w_hit = (lq[:, 0] - lq[:, 1])[self.classes][:, None]  # (n, 1)
        w_pass = (l1q[:, 0] - l1q[:, 1])[self.classes][:, None]
        f_hit, f_pass = lq[self.classes, 1][:, None], l1q[self.classes, 1][:, None]
        h, m = self.hits, self.passes

        def part(i: int, j: int) -> hmm.ScaledEmission:
            return hmm.scale_log_odds(h[i:j] * w_hit[i:j] + m[i:j] * w_pass[i:j], h[i:j] * f_hit[i:j] + m[i:j] * f_pass[i:j])

        out = _scaled_by_blocks(h.shape[0], h.shape[1], h, part)
        self._scaled_cache = (self.q.clone(), out)
        return out

    def update(self, gamma_occ: torch.Tensor, *, record: bool = True) -> None:
        """Closed-form M-step; ``record=False``: do not append the new rates to ``history``."""
        if not self.learned:
            return
        g = torch.stack([gamma_occ, 1.0 - gamma_occ], dim=-1)  # (n, T, 2)
        gh = (g * self.hits[..., None]).sum(dim=1)  # (n, 2)
        gn = (g * (self.hits + self.passes)[..., None]).sum(dim=1)
        K = self.n_classes
        num = torch.zeros(K, 2, dtype=gh.dtype, device=gh.device).index_add_(0, self.classes, gh)
        den = torch.zeros(K, 2, dtype=gh.dtype, device=gh.device).index_add_(0, self.classes, gn)
        a, b = self.prior[:, 0], self.prior[:, 1]
        num = num + (a - 1.0)
        den = den + (a + b - 2.0)
        # A class with no reading and a flat prior has no information: keep its rates.
        q_new = torch.where(den > 0, num / den.clamp_min(1e-300), self.q)
        self.q = q_new.clamp(1e-9, 1.0 - 1e-9)
        if record:
            self.history.append(self.q.tolist())

    def get_rates(self) -> torch.Tensor:
        """(K, 2) copy of the current rates [q_occ, q_free] per class."""
        return self.q.clone()

    def set_rates(self, q: torch.Tensor, *, record: bool = True) -> None:
        """Set the (K, 2) rates (clamped to [1e-9, 1 - 1e-9] as ``update``'s); ``record``: append to ``history``."""
        q = torch.as_tensor(q, dtype=self.q.dtype, device=self.q.device)
        if q.shape != self.q.shape:
            raise ValueError(f"rates must have shape {tuple(self.q.shape)}, got {tuple(q.shape)}")
        self.q = q.clamp(1e-9, 1.0 - 1e-9).contiguous()
        if record:
            self.history.append(self.q.tolist())

    def log_prior(self) -> torch.Tensor:
        a, b = self.prior[:, 0], self.prior[:, 1]
        # Beta densities up to their normalising constants (which do not depend on q).
        return ((a - 1.0) * torch.log(self.q) + (b - 1.0) * torch.log1p(-self.q)).sum()

    def state(self) -> dict:
        return {"name": "learned" if self.learned else "counts_fixed", "q_occ": self.q[:, 0].tolist(),
                "q_free": self.q[:, 1].tolist(), "n_classes": self.n_classes,
                "prior_occ": self.prior[0].tolist(), "prior_free": self.prior[1].tolist(),
                "history": [list(map(list, h)) for h in self.history]}  # a snapshot, not the live list

    def load_state(self, state: dict) -> None:
        """Set the rates from :meth:`state` (resume)."""
        q = torch.tensor([state["q_occ"], state["q_free"]], dtype=self.q.dtype, device=self.q.device).T
        if q.shape != self.q.shape:
            raise ValueError(f"emission state has {q.shape[0]} classes, the model {self.q.shape[0]}")
        self.q = q.contiguous()
        self.history = [list(map(list, x)) for x in state.get("history") or [self.q.tolist()]]


#: Names accepted by ``fit_map(..., emission=...)``.
EMISSIONS = ("paper", "learned", "counts_fixed")


# --------------------------------------------------------------------------------------
# Emission specs: what ``fit_map(emission=...)`` takes, built into a model over the observed cells
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PaperLogOdds:
    """The paper's emission (``"paper"``): the evidence's fixed log-odds (eqs 26-31), nothing learned."""

    name = "paper"
    needs_counts = False

    def build(self, log_odds: torch.Tensor, counts, obs_cells: torch.Tensor, grid, shared: bool = False) -> FixedLogOdds:
        """The model over the observed cells (rows in ``obs_cells`` order).

        Args:
            log_odds: (T, H, W) per-step log-odds; counts: unused (the fixed model reads L only)
            obs_cells: (n_obs,) int64 flat indices; grid: unused
            shared: ``log_odds`` is the caller's tensor (not a converted copy): the model then
                reads its columns block by block instead of copying the observed cells
        """
        T = log_odds.shape[0]
        if shared:
            return FixedLogOdds(log_odds.reshape(T, -1), cells=obs_cells)
        return FixedLogOdds(log_odds.reshape(T, -1)[:, obs_cells].T)  # a converted copy: keep only these cells


@dataclass(frozen=True)
class LearnedRates:
    """Hit/pass counts with hit rates per (emission class, state) (``"learned"``; ``fixed=True``:
    ``"counts_fixed"``, the rates held at ``init``). Needs evidence with hits and passes.

    Args:
        init: (q_occ, q_free) starting rates, 0 < q_free < q_occ < 1
        prior_occ, prior_free: Beta (a, b) priors of q_occ, q_free, a, b >= 1 ((1, 1) is flat)
        classes: (H, W) int64 emission class of every cell, or None (one class)
        fixed: hold the rates at ``init`` instead of learning them
    """

    init: tuple[float, float] = DEFAULT_INIT_RATES
    prior_occ: tuple[float, float] = FLAT_BETA
    prior_free: tuple[float, float] = FLAT_BETA
    classes: object = field(default=None, compare=False)  # a tensor: not compared
    fixed: bool = False
    needs_counts = True

    @property
    def name(self) -> str:
        return "counts_fixed" if self.fixed else "learned"

    def build(self, log_odds: torch.Tensor, counts, obs_cells: torch.Tensor, grid, shared: bool = False) -> LearnedHitRate:
        """The model over the observed cells (rows in ``obs_cells`` order); ``counts`` = (hits, passes), each (T, H, W)."""
        T = log_odds.shape[0]
        classes, n_classes = self.classes, None
        if classes is not None:
            classes = torch.as_tensor(classes).to(device=log_odds.device, dtype=torch.int64)
            if tuple(classes.shape) != tuple(grid.shape):
                raise ValueError(f"emission_options['classes'] must be an (H, W) = {grid.shape} int map, "
                                 f"got {tuple(classes.shape)}")
            n_classes = int(classes.max()) + 1
            classes = classes.reshape(-1)[obs_cells]
        hits, passes = (c.reshape(T, -1)[:, obs_cells].T for c in counts)
        rates = {k: tuple(float(v) for v in getattr(self, k)) for k in ("init", "prior_occ", "prior_free")}
        return LearnedHitRate(hits, passes, classes, n_classes=n_classes, fixed=self.fixed, **rates)


def emission_spec(emission="auto", options: dict | None = None, *, has_counts: bool = True):
    """The emission spec of ``fit_map(emission=..., emission_options=...)``.

    Args:
        emission: a spec (:class:`PaperLogOdds`, :class:`LearnedRates`) or a name: "paper",
            "learned", "counts_fixed", or "auto" ("learned" when ``has_counts``, else "paper")
        options: for a "learned" / "counts_fixed" name: the :class:`LearnedRates` fields
            ``classes``, ``init``, ``prior_occ``, ``prior_free``
        has_counts: whether the evidence carries hits and passes (resolves "auto")
    Raises:
        ValueError: an unknown name or option key, options for "paper" or given with a spec.
    """
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"emission_options must be None or a dict, got {type(options).__name__}")
    opts = dict(options or {})
    if isinstance(emission, (PaperLogOdds, LearnedRates)):
        if opts:
            raise ValueError(f"emission_options: give the settings in the {type(emission).__name__} spec, got {sorted(opts)}")
        return emission
    if not isinstance(emission, str) or emission not in EMISSIONS + ("auto",):
        raise ValueError(f"emission must be one of {EMISSIONS + ('auto',)} or an emission spec "
                         f"(PaperLogOdds, LearnedRates), got {emission!r}")
    if emission == "auto":
        emission = "learned" if has_counts else "paper"
    if emission == "paper":
        if opts:
            raise ValueError(f'emission_options: the "paper" emission takes none, got {sorted(opts)}')
        return PaperLogOdds()
    known = {"classes", "init", "prior_occ", "prior_free"}
    unknown = set(opts) - known
    if unknown:
        raise ValueError(f"emission_options: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    return LearnedRates(fixed=(emission == "counts_fixed"), **opts)
