"""MAP estimation of the Markov-chain field from per-step evidence (paper Sections 3-4).

Input: an :class:`~torchmap.model.evidence.Evidence` or ``log_odds`` (T, H, W), one log-odds number
per cell and step, 0 = not observed in that step. Output: a :class:`~torchmap.model.dynmap.DynamicMap`.
The objective every GRF solver maximises is the log posterior of the logits l11 = logit(a11),
l22 = logit(a22) and the initial occupancy probabilities rho (no prior on rho, as the paper's
eq 62):

    F(l11, l22, rho) = sum_c log p(O_c | a_c, rho_c) - U(l11) / 2 - U(l22) / 2      (+ const)

with U the GRF quadratic form (eq 40). The optimiser works on whitened parameters w with
l = mu + K^(1/2) w, so that U = |w|^2 (docs/design.md "Whitening").

This module is the set-up: :func:`fit_map` checks its arguments, builds the emission model
(:mod:`torchmap.model.emission`) and the prior, hands a
:class:`~torchmap.inference.solvers.base.Problem` to the chosen solver and assembles the map
(GP prediction of the cells the prior does not cover).

Solvers (registry ``SOLVERS``, :mod:`torchmap.inference.solvers`, one module each): ``"em"``,
``"map"``, ``"paper"`` (the paper's own procedure, to reproduce its Figures 14-21),
``"independent"`` (per-cell Baum-Welch, the baseline).

Priors (registry ``PRIORS``, :mod:`torchmap.prior`): ``"dense"`` covers the observed cells only
(Cholesky of K_II); unobserved cells are then predicted by ``kernel.predict`` (eqs 66-67, 71).
``"fft"`` and ``"auto"`` (:mod:`torchmap.prior.fft`) are a matrix-free prior over the whole
grid: with a prior covering every cell the unobserved cells come out of the same optimisation
(the joint MAP equals the paper's two-step answer, docs/design.md "GP prediction") and no predict
step is needed.

Imports go one way: ``inference.fit -> inference.solvers -> prior``.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import torch

from torchmap.model import hmm
from torchmap.model.dynmap import STATE_COUNT_LAYERS, DynamicMap
from torchmap.model.emission import EMISSIONS, FixedLogOdds, LearnedHitRate
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.inference.solvers import SOLVERS, Problem, fake_unknown_mask
from torchmap.prior import PRIORS, LogitPrior
from torchmap.prior.kernel import OUKernel, predict

__all__ = ["fit_map"]


# --------------------------------------------------------------------------------------
# The public entry point
# --------------------------------------------------------------------------------------
def _build_emission(name: str, opts: dict, log_odds: torch.Tensor, counts, obs_cells: torch.Tensor, grid: Grid,
                    shared: bool = False):
    """The emission model over the observed cells (rows in ``obs_cells`` order).

    ``shared``: ``log_odds`` is the caller's tensor (not a converted copy), which the model
    may then reference instead of copying its observed cells.
    """
    T = log_odds.shape[0]
    if name == "paper":
        if opts:
            raise ValueError(f'emission_options: the "paper" emission takes none, got {sorted(opts)}')
        if shared:  # the caller's own tensor: read its columns block by block, no (n, T) copy
            return FixedLogOdds(log_odds.reshape(T, -1), cells=obs_cells)
        return FixedLogOdds(log_odds.reshape(T, -1)[:, obs_cells].T)  # a converted copy: keep only these cells
    known = {"classes", "init", "prior_occ", "prior_free"}
    unknown = set(opts) - known
    if unknown:
        raise ValueError(f"emission_options: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    classes = opts.get("classes")
    n_classes = None
    if classes is not None:
        classes = torch.as_tensor(classes).to(device=log_odds.device, dtype=torch.int64)
        if tuple(classes.shape) != tuple(grid.shape):
            raise ValueError(f"emission_options['classes'] must be an (H, W) = {grid.shape} int map, got {tuple(classes.shape)}")
        n_classes = int(classes.max()) + 1
        classes = classes.reshape(-1)[obs_cells]
    hits, passes = (c.reshape(T, -1)[:, obs_cells].T for c in counts)
    kw = {k: tuple(float(v) for v in opts[k]) for k in ("init", "prior_occ", "prior_free") if k in opts}
    return LearnedHitRate(hits, passes, classes, n_classes=n_classes, fixed=(name == "counts_fixed"), **kw)


def _probability(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}") from None
    if not (0.0 < v < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}")
    return v


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def fit_map(
    evidence,
    grid: Grid,
    *,
    solver: str = "map",
    lengthscale: float = 3.0,
    variance: float = 25.0,
    mean_a11: float = 0.5,
    mean_a22: float = 0.5,
    init_a: float = 0.5,
    max_iter: int | None = None,
    tol: float | None = None,
    device=None,
    dtype: torch.dtype = torch.float64,
    progress: bool | str = False,
    prior="dense",
    callback: Callable[[dict], None] | None = None,
    state: dict | None = None,
    options: dict | None = None,
    emission: str = "auto",
    emission_options: dict | None = None,
    warm_start: DynamicMap | None = None,
) -> DynamicMap:
    """Estimate the Markov-chain field from per-step evidence (or per-loop log-odds grids).

    Observed cells (at least one loop with L != 0) are estimated by the chosen solver; with the
    dense prior the others are then predicted by GP regression on the observed cells' logits
    (eqs 66-67, 71) and get their predictive variance.

    Args:
        evidence: a :class:`~torchmap.model.evidence.Evidence` (per-step hits, passes and log-odds),
            or a (T, H, W) tensor of per-loop log-odds (0 = not observed in that loop), T >= 2, finite.
        grid: the Grid, ``grid.shape == (H, W)``; its resolution and the length-scale share a unit.
        solver: a key of ``SOLVERS``: "map" (default), "em", "paper", "independent".
        lengthscale: OU kernel length-scale l [grid unit], > 0 (the paper: 3 cells).
        variance: OU kernel signal variance sigma_f^2 [logit^2], > 0 (the paper: 25).
        mean_a11, mean_a22: prior mean of a11, a22 as probabilities in (0, 1); the GRF mean is
            their logit. Default 0.5 / 0.5 (logit 0, as the CLI): an uninformed parameter then
            sits at Table 2's "unknown" value. The paper's (0.9, 0.99) turn never-occupied free
            cells into "low dynamic" at a converged optimum, because such cells carry no
            information on a11 (docs/design.md "Prior means").
        init_a: initial a11 = a22 in (0, 1) (the paper: 0.5).
        max_iter: iteration cap; None = the solver's default (map 150 LBFGS iterations, as the
            CLI; em 200 SQUAREM cycles of up to 3 EM steps each, paper 800, independent 200).
        tol: relative change of the objective that counts as converged; None = the solver's
            default (map 1e-8, as the CLI; em 1e-10, paper 0 = run to max_iter, independent 1e-9).
        device, dtype: where and in what precision to compute (float64 CPU by default; float32
            on GPU works). The returned map's tensors live there too.
        progress: show a tqdm bar over iterations with the objective in the postfix; a string
            names the stage on the bar ("fit" -> "fit (MAP)").
        prior: "dense", another key of ``PRIORS`` ("fft", "auto"), or a ``LogitPrior`` object (zero-mean field; its ``cells`` must contain
            every observed cell).
        callback: called as ``callback(state)`` after each iteration; "em" and "map" states are
            dicts {"solver", "iteration", "w" (2, n), "rho" (n_obs,), "log_rho" (n_obs, 2), "history"} of plain
            tensors and lists that can be passed back as ``state=`` to resume ("em" adds "accel",
            its SQUAREM step control and counters).
        state: a state from ``callback`` to resume from ("em", "map").
        options: solver-specific settings (see each solver's docstring), e.g. for "paper":
            {"trace_cells": [c1, c2, c3, c4], "halt_at": 0.995}; for "em": {"mstep_max_iter": 50,
            "accelerate": "squarem"} ("none": plain EM).
        emission: the observation model (:mod:`torchmap.model.emission`): "auto" (default: "learned"
            when the evidence carries hits and passes, as the CLI, else "paper"), "paper" (the
            fixed log-odds of the evidence, eqs 26-31), "learned" (hit rates per state learned
            in the same objective; needs evidence with hits and passes) or "counts_fixed" (the
            same model with the rates held at ``emission_options["init"]``).
        emission_options: for "learned" / "counts_fixed": ``classes`` ((H, W) int64 emission
            class of every cell, default one class), ``init`` ((q_occ, q_free), default
            (0.5, 0.01)), ``prior_occ`` / ``prior_free`` (Beta (a, b), default flat).
        warm_start: a DynamicMap on the same grid (e.g. the fit of slightly different evidence)
            whose logits, rho and learned emission rates are the starting point of "em" / "map"
            (a fresh convergence monitor; unlike ``state``, which resumes an interrupted run).
    Returns:
        DynamicMap with ``meta`` = {solver, prior, kernel, mean_a11, mean_a22, mean_logit_a11,
        mean_logit_a22, init_a, iterations, converged, n_observed, T, timings [s], ...} and
        ``history`` holding the solver's monitor (``to_dict``) and any traces.
    Raises:
        ValueError: on a bad argument (wrong shape, NaN/inf, a probability outside (0, 1), a
            non-positive length-scale/variance, no observed cell, unknown solver/prior/option).
    """
    t_start = time.perf_counter()
    # --- checks --------------------------------------------------------------------------
    if not isinstance(grid, Grid):
        raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {solver!r}")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype (torch.float64 or torch.float32), got {dtype!r}")
    lengthscale = _positive("lengthscale", lengthscale)
    variance = _positive("variance", variance)
    mean_a11 = _probability("mean_a11", mean_a11)
    mean_a22 = _probability("mean_a22", mean_a22)
    init_a = _probability("init_a", init_a)
    if max_iter is not None and not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be None or an integer >= 1, got {max_iter!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be None or a finite number >= 0, got {tol!r}")
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"options must be None or a dict, got {type(options).__name__}")
    if callback is not None and not callable(callback):
        raise ValueError("callback must be callable (state) -> None")
    device = torch.device("cpu") if device is None else torch.device(device)
    H, W = grid.shape
    if emission not in EMISSIONS + ("auto",):
        raise ValueError(f"emission must be one of {EMISSIONS + ('auto',)}, got {emission!r}")
    if emission_options is not None and not isinstance(emission_options, dict):
        raise ValueError(f"emission_options must be None or a dict, got {type(emission_options).__name__}")
    if isinstance(evidence, Evidence):
        if evidence.grid.shape != (H, W):
            raise ValueError(f"evidence is on a {evidence.grid.shape} grid, grid is {(H, W)}")
        log_odds, counts = evidence.log_odds, (evidence.hits, evidence.passes) if evidence.has_counts else None
    else:
        log_odds, counts = torch.as_tensor(evidence), None
        if log_odds.ndim != 3 or tuple(log_odds.shape[1:]) != (H, W):
            raise ValueError(f"log_odds must have shape (T, H, W) = (T, {H}, {W}), got {tuple(log_odds.shape)}")
        if not (log_odds.is_floating_point() or log_odds.dtype in (torch.int32, torch.int64, torch.int16)):
            raise ValueError(f"log_odds must be a real tensor, got dtype {log_odds.dtype}")
    if log_odds.shape[0] < 2:
        raise ValueError(f"log_odds must hold at least two loops (T >= 2), got T = {log_odds.shape[0]}")
    given = log_odds
    log_odds = log_odds.to(device=device, dtype=dtype)
    # loop by loop: isfinite makes a full-size temporary (0.8 GB at 10^6 cells x 100 loops)
    if not all(bool(torch.isfinite(lo).all()) for lo in log_odds):
        raise ValueError("log_odds must be finite (no NaN or inf); use 0 for 'not observed'")
    if emission == "auto":
        emission = "learned" if counts is not None else "paper"
    if emission != "paper" and counts is None:
        raise ValueError(f'emission "{emission}" needs evidence with hits and passes (a torchmap.model.evidence.Evidence '
                         "built with counts), not log-odds alone")
    T = log_odds.shape[0]
    opts = dict(options or {})

    # --- the paper's fake unknown observations (Section 6.4) -----------------------------
    n_faked_cells = 0
    if solver == "paper":
        more_than = int(opts.get("fake_more_than", 95))
        n_fake = int(opts.get("fake_n", 45))
        if n_fake > 0:
            fake = fake_unknown_mask(log_odds, more_than=more_than, n_fake=n_fake)
            n_faked_cells = int(fake.any(dim=0).sum())
            log_odds = torch.where(fake, torch.zeros_like(log_odds), log_odds)

    seen = log_odds != 0
    if counts is not None:
        counts = tuple(c.to(device=device, dtype=dtype) for c in counts)
        seen = seen | (counts[0] + counts[1] > 0)
    observed = seen.any(dim=0)  # (H, W)
    obs_cells = torch.nonzero(observed.reshape(-1)).squeeze(-1)  # (n_obs,)
    n_obs = int(obs_cells.numel())
    if n_obs == 0:
        raise ValueError("log_odds has no observed cell (every entry is 0); at least one L != 0 is needed")
    emission_model = _build_emission(emission, dict(emission_options or {}), log_odds, counts, obs_cells, grid,
                                     shared=log_odds is given)
    kernel = OUKernel(lengthscale=lengthscale, variance=variance)
    mean_logit = torch.tensor(
        [math.log(mean_a11) - math.log1p(-mean_a11), math.log(mean_a22) - math.log1p(-mean_a22)], dtype=dtype, device=device
    )

    # --- prior -----------------------------------------------------------------------------
    prior_obj, obs_pos, prior_name = None, None, None
    if solver != "independent":
        if isinstance(prior, str):
            if prior not in PRIORS:
                raise ValueError(f"prior must be one of {sorted(PRIORS)} or a LogitPrior object, got {prior!r}")
            prior_name = prior
            prior_obj = PRIORS[prior](grid, obs_cells, kernel, dtype, device)
        elif isinstance(prior, LogitPrior):
            prior_name = type(prior).__name__
            prior_obj = prior
        else:
            raise ValueError(f"prior must be a name in {sorted(PRIORS)} or an object with n, cells, to_logit; got {prior!r}")
        cells = torch.as_tensor(prior_obj.cells, device=device).to(torch.int64)
        pos_of = torch.full((grid.n_cells,), -1, dtype=torch.int64, device=device)
        pos_of[cells] = torch.arange(cells.numel(), device=device)
        obs_pos = pos_of[obs_cells]
        if bool((obs_pos < 0).any()):
            raise ValueError("prior.cells must contain every observed cell")
        zero = prior_obj.to_logit(torch.zeros(2, prior_obj.n, dtype=dtype, device=device))
        if tuple(zero.shape) != (2, cells.numel()) or bool(zero.abs().max() > 0):
            raise ValueError("prior.to_logit must map w (2, n) to a zero-mean field (2, n_points) (to_logit(0) = 0)")

    if warm_start is not None:
        if not isinstance(warm_start, DynamicMap) or warm_start.shape != (H, W):
            raise ValueError(f"warm_start must be a DynamicMap on the ({H}, {W}) grid")
        if solver not in ("em", "map"):
            raise ValueError(f'warm_start applies to the "em" and "map" solvers, not {solver!r}')
        if state is not None:
            raise ValueError("give warm_start or state (resume), not both")
        ws = warm_start.meta.get("emission") or {}
        if emission_model.learned and ws.get("name") == emission_model.state()["name"]:
            emission_model.load_state({"q_occ": ws["q_occ"], "q_free": ws["q_free"]})  # rates only
    problem = Problem(
        grid=grid, emission=emission_model, obs_cells=obs_cells, mean_logit=mean_logit,
        init_logit=math.log(init_a) - math.log1p(-init_a), kernel=kernel, prior=prior_obj, obs_pos=obs_pos,
        max_iter=max_iter, tol=tol, progress=progress, callback=callback, state=state, options=opts,
        dtype=dtype, device=device, warm=warm_start,
    )
    t_setup = time.perf_counter()
    sol = SOLVERS[solver](problem)
    t_solve = time.perf_counter()

    # --- assemble the map ----------------------------------------------------------------
    n_cells = grid.n_cells
    logit = mean_logit[:, None].expand(2, n_cells).clone()  # (2, H*W) prior mean by default
    logit[:, sol.cells] = sol.logit.to(dtype)
    var = torch.zeros(n_cells, dtype=dtype, device=device)
    covered = torch.zeros(n_cells, dtype=torch.bool, device=device)
    covered[sol.cells] = True
    flat_obs = observed.reshape(-1)
    rest = ~covered
    if sol.predict_rest and bool(rest.any()):
        centers = grid.centers(dtype=dtype, device=device)
        centred = logit[:, obs_cells] - mean_logit[:, None]
        mean, v = predict(centers[obs_cells], centred, centers[rest], kernel, 0.0, 0.0)
        logit[:, rest] = mean + mean_logit[:, None]
        var[rest] = v
    elif bool(rest.any()):
        var[rest] = variance  # no GP step: the prior variance
    covered_unobs = covered & ~flat_obs
    if bool(covered_unobs.any()):
        pv = getattr(prior_obj, "predictive_variance", None)
        if pv is not None:
            var[sol.cells] = torch.where(flat_obs[sol.cells], torch.zeros_like(var[sol.cells]), pv(flat_obs[sol.cells]))
        else:
            var[covered_unobs] = math.nan
    rho = torch.full((n_cells,), 0.5, dtype=dtype, device=device)
    rho[obs_cells] = sol.rho_obs.to(dtype)
    # What the fitted chains say of each observed cell's record: the evidence of the classes
    # (DynamicMap.classify), computed once here where the emission model is at hand.
    with torch.no_grad():
        stats = hmm.record_statistics(emission_model.scaled(), logit[0, obs_cells], logit[1, obs_cells],
                                      rho[obs_cells], seen.reshape(T, -1)[:, obs_cells].T)
    state_counts = torch.full((len(STATE_COUNT_LAYERS), n_cells), math.nan, dtype=torch.float64, device=device)
    state_counts[:, obs_cells] = stats
    t_end = time.perf_counter()

    meta = {
        "solver": solver,
        "prior": prior_name,
        "kernel": {"name": "ou", "lengthscale": lengthscale, "variance": variance},
        "mean_a11": mean_a11,
        "mean_a22": mean_a22,
        "mean_logit_a11": float(mean_logit[0]),
        "mean_logit_a22": float(mean_logit[1]),
        "init_a": init_a,
        "iterations": sol.iterations,
        "converged": bool(sol.converged),
        "n_observed": n_obs,
        "T": T,
        "dtype": str(dtype).replace("torch.", ""),
        "device": str(device),
        "options": {k: v for k, v in opts.items()},
        "timings": {"setup_s": t_setup - t_start, "solve_s": t_solve - t_setup, "assemble_s": t_end - t_solve,
                    "total_s": t_end - t_start},
    }
    if solver == "paper":
        meta["n_faked_cells"] = n_faked_cells
    meta["emission"] = emission_model.state()
    meta.update({k: v for k, v in sol.extra.items() if k != "w"})
    return DynamicMap(
        grid=grid,
        logit_a11=logit[0].reshape(H, W),
        logit_a22=logit[1].reshape(H, W),
        rho=rho.reshape(H, W),
        logit_variance=torch.stack([var, var]).reshape(2, H, W),
        observed=observed,
        history=sol.history,
        meta=meta,
        state_counts=state_counts.reshape(len(STATE_COUNT_LAYERS), H, W),
    )
