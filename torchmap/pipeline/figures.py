"""Counterparts of the paper's Figures 10-26, as pure functions ``plot_x(ax, ...)``.

Each ``plot_x`` draws on the matplotlib Axes it is given and returns what it drew (an image,
a list of lines); none of them creates a figure, touches global state or calls ``show``.
:func:`render_all` builds one figure per plot with ``matplotlib.figure.Figure`` (no pyplot,
so no GUI backend is ever selected) and saves each as a PNG through
:func:`torchmap.io.save_figure`.

Maps are drawn with ``origin="lower"`` over ``grid.extent``, so x grows to the right and y up,
as in the paper's figures. State index 0 = occupied, 1 = free; class codes 0 free, 1
occupied, 2 low dynamic, 3 high dynamic, 4 unknown, with one colour each (:data:`CLASS_COLORS`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

# No matplotlib.use(): a bare Figure renders PNGs without any backend, and switching the
# backend here would break inline figures of a notebook that imports this module.
import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Patch, Polygon

from torchmap.io import save_figure

__all__ = [
    "plot_heldout_logloss",
    "CLASS_NAMES",
    "CLASS_COLORS",
    "CLASS_CMAP",
    "CLASS_NORM",
    "plot_pose_prediction",
    "plot_corrected_poses",
    "plot_counts",
    "plot_probability_map",
    "plot_free_point_traces",
    "plot_class_map",
    "plot_expected_duration",
    "plot_convergence",
    "plot_world",
    "render_all",
]

CLASS_NAMES = ("free", "occupied", "low dynamic", "high dynamic", "unknown")
# free light, occupied dark, low dynamic blue, high dynamic orange, unknown purple-grey.
CLASS_COLORS = ("#f2f2f2", "#252525", "#3182bd", "#e6550d", "#9e9ac8")
CLASS_CMAP = ListedColormap(CLASS_COLORS, name="torchmap_classes")
CLASS_NORM = BoundaryNorm(np.arange(-0.5, 5.5, 1.0), CLASS_CMAP.N)


def _xy_labels(ax, unit: str | None) -> None:
    """World axes: "x [unit]" / "y [unit]" (the grid's unit: cm for the paper's experiment, m for lidar)."""
    suffix = f" [{unit}]" if unit else ""
    ax.set_xlabel(f"x{suffix}")
    ax.set_ylabel(f"y{suffix}")


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _map(name: str, values, grid) -> np.ndarray:
    v = _np(values)
    if v.shape != tuple(grid.shape):
        raise ValueError(f"{name} must have the grid's shape {tuple(grid.shape)}, got {v.shape}")
    return v


def _covariance_ellipse(xy: np.ndarray, cov2: np.ndarray, n_sigma: float, **kw) -> Ellipse:
    """Level curve at ``n_sigma`` standard deviations of a 2-D Gaussian."""
    vals, vecs = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    vals = np.clip(vals, 0.0, None)
    angle = math.degrees(math.atan2(vecs[1, -1], vecs[0, -1]))
    width, height = 2 * n_sigma * np.sqrt(vals[::-1])  # major axis first
    return Ellipse(xy, width=width, height=height, angle=angle, fill=False, **kw)


def _poses(mean, cov) -> tuple[np.ndarray, np.ndarray]:
    m, c = _np(mean).astype(np.float64), _np(cov).astype(np.float64)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ValueError(f"mean must be (K+1, 3) poses (x, y, phi), got {m.shape}")
    if c.shape != (m.shape[0], 3, 3):
        raise ValueError(f"cov must be (K+1, 3, 3) matching mean, got {c.shape}")
    return m, c


def _draw_track(ax, track_xy, mark) -> None:
    if track_xy is not None:
        t = _np(track_xy)
        ax.plot(np.r_[t[:, 0], t[:1, 0]], np.r_[t[:, 1], t[:1, 1]], color="0.6", lw=1.0, ls="--", label="track")
    if mark is not None:
        ax.plot([mark[0]], [mark[1]], marker="*", ms=12, color="gold", mec="k", ls="none", label="mark")


def plot_pose_prediction(ax, mean, cov, *, n_sigma: float = 3.0, every: int | None = None,
                         track_xy=None, mark=None, true_xy=None, unit: str | None = None):
    """Figure 10: forward-predicted positions with their ``n_sigma`` ellipses.

    Args:
        ax: matplotlib Axes
        mean: (K+1, 3) predicted poses (x, y, phi)  # [unit, unit, rad]
        cov: (K+1, 3, 3) their covariances; the (x, y) block is drawn
        n_sigma: ellipse level in standard deviations (the paper: 3)
        every: draw an ellipse every this many steps (None: about 20 along the loop)
        track_xy: (M, 2) closed track polyline to draw, or None
        mark: (x, y) of the mark, or None
        true_xy: (K+1, 2) true positions (simulation), or None
        unit: the world's length unit for the axis labels ("cm", "m"; None: unlabelled "x", "y")
    Returns:
        list of the ellipse patches
    """
    m, c = _poses(mean, cov)
    _draw_track(ax, track_xy, mark)
    if true_xy is not None:
        t = _np(true_xy)
        ax.plot(t[:, 0], t[:, 1], color="tab:green", lw=1.0, label="true")
    ax.plot(m[:, 0], m[:, 1], color="tab:blue", lw=1.2, label="predicted")
    step = max(1, m.shape[0] // 20) if every is None else max(1, int(every))
    patches = []
    for k in range(0, m.shape[0], step):  # a few dozen ellipses at most, not a loop over cells
        e = _covariance_ellipse(m[k, :2], c[k, :2, :2], n_sigma, color="tab:red", lw=0.8)
        ax.add_patch(e)
        patches.append(e)
    ax.set_aspect("equal")
    _xy_labels(ax, unit)
    ax.set_title(f"Pose prediction with {n_sigma:g}-sigma ellipses")
    ax.legend(loc="best", fontsize="small")
    return patches


def plot_corrected_poses(ax, mean, cov, *, n_sigma: float = 3.0, every: int | None = None,
                         track_xy=None, mark=None, true_xy=None, predicted_xy=None, unit: str | None = None):
    """Figure 11: smoothed (loop-closed) positions with their ``n_sigma`` ellipses.

    Args:
        mean, cov: (K+1, 3), (K+1, 3, 3) smoothed poses and covariances
        predicted_xy: (K+1, 2) forward-predicted positions to draw for comparison, or None
        others: as :func:`plot_pose_prediction`
    Returns:
        list of the ellipse patches
    """
    if predicted_xy is not None:
        p = _np(predicted_xy)
        ax.plot(p[:, 0], p[:, 1], color="0.5", lw=0.8, ls=":", label="predicted")
    patches = plot_pose_prediction(ax, mean, cov, n_sigma=n_sigma, every=every, track_xy=track_xy,
                                   mark=mark, true_xy=true_xy, unit=unit)
    ax.lines[-1].set_label("corrected")
    ax.set_title(f"Corrected poses with {n_sigma:g}-sigma ellipses")
    ax.legend(loc="best", fontsize="small")
    return patches


def plot_counts(ax, counts, grid, *, title: str = "observations", cmap: str = "viridis", unit: str | None = None):
    """Figures 12-13: number of loops that observed each cell free (or occupied).

    Args:
        counts: (H, W) int counts
        grid: the :class:`torchmap.model.grid.Grid`
        unit: the grid's length unit for the axis labels ("cm", "m"; None: unlabelled)
    Returns:
        the AxesImage
    """
    c = _map("counts", counts, grid)
    im = ax.imshow(c, origin="lower", extent=grid.extent, cmap=cmap, interpolation="nearest")
    ax.figure.colorbar(im, ax=ax, label="loops")
    ax.set_title(title)
    _xy_labels(ax, unit)
    return im


def plot_probability_map(ax, values, grid, *, hide=None, title: str = "", label: str = "probability",
                         cmap: str = "gray_r", unit: str | None = None):
    """Figures 14/15, 20/21 (observed space) and 22/23 (unobserved space) of a11 or a22.

    Args:
        values: (H, W) probabilities in [0, 1]
        grid: the grid
        hide: (H, W) bool cells to cover (hatched, as the paper's asterisks), or None
        title, label: title and colour-bar label
        cmap: colour map; ``gray_r`` draws 1 dark as the paper does
        unit: the grid's length unit for the axis labels ("cm", "m"; None: unlabelled)
    Returns:
        the AxesImage
    """
    v = _map("values", values, grid).astype(np.float64)
    shown = v if hide is None else np.ma.masked_array(v, mask=_map("hide", hide, grid).astype(bool))
    im = ax.imshow(shown, origin="lower", extent=grid.extent, cmap=cmap, vmin=0.0, vmax=1.0,
                   interpolation="nearest")
    if hide is not None and np.any(shown.mask):
        _hatch(ax, shown.mask, grid, "xx")
    ax.figure.colorbar(im, ax=ax, label=label)
    ax.set_title(title)
    _xy_labels(ax, unit)
    return im


def plot_free_point_traces(ax, trace, *, ylabel: str, labels: Sequence[str] | None = None, title: str = ""):
    """Figures 16-19: per-iteration trace of a11, a22 or dQ/da of the Table 1 free points.

    Args:
        trace: (K+1, P) values per iteration and point
        ylabel: what is traced (e.g. "a11", "dQ/da22")
        labels: one legend entry per point, e.g. "point 1 (19 free)"
    Returns:
        list of the Line2D objects
    """
    t = _np(trace)
    if t.ndim != 2:
        raise ValueError(f"trace must be (K+1, P), got {t.shape}")
    labels = [f"point {p + 1}" for p in range(t.shape[1])] if labels is None else list(labels)
    if len(labels) != t.shape[1]:
        raise ValueError(f"labels must have {t.shape[1]} entries, got {len(labels)}")
    lines = ax.plot(np.arange(t.shape[0]), t)
    for line, lab in zip(lines, labels):
        line.set_label(lab)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"Optimisation of {ylabel}")
    ax.legend(loc="best", fontsize="small")
    ax.grid(True, alpha=0.3)
    return lines


def _hatch(ax, mask: np.ndarray, grid, hatch: str) -> None:
    """Hatch the cells of ``mask`` (H, W): contourf of the mask draws them as one hatched region."""
    x0, x1, y0, y1 = grid.extent
    xs = np.linspace(x0, x1, grid.W + 1)
    ys = np.linspace(y0, y1, grid.H + 1)
    xc, yc = 0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1])
    ax.contourf(xc, yc, mask.astype(float), levels=[0.5, 1.5], colors="none", hatch=hatch)


def plot_class_map(ax, labels, grid, *, title: str = "classes", legend: bool = True, observed=None,
                   legend_predicted: bool = False, unit: str | None = None):
    """Figure 24: class map (prediction or truth) in the five class colours.

    Args:
        labels: (H, W) int codes 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown
        observed: (H, W) bool cells some step observed, or None. The others hold the prior
            field's predictions, never a measurement: they are drawn faded and hatched, and the
            legend says so.
        legend_predicted: add the "never observed" entry to the legend even when this axes
            has none (a truth panel whose legend serves the classification beside it)
        unit: the grid's length unit for the axis labels ("cm", "m"; None: unlabelled)
    Returns:
        the AxesImage
    """
    lab = _map("labels", labels, grid)
    im = ax.imshow(lab, origin="lower", extent=grid.extent, cmap=CLASS_CMAP, norm=CLASS_NORM,
                   interpolation="nearest")
    predicted = None
    if observed is not None:
        predicted = ~_map("observed", observed, grid).astype(bool)
        if predicted.any():
            veil = np.ma.masked_array(np.ones(predicted.shape), mask=~predicted)
            ax.imshow(veil, origin="lower", extent=grid.extent, cmap=ListedColormap(["white"]), alpha=0.55,
                      interpolation="nearest")
            _hatch(ax, predicted, grid, "//")
    if legend:
        handles = [Patch(facecolor=c, edgecolor="k", label=n) for n, c in zip(CLASS_NAMES, CLASS_COLORS)]
        if legend_predicted or (predicted is not None and predicted.any()):
            handles.append(Patch(facecolor="white", edgecolor="k", hatch="//", label="never observed:\nprior prediction"))
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    ax.set_title(title)
    _xy_labels(ax, unit)
    return im


def plot_expected_duration(ax, duration, grid, *, log: bool = False, title: str | None = None,
                           unit: str | None = None):
    """Figures 25 (linear) and 26 (log10) of the overall expected duration E(d), eq 4.

    Args:
        duration: (H, W) expected duration  # [loops]
        log: draw log10(E(d)) instead of E(d)
        unit: the grid's length unit for the axis labels ("cm", "m"; None: unlabelled)
    Returns:
        the AxesImage
    """
    d = _map("duration", duration, grid).astype(np.float64)
    shown = np.log10(np.clip(d, 1.0, None)) if log else d  # E(d) >= 1 loop by eq 4
    im = ax.imshow(shown, origin="lower", extent=grid.extent, cmap="magma", interpolation="nearest")
    ax.figure.colorbar(im, ax=ax, label="log10 E(d) [loops]" if log else "E(d) [loops]")
    ax.set_title(title or ("Expected duration (log scale)" if log else "Expected duration"))
    _xy_labels(ax, unit)
    return im


def plot_convergence(ax, values, *, name: str = "objective"):
    """The solver's convergence history: the objective per iteration and its change.

    Args:
        values: (K,) objective per iteration (e.g. the log posterior)
    Returns:
        list of the Line2D objects
    """
    v = _np(values).astype(np.float64).reshape(-1)
    lines = ax.plot(np.arange(v.size), v, marker=".", color="tab:blue", label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel(name)
    if v.size > 1:
        ax2 = ax.twinx()
        change = np.abs(np.diff(v)) / np.maximum(np.abs(v[:-1]), 1e-300)
        # An iteration that did not move F (e.g. a rate update's restart) has no point on a log
        # axis; drawn at a floor it would stretch the axis over hundreds of decades.
        change = np.where(change > 0, change, np.nan)
        lines += ax2.semilogy(np.arange(1, v.size), change, color="tab:orange", label="relative change")
        ax2.set_ylabel("relative change")
    ax.set_title("Convergence")
    # Below the axes: inside, "best" sees only this axes' curve, not the twin's, and covered it.
    ax.legend(handles=lines, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=len(lines), fontsize="small",
              frameon=False)
    return lines


def plot_world(ax, world, *, grid=None, truth_labels=None, track_xy=None, poses_xy=None, unit: str | None = None):
    """The world's layout: objects (numbered, coloured by truth class), the track and the mark.

    Args:
        world: a :class:`torchmap.sim.World`
        grid: the grid, to draw ``truth_labels`` under the objects
        truth_labels: (H, W) int truth codes, or None
        track_xy: (M, 2) track polyline (default: the world's track points when it has them)
        poses_xy: (N, 2) true robot positions to draw, or None
        unit: the world's length unit for the axis labels ("cm", "m"; None: unlabelled)
    Returns:
        list of the object patches
    """
    if truth_labels is not None:
        if grid is None:
            raise ValueError("grid is required with truth_labels")
        plot_class_map(ax, truth_labels, grid, title="", legend=False, unit=unit)
    hd = getattr(world, "high_dynamic_max_period", 10)
    patches = []
    for obj in world.objects:  # nine objects, not cells
        color = CLASS_COLORS[obj.truth_class(hd)]
        if obj.shape == "circle":
            patch = Circle(obj.center, obj.radius, facecolor=color, edgecolor="k", alpha=0.6)
            cx, cy = obj.center
        else:
            v = np.asarray(obj.vertices, dtype=np.float64)
            patch = Polygon(v, closed=True, facecolor=color, edgecolor="k", alpha=0.6)
            cx, cy = v.mean(axis=0)
        ax.add_patch(patch)
        patches.append(patch)
        period = "static" if obj.period == 0 else f"p={obj.period}"
        ax.annotate(f"{obj.id}\n{period}", (cx, cy), ha="center", va="center", fontsize=7, color="w",
                    bbox=dict(boxstyle="round,pad=0.1", fc="0.2", alpha=0.6, lw=0))
    track = world.track
    if track_xy is None:
        track_xy = getattr(track, "points", None)
    _draw_track(ax, track_xy, getattr(track, "mark", None))
    if poses_xy is not None:
        p = _np(poses_xy)
        ax.plot(p[:, 0], p[:, 1], color="tab:green", lw=0.5, alpha=0.7, label="true path")
    if grid is not None:
        x0, x1, y0, y1 = grid.extent
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    else:
        ax.autoscale_view()
    ax.set_aspect("equal")
    _xy_labels(ax, unit)
    ax.set_title(f"World {getattr(world, 'name', '')}".strip())
    ax.legend(loc="best", fontsize="small")
    return patches


def plot_heldout_logloss(ax, per_window: dict, *, title: str | None = None, step: str | None = None):
    """Per-window held-out log-loss of each model (pure: draws on ``ax`` only).

    Args:
        ax: a matplotlib Axes
        per_window: the ``"per_window"`` entry of :func:`torchmap.evaluation.heldout.heldout_evaluation`
        title: optional axes title
        step: what one window is (e.g. "window of 120 s", "40 scans"), for the x label; None: "window t"
    Returns:
        ax
    """
    t = per_window["t"]
    names = [k for k in per_window if k not in ("t", "n")]  # the models, in the evaluation's order
    for name, marker in zip(names, ("s", "o", "^", "v", "D", "P", "X")):
        ax.plot(t, per_window[name], marker=marker, label=name)
    ax.set_xlabel(f"window t ({step})" if step else "window t")
    ax.set_ylabel("held-out log-loss [nats]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return ax


def _figure(ncols: int = 1, width: float = 6.0, height: float = 4.5):
    fig = Figure(figsize=(width * ncols, height))
    axes = [fig.add_subplot(1, ncols, k + 1) for k in range(ncols)]
    return fig, axes


def render_all(
    out_dir: str | os.PathLike,
    *,
    grid,
    dynmap=None,
    counts_free=None,
    counts_occ=None,
    truth_labels=None,
    labels=None,
    predicted_poses=None,
    smoothed_poses=None,
    true_xy=None,
    traces=None,
    table1=None,
    history_values=None,
    history_name: str = "objective",
    world=None,
    mark=None,
    dpi: int = 110,
    unit: str | None = None,
) -> list[Path]:
    """Draw every figure whose inputs are given and save each as ``out_dir/<name>.png``.

    Args:
        out_dir: the figures directory (created if missing)
        grid: the map's grid
        dynmap: the fitted :class:`torchmap.model.dynmap.DynamicMap` (Figures 14/15, 20-26)
        counts_free, counts_occ: (H, W) observation counts (Figures 12-13)
        truth_labels: (H, W) truth codes (Figure 24's right panel, the world figure)
        labels: (H, W) predicted class codes to draw in Figure 24 (the run's own thresholds);
            None classifies ``dynmap`` with the default Table 2 thresholds
        predicted_poses: (mean (K+1, 3), cov (K+1, 3, 3)) of one loop's prediction (Figure 10)
        smoothed_poses: (mean, cov) of the same loop after smoothing (Figure 11)
        true_xy: (K+1, 2) true positions of that loop, or None
        traces: :func:`torchmap.evaluation.metrics.free_point_traces` output (Figures 16-19)
        table1: the Table 1 entries (for legend labels)
        history_values: (K,) convergence history of the solver
        world: the simulated world, for its layout figure
        mark: (x, y) of the mark for the pose figures
        dpi: PNG resolution [dots per inch]
        unit: the grid's length unit (``input.unit``: "cm" for the paper's experiment, "m" for
            lidar), on every map and pose figure's axes; None leaves them "x" / "y"
    Returns:
        the paths written, in drawing order.
    """
    out = Path(out_dir)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        written.append(save_figure(fig, out / f"{name}.png", dpi=dpi))

    track_xy = getattr(getattr(world, "track", None), "points", None) if world is not None else None
    if predicted_poses is not None:
        fig, (ax,) = _figure(height=5.0)
        plot_pose_prediction(ax, *predicted_poses, track_xy=track_xy, mark=mark, true_xy=true_xy, unit=unit)
        save(fig, "fig10_pose_prediction")
    if smoothed_poses is not None:
        fig, (ax,) = _figure(height=5.0)
        pred_xy = None if predicted_poses is None else _np(predicted_poses[0])[:, :2]
        plot_corrected_poses(ax, *smoothed_poses, track_xy=track_xy, mark=mark, true_xy=true_xy,
                             predicted_xy=pred_xy, unit=unit)
        save(fig, "fig11_pose_correction")
    if counts_free is not None:
        fig, (ax,) = _figure()
        plot_counts(ax, counts_free, grid, title="Free observations (Fig. 12)", unit=unit)
        save(fig, "fig12_free_observations")
    if counts_occ is not None:
        fig, (ax,) = _figure()
        plot_counts(ax, counts_occ, grid, title="Occupied observations (Fig. 13)", cmap="inferno", unit=unit)
        save(fig, "fig13_occupied_observations")
    if dynmap is not None:
        observed = _np(dynmap.observed).astype(bool)
        a11, a22 = _np(dynmap.a11), _np(dynmap.a22)
        for fig_no, name, values in (("14_20", "a11", a11), ("15_21", "a22", a22)):
            fig, (ax,) = _figure()
            plot_probability_map(ax, values, grid, hide=~observed, label=name,
                                 title=f"{name}, observed space (unobserved hatched)", unit=unit)
            save(fig, f"fig{fig_no}_{name}_observed")
        for fig_no, name, values in (("22", "a11", a11), ("23", "a22", a22)):
            fig, (ax,) = _figure()
            plot_probability_map(ax, values, grid, hide=observed, label=name,
                                 title=f"{name}, unobserved (predicted) space; observed hatched", unit=unit)
            save(fig, f"fig{fig_no}_{name}_unobserved")
        # the run's classes (its own Table 2 thresholds) when given, else the default thresholds
        pred = _np(labels) if labels is not None else _np(dynmap.classify())
        fig, axes = _figure(ncols=2 if truth_labels is not None else 1, width=5.5)
        plot_class_map(axes[0], pred, grid, title="Classification", legend=truth_labels is None, observed=observed,
                       unit=unit)
        if truth_labels is not None:
            plot_class_map(axes[1], truth_labels, grid, title="Truth", legend=True,
                           legend_predicted=bool((~observed).any()), unit=unit)
        save(fig, "fig24_classes")
        duration = _np(dynmap.expected_duration())
        for log, name in ((False, "fig25_expected_duration"), (True, "fig26_expected_duration_log")):
            fig, (ax,) = _figure()
            plot_expected_duration(ax, duration, grid, log=log, unit=unit)
            save(fig, name)
    if traces is not None:
        labels = None
        if table1:
            labels = [f"point {p['point']} ({p['free']} free)" for p in table1]
        for fig_no, key, ylabel in (("16", "a11", "a11"), ("17", "a22", "a22"),
                                    ("18", "dq_da11", "dQ/da11"), ("19", "dq_da22", "dQ/da22")):
            fig, (ax,) = _figure()
            plot_free_point_traces(ax, traces[key], ylabel=ylabel, labels=labels)
            save(fig, f"fig{fig_no}_trace_{key}")
    if history_values is not None and len(history_values):
        fig, (ax,) = _figure()
        plot_convergence(ax, history_values, name=history_name)
        save(fig, "convergence")
    if world is not None:
        fig, (ax,) = _figure(height=5.0)
        plot_world(ax, world, grid=grid, truth_labels=truth_labels, poses_xy=true_xy, unit=unit)
        save(fig, "world")
    return written
