"""One path from any source to the outputs: fit, evaluate, write (``python -m torchmap.fit``'s work).

Stages (each timed into report.json "timings")::

    source: SOURCES[input.source].load(ctx) -> SourceRun   torchmap.sources (their own stages)
    fit (the source's refinement when it has one)         torchmap.inference.fit.fit_map, with checkpoints
    classify, evaluate (truth, Table 1)                    DynamicMap.classify, torchmap.evaluation.metrics
    held-out scores (sources that ask for them)            torchmap.evaluation.heldout
    write                                                  map.npz, figures/*.png, report.json/.md
    diagnostics (source-specific, e.g. pose consistency)   the source's own

:func:`run` is the whole run for a resolved config; :func:`run_source` is everything after the
source, the same code for every source. ``OUT/config.toml`` (the resolved config) is written
first; ``OUT/checkpoint/`` holds what ``--resume`` reuses (the sources' per-step evidence, each
fit's state every ``run.checkpoint_every`` iterations through ``fit_map``'s callback, the
alignment rounds), matched against the config's fingerprint: a checkpoint written under a
different config is refused, not mixed in.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchmap import sources
from torchmap.config import Config, ConfigError, config_to_dict, config_to_toml
from torchmap.evaluation.heldout import heldout_evaluation
from torchmap.pipeline.figures import plot_heldout_logloss
from torchmap.evaluation.metrics import (
    confusion,
    evaluate_map,
    evidence_block,
    false_dynamic_block,
    free_point_traces,
    identifiable_cells,
    observation_counts,
    table1_free_points,
)
from torchmap.inference.fit import fit_map
from torchmap.inference.forward_sweeps import ForwardSweeps
from torchmap.io import atomic_savez, atomic_write_bytes, atomic_write_text
from torchmap.model.dynmap import FREE, ClassThresholds
from torchmap.model.posterior import step_log_odds
from torchmap.pipeline import interrupt
from torchmap.pipeline.components import emission_from_config, fit_components, lean_prior, solver_from_config
from torchmap.pipeline.report import write_report
from torchmap.sources import SOURCES, RunContext, SourceRun

__all__ = ["run", "run_source", "start_run", "fit_with_checkpoints", "save_map"]


# --------------------------------------------------------------------------------------
# The run's context: output folder, config.toml, checkpoints, stage clock
# --------------------------------------------------------------------------------------
class _StageClock:
    """Seconds per pipeline stage: ``lap(name)`` closes the stage that ran since the last lap."""

    def __init__(self, timings: dict[str, float]) -> None:
        self.timings = timings
        self.clock = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = now - self.clock
        self.clock = now


def _fingerprint(cfg: Config) -> str:
    """Hash of everything that changes the per-loop grids or the fit (not output paths or bars)."""
    d = config_to_dict(cfg)
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("out", "progress", "figures", "name")}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def start_run(cfg: Config, resume: bool = False) -> RunContext:
    """Output folder, checkpoint folder, the resolved config written next to the outputs, the
    config fingerprint that checkpoints are matched against, and the stage clock.

    Raises:
        ConfigError: ``run.out`` cannot be written (e.g. /proc/x, a read-only or full disk).
    """
    out = Path(cfg.run.out)
    ckpt = out / "checkpoint"
    try:
        ckpt.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.toml", config_to_toml(cfg))
    except OSError as err:  # e.g. --out /proc/x, a read-only or full disk
        raise ConfigError(f"run.out: cannot write to {cfg.run.out!r}: {err.strerror or err}") from None
    timings: dict[str, float] = {}
    return RunContext(cfg=cfg, out=out, ckpt=ckpt, fingerprint=_fingerprint(cfg), resume=resume, timings=timings,
                      lap=_StageClock(timings))


# --------------------------------------------------------------------------------------
# Fit
# --------------------------------------------------------------------------------------
def fit_with_checkpoints(ctx: RunContext, evidence, *, prior=None, state_name: str = "fit_state.pt", warm=None,
                         max_iter: int | None = None, label: str = "fit", emission: str | None = None,
                         predict_variance: bool = True):
    """``fit_map`` with the config's components (:func:`~torchmap.pipeline.components.fit_components`)
    and checkpoints.

    Args:
        ctx: the run (config, checkpoint folder, fingerprint, resume)
        evidence: the Evidence (T, H, W) to fit
        prior: a GRFPrior (e.g. :func:`~torchmap.pipeline.components.lean_prior`'s); None = the config's
        state_name: the fit state's file under ``ctx.ckpt`` (saved every ``run.checkpoint_every``
            iterations of "em" / "map"; resumed from with ``ctx.resume``)
        warm: a DynamicMap to start from (ignored when resuming)
        max_iter: iteration cap; None = the [fit] section's
        label: names the stage on the progress bar ("fit" -> "fit (MAP)")
        emission: the emission model to fit with; None = ``emission.model``
        predict_variance: the prior's predictive variance of unobserved cells (``fit_map``'s);
            False for an intermediate map (NaN there)
    Returns:
        (DynamicMap, whether the fit resumed from its checkpoint)
    """
    cfg, fingerprint = ctx.cfg, ctx.fingerprint
    emission_spec, config_prior, solver = fit_components(cfg, emission=emission)
    if emission_spec is None:
        emission_from_config(cfg)  # "forward" without rays: the config error that says so
    if max_iter is not None:
        solver = solver.replace(max_iter=max_iter)
    resumable = solver.resumable
    state_path = ctx.ckpt / state_name
    state = None
    if ctx.resume and resumable and state_path.is_file():
        saved = torch.load(state_path, weights_only=True)
        if saved.get("fingerprint") == fingerprint:
            state = saved["state"]

    def callback(st: dict) -> None:
        if resumable and int(st.get("iteration", 0)) % cfg.run.checkpoint_every == 0:
            buf = io.BytesIO()
            torch.save({"fingerprint": fingerprint, "state": st}, buf)
            atomic_write_bytes(state_path, buf.getvalue())
        interrupt.check()  # a Ctrl-C that Python swallowed (torchmap.pipeline.interrupt) stops the fit here

    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.run.dtype]
    dynmap = fit_map(
        evidence, evidence.grid, emission=emission_spec, prior=config_prior if prior is None else prior, solver=solver,
        device=cfg.run.device, dtype=dtype, progress=label if cfg.run.progress else False, callback=callback,
        state=state, warm_start=warm if state is None and resumable else None, predict_variance=predict_variance,
    )
    return dynmap, state is not None


# --------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------
def _evaluate(cfg: Config, source: SourceRun, dynmap, evidence) -> dict:
    """Classes, observation counts, and what the source allows: the truth blocks (Table 3,
    recall; the evidence block when the truth covers exactly the fitted steps), Table 1."""
    L = evidence.log_odds
    thresholds = ClassThresholds(**dataclasses.asdict(cfg.classify))
    pred = dynmap.classify(thresholds).cpu()
    counts_free, counts_occ = observation_counts(L)
    truth = None if source.truth is None else source.truth.labels
    evaluation, evidence_summary = {}, None
    if source.truth is not None:
        occupancy = source.truth.occupancy
        # the "identifiable" block needs the truth of exactly the loops that were fitted
        identifiable = identifiable_cells(evidence.seen, occupancy, truth) if occupancy.shape == L.shape else None
        evaluation = evaluate_map(dynmap, truth, thresholds, identifiable=identifiable)
        world = source.truth.world
        if identifiable is not None and world is not None and hasattr(world, "mixed_cells"):
            # the identifiable cells no object face crosses: their centre's label is the whole cell's
            mixed = world.mixed_cells(source.grid)
            evaluation["identifiable_unmixed"] = confusion(pred, truth, identifiable & dynmap.observed.cpu() & ~mixed)
        if identifiable is not None:
            evidence_summary = evidence_block(step_log_odds(dynmap, evidence), evidence.seen, occupancy, truth,
                                              cells=identifiable, hits=evidence.hits)

            evidence_summary["false_dynamic"] = false_dynamic_block(pred, truth, identifiable & dynmap.observed.cpu())
    table1, traces = [], None
    if source.paper:
        observed = dynmap.observed.cpu()
        candidates = observed & (truth == FREE) if truth is not None else observed
        table1 = table1_free_points(counts_free, counts_occ, cfg.evaluate.table1_targets,
                                    candidates=candidates if cfg.evaluate.table1_observed_only else None)
    if table1:
        flat = torch.tensor([p["flat"] for p in table1])
        traces = free_point_traces(L.reshape(L.shape[0], -1)[:, flat], init_a=cfg.prior.init_a, iterations=100)
        a11, a22 = dynmap.a11.reshape(-1).cpu(), dynmap.a22.reshape(-1).cpu()
        for k, p in enumerate(table1):
            p.update(a11=float(a11[p["flat"]]), a22=float(a22[p["flat"]]),
                     a11_independent=float(traces["a11"][-1, k]), a22_independent=float(traces["a22"][-1, k]))
    return {"pred": pred, "counts_free": counts_free, "counts_occ": counts_occ, "truth": truth,
            "evaluation": evaluation, "evidence": evidence_summary, "table1": table1, "traces": traces,
            "identifiable": identifiable if source.truth is not None else None}


def _heldout(cfg: Config, source: SourceRun, L: torch.Tensor, grid) -> dict:
    """Held-out one-step predictions (torchmap.evaluation.heldout): separate fits on the first
    ``heldout.train_fraction`` of the steps, so no parameter behind a score has seen the step
    it predicts (the map written is fitted on every step)."""
    T = L.shape[0]
    n_train = min(T - 1, max(1, int(T * cfg.heldout.train_fraction)))
    _, prior, solver = fit_components(cfg)
    if not solver.resumable:  # the held-out GRF model is "em" or "map" (the same optimum)
        solver = solver_from_config(cfg, "map")
    train_prior = prior if source.map_variance else lean_prior(prior, L[:n_train], grid)
    heldout = heldout_evaluation(
        L, grid, n_train=n_train, threshold=cfg.heldout.threshold, eps=cfg.heldout.eps,
        fit_kwargs={"prior": train_prior, "init_a": cfg.prior.init_a}, grf_solver=solver,
        predictor=cfg.heldout.predictor, progress=cfg.run.progress,
    )
    heldout.pop("maps")
    return heldout


# --------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------
def _history(dynmap) -> tuple[dict, list]:
    """The main convergence history (a ConvergenceMonitor dict) and its values."""
    for value in dynmap.history.values():
        if isinstance(value, dict) and isinstance(value.get("history"), list):
            return value, value["history"]
    return {}, []


def save_map(path: Path, dynmap, **extra) -> None:
    """Write map.npz atomically: the DynamicMap's own file format (DynamicMap.load reads it) plus
    ``extra`` arrays (e.g. the live command's ``p_now``); an extra name that is a DynamicMap field
    raises ValueError."""
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        dm_path = Path(tmp) / "map.npz"
        dynmap.save(dm_path)
        with np.load(dm_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    clash = set(arrays) & set(extra)
    if clash:
        raise ValueError(f"extra arrays {sorted(clash)} would overwrite DynamicMap fields")
    atomic_savez(path, **arrays, **extra)


def _map_arrays(source: SourceRun, ev: dict) -> dict:
    """map.npz's arrays beside the DynamicMap's: counts, classes, truth, loop 0's poses, the source's."""
    arrays = {"counts_free": ev["counts_free"].numpy(), "counts_occ": ev["counts_occ"].numpy(),
              "labels": ev["pred"].numpy()}
    if ev["truth"] is not None:
        arrays["truth_labels"] = ev["truth"].numpy()
    if ev.get("identifiable") is not None:
        arrays["identifiable"] = ev["identifiable"].numpy()
    if source.poses is not None:
        (pm, pc), (sm, sc) = source.poses.predicted, source.poses.smoothed
        arrays.update(pose_predicted_mean=np.asarray(pm), pose_predicted_cov=np.asarray(pc),
                      pose_smoothed_mean=np.asarray(sm), pose_smoothed_cov=np.asarray(sc))
        if source.poses.true_xy is not None:
            arrays["pose_true_xy"] = np.asarray(source.poses.true_xy)
    arrays.update(source.arrays)
    return arrays


def _figures(out: Path, source: SourceRun, dynmap, ev: dict, heldout: dict | None, unit: str) -> list[Path]:
    """figures/*.png: every figure whose inputs the source gives (torchmap.pipeline.figures);
    ``unit``: the grid's length unit (input.unit) on the map and pose axes."""
    from matplotlib.figure import Figure

    from torchmap.pipeline.figures import plot_probability_map, render_all, save_figure

    history_dict, values = _history(dynmap)
    poses, truth = source.poses, source.truth
    figures = render_all(
        out / "figures", grid=source.grid, dynmap=dynmap,
        counts_free=ev["counts_free"], counts_occ=ev["counts_occ"], truth_labels=ev["truth"], labels=ev["pred"],
        predicted_poses=None if poses is None else poses.predicted, smoothed_poses=None if poses is None else poses.smoothed,
        true_xy=None if poses is None else poses.true_xy, traces=ev["traces"], table1=ev["table1"],
        history_values=values, history_name=history_dict.get("name", "objective"),
        world=None if truth is None else truth.world, mark=None if poses is None else poses.mark, unit=unit,
    )
    if not source.paper:
        # Not in render_all: the paper's experiment's figures follow the paper, which has no stationary map.
        fig = Figure(figsize=(6.0, 4.5))
        plot_probability_map(fig.add_subplot(1, 1, 1), dynmap.stationary().cpu(), source.grid,
                             hide=~dynmap.observed.cpu(), label="P(occupied)",
                             title="stationary occupancy (eq 6), observed space", unit=unit)
        figures.append(save_figure(fig, out / "figures" / "stationary_occupancy.png"))
    if heldout is not None:
        fig = Figure(figsize=(6.0, 3.5))
        plot_heldout_logloss(fig.add_subplot(1, 1, 1), heldout["per_window"], title="held-out log-loss per window",
                             step=source.evidence.meta.get("step"))
        figures.append(save_figure(fig, out / "figures" / "heldout_logloss.png"))
    return figures


# --------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------
def fit_source(ctx: RunContext, source: SourceRun) -> tuple:
    """The batch fit of one source's evidence: its refinement (the alignment rounds of a
    robot's loops) when it gives one, the forward beam model's sweeps over its rays, or one fit.

    Args:
        ctx: the run (config, checkpoint folder, fingerprint, resume, stage clock)
        source: what the source produced
    Returns:
        (the evidence the final map was fitted on, the DynamicMap, whether the final fit resumed
        from its checkpoint, one stats dict per refinement round)
    """
    cfg, grid = ctx.cfg, source.grid
    prior = None if source.map_variance else lean_prior(fit_components(cfg)[1], source.evidence.log_odds, grid)
    fit = functools.partial(fit_with_checkpoints, ctx, prior=prior)
    if source.refine is not None:
        refined = source.refine(ctx, source.evidence, fit)
        return refined.evidence, refined.dynmap, refined.resumed, refined.stats
    if cfg.emission.model == "forward" and source.rays is not None:
        sweeps = ForwardSweeps.from_config(cfg.emission, grid)
        dynmap, evidence, fit_resumed = sweeps(fit, source.evidence, source.rays)
        return evidence, dynmap, fit_resumed, []
    emission_note = None
    if cfg.emission.model == "forward":
        emission_note = (f'emission.model = "forward" needs the readings as rays, which input.source = '
                         f'"{cfg.input.source}" does not give: fitted with "learned" (per-cell hit and pass counts)')
        print(f"torchmap.fit: {emission_note}", file=sys.stderr)
    dynmap, fit_resumed = fit(source.evidence, emission="learned" if emission_note else None)
    if emission_note:
        dynmap.meta["emission_note"] = emission_note
    return source.evidence, dynmap, fit_resumed, []


def run_source(ctx: RunContext, source: SourceRun) -> dict:
    """Fit, evaluate and write one source's run; the same code for every source.

    Args:
        ctx: the run (from :func:`start_run`; the source's own stages already lapped)
        source: what the source produced
    Returns:
        the content of ``report.json``
    """
    cfg, out, lap, timings = ctx.cfg, ctx.out, ctx.lap, ctx.timings
    grid = source.grid

    # --- fit (+ the source's refinement) ---------------------------------------------------
    evidence, dynmap, fit_resumed, refine_stats = fit_source(ctx, source)
    lap("fit")

    # --- classify + evaluate -----------------------------------------------------------------
    ev = _evaluate(cfg, source, dynmap, evidence)
    if source.truth is not None or source.paper:
        lap("classify_evaluate")
    heldout, heldout_skipped = None, None
    if source.heldout:
        T = evidence.T
        n_train = min(T - 1, max(1, int(T * cfg.heldout.train_fraction)))
        if cfg.heldout.enabled and n_train < 2:
            # An HMM fit needs two training steps: say so instead of failing inside the fit.
            heldout_skipped = (f"held-out scores skipped: {T} steps give {n_train} training step(s) at "
                               f"heldout.train_fraction = {cfg.heldout.train_fraction:g}; an HMM needs at least 2 "
                               "(use shorter steps, e.g. input.window or input.scans_per_step)")
            print(f"torchmap.fit: {heldout_skipped}", file=sys.stderr)
        elif cfg.heldout.enabled:
            # the source's own per-step evidence: a refinement's messages were computed with beliefs
            # that had seen every step, the held-out ones included
            heldout = _heldout(cfg, source, source.evidence.log_odds, grid)
        lap("heldout")

    # --- write -------------------------------------------------------------------------------
    save_map(out / "map.npz", dynmap, **_map_arrays(source, ev))
    figures = _figures(out, source, dynmap, ev, heldout, cfg.input.unit) if cfg.run.figures else []
    lap("write_outputs")
    history_dict, _ = _history(dynmap)
    meta = dynmap.meta
    iterations = {"total": meta.get("iterations"), "converged": meta.get("converged"),
                  "n_observed": meta.get("n_observed"), "T": meta.get("T")}
    extra = {
        "solver": meta.get("solver"), "prior": meta.get("prior"), "grid": grid.to_dict(), **source.extra,
        "fit_resumed_from_checkpoint": fit_resumed, "fit_timings": meta.get("timings"),
        "figures": [str(p.relative_to(out)) for p in figures], "n_faked_cells": meta.get("n_faked_cells"),
        "emission": meta.get("emission"), "evidence": evidence.meta, "align": refine_stats,
        "forward_model": meta.get("forward"), "emission_note": meta.get("emission_note"),
    }
    extra["solver_history"] = dynmap.history  # every monitor and trace the solver kept
    for name, diagnostic in source.diagnostics.items():
        extra[name] = diagnostic()
        lap(name)
    if ev["traces"] is not None:
        extra["table1_traces"] = {k: v.tolist() for k, v in ev["traces"].items()}
    entries = dict(source.report)
    entries["input_warnings"] = list(source.warnings)  # inputs cut short or partly unreadable, one line each
    if heldout_skipped is not None:
        extra["heldout_skipped"] = heldout_skipped
    if heldout is not None:
        extra["heldout_per_window"] = heldout["per_window"]
        extra["heldout_protocol"] = heldout["protocol"]
        extra["heldout_fit_seconds"] = heldout["fit_seconds"]
        entries["heldout"] = heldout["heldout"]
    timings["total"] = sum(timings.values())
    write_report(out, evaluation=ev["evaluation"], timings=timings, config_dict=config_to_dict(cfg),
                 table1=ev["table1"], iterations=iterations, history=history_dict, entries=entries, extra=extra,
                 evidence=ev["evidence"])
    return json.loads((out / "report.json").read_text())


def run(cfg: Config, *, resume: bool = False) -> dict:
    """Run every stage with a resolved config; returns the report dict (also written to disk).

    Args:
        cfg: a config from :func:`torchmap.config.load_config` (its source keys are checked here,
            :func:`torchmap.sources.validate`)
        resume: reuse ``OUT/checkpoint/`` when it was written under the same config
    Returns:
        the content of ``report.json``
    Raises:
        torchmap.sources.InputError: the input cannot give a map
        ConfigError: a bad ``input.source`` or source key, or the output folder cannot be written
    """
    sources.validate(cfg)
    if cfg.run.threads > 0:
        # Many tiny ops (3x3 sigma-point algebra per step): extra threads only add hand-offs.
        torch.set_num_threads(cfg.run.threads)
    ctx = start_run(cfg, resume)
    source = SOURCES[cfg.input.source].load(ctx)
    return run_source(ctx, source)
