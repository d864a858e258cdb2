"""Laser scans -> steps -> per-step evidence: the half the lidar sources share.

A lidar source (CARMEN logs, ROS bags) reads its input into ``torchmap.readers.carmen.LaserScans``
(poses, ranges, beam angles) and reader counts; :func:`scans_run` puts a grid around the
scans (``grid.resolution``, ``grid.margin``), applies the laser's own range_max
(:func:`laser_range`), cuts the scans into steps (``input.step``, ``input.window``: time
windows, scan counts or passes, torchmap.readers.steps.step_indices) and builds one step of evidence
per window (torchmap.sensing.scan_evidence.build_window_grids). What was read, used and left out, by which
rule, goes to report.json "lidar_input" (:func:`input_summary`; report.md "Lidar input").
A lidar run has no truth: the pipeline scores held-out one-step predictions instead
(``SourceRun.heldout``), and draws the stationary map. Stages: "read_carmen" (reading and the
grid), "window_grids".
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Callable

import torch

from torchmap.config import Config
from torchmap.model.evidence import Evidence
from torchmap.readers.range_max import RANGE_MAX_ATOL, RANGE_MAX_RTOL, detect_range_max, range_max_tolerance
from torchmap.readers.steps import min_steps_for, step_indices
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model
from torchmap.sources.base import InputError, RunContext, SourceRun, input_warning, progress

__all__ = ["scans_run", "prepare_scans", "step_plan", "step_grids", "step_meta", "window_evidence", "laser_range", "apply_laser_range", "input_summary", "reader_warnings"]


def laser_range(cfg: Config, scans) -> dict:
    """The laser's own range_max, where it comes from, and the range the run models.

    From ``input.laser_range_max`` when > 0, else a ROS bag's LaserScan ``range_max`` (each
    scan's own, ``scans.meta["scan_range_max"]``; the smallest is reported), else the readings'
    pile-up (:func:`torchmap.readers.range_max.detect_range_max`, CARMEN logs). Readings at or beyond
    ``threshold`` = range_max - :func:`torchmap.readers.range_max.range_max_tolerance` are no-returns
    (:func:`apply_laser_range`). The modelling range is ``sensor.max_range``, cut to
    ``threshold`` where it reaches beyond: the laser says nothing about space past its
    range_max, so a no-return is free only up to there.

    Args:
        cfg: the run's config (``input.laser_range_max``, ``sensor.max_range``, ``sensor.min_range``)
        scans: torchmap.readers.carmen.LaserScans
    Returns:
        dict: ``value`` (the laser's range_max [m], None when unknown), ``source``
        ("input.laser_range_max", "LaserScan range_max", "detected", or None), ``tolerance``,
        ``threshold`` [m] (None when unknown; the smallest scan's for LaserScan range_max),
        ``per_scan`` (the thresholds differ per scan: LaserScan range_max), ``sensor_max_range``, ``modelling_range`` [m],
        ``exceeds`` (sensor.max_range > the laser's range_max), ``detection`` (the detector's
        dict, CARMEN logs), ``message`` (the warning, None when it does not exceed)
    Raises:
        InputError: a range_max at or below ``sensor.min_range`` (nothing left to map).
    """
    e = cfg.sensor
    value, source, detection = None, None, None
    meta_range = scans.meta.get("range_max")
    if cfg.input.laser_range_max > 0:
        value, source = float(cfg.input.laser_range_max), "input.laser_range_max"
    elif meta_range is not None:
        lo = float(meta_range[0])
        if math.isfinite(lo) and lo > 0:
            value, source = lo, "LaserScan range_max"
    else:
        detection = detect_range_max(scans.ranges, scans.pose)
        if detection["detected"]:
            value, source = float(detection["value"]), "detected"
    out = {"value": value, "source": source, "tolerance": None, "threshold": None,
           "per_scan": source == "LaserScan range_max" and "scan_range_max" in scans.meta,
           "sensor_max_range": float(e.max_range), "modelling_range": float(e.max_range), "exceeds": False,
           "detection": detection, "message": None}
    if value is None:
        return out
    tol = range_max_tolerance(value)
    threshold = value - tol
    if threshold <= e.min_range:
        raise InputError(f"the laser's range_max ({value:g} m, {source}) is at most sensor.min_range = "
                         f"{e.min_range:g} m: no reading could be a hit; set input.laser_range_max")
    out.update(tolerance=tol, threshold=threshold, modelling_range=min(float(e.max_range), threshold),
               exceeds=float(e.max_range) > value)
    if out["exceeds"]:
        what = {"detected": "detected from the readings' pile-up", "LaserScan range_max": "the LaserScan range_max",
                "input.laser_range_max": "input.laser_range_max"}[source]
        out["message"] = (f"sensor.max_range = {e.max_range:g} m exceeds the laser's range_max of {value:g} m "
                          f"({what}); readings at or beyond {threshold:.4g} m (range_max - {tol:.3g} m) are "
                          f"no-returns, free out to {out['modelling_range']:.4g} m with no hit, never hits")
    return out


def apply_laser_range(scans, info: dict, beam_step: int = 1):
    """Readings at or beyond the laser's range_max made no-returns (+inf).

    Args:
        scans: torchmap.readers.carmen.LaserScans, ranges (N, B) [m]
        info: :func:`laser_range`'s dict
        beam_step: the beams the run uses, for the counts
    Returns:
        (scans with those readings at +inf, {"no_return": finite readings of the used beams at
        or beyond the threshold, "hits_removed": those of them below sensor.max_range, which
        the beam model would have taken as hits})
    """
    if info["threshold"] is None:
        return scans, {"no_return": 0, "hits_removed": 0}
    r = scans.ranges
    if info["per_scan"]:  # each LaserScan's own range_max
        rmax = scans.meta["scan_range_max"].reshape(-1, 1)  # (N, 1)
        threshold = rmax - torch.clamp(RANGE_MAX_RTOL * rmax, min=RANGE_MAX_ATOL)
    else:
        threshold = info["threshold"]
    at_max = torch.isfinite(r) & (r >= threshold)  # (N, B)
    used = at_max[:, ::beam_step]
    counts = {"no_return": int(used.sum()),
              "hits_removed": int((used & (r[:, ::beam_step] < info["sensor_max_range"])).sum())}
    if not bool(at_max.any()):
        return scans, counts
    ranges = torch.where(at_max, torch.full_like(r, math.inf), r)
    return dataclasses.replace(scans, ranges=ranges), counts


def step_plan(cfg: Config, scans, *, max_range: float | None = None, prog: str = "torchmap.fit"):
    """How the run cuts ``scans`` into steps, and the beam model each step's evidence uses.

    Prints steps.step_indices's message and the ``input.window = "auto"`` choice on stderr,
    prefixed with ``prog``.

    Args:
        cfg: the run's config ([input] steps, [sensor] beam model, ``heldout.train_fraction``
            for ``input.window = "auto"``)
        scans: torchmap.readers.carmen.LaserScans
        max_range: the modelling range [m]; None = ``sensor.max_range``
        prog: the command named in the printed lines
    Returns:
        (windows: list of (n_k,) int64 scan indices, one per step in time order,
        step_info: steps.step_indices's info, model: the LidarBeamModel)
    Raises:
        InputError: timestamps unusable for ``input.step = "time"``, or fewer than 2 steps.
    """
    e = cfg.sensor
    model = lidar_beam_model(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                             p_free_pass=e.p_free_pass, min_range=e.min_range,
                             max_range=e.max_range if max_range is None else max_range)
    i = cfg.input
    try:
        windows, step_info = step_indices(scans, step=i.step, window=i.window, keep_empty=i.keep_empty_windows,
                                          scans_per_step=i.scans_per_step, pass_radius=i.pass_radius,
                                          pass_min_travel=i.pass_min_travel,
                                          min_steps=min_steps_for(cfg.heldout.train_fraction))
    except ValueError as err:  # unusable timestamps for step = "time", or fewer than 2 steps
        raise InputError(str(err)) from None
    if step_info["message"]:
        print(f"{prog}: {step_info['message']}", file=sys.stderr)
    if step_info["auto"] is not None:
        a = step_info["auto"]
        print(f"{prog}: input.window = \"auto\": steps of {a['choice']}, {step_info['n_steps']} steps "
              f"({a['reason']})", file=sys.stderr)
    return windows, step_info, model


def step_grids(cfg: Config, scans, window: torch.Tensor, grid, model):
    """The evidence of one step: its scans' log-odds, hits and passes.

    Args:
        cfg: the run's config (``input.beam_step``, ``sensor.hit_rule``)
        scans: torchmap.readers.carmen.LaserScans
        window: (n,) int64 indices of the step's scans (:func:`step_plan`'s windows)
        grid: the Grid around the scans
        model: :func:`step_plan`'s beam model
    Returns:
        (L, hits, passes: (H, W) float64 [log-odds, counts, counts], stats: build_window_grids's
        stats of this one window)
    """
    Lk, st = build_window_grids(scans, [window], grid, model, beam_step=cfg.input.beam_step,
                                hit_rule=cfg.sensor.hit_rule)
    return Lk[0], st["hits"][0], st["passes"][0], st


def step_meta(cfg: Config, step_info: dict, model) -> dict:
    """The Evidence meta of a lidar run's steps."""
    return {"source": "carmen", "unit": cfg.input.unit, "step": step_info["description"],
            "step_kind": step_info["kind"], "step_message": step_info["message"],
            "hit_rule": cfg.sensor.hit_rule, "pose_points": "mean", "max_range": model.max_range}


def window_evidence(cfg: Config, scans, grid, *, max_range: float | None = None):
    """The windows' Evidence (T, H, W), one tqdm step per window, and the summed stats.

    Args:
        cfg: the run's config ([input] steps, [sensor] beam model, ``sensor.hit_rule``,
            ``heldout.train_fraction`` for ``input.window = "auto"``)
        scans: torchmap.readers.carmen.LaserScans
        grid: the Grid around the scans
        max_range: the modelling range [m]; None = ``sensor.max_range``
    Returns:
        (Evidence, {"n_scans": scans per window, "n_beams": beams per scan, "readings": reading
        counts by kind, "observations": (H, W) int64 beams that saw each cell, "hits", "passes":
        (H, W) float64 summed over the steps, "step_info": steps.step_indices's info})
    Raises:
        InputError: timestamps unusable for ``input.step = "time"``, or fewer than 2 steps.
    """
    windows, step_info, model = step_plan(cfg, scans, max_range=max_range)
    H, W = grid.shape
    L = torch.zeros(len(windows), H, W, dtype=torch.float64)
    hits, passes = torch.zeros_like(L), torch.zeros_like(L)
    observations = torch.zeros(H, W, dtype=torch.int64)
    readings: dict[str, int] = {}
    n_scans, n_beams = [], 0
    for k in progress(range(len(windows)), len(windows), "per-window grids", cfg.run.progress):
        L[k], hits[k], passes[k], st = step_grids(cfg, scans, windows[k], grid, model)
        observations += st["observations"][0]
        for key, v in st["readings"].items():
            readings[key] = readings.get(key, 0) + v
        n_scans += st["n_scans"]
        n_beams = st["n_beams"]

    evidence = Evidence(grid, L, hits, passes, step_meta(cfg, step_info, model))
    return evidence, {"n_scans": n_scans, "n_beams": n_beams, "readings": readings, "observations": observations,
                      "hits": hits.sum(dim=0), "passes": passes.sum(dim=0), "step_info": step_info}


# Reader counts of scans left out, by reader: CARMEN (torchmap.readers.carmen.MALFORMED_KINDS) and ROS
# bags (torchmap.readers.rosbag.SKIP_KINDS), and what each kind means in the report.
_DROPPED = {
    "wrong_count": "FLASER line with a wrong token count",
    "non_numeric": "FLASER field not a number",
    "non_finite": "FLASER field NaN or inf",
    "other_beam_count": "another beam count than the log's most common",
    "bad_layout": "LaserScan with no beams or a non-finite angle field",
    "other_layout": "another scan layout than the bag's most common",
    "no_pose": "no pose at the scan's stamp",
    "flipped": "laser turned over relative to the others",
}


def reader_warnings(path: str, reader_counts: dict, *, prog: str = "torchmap.fit") -> list[str]:
    """The warning line (:func:`torchmap.sources.base.input_warning`, printed on stderr) of a
    lidar input the reader could not read whole: a gzip file cut short, scans it skipped (the
    kinds of ``_DROPPED``), a bag's messages that do not deserialize and its unusable tf
    transforms or pose messages; [] when none."""
    problems = []
    if reader_counts.get("truncated_gzip"):
        problems.append("gzip stream cut short (a truncated file): read up to the cut")
    if reader_counts.get("unreadable"):
        problems.append(f"{reader_counts['unreadable']} messages unreadable (damaged bytes) skipped")
    if reader_counts.get("bad_transforms"):
        problems.append(f"{reader_counts['bad_transforms']} tf transforms or pose messages with a zero or non-finite "
                        "quaternion or position skipped")
    what = "FLASER lines" if "flaser" in reader_counts else "scan messages"
    skipped = {k: reader_counts.get(k, 0) for k in _DROPPED}
    return input_warning(path, problems, skipped, what, labels=_DROPPED, prog=prog)


def input_summary(cfg: Config, scans_read: int | None, reader_counts: dict, range_info: dict,
                  range_counts: dict, stats: dict, n_beams_raw: int) -> dict:
    """report.json "lidar_input": scans read / used / left out by rule, beams, readings, range_max, steps.

    Args:
        cfg: the run's config
        scans_read: scan lines or messages read (None when the reader does not count them)
        reader_counts: the reader's counts (carmen.read_carmen / rosbag.read_rosbag)
        range_info: :func:`laser_range`'s dict
        range_counts: :func:`apply_laser_range`'s counts
        stats: :func:`window_evidence`'s stats
        n_beams_raw: beams per scan in the input
    Returns:
        dict: ``scans`` {read, used, in_steps, dropped {kind: n}, thinned {rule: n}}, ``beams``
        {per_scan, beam_step, used_per_scan, thinned}, ``readings`` (the beam model's counts over
        the used beams, ``at_laser_range_max`` and ``hits_removed`` from the range_max rule,
        ``reader`` the reader's own reading counts), ``range_max`` (range_info), ``steps``
        {kind, description, n_steps, non_empty, window, scans_per_step, requested, auto},
        ``notes`` (report.md's lines) and ``table`` ([quantity, value] rows for report.md)
    """
    used = int(reader_counts.get("scans", 0))
    dropped = {k: int(reader_counts[k]) for k in _DROPPED if reader_counts.get(k)}
    thinned = {"input.min_scan_interval": int(reader_counts["thinned"])} if reader_counts.get("thinned") else {}
    n_steps = stats["n_scans"]
    b_used = stats["n_beams"]
    beams = {"per_scan": int(n_beams_raw), "beam_step": int(cfg.input.beam_step), "used_per_scan": int(b_used),
             "thinned": used * (int(n_beams_raw) - int(b_used))}
    rd = dict(stats["readings"])
    reader_readings = {k: int(v) for k, v in reader_counts.items() if k.startswith("readings_")}
    rd.update(at_laser_range_max=range_counts["no_return"], hits_removed=range_counts["hits_removed"],
              reader=reader_readings)
    si = stats["step_info"]
    steps = {"kind": si["kind"], "description": si["description"], "n_steps": si["n_steps"],
             "non_empty": sum(1 for n in n_steps if n > 0), "window": si["window"],
             "scans_per_step": si["scans_per_step"], "requested_window": cfg.input.window,
             "requested_step": cfg.input.step, "auto": si["auto"], "message": si["message"]}
    out = {"scans": {"read": scans_read, "used": used, "in_steps": int(sum(n_steps)), "dropped": dropped,
                     "thinned": thinned},
           "beams": beams, "readings": rd, "range_max": range_info, "steps": steps}
    out["notes"] = _notes(range_info, steps, cfg)
    out["table"] = _table(out)
    return out


def _notes(r: dict, steps: dict, cfg: Config) -> list[str]:
    lines = []
    if r["exceeds"]:
        lines.append(f"**Warning:** {r['message']}.")
    elif r["value"] is not None:
        lines.append(f"Laser range_max {r['value']:g} m ({r['source']}); readings at or beyond {r['threshold']:.4g} m "
                     f"are no-returns; sensor.max_range = {r['sensor_max_range']:g} m, modelling range "
                     f"{r['modelling_range']:.4g} m.")
    else:
        why = f": {r['detection']['reason']}" if r["detection"] else ""
        lines.append(f"Laser range_max unknown{why}; readings at or beyond sensor.max_range = "
                     f"{r['sensor_max_range']:g} m are no-returns (set input.laser_range_max if the laser's is lower).")
    if r["detection"] and r["detection"]["detected"]:
        lines.append(f"Detected: {r['detection']['reason']}.")
    text = (f"Steps: {steps['n_steps']} x {steps['description']} ({steps['non_empty']} holding scans), "
            f"input.step = \"{steps['requested_step']}\", input.window = "
            + (f"\"{steps['requested_window']}\"" if isinstance(steps["requested_window"], str)
               else f"{steps['requested_window']:g}"))
    if steps["auto"] is not None:
        a = steps["auto"]
        text += (f": {a['choice']}, {a['reason']} (at least {a['min_steps']} for heldout.train_fraction = "
                 f"{cfg.heldout.train_fraction:g})" + ("" if a["reached"] else "; fewer than wanted"))
    lines.append(text + ".")
    if steps["message"]:
        lines.append(steps["message"] + ".")
    return lines


def _table(s: dict) -> list[list[str]]:
    sc, b, rd = s["scans"], s["beams"], s["readings"]
    rows = [["scans read", "-" if sc["read"] is None else str(sc["read"])], ["scans used", str(sc["used"])],
            ["scans in the steps", str(sc["in_steps"])]]
    rows += [[f"scans dropped: {k} ({_DROPPED[k]})", str(n)] for k, n in sc["dropped"].items()]
    rows += [[f"scans thinned: {k}", str(n)] for k, n in sc["thinned"].items()]
    rows += [["beams per scan", str(b["per_scan"])],
             [f"beams used per scan (input.beam_step = {b['beam_step']})", str(b["used_per_scan"])],
             ["beams thinned by input.beam_step", str(b["thinned"])],
             ["readings traced (used scans x used beams)", str(rd.get("readings", 0))],
             ["hits", str(rd.get("hits", 0))],
             ["no-returns (at or beyond the modelling range, or +inf)", str(rd.get("no_return", 0))],
             ["of which at or beyond the laser's range_max (made no-returns)", str(rd["at_laser_range_max"])],
             ["of which below sensor.max_range (hits without the range_max rule)", str(rd["hits_removed"])],
             ["invalid: NaN", str(rd.get("nan", 0))], ["invalid: negative or -inf", str(rd.get("negative", 0))],
             ["invalid: below sensor.min_range", str(rd.get("below_min", 0))]]
    labels = {"readings_nan": "bag: NaN readings", "readings_pos_inf": "bag: +inf readings",
              "readings_neg_inf": "bag: -inf readings",
              "readings_below_range_min": "bag: below the LaserScan range_min (made NaN)",
              "readings_above_range_max": "bag: above the LaserScan range_max (made +inf)",
              "readings_at_range_max": "bag: at the LaserScan range_max (within its tolerance)"}
    rows += [[f"{labels.get(k, k)}, every beam", str(v)] for k, v in rd["reader"].items()]
    return rows


def prepare_scans(cfg: Config, read: Callable[[], tuple], *, prog: str = "torchmap.fit"):
    """Read the scans, put a grid around them and apply the laser's range_max.

    Args:
        cfg: the run's config
        read: ``read() -> (LaserScans, reader counts)``; a ValueError it raises is bad input
        prog: the command named in the printed warning
    Returns:
        (scans with no-returns at +inf, reader counts, Grid, :func:`laser_range`'s dict,
        :func:`apply_laser_range`'s counts, :func:`reader_warnings`'s lines)
    Raises:
        InputError: unreadable input, no usable scan.
    """
    try:
        scans, reader_counts = read()
    except ValueError as err:  # a bag without the map frame, ...: bad input, one line
        raise InputError(str(err)) from None
    if scans.n_scans == 0:
        raise InputError(f"no usable scan in {cfg.input.path!r} (reader counts: {reader_counts})")
    warnings = reader_warnings(cfg.input.path, reader_counts, prog=prog)
    grid = grid_for_scans(scans, resolution=cfg.grid.resolution, margin=cfg.grid.margin)
    range_info = laser_range(cfg, scans)
    if range_info["message"]:
        print(f"{prog}: warning: {range_info['message']}", file=sys.stderr)
    scans, range_counts = apply_laser_range(scans, range_info, cfg.input.beam_step)
    return scans, reader_counts, grid, range_info, range_counts, warnings


def scans_run(ctx: RunContext, read: Callable[[], tuple]) -> SourceRun:
    """The SourceRun of a lidar input.

    Args:
        ctx: the run
        read: ``read() -> (LaserScans, reader counts)``; a ValueError it raises (a bag without
            the map frame, ...) is bad input
    Returns:
        the SourceRun: per-window evidence, the reader's counts as report.json "carmen_counts",
        :func:`input_summary` as "lidar_input", reading counts / scans per window / beams per
        scan in "extra", map.npz "observations" (beams that touched each cell), "hit_counts" and
        "pass_counts" (summed over the steps), held-out scoring on, no pathwise map variance,
        and :func:`reader_warnings` (printed on stderr) when the input was read only in part.
    Raises:
        InputError: unreadable input, no usable scan, unusable steps.
    """
    cfg = ctx.cfg
    scans, reader_counts, grid, range_info, range_counts, warnings = prepare_scans(cfg, read)
    ctx.lap("read_carmen")
    evidence, stats = window_evidence(cfg, scans, grid, max_range=range_info["modelling_range"])
    ctx.lap("window_grids")
    scans_read = reader_counts.get("scan_messages", reader_counts.get("flaser"))
    summary = input_summary(cfg, scans_read, reader_counts, range_info, range_counts, stats, scans.n_beams)
    return SourceRun(
        evidence=evidence,
        # "carmen_counts" for every lidar source (ROS bags too): the report's field name since CARMEN came first
        report={"carmen_counts": reader_counts, "lidar_input": summary},
        extra={"reading_counts": stats["readings"], "scans_per_window": stats["n_scans"],
               "beams_per_scan": stats["n_beams"]},
        arrays={"observations": stats["observations"].numpy(), "hit_counts": stats["hits"].numpy(),
                "pass_counts": stats["passes"].numpy()},
        heldout=True,
        map_variance=False,
        warnings=warnings,
    )
