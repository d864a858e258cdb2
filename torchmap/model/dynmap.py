"""The dynamic map: a field of two-state Markov chains on a grid, and what can be read off it.

Every cell holds a11 = P(occupied -> occupied) and a22 = P(free -> free) (state 0 = occupied,
1 = free), stored as logits l = log(a / (1 - a)) so that values near 0 and 1 keep their
precision. From them: the stationary occupancy probability (eq 6), the overall expected
duration at stationarity (eq 4), Table 2's classes, and GP prediction at any continuous point
(eqs 66-72). Maps are saved as ``.npz`` files without pickle.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.nn.functional import logsigmoid

from torchmap.io import atomic_savez
from torchmap.model.forecast import forecast_map
from torchmap.model.grid import Grid
from torchmap.model.thresholds import CLASS_RULES, ClassThresholds
from torchmap.prior.kernel import OUKernel, predict

__all__ = [
    "DynamicMap",
    "ClassThresholds",
    "classify_probabilities",
    "FREE",
    "OCCUPIED",
    "LOW_DYNAMIC",
    "HIGH_DYNAMIC",
    "UNKNOWN",
    "CLASS_NAMES",
    "FORMAT_VERSION",
    "CLASS_RULES",
    "STATE_COUNT_LAYERS",
    "box_probabilities",
    "classify_record",
]

# Table 2 label codes.
FREE, OCCUPIED, LOW_DYNAMIC, HIGH_DYNAMIC, UNKNOWN = 0, 1, 2, 3, 4
CLASS_NAMES = ("free", "occupied", "low dynamic", "high dynamic", "unknown")

#: Version of the ``.npz`` layout written by ``DynamicMap.save``; ``load`` refuses others.
FORMAT_VERSION = 1



def classify_probabilities(
    a11: torch.Tensor, a22: torch.Tensor, thresholds: ClassThresholds | None = None
) -> torch.Tensor:
    """Table 2 classification of transition probabilities (see ``ClassThresholds`` for the rules).

    Args:
        a11: (...) P(occupied -> occupied)
        a22: (...) P(free -> free), same shape as ``a11``
        thresholds: the rule thresholds; the paper's by default.
    Returns:
        (...) int64 codes: 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown.
    """
    t = ClassThresholds() if thresholds is None else thresholds
    if not isinstance(t, ClassThresholds):
        raise ValueError(f"thresholds must be a ClassThresholds, got {type(t).__name__}")
    a11 = torch.as_tensor(a11)
    a22 = torch.as_tensor(a22)
    if a11.shape != a22.shape:
        raise ValueError(f"a11 and a22 must have the same shape, got {tuple(a11.shape)} and {tuple(a22.shape)}")
    labels = torch.full(a11.shape, HIGH_DYNAMIC, dtype=torch.int64, device=a11.device)
    free = (a11 < t.free_a11_below) & (a22 > t.free_a22_above)
    occ = (a11 > t.occ_a11_above) & (a22 < t.occ_a22_below)
    ld = (a11 > t.ld_above) & (a22 > t.ld_above)
    unk = (a11 > t.unknown_low) & (a11 < t.unknown_high) & (a22 > t.unknown_low) & (a22 < t.unknown_high)
    # Assign in reverse order so that the first matching rule of Table 2 wins.
    labels[unk] = UNKNOWN
    labels[ld] = LOW_DYNAMIC
    labels[occ] = OCCUPIED
    labels[free] = FREE
    return labels


#: Layers of :attr:`DynamicMap.state_counts` (expected numbers over the fitted record).
STATE_COUNT_LAYERS = ("occupied_steps", "free_steps", "n_oo", "n_of", "n_fo", "n_ff", "observed_steps")


def _logit_beta_moments(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance of logit(x) for x ~ Beta(a, b): digamma(a) - digamma(b), trigamma(a) + trigamma(b)."""
    return torch.digamma(a) - torch.digamma(b), torch.polygamma(1, a) + torch.polygamma(1, b)


def _above(mean: torch.Tensor, var: torch.Tensor, p: float) -> torch.Tensor:
    """P(x > p) for logit(x) ~ N(mean, var) (var 0: a step)."""
    t = math.log(p) - math.log1p(-p) if 0.0 < p < 1.0 else (-math.inf if p <= 0 else math.inf)
    sd = var.clamp_min(0.0).sqrt()
    z = (mean - t) / sd.clamp_min(1e-300)
    step = (mean > t).to(mean.dtype)
    return torch.where(sd > 0, torch.special.ndtr(z), step)


def box_probabilities(mean: torch.Tensor, var: torch.Tensor, thresholds: ClassThresholds | None = None) -> torch.Tensor:
    """Posterior probability of each Table 2 class, from Gaussian beliefs about the two logits.

    The two logits are taken as independent, ``logit a11 ~ N(mean[0], var[0])`` and
    ``logit a22 ~ N(mean[1], var[1])``; the classes partition the (a11, a22) square in Table 2's
    order (free, occupied, low dynamic, unknown, the rest high dynamic) for the paper's
    thresholds, whose boxes do not overlap.

    Args:
        mean: (2, ...) logit means of a11, a22
        var: (2, ...) their variances (0 = a point value)
        thresholds: the boxes; the paper's by default
    Returns:
        (5, ...) probabilities of free, occupied, low dynamic, high dynamic, unknown (sum 1)
    """
    t = ClassThresholds() if thresholds is None else thresholds
    up11 = lambda p: _above(mean[0], var[0], p)  # noqa: E731
    up22 = lambda p: _above(mean[1], var[1], p)  # noqa: E731
    p_free = (1.0 - up11(t.free_a11_below)) * up22(t.free_a22_above)
    p_occ = up11(t.occ_a11_above) * (1.0 - up22(t.occ_a22_below))
    p_ld = up11(t.ld_above) * up22(t.ld_above)
    p_unk = (up11(t.unknown_low) - up11(t.unknown_high)) * (up22(t.unknown_low) - up22(t.unknown_high))
    p_hd = (1.0 - p_free - p_occ - p_ld - p_unk).clamp_min(0.0)
    return torch.stack([p_free, p_occ, p_ld, p_hd, p_unk])


def classify_record(state_counts: torch.Tensor, thresholds: ClassThresholds | None = None, *,
                    predicted: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Classes the data decide: Table 2 on each cell's own record, "unknown" where undecided.

    Table 2 on point estimates of a11 and a22 classifies from parameters the data may never
    have seen: a wall is never free, so its a22 is whatever the prior field says (usually its
    free neighbours' high value), which makes it "low dynamic"; a free cell's a11 likewise.
    Here, per observed cell, from the fitted chain's smoothed posterior over the record
    (:attr:`DynamicMap.state_counts`):

    1. a cell observed in the free state for less than ``static_steps`` expected steps of all
       its observed steps is **occupied** (static; nothing in the data says how long its free
       spells last, so a22 is not asked); one observed occupied for less than that is **free**;
    2. otherwise each parameter has the posterior of its own record's transitions,
       a11 ~ Beta(1 + n_oo, 1 + n_of), a22 ~ Beta(1 + n_ff, 1 + n_fo) (the expected transition
       counts: the Baum-Welch re-estimate with a flat prior, and its spread); each class gets
       the posterior probability of its Table 2 box (:func:`box_probabilities`, the logits'
       exact Beta moments), shared among the four classes (Table 2's own "unknown" box, a11
       and a22 both near 0.5, takes no part), and the class is the one whose share reaches
       ``decide``, else **unknown**;
    3. a dynamic class needs a record to show it: a cell observed in fewer than ``min_steps``
       steps is **unknown** unless rule 1 makes it static. (The counts of a cell seen in two
       steps come mostly from the chain filling its 98 unseen steps, not from the data; and
       "high dynamic", Table 2's "everything else", holds 79 % of the (a11, a22) square, so a
       flat posterior would call every such glimpse high dynamic.)

    Cells with no record (never observed, NaN counts) are classified from ``predicted``, the
    prior field's prediction (mean, variance) of their logits, by the same vote: far from the
    data the predictive variance spreads the belief over every box and no class reaches
    ``decide``; a dynamic class there needs its share to reach ``decide`` and to exceed its
    share under the field's prior N(prior mean, prior variance) as well.

    Args:
        state_counts: (7, H, W) expected counts, layers :data:`STATE_COUNT_LAYERS`; NaN where
            the cell was never observed
        thresholds: Table 2's boxes and the rule's ``static_steps``, ``decide``
        predicted: ((2, H, W) logit means, (2, H, W) logit variances) of a11, a22 for the
            unobserved cells, optionally with the field's prior ((2,) means, (2,) variances) as
            a third item (default: mean 0, variance 25, the paper's); None: those cells are unknown
    Returns:
        (H, W) int64 class codes
    """
    t = ClassThresholds() if thresholds is None else thresholds
    sc = torch.as_tensor(state_counts, dtype=torch.float64)
    if sc.ndim != 3 or sc.shape[0] != len(STATE_COUNT_LAYERS):
        raise ValueError(f"state_counts must be ({len(STATE_COUNT_LAYERS)}, H, W), got {tuple(sc.shape)}")
    occ_steps, free_steps, n_oo, n_of, n_fo, n_ff, _ = sc
    has = torch.isfinite(sc).all(dim=0)
    mean = torch.zeros((2, *sc.shape[1:]), dtype=torch.float64)
    var = torch.full_like(mean, math.inf)
    one = torch.ones_like(n_oo)
    m11, v11 = _logit_beta_moments(one + n_oo.nan_to_num(0.0), one + n_of.nan_to_num(0.0))
    m22, v22 = _logit_beta_moments(one + n_ff.nan_to_num(0.0), one + n_fo.nan_to_num(0.0))
    mean[0], mean[1], var[0], var[1] = m11, m22, v11, v22
    # each box's prior probability: Beta(1, 1) for a record, the field's prior for a prediction
    flat_m, flat_v = _logit_beta_moments(torch.ones(2, 1, 1, dtype=torch.float64), torch.ones(2, 1, 1, dtype=torch.float64))
    prior = box_probabilities(flat_m.expand_as(mean), flat_v.expand_as(mean), t)  # (5, H, W)
    if predicted is not None:
        pm = torch.as_tensor(predicted[0], dtype=torch.float64)
        pv = torch.as_tensor(predicted[1], dtype=torch.float64).nan_to_num(math.inf)
        f_mean, f_var = (predicted[2] if len(predicted) > 2 else ((0.0, 0.0), (25.0, 25.0)))
        f_mean = torch.as_tensor(f_mean, dtype=torch.float64).reshape(2, 1, 1).expand_as(mean)
        f_var = torch.as_tensor(f_var, dtype=torch.float64).reshape(2, 1, 1).expand_as(mean)
        mean = torch.where(has[None], mean, pm)
        var = torch.where(has[None], var, pv)
        prior = torch.where(has[None], prior, box_probabilities(f_mean, f_var, t))
    probs = box_probabilities(mean, torch.where(torch.isinf(var), torch.full_like(var, 1e12), var), t)  # (5, H, W)
    share = probs[:UNKNOWN] / probs[:UNKNOWN].sum(dim=0, keepdim=True).clamp_min(1e-300)
    prior_share = prior[:UNKNOWN] / prior[:UNKNOWN].sum(dim=0, keepdim=True).clamp_min(1e-300)
    best_p, best = share.max(dim=0)
    labels = torch.where(best_p >= t.decide, best, torch.full_like(best, UNKNOWN))
    dynamic = (labels == LOW_DYNAMIC) | (labels == HIGH_DYNAMIC)
    gained = best_p > prior_share.gather(0, best[None])[0]
    short = has & (sc[6].nan_to_num(0.0) < t.min_steps)  # observed in too few steps to show dynamics
    labels = torch.where(dynamic & (short | (~has & ~gained)), torch.full_like(labels, UNKNOWN), labels)
    if predicted is None:
        labels = torch.where(has, labels, torch.full_like(labels, UNKNOWN))
    # A cell seen in both states for less than static_steps each (a weak glimpse) is left to the vote.
    occ_seen = occ_steps.nan_to_num(0.0) >= t.static_steps
    free_seen = free_steps.nan_to_num(0.0) >= t.static_steps
    labels = torch.where(has & occ_seen & ~free_seen, torch.full_like(labels, OCCUPIED), labels)
    labels = torch.where(has & free_seen & ~occ_seen, torch.full_like(labels, FREE), labels)
    return labels


def _jsonable(obj):
    """Recursively convert tensors / numpy values to plain Python so json.dumps accepts them."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj  # floats incl. inf/nan: json writes Infinity/NaN, which json.loads reads back


@dataclass
class DynamicMap:
    """A fitted map of two-state Markov chains (state 0 = occupied, 1 = free).

    Attributes:
        grid: the Grid the map lives on, ``grid.shape == (H, W)``.
        logit_a11: (H, W) float logit of a11 = P(occupied -> occupied).
        logit_a22: (H, W) float logit of a22 = P(free -> free).
        rho: (H, W) initial occupancy probability P(m^0 = occupied): gamma_0(0) (eq 62) where
            estimated, 0.5 (or the solver's prior) where not.
        logit_variance: (2, H, W) predictive variance of [logit a11, logit a22] (eq 67). It is 0
            at estimated (observed) cells: the paper treats the EM estimates as noise-free
            observations of the field (Section 4.2), so the GP has no variance there. Unobserved
            cells carry the noise-free GP predictive variance given the observed ones.
        observed: (H, W) bool, cells with at least one loop where L != 0.
        state_counts: (7, H, W) float64 or None: what the fitted chains' smoothed posterior says
            of each observed cell's record (layers :data:`STATE_COUNT_LAYERS`: expected
            observed steps in the occupied and the free state, expected transition counts
            occ->occ, occ->free, free->occ, free->free over all steps, observed steps); NaN
            at unobserved cells. The record rule of :meth:`classify` reads it.
        history: JSON-able dict of convergence histories (``ConvergenceMonitor.to_dict()``) and
            solver traces.
        meta: JSON-able dict: solver, kernel ``{"name": "ou", "lengthscale", "variance"}``, prior
            mean logits ``mean_logit_a11`` / ``mean_logit_a22``, iterations, timings [s], ...
        whitened: (2, M) or None: the GRF solver's whitened parameters at the end of the fit
            (in memory only: not saved, not compared). A fit warm-started from this map with the
            same prior starts from them instead of whitening its logits again (a conjugate-
            gradient solve, the most of a short warm refit's time on a large grid).
    """

    grid: Grid
    logit_a11: torch.Tensor
    logit_a22: torch.Tensor
    rho: torch.Tensor
    logit_variance: torch.Tensor
    observed: torch.Tensor
    history: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    state_counts: torch.Tensor | None = None
    whitened: torch.Tensor | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.grid, Grid):
            raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(self.grid).__name__}")
        H, W = self.grid.shape
        for name in ("logit_a11", "logit_a22", "rho"):
            v = torch.as_tensor(getattr(self, name))
            if v.shape != (H, W) or not v.is_floating_point():
                raise ValueError(f"{name} must be a float (H, W) = {(H, W)} tensor, got {tuple(v.shape)} {v.dtype}")
            setattr(self, name, v)
        lv = torch.as_tensor(self.logit_variance)
        if lv.shape != (2, H, W) or not lv.is_floating_point():
            raise ValueError(f"logit_variance must be a float (2, H, W) = {(2, H, W)} tensor, got {tuple(lv.shape)}")
        self.logit_variance = lv
        obs = torch.as_tensor(self.observed)
        if obs.shape != (H, W) or obs.dtype != torch.bool:
            raise ValueError(f"observed must be a bool (H, W) = {(H, W)} tensor, got {tuple(obs.shape)} {obs.dtype}")
        self.observed = obs
        if not isinstance(self.history, dict) or not isinstance(self.meta, dict):
            raise ValueError("history and meta must be dicts")
        if self.state_counts is not None:
            sc = torch.as_tensor(self.state_counts)
            if sc.shape != (len(STATE_COUNT_LAYERS), H, W) or not sc.is_floating_point():
                raise ValueError(f"state_counts must be a float ({len(STATE_COUNT_LAYERS)}, H, W) tensor, got "
                                 f"{tuple(sc.shape)}")
            self.state_counts = sc

    # --- transition probabilities ----------------------------------------------------
    @property
    def a11(self) -> torch.Tensor:
        """(H, W) P(occupied -> occupied) = sigmoid(logit_a11)."""
        return torch.sigmoid(self.logit_a11)

    @property
    def a22(self) -> torch.Tensor:
        """(H, W) P(free -> free) = sigmoid(logit_a22)."""
        return torch.sigmoid(self.logit_a22)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    # --- derived maps ------------------------------------------------------------------
    def _log_leave(self) -> tuple[torch.Tensor, torch.Tensor]:
        """log(1 - a11), log(1 - a22): the log leave probabilities, from logits without underflow."""
        return logsigmoid(-self.logit_a11), logsigmoid(-self.logit_a22)

    def stationary(self) -> torch.Tensor:
        """Stationary occupancy probability G1 = (1 - a22) / (2 - a11 - a22) (eq 6).

        Computed as exp(log(1-a22) - logaddexp(log(1-a11), log(1-a22))) from the logits, so it
        stays exact when both a's are within 1e-300 of 1. When a11 = a22 = 1 exactly (both
        logits +inf) both states are absorbing and the stationary distribution is not unique;
        we return 0.5 there, the limit along a11 = a22 -> 1 (and the "no information" value).

        Returns:
            (H, W) occupancy probability in [0, 1].
        """
        ll11, ll22 = self._log_leave()
        g1 = torch.exp(ll22 - torch.logaddexp(ll11, ll22))
        both_absorbing = torch.isinf(ll11) & torch.isinf(ll22)
        return torch.where(both_absorbing, torch.full_like(g1, 0.5), g1)

    def forecast(self, p_now: torch.Tensor, k: int) -> torch.Tensor:
        """(H, W) P(occupied k steps after a filtered state p_now), see :func:`torchmap.model.forecast.forecast_map`."""
        return forecast_map(self, p_now, k)

    def expected_duration(self) -> torch.Tensor:
        """Overall expected duration at stationarity, eq 4, in loops (time steps).

        E(d) = G1 / (1 - a11) + G2 / (1 - a22). With s_i = 1 - a_ii this is
        (s1^2 + s2^2) / (s1 s2 (s1 + s2)), evaluated in log space from the logits
        (log s_i = logsigmoid(-l_ii)); note 1 / (1 - a) = 1 + exp(l). It overflows to +inf only
        when the duration itself exceeds ~1e308 loops; when a11 = a22 = 1 it is +inf.

        Returns:
            (H, W) expected duration [loops], >= 1.
        """
        ll11, ll22 = self._log_leave()
        log_e = torch.logaddexp(2 * ll11, 2 * ll22) - ll11 - ll22 - torch.logaddexp(ll11, ll22)
        both_absorbing = torch.isinf(ll11) & torch.isinf(ll22)
        return torch.where(both_absorbing, torch.full_like(log_e, math.inf), torch.exp(log_e))

    def classify(self, thresholds: ClassThresholds | None = None) -> torch.Tensor:
        """The class of every cell.

        With ``thresholds.rule == "record"`` (the default) and :attr:`state_counts` known, the
        classes the data decide (:func:`classify_record`; unobserved cells from the prior
        field's prediction and its variance); otherwise Table 2 on a11, a22 (see
        ``ClassThresholds`` for order and strictness).

        Returns:
            (H, W) int64: 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown.
        """
        t = ClassThresholds() if thresholds is None else thresholds
        if t.rule == "record" and self.state_counts is not None:
            mean = torch.stack([self.logit_a11, self.logit_a22]).detach().cpu().to(torch.float64)
            field = ((float(self.meta.get("mean_logit_a11", 0.0)), float(self.meta.get("mean_logit_a22", 0.0))),
                     (float(self.meta.get("kernel", {}).get("variance", 25.0)),) * 2)
            labels = classify_record(self.state_counts.cpu(), t,
                                     predicted=(mean, self.logit_variance.detach().cpu().to(torch.float64), field))
            return labels.to(self.logit_a11.device)
        return classify_probabilities(self.a11, self.a22, t)

    # --- continuous queries ------------------------------------------------------------
    def query(self, xy: torch.Tensor) -> dict[str, torch.Tensor]:
        """GP prediction of both fields at arbitrary points from the observed cells (eqs 66-72).

        The observed cells' logits are the noise-free training values, as in the paper's
        two-step estimate; at an observed cell centre the answer is that cell's logit with
        variance 0. Needs ``meta["kernel"]`` (``{"name": "ou", "lengthscale", "variance"}``) and
        ``meta["mean_logit_a11"]``, ``meta["mean_logit_a22"]`` (prior mean logits). Dense: costs
        one Cholesky of the n observed cells (fine for n up to ~10^4).

        Args:
            xy: (m, 2) query points in world coordinates [grid unit].
        Returns:
            dict with "a11", "a22" (m,) probabilities, "logit_a11", "logit_a22" (m,) predictive
            mean logits, and "logit_variance" (m,) predictive variance of either logit (the two
            fields share the kernel and training points, so their variances are equal, eq 67).
        """
        xy = torch.as_tensor(xy, dtype=self.logit_a11.dtype, device=self.logit_a11.device)
        if xy.ndim != 2 or xy.shape[-1] != 2 or not torch.isfinite(xy).all():
            raise ValueError(f"xy must be a finite (m, 2) tensor of points, got shape {tuple(xy.shape)}")
        kern = self.meta.get("kernel")
        if not isinstance(kern, dict) or kern.get("name", "ou") != "ou":
            raise ValueError('query needs meta["kernel"] = {"name": "ou", "lengthscale": ..., "variance": ...}')
        for key in ("mean_logit_a11", "mean_logit_a22"):
            if key not in self.meta:
                raise ValueError(f'query needs meta["{key}"] (the prior mean logit)')
        if not bool(self.observed.any()):
            raise ValueError("query needs at least one observed cell")
        kernel = OUKernel(lengthscale=float(kern["lengthscale"]), variance=float(kern["variance"]))
        flat_obs = self.observed.reshape(-1)
        train_xy = self.grid.centers(dtype=xy.dtype, device=xy.device)[flat_obs]  # (n, 2)
        # Both fields share kernel and training points: one Cholesky, centred logits, mean 0.
        mu = torch.tensor(
            [float(self.meta["mean_logit_a11"]), float(self.meta["mean_logit_a22"])], dtype=xy.dtype, device=xy.device
        )
        centred = torch.stack([self.logit_a11.reshape(-1)[flat_obs], self.logit_a22.reshape(-1)[flat_obs]]) - mu[:, None]
        mean, var = predict(train_xy, centred, xy, kernel, 0.0, 0.0)  # (2, m), (m,)
        mean = mean + mu[:, None]
        out = {
            "logit_a11": mean[0],
            "logit_a22": mean[1],
            "a11": torch.sigmoid(mean[0]),
            "a22": torch.sigmoid(mean[1]),
            "logit_variance": var,
        }
        return out

    # --- persistence -------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the map to ``path`` as ``.npz`` atomically, without pickle.

        The file holds ``format_version``, ``grid`` (JSON), ``logit_a11``, ``logit_a22``, ``rho``
        (H, W) float64, ``logit_variance`` (2, H, W) float64, ``observed`` (H, W) bool,
        ``state_counts`` (7, H, W) float64 when known, and
        ``meta`` / ``history`` as JSON strings. It is written to a temporary file in the same
        directory and then ``os.replace``d, so a crash never leaves a half-written map.

        Raises:
            ValueError: if meta or history cannot be written as JSON.
        """
        path = os.fspath(path)
        try:
            meta_json = json.dumps(_jsonable(self.meta))
            history_json = json.dumps(_jsonable(self.history))
        except TypeError as err:
            raise ValueError(f"meta and history must be JSON-able (plain numbers, strings, lists, dicts): {err}")
        arrays = {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "grid": np.array(json.dumps(self.grid.to_dict())),
            "logit_a11": self.logit_a11.detach().cpu().to(torch.float64).numpy(),
            "logit_a22": self.logit_a22.detach().cpu().to(torch.float64).numpy(),
            "rho": self.rho.detach().cpu().to(torch.float64).numpy(),
            "logit_variance": self.logit_variance.detach().cpu().to(torch.float64).numpy(),
            "observed": self.observed.detach().cpu().numpy(),
            **({} if self.state_counts is None else
               {"state_counts": self.state_counts.detach().cpu().to(torch.float64).numpy()}),
            "meta": np.array(meta_json),
            "history": np.array(history_json),
        }

        atomic_savez(path, **arrays)  # temp file + os.replace; the mode honours the umask

    @classmethod
    def load(cls, path: str | os.PathLike) -> "DynamicMap":
        """Read a map written by ``save`` (float64 CPU tensors).

        Raises:
            ValueError: if the file's ``format_version`` is missing or not ``FORMAT_VERSION``.
        """
        with np.load(os.fspath(path), allow_pickle=False) as z:
            if "format_version" not in z.files:
                raise ValueError(f"{path}: not a torchmap DynamicMap file (no format_version)")
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise ValueError(
                    f"{path}: format_version {version} is not supported (this torchmap reads {FORMAT_VERSION})"
                )
            return cls(
                grid=Grid.from_dict(json.loads(str(z["grid"]))),
                logit_a11=torch.from_numpy(z["logit_a11"].copy()),
                logit_a22=torch.from_numpy(z["logit_a22"].copy()),
                rho=torch.from_numpy(z["rho"].copy()),
                logit_variance=torch.from_numpy(z["logit_variance"].copy()),
                observed=torch.from_numpy(z["observed"].copy()),
                history=json.loads(str(z["history"])),
                meta=json.loads(str(z["meta"])),
                state_counts=torch.from_numpy(z["state_counts"].copy()) if "state_counts" in z.files else None,
            )
