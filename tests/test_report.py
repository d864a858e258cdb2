"""report.json / report.md content and the atomic writers of torchmap.io."""

import json
import os

import numpy as np
import pytest
import torch

from torchmap.config import config_to_dict, load_config
from torchmap.evaluation.metrics import TABLE3_KEYS, confusion
from torchmap.io import atomic_savez, atomic_write_bytes, atomic_write_json, atomic_write_text, save_figure
from torchmap.pipeline.report import write_report


def _evaluation(seed=0):
    g = torch.Generator().manual_seed(seed)
    pred = torch.randint(0, 5, (6, 8), generator=g)
    truth = torch.randint(0, 4, (6, 8), generator=g)
    obs = torch.rand(6, 8, generator=g) < 0.5
    return {"observed": confusion(pred, truth, obs), "unobserved": confusion(pred, truth, ~obs), "all": confusion(pred, truth)}


def test_write_report_json_and_markdown(tmp_path):
    ev = _evaluation()
    table1 = [{"point": 1, "ij": [2, 3], "flat": 19, "free": 20, "occupied": 0, "target": 19, "a11": 0.51, "a22": 0.97}]
    history = {"name": "log_posterior", "history": [-10.0, -5.0, -4.9]}
    jpath, mpath = write_report(
        tmp_path / "out", evaluation=ev, timings={"simulate": 0.5, "fit": 1.25},
        config_dict=config_to_dict(load_config()), table1=table1, iterations={"total": 3}, history=history,
        loop_report={"loops": 5, "dropped": 0},
    )
    report = json.loads(jpath.read_text())
    for key in ("observed", "unobserved", "all", "timings", "config", "table1", "iterations", "history"):
        assert key in report
    for block in ("observed", "unobserved", "all"):
        assert sum(report[block][k] for k in TABLE3_KEYS) == report[block]["cells"]
    assert report["observed"]["cells"] + report["unobserved"]["cells"] == report["all"]["cells"] == 48
    assert report["paper"]["table3"]["TF"] == 4648 and report["paper"]["accuracy_observed"] == 0.96
    assert report["config"]["prior"]["lengthscale"] == 3.0
    md = mpath.read_text()
    assert "| paper (Table 3) | 4648 | 146 | 16 | 11 | 0 | 752 | 2 | 725 | 0 |" in md
    acc = report["observed"]["accuracy"]
    assert f"{100 * acc:.1f} %" in md
    assert "| free observations | 20 |" in md
    assert "fit | 1.250" in md
    assert not [p for p in os.listdir(tmp_path / "out") if p.endswith(".tmp")]


def test_write_report_rejects_counts_that_do_not_add_up(tmp_path):
    ev = _evaluation()
    ev["all"] = dict(ev["all"], TF=ev["all"]["TF"] + 1)
    with pytest.raises(ValueError, match="add up"):
        write_report(tmp_path, evaluation=ev, timings={}, config_dict={}, table1=[], iterations={}, history={})
    assert not (tmp_path / "report.json").exists()


def test_atomic_writes_round_trip(tmp_path):
    atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01")
    atomic_write_text(tmp_path / "sub" / "b.txt", "héllo")
    atomic_write_json(tmp_path / "c.json", {"x": np.float64(1.5), "y": np.arange(3), "t": torch.tensor([1, 2])})
    atomic_savez(tmp_path / "d.npz", a=np.eye(2), b=torch.ones(3, dtype=torch.bool))
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    assert (tmp_path / "sub" / "b.txt").read_text(encoding="utf-8") == "héllo"
    assert json.loads((tmp_path / "c.json").read_text()) == {"x": 1.5, "y": [0, 1, 2], "t": [1, 2]}
    with np.load(tmp_path / "d.npz", allow_pickle=False) as z:
        np.testing.assert_array_equal(z["a"], np.eye(2))
        assert z["b"].dtype == bool and z["b"].all()


def test_atomic_savez_compresslevel_reads_back_the_same_arrays(tmp_path):
    rng = np.random.default_rng(3)
    sparse = np.where(rng.random((20, 30, 40)) < 0.05, rng.normal(size=(20, 30, 40)), 0.0)
    arrays = dict(grid=sparse, done=np.int64(7), tag=np.array("abc"), mask=sparse > 0)
    atomic_savez(tmp_path / "six.npz", **arrays)
    atomic_savez(tmp_path / "one.npz", compresslevel=1, **arrays)
    for name in ("six.npz", "one.npz"):
        with np.load(tmp_path / name, allow_pickle=False) as z:
            assert sorted(z.files) == sorted(arrays)
            for k, a in arrays.items():
                assert z[k].dtype == a.dtype and z[k].shape == a.shape
                np.testing.assert_array_equal(z[k], a)
    # level 1 compresses less than numpy's level 6, and far below the raw bytes
    one, six = (tmp_path / "one.npz").stat().st_size, (tmp_path / "six.npz").stat().st_size
    assert six < one < sparse.nbytes / 4
    for bad in (0, 10, True, 2.0):
        with pytest.raises(ValueError, match="compresslevel"):
            atomic_savez(tmp_path / "bad.npz", compresslevel=bad, a=np.zeros(2))


class _Boom(RuntimeError):
    pass


def test_writer_raising_midway_leaves_old_file_and_no_partial(tmp_path):
    target = tmp_path / "report.json"
    atomic_write_text(target, "old")

    class Exploding:
        """Serialises half-way, then raises (like a figure whose savefig fails)."""

        def savefig(self, f, **kwargs):
            f.write(b"\x89PNG partial")
            raise _Boom("disk full")

    with pytest.raises(_Boom):
        save_figure(Exploding(), target)
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["report.json"]

    # atomic_savez: an array that numpy cannot write after some have been written.
    class BadArray:
        def __array__(self, dtype=None, copy=None):
            raise _Boom("cannot convert")

    with pytest.raises(_Boom):
        atomic_savez(tmp_path / "m.npz", ok=np.zeros(3), bad=BadArray())
    assert sorted(os.listdir(tmp_path)) == ["report.json"]

    # A JSON value that is not serialisable fails before anything is written.
    with pytest.raises(ValueError, match="JSON"):
        atomic_write_json(tmp_path / "x.json", {"f": object()})
    assert sorted(os.listdir(tmp_path)) == ["report.json"]


def test_atomic_write_fails_inside_the_temp_file(tmp_path, monkeypatch):
    """A crash between writing and renaming (fsync raising) leaves neither target nor temp file."""

    def failing_fsync(fd):
        raise _Boom("fsync failed")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(_Boom):
        atomic_write_bytes(tmp_path / "z.bin", b"data" * 1000)
    assert os.listdir(tmp_path) == []


def test_report_without_truth_leaves_out_the_simulated_sections(tmp_path):
    """A recording or a lidar log has no truth: no Table 3 with the paper's row alone, no empty
    recall table, no "No cell ..." line; a Table 1 it does have is kept."""
    kw = dict(timings={"fit": 1.0}, config_dict=config_to_dict(load_config()), iterations={"total": 3},
              history={}, evaluation={})
    _, md_path = write_report(tmp_path / "lidar", table1=[], **kw)
    md = md_path.read_text()
    for absent in ("Table 3", "Precision, recall and F1 per class", "No cell with free", "Table 1", "Confusion matrix"):
        assert absent not in md, absent
    assert "## Iterations" in md and "## Timings [s]" in md
    table1 = [{"point": 1, "ij": [2, 3], "flat": 19, "free": 20, "occupied": 0, "target": 19}]
    md = write_report(tmp_path / "telemetry", table1=table1, **kw)[1].read_text()
    assert "## Table 1: selected free points" in md and "| free observations | 20 |" in md
    assert "Table 3" not in md and "Precision, recall and F1 per class" not in md
    # A simulated run keeps every section, the empty Table 1 saying so.
    md = write_report(tmp_path / "sim", table1=[], **dict(kw, evaluation=_evaluation()))[1].read_text()
    for present in ("## Classification (the paper's Table 3)", "| paper (Table 3) |", "## Precision, recall and F1 per class",
                    "No cell with free and without occupied observations."):
        assert present in md, present


def test_lidar_input_section(tmp_path):
    """A lidar source's "lidar_input" entry: kept in report.json, its lines and table in report.md
    right after the solver line; a run without one has no such section."""
    block = {"scans": {"read": 12, "used": 9}, "notes": ["**Warning:** sensor.max_range = 15 m exceeds it.",
                                                       "Steps: 10 x window of 20 s."],
             "table": [["scans read", "12"], ["scans thinned: input.min_scan_interval", "3"]]}
    kw = dict(timings={"fit": 1.0}, config_dict=config_to_dict(load_config()), iterations={"total": 3},
              history={}, evaluation={}, table1=[])
    json_path, md_path = write_report(tmp_path / "lidar", entries={"lidar_input": block}, **kw)
    assert json.loads(json_path.read_text())["lidar_input"] == block
    md = md_path.read_text()
    section = md[md.index("## Lidar input"):md.index("## Iterations")]
    assert md.index("Solver `") < md.index("## Lidar input")
    for line in ("**Warning:** sensor.max_range = 15 m exceeds it.", "Steps: 10 x window of 20 s.",
                 "| scans read | 12 |", "| scans thinned: input.min_scan_interval | 3 |"):
        assert line in section, line
    assert "## Lidar input" not in write_report(tmp_path / "sim", **kw)[1].read_text()


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_atomic_writes_honour_the_umask(tmp_path, umask):
    """mkstemp makes 0600 files; every atomic writer gives what open() would: 0o666 & ~umask."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1])
    old = os.umask(umask)
    try:
        paths = [atomic_write_bytes(tmp_path / "a.bin", b"x"), atomic_write_text(tmp_path / "b.txt", "x"),
                 atomic_write_json(tmp_path / "c.json", {"x": 1}), atomic_savez(tmp_path / "d.npz", a=np.zeros(2)),
                 save_figure(fig, tmp_path / "e.png")]
        (tmp_path / "b.txt").chmod(0o600)
        paths.append(atomic_write_text(tmp_path / "b.txt", "replaced"))  # a replaced file too
    finally:
        os.umask(old)
    for p in paths:
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, (p, oct(p.stat().st_mode))


@pytest.mark.parametrize("unit", ["cm", "m"])
def test_report_lines_give_the_runs_length_unit(tmp_path, unit):
    """Every length in report.md carries input.unit: the grid line, the pose consistency, the mark model."""
    cfg = config_to_dict(load_config(overrides=[f'input.unit="{unit}"']))
    pc = {"mark_model": "detection",
          "pooled": {"n": 10, "mean_nees3": 3.0, "mean_nees2": 2.0, "coverage95_2d": 0.95, "coverage95_3d": 0.95,
                     "coverage99_2d": 0.99, "coverage99_3d": 0.99, "median_position_error": 0.5},
          "closure": {"loops": 4, "mean_nis": 3.0, "fraction_above_chi2_95": 0.05, "innovation_sd": [1.0, 2.0, 0.1]},
          "follower": {"mark_spread": "estimate", "window": 8.0,
                       "fit": {"gains": [1.1, 5.0], "steps": 13},
                       "estimate": {"cross_sd": 0.03, "heading_sd": 0.01, "correlation": 0.1},
                       "population": {"mean": [0.0, 0.0], "offset_sd": [0.01, 0.001], "identified": [True, True]}}}
    extra = {"grid": {"origin": [0.0, -2.5], "resolution": 0.25, "shape": [24, 30]}, "pose_consistency": pc}
    md = write_report(tmp_path / unit, timings={"fit": 1.0}, config_dict=cfg, iterations={"total": 3}, history={},
                      evaluation={}, table1=[], extra=extra)[1].read_text()
    assert f"Grid: 24 x 30 cells of 0.25 {unit}, lower-left corner at (0, -2.5) {unit}; lengths in {unit}" in md
    for line in (f"| median position error [{unit}] | 0.500 |", f"| innovation sd (x, y [{unit}], phi [rad]) |",
                 f"[rad/s per {unit}, 1/s]", f"| window before the mark [{unit}] / steps | 8.000 / 13 |",
                 f"offset at the mark (cross-track [{unit}], heading [rad])", f"spread estimated (cross_sd [{unit}]"):
        assert line in md, line
    assert "[unit]" not in md and "per unit" not in md


def test_input_warnings_section(tmp_path):
    kw = dict(timings={"fit": 1.0}, config_dict=config_to_dict(load_config()), iterations={"total": 3},
              history={}, evaluation={}, table1=[])
    warnings = ["log.gz: gzip stream cut short (a truncated file): read up to the cut"]
    json_path, md_path = write_report(tmp_path / "cut", entries={"input_warnings": warnings}, **kw)
    assert json.loads(json_path.read_text())["input_warnings"] == warnings
    md = md_path.read_text()
    assert md.index("Solver `") < md.index("## Input warnings") < md.index("## Iterations")
    assert f"- **Warning:** {warnings[0]}" in md
    for clean in ({"input_warnings": []}, None):
        assert "Input warnings" not in write_report(tmp_path / "clean", entries=clean, **kw)[1].read_text()
