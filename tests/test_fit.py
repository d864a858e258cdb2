"""The whole CLI on the reduced config: outputs, counts adding up, resume, and config errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from torchmap.dynmap import DynamicMap
from torchmap.evaluate import TABLE3_KEYS, confusion
from torchmap.fit import main

SMALL = str(Path(__file__).resolve().parent.parent / "torchmap" / "configs" / "small.toml")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "small"
    assert main(["--config", SMALL, "--out", str(out), "--quiet"]) == 0
    return out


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
