"""MAP estimation of the Markov-chain field from per-step evidence (paper Sections 3-4).

Input: an :class:`~torchmap.model.evidence.Evidence` or ``log_odds`` (T, H, W), one log-odds number
per cell and step, 0 = not observed in that step. Output: a :class:`~torchmap.model.dynmap.DynamicMap`.
The objective every GRF solver maximises is the log posterior of the logits l11 = logit(a11),
l22 = logit(a22) and the initial occupancy probabilities rho (no prior on rho, as the paper's
eq 62):

    F(l11, l22, rho) = sum_c log p(O_c | a_c, rho_c) - U(l11) / 2 - U(l22) / 2      (+ const)

with U the GRF quadratic form (eq 40). The optimiser works on whitened parameters w with
l = mu + K^(1/2) w, so that U = |w|^2 (docs/design.md "Whitening").

This module is the set-up. :func:`fit_map` composes three components, the way a likelihood, a
prior and an optimiser are composed:

- the emission (:mod:`torchmap.model.emission`): a spec, ``PaperLogOdds()`` (the paper's fixed
  log-odds) or ``LearnedRates(...)`` (hit rates learned in the same objective), or its name;
- the prior (:class:`torchmap.prior.base.GRFPrior`: a ``PRIORS`` kind, the OU kernel, the prior
  means), a kind name or a built ``LogitPrior``. ``"dense"`` covers the observed cells only
  (Cholesky of K_II); unobserved cells are then predicted by ``kernel.predict`` (eqs 66-67,
  71). ``"fft"`` and ``"auto"`` (:mod:`torchmap.prior.fft`) are a matrix-free prior over the
  whole grid: with a prior covering every cell the unobserved cells come out of the same
  optimisation (the joint MAP equals the paper's two-step answer, docs/design.md "GP prediction")
  and no predict step is needed;
- the solver (:class:`torchmap.inference.solvers.base.Solver`, registry ``SOLVERS``, one module
  each): ``MapSolver`` ("map"), ``EMSolver`` ("em"), ``PaperSolver`` ("paper", the paper's own
  procedure, to reproduce its Figures 14-21) and ``IndependentSolver`` ("independent",
  per-cell Baum-Welch, the baseline), or its name.

It checks the evidence, lets the solver prepare it (``Solver.prepare``: the paper's fake
unknown observations), builds the emission model over the observed cells and the prior (none
where ``Solver.requires_prior`` is false), hands a
:class:`~torchmap.inference.solvers.base.Problem` to ``solver.solve`` and assembles the map
(GP prediction of the cells the prior does not cover). Nothing in it names a solver.

Imports go one way: ``inference.fit -> inference.solvers -> prior``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import torch

from torchmap.model import hmm
from torchmap.model.dynmap import STATE_COUNT_LAYERS, DynamicMap
from torchmap.model.emission import LearnedRates, PaperLogOdds, emission_spec
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.inference.solvers import (
    SOLVERS, EMSolver, IndependentSolver, MapSolver, PaperSolver, Problem, Solver, make_solver,
)
from torchmap.prior.base import GRFPrior
from torchmap.prior.kernel import OUKernel, predict

__all__ = ["fit_map", "make_prior_spec", "GRFPrior", "LearnedRates", "PaperLogOdds", "Solver", "MapSolver", "EMSolver",
           "PaperSolver", "IndependentSolver"]


# --------------------------------------------------------------------------------------
# The three components: emission, prior, solver
# --------------------------------------------------------------------------------------
def make_prior_spec(prior="dense", *, lengthscale: float | None = None, variance: float | None = None,
                    mean_a11: float | None = None, mean_a22: float | None = None) -> GRFPrior:
    """The :class:`~torchmap.prior.base.GRFPrior` of ``fit_map(prior=..., lengthscale=..., ...)``.

    Args:
        prior: a GRFPrior, a name in ``PRIORS`` or a built ``LogitPrior`` (then with the default
            kernel and means unless the keywords say otherwise)
        lengthscale [grid unit], variance [logit^2]: replace the spec's OU kernel's when not None
        mean_a11, mean_a22: replace the spec's prior means when not None
    Raises:
        ValueError: an unknown prior, a non-positive length-scale / variance, a mean outside (0, 1).
    """
    spec = prior if isinstance(prior, GRFPrior) else GRFPrior(kind=prior)
    changes = {k: v for k, v in (("mean_a11", mean_a11), ("mean_a22", mean_a22)) if v is not None}
    if lengthscale is not None or variance is not None:
        k = spec.kernel
        changes["kernel"] = OUKernel(lengthscale=k.lengthscale if lengthscale is None else _positive("lengthscale", lengthscale),
                                     variance=k.variance if variance is None else _positive("variance", variance))
    return dataclasses.replace(spec, **changes) if changes else spec


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


# --------------------------------------------------------------------------------------
# The public entry point
# --------------------------------------------------------------------------------------
def _seen(log_odds: torch.Tensor, counts) -> torch.Tensor:
    """Where the evidence observed a cell: L != 0, or a hit or a pass counted (any shape)."""
    seen = log_odds != 0
    if counts is not None:
        seen = seen | (counts[0] + counts[1] > 0)
    return seen


def _seen_steps(log_odds: torch.Tensor, counts, cells: torch.Tensor) -> torch.Tensor:
    """(n, T) bool: the steps in which each of ``cells`` was observed (:func:`_seen`).

    Built one step at a time from the (T, H, W) evidence, so that no (T, n) temporary is made.
    """
    T = log_odds.shape[0]
    out = torch.empty((cells.numel(), T), dtype=torch.bool, device=log_odds.device)

    def at(x: torch.Tensor, t: int) -> torch.Tensor:
        return x[t].reshape(-1).index_select(0, cells)

    for t in range(T):  # T steps, each vectorised over the cells
        out[:, t] = _seen(at(log_odds, t), None if counts is None else tuple(at(c, t) for c in counts))
    return out


def fit_map(
    evidence,
    grid: Grid,
    *,
    emission="auto",
    prior="dense",
    solver="map",
    device=None,
    dtype: torch.dtype = torch.float64,
    progress: bool | str = False,
    callback: Callable[[dict], None] | None = None,
    state: dict | None = None,
    warm_start: DynamicMap | None = None,
    lengthscale: float | None = None,
    variance: float | None = None,
    mean_a11: float | None = None,
    mean_a22: float | None = None,
    init_a: float | None = None,
    max_iter: int | None = None,
    tol: float | None = None,
    options: dict | None = None,
    emission_options: dict | None = None,
    predict_variance: bool = True,
) -> DynamicMap:
    """Estimate the Markov-chain field from per-step evidence (or per-loop log-odds grids).

    Three components, as a likelihood, a prior and an optimiser: ``emission`` (how a step's
    evidence depends on a cell's state), ``prior`` (the GRF on the two logit fields) and
    ``solver`` (what maximises the posterior). Each is an object or a string shortcut for one
    with its defaults; the keywords after ``warm_start`` are shortcuts that replace one setting
    of a component. Observed cells (at least one step with evidence) are estimated by the
    solver; with the dense prior the others are then predicted by GP regression on the observed
    cells' logits (eqs 66-67, 71) and get their predictive variance.

    Args:
        evidence: a :class:`~torchmap.model.evidence.Evidence` (per-step hits, passes and log-odds),
            or a (T, H, W) tensor of per-loop log-odds (0 = not observed in that loop), T >= 2, finite.
        grid: the Grid, ``grid.shape == (H, W)``; its resolution and the length-scale share a unit.
        emission: the observation model (:mod:`torchmap.model.emission`): a spec,
            :class:`~torchmap.model.emission.PaperLogOdds` (the fixed log-odds of the evidence,
            eqs 26-31) or :class:`~torchmap.model.emission.LearnedRates` (hit rates per state
            learned in the same objective, ``fixed=True`` held at ``init``; needs evidence with
            hits and passes), or a name: "auto" (default: "learned" when the evidence carries
            hits and passes, as the CLI, else "paper"), "paper", "learned", "counts_fixed".
        prior: the GRF prior: a :class:`~torchmap.prior.base.GRFPrior` (kind, OU kernel, prior
            means), a name in ``PRIORS`` ("dense" default, "fft", "auto") or a built
            ``LogitPrior`` (zero-mean field; its ``cells`` must contain every observed cell); a
            name or object gets the GRFPrior defaults (l = 3, sigma_f^2 = 25, means 0.5 / 0.5).
        solver: a :class:`~torchmap.inference.solvers.base.Solver` (``MapSolver(max_iter=...,
            tol=..., emission_every=..., history_size=..., keep_curvature=...)``, ``EMSolver``,
            ``PaperSolver(fake_more_than=..., fake_n=..., halt_at=..., trace_cells=...)``,
            ``IndependentSolver``) or a key of ``SOLVERS`` ("map" default, "em", "paper",
            "independent") for one with its defaults.
        device, dtype: where and in what precision to compute (float64 CPU by default; float32
            on GPU works). The returned map's tensors live there too.
        progress: show a tqdm bar over iterations with the objective in the postfix; a string
            names the stage on the bar ("fit" -> "fit (MAP)").
        callback: called as ``callback(state)`` after each iteration; "em" and "map" states are
            dicts {"solver", "iteration", "w" (2, n), "rho" (n_obs,), "log_rho" (n_obs, 2), "history"} of plain
            tensors and lists that can be passed back as ``state=`` to resume ("em" adds "accel",
            its SQUAREM step control and counters).
        state: a state from ``callback`` to resume from (solvers with ``resumable``: "em", "map").
        warm_start: a DynamicMap on the same grid (e.g. the fit of slightly different evidence)
            whose logits, rho and learned emission rates are the starting point of "em" / "map"
            (a fresh convergence monitor; unlike ``state``, which resumes an interrupted run).
        lengthscale, variance: replace the prior's OU kernel length-scale l [grid unit] / signal
            variance sigma_f^2 [logit^2], > 0.
        mean_a11, mean_a22: replace the prior means of a11, a22 (probabilities in (0, 1)).
        init_a, max_iter, tol: replace the solver's starting a11 = a22 in (0, 1), iteration cap
            (>= 1) and relative tolerance (>= 0); None keeps the solver's (map 150 LBFGS
            iterations and 1e-8, as the CLI; em 200 SQUAREM cycles and 1e-10; paper 800 and 0 =
            run to max_iter; independent 200 and 1e-9).
        options: replace the solver's own settings (its class's fields, e.g. for "paper":
            {"trace_cells": [c1, c2, c3, c4], "halt_at": 0.995}; for "em": {"mstep_max_iter": 50,
            "accelerate": "squarem"} ("none": plain EM)).
        emission_options: with an emission name "learned" / "counts_fixed": the LearnedRates
            fields ``classes`` ((H, W) int64 emission class of every cell, default one class),
            ``init`` ((q_occ, q_free), default (0.5, 0.01)), ``prior_occ`` / ``prior_free``
            (Beta (a, b), default flat).
        predict_variance: compute the prior's predictive variance of the covered, unobserved
            cells (its ``predictive_variance`` hook, e.g. the FFT prior's local kriging);
            False leaves them NaN in ``logit_variance``: for a map that is only read for its
            logits and rho (a warm start, step posteriors), which the variance does not change.
    Returns:
        DynamicMap with ``meta`` = {solver, prior, kernel, mean_a11, mean_a22, mean_logit_a11,
        mean_logit_a22, init_a, iterations, converged, n_observed, T, dtype, device, options
        (the solver's own settings), timings [s], emission, the solver's extras} and
        ``history`` holding the solver's monitor (``to_dict``) and any traces.
    Raises:
        ValueError: on a bad argument (wrong shape, NaN/inf, a probability outside (0, 1), a
            non-positive length-scale/variance, no observed cell, unknown solver/prior/option).
    """
    t_start = time.perf_counter()
    # --- the components --------------------------------------------------------------------
    if not isinstance(grid, Grid):
        raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
    solver = make_solver(solver, max_iter=max_iter, tol=tol, init_a=init_a, options=options)
    spec = make_prior_spec(prior, lengthscale=lengthscale, variance=variance, mean_a11=mean_a11, mean_a22=mean_a22)
    if solver.requires_prior and isinstance(spec.kind, str):
        spec = dataclasses.replace(spec, kind=solver.prior_kind(spec.kind))
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype (torch.float64 or torch.float32), got {dtype!r}")
    if callback is not None and not callable(callback):
        raise ValueError("callback must be callable (state) -> None")
    device = torch.device("cpu") if device is None else torch.device(device)
    H, W = grid.shape
    has_counts = isinstance(evidence, Evidence) and evidence.has_counts
    emission = emission_spec(emission, emission_options, has_counts=has_counts)

    # --- the evidence ----------------------------------------------------------------------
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
    if emission.needs_counts and counts is None:
        raise ValueError(f'emission "{emission.name}" needs evidence with hits and passes (a torchmap.model.evidence.Evidence '
                         "built with counts), not log-odds alone")
    T = log_odds.shape[0]
    log_odds, prepared = solver.prepare(log_odds)  # the solver's own changes to the evidence (e.g. the paper's)

    if counts is not None:
        counts = tuple(c.to(device=device, dtype=dtype) for c in counts)
    # the (T, H, W) mask (95 MB at 10^6 cells x 100 loops) is not held through the solve (_seen_steps)
    observed = _seen(log_odds, counts).any(dim=0)  # (H, W)
    obs_cells = torch.nonzero(observed.reshape(-1)).squeeze(-1)  # (n_obs,)
    n_obs = int(obs_cells.numel())
    if n_obs == 0:
        raise ValueError("log_odds has no observed cell (every entry is 0); at least one L != 0 is needed")
    emission_model = emission.build(log_odds, counts, obs_cells, grid, shared=log_odds is given)
    kernel = spec.kernel
    mean_logit = spec.mean_logit(dtype, device)

    # --- prior -----------------------------------------------------------------------------
    prior_obj, obs_pos, prior_name = None, None, None
    if solver.requires_prior:
        prior_name = spec.name
        prior_obj = spec.build(grid, obs_cells, dtype, device)
        cells = torch.as_tensor(prior_obj.cells, device=device).to(torch.int64)
        pos_of = torch.full((grid.n_cells,), -1, dtype=torch.int64, device=device)
        pos_of[cells] = torch.arange(cells.numel(), device=device)
        obs_pos = pos_of[obs_cells]
        if bool((obs_pos < 0).any()):
            raise ValueError("prior.cells must contain every observed cell")
        zero = prior_obj.to_logit(torch.zeros(2, prior_obj.n, dtype=dtype, device=device))
        if tuple(zero.shape) != (2, cells.numel()) or bool(zero.abs().max() > 0):
            raise ValueError("prior.to_logit must map w (2, n) to a zero-mean field (2, n_points) (to_logit(0) = 0)")

    if warm_start is not None or state is not None:
        if not solver.resumable:
            what = "warm_start" if warm_start is not None else "state"
            resumable = sorted(n for n, c in SOLVERS.items() if c.resumable)
            raise ValueError(f"{what} applies to the solvers {resumable}, not {solver.name!r}")
    if warm_start is not None:
        if not isinstance(warm_start, DynamicMap) or warm_start.shape != (H, W):
            raise ValueError(f"warm_start must be a DynamicMap on the ({H}, {W}) grid")
        if state is not None:
            raise ValueError("give warm_start or state (resume), not both")
        ws = warm_start.meta.get("emission") or {}
        if emission_model.learned and ws.get("name") == emission_model.state()["name"]:
            emission_model.load_state({"q_occ": ws["q_occ"], "q_free": ws["q_free"]})  # rates only
    opts = solver.options()
    problem = Problem(
        grid=grid, emission=emission_model, obs_cells=obs_cells, mean_logit=mean_logit,
        init_logit=math.log(solver.init_a) - math.log1p(-solver.init_a), kernel=kernel, prior=prior_obj,
        obs_pos=obs_pos, max_iter=solver.max_iter, tol=float(solver.tol), progress=progress, callback=callback,
        state=state, options=opts, dtype=dtype, device=device, warm=warm_start,
    )
    t_setup = time.perf_counter()
    sol = solver.solve(problem)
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
        var[rest] = kernel.variance  # no GP step: the prior variance
    covered_unobs = covered & ~flat_obs
    if bool(covered_unobs.any()):
        pv = getattr(prior_obj, "predictive_variance", None)
        if pv is not None and predict_variance:
            var[sol.cells] = torch.where(flat_obs[sol.cells], torch.zeros_like(var[sol.cells]), pv(flat_obs[sol.cells]))
        else:
            var[covered_unobs] = math.nan
    rho = torch.full((n_cells,), 0.5, dtype=dtype, device=device)
    rho[obs_cells] = sol.rho_obs.to(dtype)
    # What the fitted chains say of each observed cell's record: the evidence of the classes
    # (DynamicMap.classify), computed once here where the emission model is at hand.
    with torch.no_grad():
        stats = hmm.record_statistics(emission_model.scaled(), logit[0, obs_cells], logit[1, obs_cells],
                                      rho[obs_cells], _seen_steps(log_odds, counts, obs_cells))
    state_counts = torch.full((len(STATE_COUNT_LAYERS), n_cells), math.nan, dtype=torch.float64, device=device)
    state_counts[:, obs_cells] = stats
    t_end = time.perf_counter()

    meta = {
        "solver": solver.name,
        "prior": prior_name,
        "kernel": {"name": "ou", "lengthscale": kernel.lengthscale, "variance": kernel.variance},
        "mean_a11": spec.mean_a11,
        "mean_a22": spec.mean_a22,
        "mean_logit_a11": float(mean_logit[0]),
        "mean_logit_a22": float(mean_logit[1]),
        "init_a": solver.init_a,
        "iterations": sol.iterations,
        "converged": bool(sol.converged),
        "n_observed": n_obs,
        "T": T,
        "dtype": str(dtype).replace("torch.", ""),
        "device": str(device),
        "options": opts,
        "timings": {"setup_s": t_setup - t_start, "solve_s": t_solve - t_setup, "assemble_s": t_end - t_solve,
                    "total_s": t_end - t_start},
    }
    meta.update(prepared)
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
        whitened=sol.extra.get("w"),
    )
