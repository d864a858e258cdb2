"""Baseline maps for the held-out test on real lidar logs: what users already run.

Every baseline here produces, for a log cut into T steps (time windows, scan counts or passes,
see :mod:`torchmap.readers.carmen`), the one-step-ahead predictions ``p[t] = P(occupied in step t |
steps < t)`` as a (T, H, W) tensor, so that :func:`torchmap.evaluation.heldout.heldout_evaluation` scores
them by exactly the same protocol as the static grid and the HMMs. Only steps before t ever
enter ``p[t]``; hyper-parameters are fixed by the caller (the benchmark chooses them on a
validation split inside the training steps). ``L_t`` below is the step's summed log-odds of
the lidar inverse sensor model (hit 0.7 / 0.3, pass 0.4 / 0.6, :func:`torchmap.sensing.scan_evidence.lidar_beam_model`),
0 where the step did not observe the cell.

* **OctoMap** (Hornung et al., Autonomous Robots 2013): a log-odds occupancy grid updated beam by
  beam, each update clamped,

      l <- min(max(l + log(p / (1 - p)), l_min), l_max),

  with p = 0.7 for the cell holding a beam's end point ("hit"), p = 0.4 for every cell the beam
  crosses before it ("miss"), ``l_min = logit(0.12)``, ``l_max = logit(0.97)`` (OctoMap's
  defaults), starting from l = 0 (p = 0.5, unknown). Rays longer than the maximum range are
  free up to it with no hit (OctoMap's ``maxrange``). Updates are applied in the order of the
  log: scan by scan, beam by beam within a scan, from the sensor outwards along a beam
  (``insertRay``); ``mode="scan"`` instead updates each cell at most once per scan, occupied
  taking precedence (``insertPointCloud``'s discretised update). Prediction: ``p[t] =
  sigmoid(l after the scans of steps < t)``. Clamping bounds the confidence (at most 0.97 /
  at least 0.12) and lets a changed cell flip back within a few beams.
* **IMAC** (Saarinen, Andreasson, Lilienthal, IROS 2012, "Independent Markov chain occupancy
  grid maps for representation of dynamic environments"): each cell is a two-state Markov chain
  whose entry rate ``lambda_e = P(free -> occupied)`` and exit rate ``lambda_x = P(occupied ->
  free)`` are *counted* from the transitions observed between consecutive observed steps, with
  a Beta prior (pseudo-counts a, b),

      lambda_e = (n_fo + a_e) / (n_f + a_e + b_e),    lambda_x = (n_of + a_x) / (n_o + a_x + b_x),

  where o_t = occupied if L_t > tau, free if L_t < -tau (unobserved otherwise), n_fo counts
  steps with o_{t-1} = free, o_t = occupied, and n_f the steps with o_{t-1} = free and o_t
  observed (n_o, n_of alike). The counts are online: ``p[t]`` uses the transitions among
  steps < t only. The cell's belief is filtered with the same measurement as the HMMs,
  ``logit b_t = logit p_t + L_t`` (L_t = 0 leaves it), and predicted by the chain,
  ``p_{t+1} = b_t (1 - lambda_x) + (1 - b_t) lambda_e``; k steps ahead in closed form,
  ``p_{t+k} = pi + (b_t - pi)(1 - lambda_e - lambda_x)^k``, pi = lambda_e / (lambda_e + lambda_x)
  (:func:`torchmap.model.forecast.chain_forecast`).
* **FreMEn** (Krajnik, Fentanes, Santos, Duckett, IEEE T-RO 2017, "FreMEn: Frequency map
  enhancement for long-term mobile robot autonomy in changing environments"): each cell's
  binary state s(t) (o_t above, observed steps only, times = step indices) is modelled by the
  mean and the m strongest components of its spectrum over a fixed set of candidate periods
  ``P_k = n / k`` (n = number of steps the periods are chosen from, k = 1 .. floor(n / 2), so
  P_k >= 2 steps, the Nyquist limit):

      alpha_0 = mean_i s(t_i),   gamma_k = (1 / N) sum_i (s(t_i) - alpha_0) exp(-j omega_k t_i),
      p(t) = alpha_0 + sum_{k in top m |gamma_k|} 2 |gamma_k| cos(omega_k t + arg gamma_k),

  omega_k = 2 pi / P_k, clipped to ``[p_floor, 1 - p_floor]`` (the published model clips to
  [0, 1]; a floor keeps its log-loss finite and is a validated choice here). ``alpha_0`` is
  shrunk to 1/2 by ``prior`` pseudo-observations (0 = the published mean). A cell never observed
  predicts 1/2. With fewer than 4 steps no period of at least two cycles exists and FreMEn is
  its mean alone (:func:`fremen_periods` says so).
* **Exponential forgetting**: ``p[t] = sigmoid(sum_{s<t} lambda^(t-1-s) L_s)``, 0 < lambda <= 1
  (lambda = 1 is the static grid); recent evidence weighs more.

The static grid (``sigmoid(sum_{s<t} L_s)``) and the per-cell HMM stay in
:mod:`torchmap.evaluation.heldout`.
"""

from __future__ import annotations

import math

import torch

from torchmap.sensing.beam import BeamModel, traverse_entries, traverse_steps
from torchmap.model.grid import Grid

__all__ = [
    "BASELINES",
    "OCTOMAP_DEFAULTS",
    "logit",
    "ray_events",
    "clamped_updates",
    "octomap_states",
    "predict_from_states",
    "observed_states",
    "imac_rates",
    "predict_imac",
    "fremen_periods",
    "fremen_fit",
    "fremen_predict",
    "predict_fremen",
    "forgetting_weights",
    "predict_forgetting",
]

#: The baselines of this module, in report order.
BASELINES = ("octomap", "imac", "fremen", "forgetting")

#: OctoMap's default sensor model and clamping thresholds (probabilities).
OCTOMAP_DEFAULTS = {"p_hit": 0.7, "p_miss": 0.4, "clamp_min": 0.12, "clamp_max": 0.97}


def logit(p: float) -> float:
    """log(p / (1 - p)) of a probability in (0, 1)."""
    if not (0.0 < p < 1.0):
        raise ValueError(f"p must be a probability in (0, 1), got {p!r}")
    return math.log(p) - math.log1p(-p)


def _check_L(log_odds) -> torch.Tensor:
    L = torch.as_tensor(log_odds)
    if L.ndim != 3 or not L.is_floating_point():
        raise ValueError(f"log_odds must be a float (T, H, W) tensor, got {tuple(L.shape)} {L.dtype}")
    if not bool(torch.isfinite(L).all()):
        raise ValueError("log_odds must be finite (0 marks an unobserved cell)")
    return L


# --------------------------------------------------------------------------------------
# OctoMap
# --------------------------------------------------------------------------------------
def ray_events(
    grid: Grid,
    pose: torch.Tensor,
    ranges: torch.Tensor,
    angles: torch.Tensor,
    model: BeamModel,
    *,
    hit_rule: str = "end",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every (ray, cell) update of a set of scans, in insertion order, corrected poses as exact.

    The rays are those of :func:`torchmap.sensing.step_evidence.loop_evidence` with ``pose_points="mean"``
    and the laser at the pose: valid readings only (``model.readings``), readings >= max_range
    traced as free rays of max_range with no hit, the hit cell chosen by ``hit_rule``, cells
    past the hit cell not observed. Summing ``log-odds(hit or pass)`` over the events of a step
    gives exactly that step's log-odds grid (a test checks it).

    Args:
        grid: the grid  # [m]
        pose: (P, 3) laser poses (x, y, theta)  # [m, m, rad]
        ranges: (P, B) readings  # [m]
        angles: (B,) beam angles about the laser heading  # [rad]
        model: the beam model (ranges rules)
        hit_rule: "end" or "entry" (:data:`torchmap.sensing.step_evidence.HIT_RULES`)
    Returns:
        cell: (n,) int64 flat cell indices, is_hit: (n,) bool, scan: (n,) int64 index into the
        P scans of each event; ordered by scan, then beam, then from the sensor outwards.
    """
    if hit_rule not in ("end", "entry"):
        raise ValueError(f'hit_rule must be "end" or "entry", got {hit_rule!r}')
    pose = torch.as_tensor(pose, dtype=torch.float64)
    z = torch.as_tensor(ranges, dtype=torch.float64)
    angles = torch.as_tensor(angles, dtype=torch.float64)
    P, B = z.shape
    rd = model.readings(z)
    rp, rb = rd.valid.nonzero(as_tuple=True)  # row-major: by scan, then beam
    empty = (torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.int64))
    if rp.numel() == 0:
        return empty
    hit = rd.hit[rp, rb]
    length = rd.length[rp, rb]
    reach = length + (1.5 * grid.resolution if hit_rule == "entry" else 0.0) * hit
    direction = pose[rp, 2] + angles[rb]
    start = pose[rp, :2]
    end = start + reach[:, None] * torch.stack([torch.cos(direction), torch.sin(direction)], dim=-1)
    cells, hits, scans = [], [], []
    chunk = 4096
    for a in range(0, rp.numel(), chunk):
        s, e = start[a : a + chunk], end[a : a + chunk]
        h, zz, rr = hit[a : a + chunk], length[a : a + chunk], reach[a : a + chunk]
        if hit_rule == "entry":
            flat, n_events, entry = traverse_entries(grid, s, e)
            gap = (entry * rr[:, None] - zz[:, None]).abs()
            hit_slot = torch.where(h, gap.argmin(dim=1), n_events + 1)
        else:
            flat, n_events = traverse_steps(grid, s, e)
            hit_slot = torch.where(h, n_events, n_events + 1)
        slot = torch.arange(flat.shape[1])
        seen = (slot[None, :] <= hit_slot[:, None]) & (flat >= 0)
        cells.append(flat[seen])  # row-major: ray order, then slot order (sensor outwards)
        hits.append((slot[None, :] == hit_slot[:, None])[seen])
        scans.append(rp[a : a + chunk, None].expand_as(flat)[seen])
    return torch.cat(cells), torch.cat(hits), torch.cat(scans)


def clamped_updates(
    state: torch.Tensor, cell: torch.Tensor, delta: torch.Tensor, l_min: float, l_max: float
) -> torch.Tensor:
    """Apply ``l[c] <- min(max(l[c] + d, l_min), l_max)`` for the events (c, d) in order.

    Sequential per cell (order matters once a bound is reached), vectorised over cells: the
    events of each cell are ranked by their position in the list and applied rank by rank.

    Args:
        state: (n_cells,) starting log-odds (not modified)
        cell: (n,) int64 cell of each event
        delta: (n,) log-odds increment of each event
        l_min, l_max: the clamping bounds, l_min <= 0 <= l_max
    Returns:
        (n_cells,) the log-odds after all events
    """
    out = state.clone()
    if cell.numel() == 0:
        return out
    order = torch.argsort(cell, stable=True)
    c_sorted = cell[order]
    _, counts = torch.unique_consecutive(c_sorted, return_counts=True)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.arange(c_sorted.numel()) - torch.repeat_interleave(first, counts)
    by_rank = torch.argsort(rank, stable=True)
    sizes = torch.bincount(rank).tolist()
    ev = order[by_rank]  # events grouped by rank, each group holds distinct cells
    for idx in torch.split(ev, sizes):
        c = cell[idx]
        out[c] = (out[c] + delta[idx]).clamp(l_min, l_max)
    return out


def octomap_states(
    scans,
    steps: list[torch.Tensor],
    grid: Grid,
    model: BeamModel,
    *,
    p_hit: float = OCTOMAP_DEFAULTS["p_hit"],
    p_miss: float = OCTOMAP_DEFAULTS["p_miss"],
    clamp_min: float = OCTOMAP_DEFAULTS["clamp_min"],
    clamp_max: float = OCTOMAP_DEFAULTS["clamp_max"],
    beam_step: int = 1,
    hit_rule: str = "end",
    mode: str = "beam",
    scan_chunk: int = 64,
) -> torch.Tensor:
    """OctoMap's clamped log-odds grid after each step of a log.

    Args:
        scans: :class:`torchmap.readers.carmen.LaserScans`
        steps: T index tensors into the scans (their order is the update order within a step)
        grid: the grid  # [m]
        model: the beam model (only its range rules are used: valid readings, max_range)
        p_hit, p_miss: OctoMap's sensor model (probabilities of the hit / crossed cells)
        clamp_min, clamp_max: OctoMap's clamping thresholds (probabilities)
        beam_step: every beam_step-th beam
        hit_rule: which cell a hit belongs to ("end" = OctoMap's end point cell)
        mode: "beam" (every ray updates, in order) or "scan" (each cell at most once per scan,
            a hit winning over a miss, as ``insertPointCloud``)
        scan_chunk: scans traced at once
    Returns:
        (T, H, W) float64 log-odds after the scans of steps 0..t (the clamped state)
    """
    if mode not in ("beam", "scan"):
        raise ValueError(f'mode must be "beam" or "scan", got {mode!r}')
    l_hit, l_miss, l_min, l_max = logit(p_hit), logit(p_miss), logit(clamp_min), logit(clamp_max)
    if not (l_min <= 0.0 <= l_max):
        raise ValueError(f"clamp_min must be <= 0.5 <= clamp_max, got {clamp_min!r}, {clamp_max!r}")
    H, W = grid.shape
    state = torch.zeros(H * W, dtype=torch.float64)
    out = torch.zeros(len(steps), H, W, dtype=torch.float64)
    angles = scans.angles[::beam_step]
    for k, idx in enumerate(steps):
        idx = torch.as_tensor(idx, dtype=torch.int64)
        cells, hits = [], []
        for chunk in torch.split(idx, int(scan_chunk)):
            c, h, s = ray_events(grid, scans.pose[chunk], scans.ranges[chunk][:, ::beam_step], angles, model,
                                 hit_rule=hit_rule)
            if mode == "scan" and c.numel():
                # one update per (scan, cell); the hit wins: max over is_hit of the pair
                key = s * (H * W) + c
                ukey, inv = torch.unique(key, return_inverse=True)  # sorted: scan order kept
                uhit = torch.zeros(ukey.numel(), dtype=torch.bool).scatter_reduce_(0, inv, h, "amax")
                c, h = ukey % (H * W), uhit
            cells.append(c)
            hits.append(h)
        if cells:
            c = torch.cat(cells)
            h = torch.cat(hits)
            delta = torch.where(h, torch.tensor(l_hit, dtype=torch.float64), torch.tensor(l_miss, dtype=torch.float64))
            state = clamped_updates(state, c, delta, l_min, l_max)
        out[k] = state.view(H, W)
    return out


def predict_from_states(states: torch.Tensor) -> torch.Tensor:
    """One-step predictions from a map's log-odds after each step: ``p[t] = sigmoid(states[t-1])``.

    Args:
        states: (T, H, W) log-odds after steps 0..t
    Returns:
        (T, H, W) with p[0] = 1/2 (nothing seen yet)
    """
    p = torch.full_like(states, 0.5)
    p[1:] = torch.sigmoid(states[:-1])
    return p


# --------------------------------------------------------------------------------------
# IMAC
# --------------------------------------------------------------------------------------
def observed_states(log_odds: torch.Tensor, threshold: float = 0.0) -> torch.Tensor:
    """Binary per-step observations of each cell: 1 occupied (L > tau), 0 free (L < -tau), -1 none.

    Args:
        log_odds: (T, H, W)
        threshold: tau >= 0
    Returns:
        (T, H, W) int8
    """
    L = _check_L(log_odds)
    if not (threshold >= 0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be a finite number >= 0, got {threshold!r}")
    o = torch.full(L.shape, -1, dtype=torch.int8)
    o[L > threshold] = 1
    o[L < -threshold] = 0
    return o


def imac_rates(obs: torch.Tensor, prior_entry=(1.0, 1.0), prior_exit=(1.0, 1.0)) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """IMAC's counted entry / exit rates from observations (all transitions of ``obs``).

    Args:
        obs: (T, ...) int8 from :func:`observed_states`
        prior_entry: Beta (a_e, b_e) pseudo-counts of free -> occupied / free -> free
        prior_exit: Beta (a_x, b_x) pseudo-counts of occupied -> free / occupied -> occupied
    Returns:
        lambda_entry, lambda_exit: (...) rates; counts: dict of (...) int64 ``fo, ff, of, oo``
    """
    prev, nxt = obs[:-1], obs[1:]
    both = (prev >= 0) & (nxt >= 0)
    c = {
        "fo": ((prev == 0) & (nxt == 1) & both).sum(0),
        "ff": ((prev == 0) & (nxt == 0) & both).sum(0),
        "of": ((prev == 1) & (nxt == 0) & both).sum(0),
        "oo": ((prev == 1) & (nxt == 1) & both).sum(0),
    }
    ae, be = prior_entry
    ax, bx = prior_exit
    lam_e = (c["fo"] + ae) / (c["fo"] + c["ff"] + ae + be)
    lam_x = (c["of"] + ax) / (c["of"] + c["oo"] + ax + bx)
    return lam_e.to(torch.float64), lam_x.to(torch.float64), c


def predict_imac(
    log_odds: torch.Tensor,
    *,
    threshold: float = 2.0,
    prior_entry=(1.0, 1.0),
    prior_exit=(1.0, 1.0),
    rates_until: int | None = None,
    return_filtered: bool = False,
):
    """IMAC's one-step-ahead predictions, rates counted online from the steps before each t.

    Args:
        log_odds: (T, H, W) per-step log-odds
        threshold: tau of the binary observations (:func:`observed_states`)
        prior_entry, prior_exit: the rates' Beta pseudo-counts (a, b), a, b > 0
        rates_until: count transitions among steps < rates_until only (frozen rates, like the
            fitted HMMs); None = online (steps < t for p[t])
        return_filtered: also return the filtered beliefs and the rates used after each step
    Returns:
        (T, H, W) p[t] = P(occupied at t | steps < t) (p[0] = 1/2); with ``return_filtered``
        a tuple (p, b, lam_e, lam_x) where b[t] is the belief after step t and lam_*[t] the
        rates known after step t (what a forecast from t uses).
    """
    L = _check_L(log_odds)
    for name, (a, b) in (("prior_entry", prior_entry), ("prior_exit", prior_exit)):
        if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"{name} must be Beta pseudo-counts (a, b) > 0, got {(a, b)!r}")
    T = L.shape[0]
    o = observed_states(L, threshold)
    ae, be = prior_entry
    ax, bx = prior_exit
    zeros = torch.zeros(L.shape[1:], dtype=torch.float64)
    n = {k: zeros.clone() for k in ("fo", "ff", "of", "oo")}
    p = torch.empty_like(L)
    b_all, le_all, lx_all = torch.empty_like(L), torch.empty_like(L), torch.empty_like(L)
    pred = torch.full(L.shape[1:], 0.5, dtype=torch.float64)
    stop = T if rates_until is None else int(rates_until)
    for t in range(T):
        p[t] = pred
        # transition (t-1 -> t) becomes known once step t is seen
        if 1 <= t < stop:
            prev, nxt = o[t - 1], o[t]
            both = (prev >= 0) & (nxt >= 0)
            n["fo"] += ((prev == 0) & (nxt == 1) & both)
            n["ff"] += ((prev == 0) & (nxt == 0) & both)
            n["of"] += ((prev == 1) & (nxt == 0) & both)
            n["oo"] += ((prev == 1) & (nxt == 1) & both)
        lam_e = (n["fo"] + ae) / (n["fo"] + n["ff"] + ae + be)
        lam_x = (n["of"] + ax) / (n["of"] + n["oo"] + ax + bx)
        q = pred.clamp(1e-12, 1 - 1e-12)
        belief = torch.sigmoid(torch.log(q) - torch.log1p(-q) + L[t])
        b_all[t], le_all[t], lx_all[t] = belief, lam_e, lam_x
        pred = belief * (1.0 - lam_x) + (1.0 - belief) * lam_e
    if return_filtered:
        return p, b_all, le_all, lx_all
    return p


# --------------------------------------------------------------------------------------
# FreMEn
# --------------------------------------------------------------------------------------
def fremen_periods(n_steps: int) -> tuple[list[float], str | None]:
    """FreMEn's candidate periods for ``n_steps`` steps: n / k, k = 1 .. floor(n / 2) (>= 2 steps).

    Returns:
        (periods [steps], note): the note (None when fine) says when the number of steps allows
        too few periods: fewer than 4 steps leave no period seen twice (FreMEn is then its mean
        alone), fewer than 8 leave fewer than 4 candidate periods, each seen only a few times.
    """
    n = int(n_steps)
    if n < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps!r}")
    periods = [n / k for k in range(1, n // 2 + 1) if n / k >= 2.0]
    note = None
    if n < 4:
        note = (f"{n} steps allow no period seen at least twice (a period needs >= 2 steps, the span "
                f">= 2 periods): FreMEn is the per-cell mean only")
    elif len(periods) < 4:
        note = (f"{n} steps allow only {len(periods)} candidate periods ({', '.join(f'{p:.3g}' for p in periods)} "
                f"steps), the longest seen once: FreMEn can model at most a few fast cycles")
    return periods, note


def fremen_fit(
    obs: torch.Tensor, periods: list[float], *, order: int = 2, prior: float = 0.0
) -> dict:
    """FreMEn's per-cell spectral model from binary observations (module docstring).

    Args:
        obs: (T, ...) int8 (1, 0, -1 = not observed) at step times 0..T-1
        periods: candidate periods [steps]
        order: number m of strongest components kept (0 = the mean only)
        prior: pseudo-observations pulling the mean towards 1/2 (0 = the published mean)
    Returns:
        dict: ``alpha0`` (...), ``amp`` (m, ...) = 2 |gamma|, ``phase`` (m, ...) = arg gamma,
        ``omega`` (m, ...) angular frequency [rad / step], ``n`` (...) observations
    """
    return _fremen_fit_values((obs == 1).to(torch.float64), obs >= 0, periods, order=order, prior=prior)


def _fremen_fit_values(values: torch.Tensor, seen: torch.Tensor, periods: list[float], *, order: int = 2,
                       prior: float = 0.0) -> dict:
    """:func:`fremen_fit` of real-valued states in [0, 1] (FreMEn's update accepts probabilities)."""
    T = values.shape[0]
    seen = seen.to(torch.float64)
    s = values.to(torch.float64) * seen
    n = seen.sum(0)
    alpha0 = torch.where(n + prior > 0, (s.sum(0) + 0.5 * prior) / (n + prior).clamp_min(1e-300), torch.full_like(n, 0.5))
    m = min(int(order), len(periods))
    out = {"alpha0": alpha0, "n": n}
    shape = values.shape[1:]
    if m == 0:
        out.update(amp=torch.zeros((0, *shape), dtype=torch.float64), phase=torch.zeros((0, *shape), dtype=torch.float64),
                   omega=torch.zeros((0, *shape), dtype=torch.float64))
        return out
    t = torch.arange(T, dtype=torch.float64).reshape(T, *([1] * len(shape)))
    omegas = torch.tensor([2.0 * math.pi / p for p in periods], dtype=torch.float64)  # (K,)
    resid = (s - alpha0) * seen  # (T, ...)
    nn = n.clamp_min(1.0)
    re = torch.stack([(resid * torch.cos(w * t)).sum(0) for w in omegas]) / nn  # (K, ...)
    im = torch.stack([-(resid * torch.sin(w * t)).sum(0) for w in omegas]) / nn
    mag = torch.sqrt(re**2 + im**2)
    top = torch.topk(mag, m, dim=0).indices  # (m, ...)
    out["amp"] = 2.0 * torch.gather(mag, 0, top)
    out["phase"] = torch.atan2(torch.gather(im, 0, top), torch.gather(re, 0, top))
    out["omega"] = omegas[top]
    return out


def fremen_predict(model: dict, t: float, *, p_floor: float = 0.0) -> torch.Tensor:
    """FreMEn's occupancy probability at step time t: alpha0 + sum amp cos(omega t + phase), clipped.

    Args:
        model: from :func:`fremen_fit`
        t: the (step) time to predict
        p_floor: clip to [p_floor, 1 - p_floor]
    Returns:
        (...) probabilities; 1/2 where the cell was never observed
    """
    p = model["alpha0"] + (model["amp"] * torch.cos(model["omega"] * t + model["phase"])).sum(0)
    p = p.clamp(p_floor, 1.0 - p_floor)
    return torch.where(model["n"] > 0, p, torch.full_like(p, 0.5))


def predict_fremen(
    log_odds: torch.Tensor,
    *,
    threshold: float = 2.0,
    periods_from: int | None = None,
    order: int = 2,
    prior: float = 1.0,
    p_floor: float = 0.02,
    horizon: int = 1,
) -> tuple[torch.Tensor, str | None]:
    """FreMEn's predictions of every step t from the observations of steps <= t - horizon.

    Args:
        log_odds: (T, H, W) per-step log-odds
        threshold: tau of the binary observations
        periods_from: number of steps the candidate periods are chosen from (the training
            steps); default T
        order, prior, p_floor: see :func:`fremen_fit` / :func:`fremen_predict`
        horizon: k >= 1, predict step t from steps < t - k + 1
    Returns:
        ((T, H, W) predictions, the note of :func:`fremen_periods`)
    """
    L = _check_L(log_odds)
    T = L.shape[0]
    periods, note = fremen_periods(periods_from or T)
    o = observed_states(L, threshold)
    p = torch.full_like(L, 0.5)
    for t in range(horizon, T):
        model = fremen_fit(o[: t - horizon + 1], periods, order=order, prior=prior)
        p[t] = fremen_predict(model, float(t), p_floor=p_floor)
    return p, note


# --------------------------------------------------------------------------------------
# Exponential forgetting
# --------------------------------------------------------------------------------------
def forgetting_weights(t: int, lam: float) -> torch.Tensor:
    """Weights of steps 0..t-1 in the prediction of step t: ``lam^(t-1-s)``.

    Returns:
        (t,) float64
    """
    if not (0.0 < lam <= 1.0):
        raise ValueError(f"lam must be in (0, 1], got {lam!r}")
    return lam ** torch.arange(t - 1, -1, -1, dtype=torch.float64)


def predict_forgetting(log_odds: torch.Tensor, lam: float = 0.8) -> torch.Tensor:
    """One-step predictions of an occupancy grid with exponential forgetting.

    ``p[t] = sigmoid(sum_{s<t} lam^(t-1-s) L_s)``, by the recursion ``S_t = lam S_{t-1} + L_{t-1}``.

    Args:
        log_odds: (T, H, W)
        lam: forgetting factor in (0, 1]
    Returns:
        (T, H, W), p[0] = 1/2
    """
    L = _check_L(log_odds)
    if not (0.0 < lam <= 1.0):
        raise ValueError(f"lam must be in (0, 1], got {lam!r}")
    S = torch.zeros(L.shape[1:], dtype=L.dtype)
    p = torch.empty_like(L)
    for t in range(L.shape[0]):
        p[t] = torch.sigmoid(S)
        S = lam * S + L[t]
    return p
