"""``python -m torchmap.plot`` re-renders a run's figures from its files, equal to the fit's own.

The oracle is the fit CLI itself: a run of the small config (on a coarse 5 cm grid so that it
takes seconds) writes figures/*.png while everything is in memory; re-rendering from map.npz,
report.json and config.toml alone must give the same PNG bytes (same inputs, same dpi, Agg).
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmap
from torchmap.cli import plot
from torchmap.model.dynmap import DynamicMap
from torchmap.cli.fit import main as fit_main
from torchmap.model.grid import Grid

SMALL = Path(torchmap.__file__).parent / "configs" / "small.toml"  # from any working directory
SMALL_FAST = ["--set", "grid.from_world=false", "--set", "grid.resolution=5.0", "--set", "grid.shape=[14, 18]",
              "--set", "run.loops=3", "--set", "fit.max_iter=3", "--quiet"]


@pytest.fixture(scope="module")
def fitted_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "small"
    assert fit_main(["--config", str(SMALL), "--out", str(out), *SMALL_FAST]) == 0
    return out


def test_rerender_equals_the_fits_figures(fitted_run, tmp_path, capsys):
    report = json.loads((fitted_run / "report.json").read_text())
    fit_figures = sorted(report["extra"]["figures"])
    assert len(fit_figures) == len(plot.FIGURES)  # the fit drew every figure the registry knows
    assert plot.main([str(fitted_run), "--out", str(tmp_path)]) == 0
    assert "skipped" not in capsys.readouterr().err
    for rel in fit_figures:
        name = rel.split("/")[-1]
        assert (tmp_path / name).read_bytes() == (fitted_run / rel).read_bytes(), name
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{n}.png" for n in plot.FIGURES)  # no scratch left


def test_the_runs_unit_reaches_the_figures_and_the_report(fitted_run):
    kw, _ = plot.load_inputs(fitted_run)
    assert kw["unit"] == "cm"  # the simulated 3pi world is in cm (input.unit)
    assert "lengths in cm (input.unit)" in (fitted_run / "report.md").read_text()


def test_only_renders_the_selected_figures(fitted_run, tmp_path):
    assert plot.main([str(fitted_run), "--only", "fig24", "convergence", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["convergence.png", "fig24_classes.png"]
    assert (tmp_path / "fig24_classes.png").read_bytes() == (fitted_run / "figures" / "fig24_classes.png").read_bytes()


def test_select_patterns():
    assert plot.select(["fig14"]) == ["fig14_20_a11_observed"]
    assert plot.select(["fig26_expected_duration_log", "fig10"]) == ["fig10_pose_prediction",
                                                                      "fig26_expected_duration_log"]
    assert plot.select(None) == list(plot.FIGURES)
    with pytest.raises(ValueError, match="fig1'"):
        plot.select(["fig1"])  # a prefix must end at an underscore: fig1 is not fig10..fig19


def _synthetic_run(tmp_path, **extra):
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(6, 8))
    g = torch.Generator().manual_seed(3)
    dm = DynamicMap(grid, torch.randn(6, 8, generator=g) * 2, torch.randn(6, 8, generator=g) * 2 + 2,
                    torch.full((6, 8), 0.5), torch.zeros(2, 6, 8), torch.rand(6, 8, generator=g) < 0.6)
    run = tmp_path / "run"
    run.mkdir()
    dm.save(run / "map.npz")
    if extra:  # map.npz with extra arrays, as the fit CLI writes it
        with np.load(run / "map.npz") as z:
            arrays = {k: z[k] for k in z.files}
        np.savez(run / "map.npz", **arrays, **extra)
    return run


def test_missing_inputs_are_skipped_with_reasons(tmp_path, capsys):
    run = _synthetic_run(tmp_path, counts_free=np.arange(48).reshape(6, 8))  # no report, no config
    assert plot.main([str(run)]) == 0
    err = capsys.readouterr().err
    drawn = sorted(p.stem for p in (run / "figures").iterdir())
    assert drawn == sorted(["fig12_free_observations", *plot.GROUPS["dynmap"]])
    for name in ("fig13_occupied_observations", "fig16_trace_a11", "convergence", "world", "fig10_pose_prediction"):
        assert f"skipped {name}:" in err
    assert "config.toml" in err  # the pose figures say what they would need


def test_saved_pose_arrays_are_used(tmp_path):
    s = np.linspace(0, 2 * np.pi, 21)
    mean = np.stack([4 + 3 * np.cos(s), 3 + 2 * np.sin(s), s], axis=1)
    cov = np.tile(np.diag([0.01, 0.02, 0.001]), (21, 1, 1))
    run = _synthetic_run(tmp_path, pose_predicted_mean=mean, pose_predicted_cov=4 * cov,
                         pose_smoothed_mean=mean, pose_smoothed_cov=cov, pose_true_xy=mean[:, :2])
    written, skipped = plot.render_run(run, tmp_path / "figs", only=["fig10", "fig11"])
    assert [p.name for p in written] == ["fig10_pose_prediction.png", "fig11_pose_correction.png"]
    assert skipped == {}


def test_bad_arguments(tmp_path, capsys):
    run = _synthetic_run(tmp_path)
    assert plot.main([str(run), "--only", "nope"]) == 2
    assert "matches no figure" in capsys.readouterr().err
    assert plot.main([str(tmp_path / "nowhere")]) == 2
    assert "map.npz" in capsys.readouterr().err
    assert plot.main([str(run), "--dpi", "0"]) == 2


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit):
        plot.main(["--help"])
    text = capsys.readouterr().out
    for option in ("--only", "--out", "--dpi", "--list", "RUN_DIR"):
        assert option in text
    assert "fig24_classes" in text  # the figure names are listed


def test_list_prints_the_figure_names_without_a_run(capsys):
    assert plot.main(["--list"]) == 0
    assert capsys.readouterr().out.splitlines() == list(plot.FIGURES)
    with pytest.raises(SystemExit) as exc:  # without --list a run directory is required
        plot.main([])
    assert exc.value.code == 2 and "RUN_DIR" in capsys.readouterr().err
