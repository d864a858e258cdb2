"""The whole CLI on the reduced config: outputs, counts adding up, resume, and config errors."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from torchmap.model.dynmap import DynamicMap
from torchmap.evaluation.metrics import TABLE3_KEYS, confusion
from torchmap.cli.fit import main

SMALL = str(Path(__file__).resolve().parent.parent / "torchmap" / "configs" / "small.toml")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "small"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(["--config", SMALL, "--out", str(out), "--quiet"]) == 0
    (out.parent / "stdout.txt").write_text(stdout.getvalue())
    return out


def test_console_ends_with_precision_and_recall_per_class(small_run):
    lines = (small_run.parent / "stdout.txt").read_text().splitlines()
    report = json.loads((small_run / "report.json").read_text())
    ident = report["identifiable"]
    assert lines[0] == f"outputs in {small_run}"
    assert lines[1].startswith(f"observed accuracy {100 * report['observed']['accuracy']:.1f} % over ")
    last = lines[-1]
    assert last.startswith("identifiable cells, precision / recall: free ") and len(lines) == 3
    for cls, label in (("free", "free"), ("occupied", "occupied"), ("low_dynamic", "low dyn."),
                       ("high_dynamic", "high dyn.")):
        p, r = ident["precision"].get(cls), ident["recall"].get(cls)
        want = f"{label} {'-' if p is None else f'{p:.3f}'} / {'-' if r is None else f'{r:.3f}'}"
        assert want in last, (want, last)


def test_outputs_exist(small_run):
    out = small_run
    for name in ("map.npz", "report.json", "report.md", "config.toml", "checkpoint/grids.npz"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    figures = report["extra"]["figures"]
    assert len(figures) == 17
    for rel in figures:
        assert imread(out / rel).shape[0] > 50
    assert not list(out.rglob("*.tmp"))  # no temp file of an atomic write left behind


def test_report_counts_add_up_and_match_the_map(small_run):
    out = small_run
    report = json.loads((out / "report.json").read_text())
    for key in ("observed", "unobserved", "all", "timings", "config", "table1", "iterations", "history"):
        assert key in report
    H, W = report["extra"]["grid"]["shape"]
    for block in ("observed", "unobserved", "all"):
        b = report[block]
        assert sum(b[k] for k in TABLE3_KEYS) == b["cells"]
        assert sum(map(sum, b["matrix"])) == b["cells"]
    assert report["observed"]["cells"] + report["unobserved"]["cells"] == report["all"]["cells"] == H * W
    # The map file reloads as a DynamicMap, and re-evaluating it gives the report's numbers.
    dm = DynamicMap.load(out / "map.npz")
    with np.load(out / "map.npz", allow_pickle=False) as z:
        truth = torch.from_numpy(z["truth_labels"])
        counts_free, counts_occ = z["counts_free"], z["counts_occ"]
        labels = z["labels"]
    assert truth.shape == (H, W) and counts_free.shape == (H, W)
    np.testing.assert_array_equal(labels, dm.classify().numpy())
    # observed = at least one loop with L != 0, i.e. at least one free or occupied observation
    np.testing.assert_array_equal(dm.observed.numpy(), (counts_free + counts_occ) > 0)
    again = confusion(dm.classify(), truth, dm.observed)
    assert {k: again[k] for k in TABLE3_KEYS} == {k: report["observed"][k] for k in TABLE3_KEYS}
    assert report["timings"]["total"] > 0 and "fit" in report["timings"]
    for p in report["table1"]:
        assert p["occupied"] == 0 and counts_free[p["ij"][0], p["ij"][1]] == p["free"]


def test_resume_reuses_checkpoints(small_run, tmp_path):
    # Copy the finished run's checkpoints into a fresh directory and resume there.
    out = tmp_path / "resumed"
    (out / "checkpoint").mkdir(parents=True)
    for f in (small_run / "checkpoint").iterdir():
        (out / "checkpoint" / f.name).write_bytes(f.read_bytes())
    assert main(["--config", SMALL, "--out", str(out), "--quiet", "--resume", "--set", "run.figures=false"]) == 0
    report = json.loads((out / "report.json").read_text())
    first = json.loads((small_run / "report.json").read_text())
    assert report["extra"]["loops_resumed_from_checkpoint"] == first["config"]["run"]["loops"]
    assert report["extra"]["fit_resumed_from_checkpoint"] is True
    np.testing.assert_array_equal(np.load(out / "checkpoint" / "grids.npz")["log_odds"],
                                  np.load(small_run / "checkpoint" / "grids.npz")["log_odds"])


def test_config_typo_fails_before_work(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["--config", SMALL, "--out", str(out), "--set", "prior.lenghtscale=3"]) == 2
    err = capsys.readouterr().err
    assert "prior.lenghtscale" in err and "prior.lengthscale" in err
    assert not out.exists()  # nothing was written
    assert main(["--config", SMALL, "--out", str(out), "--solver", "newton"]) == 2
    assert "fit.solver" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[run]\nlops = 3\n')
    assert main(["--config", str(bad), "--out", str(out)]) == 2
    assert "run.lops" in capsys.readouterr().err
    assert not out.exists()


def _world_with_mark(tmp_path, mark, min_straight=10.0):
    """The paper's world file with its mark moved (written to tmp_path)."""
    import tomllib

    from torchmap.sim import PAPER_WORLD

    text = Path(PAPER_WORLD).read_text()
    tree = tomllib.loads(text)
    old = "mark = [45.0, 25.0]"
    assert old in text and tree["track"]["mark"] == [45.0, 25.0]
    text = text.replace(old, f"mark = [{mark[0]}, {mark[1]}]").replace(
        "min_straight_before_mark = 10.0", f"min_straight_before_mark = {min_straight}")
    path = tmp_path / f"mark_{mark[0]:g}_{mark[1]:g}.toml"
    path.write_text(text)
    return path


def test_mark_comes_from_the_world(tmp_path):
    # A world whose mark is not the config's (45, 25): the smoother must use the world's mark,
    # and a world-frame mark offset must follow the heading there (a mark taken from the config
    # instead would shift every pose without a word).
    import math

    import torchmap.sim as sim
    from torchmap.config import ConfigError, load_config
    from torchmap.sources.robot import mark_geometry as _mark_geometry

    moved = _world_with_mark(tmp_path, (50.0, 25.0))
    cfg = load_config(None, [f"sim.world={json.dumps(str(moved))}"])
    mark, offset = _mark_geometry(cfg, sim.World.from_toml(moved))
    assert mark[:2] == (50.0, 25.0) and mark[2] == pytest.approx(-math.pi)
    assert offset == pytest.approx((-4.75, 0.0, 0.0), abs=1e-12)
    # On the left side the robot drives up (+y): the head is 4.75 cm ahead, so the offset
    # is (0, +4.75) in the world frame.
    up = _world_with_mark(tmp_path, (15.0, 40.0), min_straight=5.0)
    mark, offset = _mark_geometry(cfg, sim.World.from_toml(up))
    assert mark == pytest.approx((15.0, 40.0, math.pi / 2), abs=1e-9)
    assert offset == pytest.approx((0.0, 4.75, 0.0), abs=1e-9)
    # Without mark_from_world the config's mark must match the world's: an error naming both.
    cfg = load_config(None, [f"sim.world={json.dumps(str(moved))}", "pose.mark_from_world=false"])
    with pytest.raises(ConfigError, match=r"pose.mark \[45.0, 25.0.*50.0, 25.0"):
        _mark_geometry(cfg, sim.World.from_toml(moved))


def test_moved_mark_is_a_config_error_before_work(tmp_path, capsys):
    moved = _world_with_mark(tmp_path, (50.0, 25.0))
    out = tmp_path / "out"
    code = main(["--out", str(out), "--quiet", "--set", f"sim.world={json.dumps(str(moved))}",
                 "--set", "pose.mark_from_world=false"])
    assert code == 2
    assert "pose.mark" in capsys.readouterr().err
    assert not out.exists()
