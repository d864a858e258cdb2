"""``python -m torchmap.plot``: re-render a finished run's figures without refitting.

Everything comes from what ``python -m torchmap.fit`` left in the run directory:

============================  ===================================================================
figures                       read from
============================  ===================================================================
fig12, fig13 (counts)         ``map.npz``: ``counts_free``, ``counts_occ``
fig14/15, 20-26 (the map)     ``map.npz``: the DynamicMap; ``truth_labels`` for Fig. 24's truth
fig16-19 (Table 1 traces)     ``report.json``: ``extra.table1_traces`` and ``table1``
convergence                   ``report.json``: ``history`` (the solver's ConvergenceMonitor)
world                         the world file named by ``config.sim.world``, ``truth_labels``
fig10, fig11 (loop-0 poses)   ``map.npz``: ``pose_predicted_mean/cov``, ``pose_smoothed_mean/cov``
                              (and ``pose_true_xy``) when the run saved them; otherwise, for a
                              simulated run, recomputed from ``config.toml``: the simulator and
                              the loop-0 smoother run again (deterministic, a second or two),
                              the map is not refitted
============================  ===================================================================

A figure whose inputs are missing is skipped with a message naming what is missing. Figures
are drawn by :func:`torchmap.pipeline.figures.render_all` into a temporary folder inside the output
folder and then moved into place one by one (``os.replace``), so each PNG is either the old
one or the complete new one.

Example::

    python -m torchmap.plot runs/paper --only fig24 fig25 --out /tmp/figs
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from torchmap.config import load_config
from torchmap.model.dynmap import DynamicMap
from torchmap.pipeline.figures import render_all
from torchmap.readers.loops import split_loops
from torchmap.sim import World
from torchmap.sources.robot import LoopMapper, grid_for
from torchmap.sources.sim import simulate

__all__ = ["FIGURES", "GROUPS", "select", "load_inputs", "render_run", "main"]

#: Input group -> the figure names (PNG file stems) that render_all draws from it.
GROUPS: dict[str, tuple[str, ...]] = {
    "predicted_poses": ("fig10_pose_prediction",),
    "smoothed_poses": ("fig11_pose_correction",),
    "counts_free": ("fig12_free_observations",),
    "counts_occ": ("fig13_occupied_observations",),
    "dynmap": ("fig14_20_a11_observed", "fig15_21_a22_observed", "fig22_a11_unobserved",
               "fig23_a22_unobserved", "fig24_classes", "fig25_expected_duration",
               "fig26_expected_duration_log"),
    "traces": ("fig16_trace_a11", "fig17_trace_a22", "fig18_trace_dq_da11", "fig19_trace_dq_da22"),
    "history_values": ("convergence",),
    "world": ("world",),
}
#: Every figure name, in render_all's drawing order.
FIGURES: tuple[str, ...] = tuple(name for names in GROUPS.values() for name in names)
_GROUP_OF = {name: group for group, names in GROUPS.items() for name in names}
# Optional arrays in map.npz holding the poses of loop 0 (Figures 10-11).
_POSE_KEYS = ("pose_predicted_mean", "pose_predicted_cov", "pose_smoothed_mean", "pose_smoothed_cov")


def select(patterns: Sequence[str] | None) -> list[str]:
    """The figure names matched by ``--only`` patterns, in drawing order.

    A pattern matches a figure whose name equals it or starts with it followed by ``_``
    (``fig24`` matches ``fig24_classes``; ``fig14`` matches ``fig14_20_a11_observed``).

    Raises:
        ValueError: a pattern that matches no figure (the message lists the names).
    """
    if not patterns:
        return list(FIGURES)
    chosen = set()
    for pat in patterns:
        hits = [n for n in FIGURES if n == pat or n.startswith(pat + "_")]
        if not hits:
            raise ValueError(f"--only {pat!r} matches no figure; figures: {', '.join(FIGURES)}")
        chosen.update(hits)
    return [n for n in FIGURES if n in chosen]


def _recompute_poses(run_dir: Path) -> tuple[dict, str | None]:
    """Loop-0 poses of a simulated run, recomputed from its config.toml (no fit).

    Returns:
        (inputs, why): ``predicted_poses``, ``smoothed_poses``, ``true_xy`` entries, or an
        empty dict and the reason they could not be recomputed.
    """
    cfg_path = run_dir / "config.toml"
    if not cfg_path.is_file():
        return {}, "no pose arrays in map.npz and no config.toml to recompute them from"

    cfg = load_config(cfg_path)
    if cfg.input.source != "sim":
        return {}, f"no pose arrays in map.npz, and the input ({cfg.input.source}) is not the simulator"
    if not Path(cfg.sim.world).is_file():
        return {}, f"no pose arrays in map.npz, and the world file {cfg.sim.world!r} is gone"
    # The simulator source's own stage functions, so the poses are the ones the fit used.

    world, sim_run = simulate(cfg)
    loops, _ = split_loops(sim_run.samples)
    if not loops:
        return {}, "the re-simulated run has no loop"
    mapper = LoopMapper(cfg, grid_for(cfg, world), world)
    mapper.prepare(loops)
    seq = loops[0].samples.seq.astype(np.int64)  # sample indices of loop 0 (from 0 in the simulator)
    return {
        "predicted_poses": mapper.poses(loops[0], smooth=False),
        "smoothed_poses": mapper.poses(loops[0]),
        "true_xy": sim_run.truth.poses[seq, :2],
    }, None


def load_inputs(run_dir: str | os.PathLike, needed: Sequence[str] = tuple(GROUPS)) -> tuple[dict, dict]:
    """render_all's keyword arguments for the input groups in ``needed``, from a run directory.

    Args:
        run_dir: a directory written by ``python -m torchmap.fit``
        needed: input group names (keys of :data:`GROUPS`)
    Returns:
        (kwargs, missing): keyword arguments for :func:`torchmap.pipeline.figures.render_all` (``grid``
        always), and group name -> why it is not available.
    Raises:
        FileNotFoundError: when ``map.npz`` is missing.
    """
    run_dir = Path(run_dir)
    map_path = run_dir / "map.npz"
    if not map_path.is_file():
        raise FileNotFoundError(f"{map_path} does not exist (is {run_dir} a torchmap.fit run directory?)")
    dynmap = DynamicMap.load(map_path)
    with np.load(map_path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    report_path = run_dir / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    config = report.get("config", {})
    # the grid's length unit on every map and pose axis (an older report without it: unlabelled)
    kw: dict = {"grid": dynmap.grid, "unit": (config.get("input") or {}).get("unit")}
    missing: dict[str, str] = {}
    needed = set(needed)
    truth = arrays.get("truth_labels")
    if "dynmap" in needed:
        kw["dynmap"] = dynmap
        if "labels" in arrays:  # the run's classes, with its own Table 2 thresholds
            kw["labels"] = arrays["labels"]
    for key in ("counts_free", "counts_occ"):
        if key in needed:
            if key in arrays:
                kw[key] = arrays[key]
            else:
                missing[key] = f"map.npz has no {key!r} array"
    if needed & {"dynmap", "world"} and truth is not None:
        kw["truth_labels"] = truth
    if "traces" in needed:
        traces = (report.get("extra") or {}).get("table1_traces")
        if traces:
            kw["traces"] = {k: np.asarray(v, dtype=np.float64) for k, v in traces.items()}
            kw["table1"] = report.get("table1")
        else:
            missing["traces"] = "report.json has no extra.table1_traces (no Table 1 point was found)"
    if "history_values" in needed:
        history = report.get("history") or {}
        values = history.get("history") or history.get("values") or []
        if values:
            kw["history_values"] = np.asarray(values, dtype=np.float64)
            kw["history_name"] = history.get("name", "objective")
        else:
            missing["history_values"] = "report.json has no convergence history"
    if "world" in needed:
        world_path = (config.get("sim") or {}).get("world")
        if (config.get("input") or {}).get("source", "sim") != "sim":
            missing["world"] = "the run did not use the simulator"
        elif not world_path or not Path(world_path).is_file():
            missing["world"] = f"the world file {world_path!r} (config.sim.world) does not exist"
        else:
            kw["world"] = World.from_toml(world_path)
    pose_groups = needed & {"predicted_poses", "smoothed_poses"}
    if pose_groups or "world" in needed:
        mark = (config.get("pose") or {}).get("mark")
        if mark:
            kw["mark"] = tuple(mark[:2])
        if all(k in arrays for k in _POSE_KEYS):
            kw["predicted_poses"] = (arrays["pose_predicted_mean"], arrays["pose_predicted_cov"])
            kw["smoothed_poses"] = (arrays["pose_smoothed_mean"], arrays["pose_smoothed_cov"])
            if "pose_true_xy" in arrays:
                kw["true_xy"] = arrays["pose_true_xy"]
        elif pose_groups or "world" not in missing:  # the world figure draws loop 0's true path too
            poses, why = _recompute_poses(run_dir)
            kw.update(poses)
            if why:
                missing.update({g: why for g in pose_groups})
        # Poses are only drawn when asked for; the world figure keeps just the true path.
        for g in ("predicted_poses", "smoothed_poses"):
            if g not in needed:
                kw.pop(g, None)
    return kw, missing


def render_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, *,
               only: Sequence[str] | None = None, dpi: int = 110) -> tuple[list[Path], dict[str, str]]:
    """Re-render the figures of a run directory (no fitting).

    Args:
        run_dir: a directory written by ``python -m torchmap.fit``
        out_dir: where the PNGs go (default ``RUN_DIR/figures``)
        only: ``--only`` patterns (see :func:`select`); None renders every figure it can
        dpi: PNG resolution [dots per inch]
    Returns:
        (written, skipped): the PNG paths written in drawing order, and figure name -> why it
        was skipped.
    """
    names = select(only)
    groups = [g for g in GROUPS if any(n in names for n in GROUPS[g])]
    kw, missing = load_inputs(run_dir, groups)
    out = Path(run_dir) / "figures" if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    skipped = {n: missing[_GROUP_OF[n]] for n in names if _GROUP_OF[n] in missing}
    written: list[Path] = []
    # render_all draws a whole group at once; render into a scratch folder on the same file
    # system and move only the selected PNGs into place.
    with tempfile.TemporaryDirectory(prefix=".plot-", dir=out) as tmp:
        drawn = {p.stem: p for p in render_all(tmp, dpi=dpi, **kw)}
        for name in names:
            if name in drawn:
                dest = out / f"{name}.png"
                os.replace(drawn[name], dest)
                written.append(dest)
            elif name not in skipped:
                skipped[name] = "render_all drew no such figure from the saved inputs"
    return written, skipped


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.plot",
        description=(
            "Re-render the figures of a finished torchmap.fit run from its map.npz, report.json and "
            "config.toml, without refitting. Figures whose inputs the run did not save are skipped "
            "with the reason."
        ),
        epilog="Figure names: " + ", ".join(FIGURES),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", nargs="?", default=None,
                   help="a run directory written by python -m torchmap.fit (not needed with --list)")
    p.add_argument("--only", nargs="+", metavar="NAME", default=None,
                   help="render only these figures: a full name (fig24_classes) or its prefix before an "
                        "underscore (fig24, fig1); default: all")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder for the PNGs (default: RUN_DIR/figures)")
    p.add_argument("--dpi", type=int, default=110, help="PNG resolution in dots per inch (default: 110)")
    p.add_argument("--list", action="store_true", help="print the figure names and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.plot``; returns the exit status (2 on a bad argument)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(FIGURES))
        return 0
    if args.run_dir is None:
        parser.error("the following arguments are required: RUN_DIR")
    if args.dpi < 1:
        print(f"torchmap.plot: --dpi must be a positive integer, got {args.dpi}", file=sys.stderr)
        return 2
    try:
        written, skipped = render_run(args.run_dir, args.out, only=args.only, dpi=args.dpi)
    except (ValueError, FileNotFoundError) as err:
        print(f"torchmap.plot: {err}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    for name, why in skipped.items():
        print(f"skipped {name}: {why}", file=sys.stderr)
    return 0 if written or not skipped else 1


if __name__ == "__main__":
    sys.exit(main())
