"""Every plot function draws on a tiny synthetic input and yields a non-empty PNG."""

import numpy as np
import pytest
import torch
from matplotlib.figure import Figure
from matplotlib.image import imread

from torchmap.pipeline import figures
from torchmap.model.dynmap import DynamicMap
from torchmap.evaluation.metrics import free_point_traces
from torchmap.model.grid import Grid
from torchmap.io import save_figure
from torchmap.sim.world import World

GRID = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(6, 8))


def _poses(K=30, seed=0):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 2 * np.pi, K + 1)
    mean = np.stack([4 + 3 * np.cos(s), 3 + 2 * np.sin(s), s], axis=1)
    A = rng.normal(size=(K + 1, 3, 3)) * 0.05
    cov = A @ np.transpose(A, (0, 2, 1)) + 1e-4 * np.eye(3)
    return mean, cov


def _dynmap(seed=0):
    g = torch.Generator().manual_seed(seed)
    l11 = torch.randn(6, 8, generator=g, dtype=torch.float64) * 2
    l22 = torch.randn(6, 8, generator=g, dtype=torch.float64) * 2 + 2
    observed = torch.rand(6, 8, generator=g) < 0.6
    return DynamicMap(GRID, l11, l22, torch.full((6, 8), 0.5, dtype=torch.float64),
                      torch.zeros(2, 6, 8, dtype=torch.float64), observed)


def _png_ok(fig, path, min_bytes=2000):
    save_figure(fig, path)
    assert path.stat().st_size > min_bytes
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
    assert img[..., :3].std() > 0  # not a blank canvas



CASES = {
    "pose_prediction": lambda ax: figures.plot_pose_prediction(ax, *_poses(), mark=(4, 1), true_xy=_poses()[0][:, :2]),
    "corrected_poses": lambda ax: figures.plot_corrected_poses(ax, *_poses(), predicted_xy=_poses(seed=1)[0][:, :2]),
    "counts": lambda ax: figures.plot_counts(ax, np.arange(48).reshape(6, 8), GRID),
    "probability_map": lambda ax: figures.plot_probability_map(ax, np.linspace(0, 1, 48).reshape(6, 8), GRID,
                                                             hide=np.eye(6, 8, dtype=bool), title="a11"),
    "free_point_traces": lambda ax: figures.plot_free_point_traces(
        ax, free_point_traces(torch.full((10, 2), -3.0, dtype=torch.float64), iterations=5)["a22"], ylabel="a22"),
    "class_map": lambda ax: figures.plot_class_map(ax, np.arange(48).reshape(6, 8) % 5, GRID),
    "expected_duration": lambda ax: figures.plot_expected_duration(ax, np.logspace(0, 3, 48).reshape(6, 8), GRID, log=True),
    "convergence": lambda ax: figures.plot_convergence(ax, -1.0 / np.arange(1, 12)),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_plot_function_makes_png(name, tmp_path):
    fig = Figure(figsize=(5, 4))
    ax = fig.add_subplot()
    out = CASES[name](ax)
    assert out is not None
    _png_ok(fig, tmp_path / f"{name}.png")


def test_plot_world_makes_png(tmp_path):
    from torchmap.sim.world import PAPER_WORLD

    world = World.from_toml(PAPER_WORLD)
    grid = world.grid
    fig = Figure(figsize=(6, 5))
    patches = figures.plot_world(fig.add_subplot(), world, grid=grid, truth_labels=world.labels(grid))
    assert len(patches) == len(world.objects)
    _png_ok(fig, tmp_path / "world.png")


def test_bad_shapes_raise():
    ax = Figure().add_subplot()
    with pytest.raises(ValueError, match="counts"):
        figures.plot_counts(ax, np.zeros((3, 3)), GRID)
    with pytest.raises(ValueError, match="cov"):
        figures.plot_pose_prediction(ax, np.zeros((4, 3)), np.zeros((3, 3, 3)))


def test_render_all_writes_every_figure(tmp_path):
    dm = _dynmap()
    traces = free_point_traces(torch.full((10, 2), -3.0, dtype=torch.float64), iterations=4)
    table1 = [{"point": 1, "free": 10}, {"point": 2, "free": 9}]
    paths = figures.render_all(
        tmp_path / "figures", grid=GRID, dynmap=dm, counts_free=np.arange(48).reshape(6, 8),
        counts_occ=np.zeros((6, 8), dtype=int), truth_labels=np.arange(48).reshape(6, 8) % 4,
        predicted_poses=_poses(), smoothed_poses=_poses(seed=2), traces=traces, table1=table1,
        history_values=[-5.0, -4.0, -3.9], mark=(4.0, 1.0), dpi=60,
    )
    names = sorted(p.name for p in paths)
    assert len(names) == 16
    assert "fig24_classes.png" in names and "fig26_expected_duration_log.png" in names
    for p in paths:
        assert p.stat().st_size > 1000 and imread(p).shape[0] > 20


def test_convergence_legend_does_not_cover_the_curves():
    """The legend sits outside the plotting area: "best" inside it saw only the objective's axes,
    not the twin axes' relative change, and covered that curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(6.0, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    values = -815.0 + 26.0 * (1.0 - np.exp(-0.5 * np.arange(8)))  # rises to a plateau, like a short fit
    figures.plot_convergence(ax, values, name="log_posterior")
    renderer = fig.canvas.get_renderer()
    fig.draw(renderer)
    legend = ax.get_legend()
    assert legend is not None and [t.get_text() for t in legend.get_texts()] == ["log_posterior", "relative change"]
    box = legend.get_window_extent(renderer)
    assert len(fig.axes) == 2  # the objective and its twin (relative change)
    for a in fig.axes:
        assert not box.overlaps(a.get_window_extent(renderer)), (box, a.get_window_extent(renderer))
    assert box.y1 < ax.get_window_extent(renderer).y0  # below the plot
    saved = fig.get_tightbbox(renderer).transformed(fig.dpi_scale_trans)  # what save_figure writes (bbox "tight")
    assert saved.x0 <= box.x0 and box.x1 <= saved.x1 and saved.y0 <= box.y0 + 1e-6


WORLD_AXES = {
    "pose_prediction": lambda ax, u: figures.plot_pose_prediction(ax, *_poses(), unit=u),
    "corrected_poses": lambda ax, u: figures.plot_corrected_poses(ax, *_poses(), unit=u),
    "counts": lambda ax, u: figures.plot_counts(ax, np.arange(48).reshape(6, 8), GRID, unit=u),
    "probability_map": lambda ax, u: figures.plot_probability_map(ax, np.linspace(0, 1, 48).reshape(6, 8), GRID, unit=u),
    "class_map": lambda ax, u: figures.plot_class_map(ax, np.arange(48).reshape(6, 8) % 5, GRID, unit=u),
    "expected_duration": lambda ax, u: figures.plot_expected_duration(ax, np.ones((6, 8)), GRID, unit=u),
    "world": lambda ax, u: figures.plot_world(ax, World.paper(), unit=u),
}


@pytest.mark.parametrize("name", sorted(WORLD_AXES))
@pytest.mark.parametrize("unit", ["cm", "m"])
def test_world_axes_name_the_unit(name, unit):
    ax = Figure().add_subplot()
    WORLD_AXES[name](ax, unit)
    assert (ax.get_xlabel(), ax.get_ylabel()) == (f"x [{unit}]", f"y [{unit}]")
    ax = Figure().add_subplot()
    WORLD_AXES[name](ax, None)  # no unit given: plain "x", "y"
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "y")


def test_render_all_puts_the_unit_on_every_map_and_pose_axis(tmp_path, monkeypatch):
    labels = {}
    save = figures.save_figure

    def keep_labels(fig, path, **kw):
        labels[path.stem] = [(a.get_xlabel(), a.get_ylabel()) for a in fig.axes if a.get_xlabel() in ("x", "x [m]")]
        return save(fig, path, **kw)

    monkeypatch.setattr(figures, "save_figure", keep_labels)
    figures.render_all(tmp_path, grid=GRID, dynmap=_dynmap(), counts_free=np.ones((6, 8)), counts_occ=np.ones((6, 8)),
                       predicted_poses=_poses(), smoothed_poses=_poses(seed=2), dpi=40, unit="m")
    spatial = {k: v for k, v in labels.items() if v}
    assert len(spatial) == 11 and "fig10_pose_prediction" in spatial and "fig24_classes" in spatial
    assert all(pair == ("x [m]", "y [m]") for v in spatial.values() for pair in v), spatial
