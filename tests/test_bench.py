"""Smoke tests of ``python -m torchmap.bench`` at tiny sizes (seconds, no timing assertions)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from torchmap import bench


def test_synthetic_problem_shapes_and_coverage():
    grid, log_odds, kw = bench.synthetic_problem(10, 20, 15, seed=3)
    assert grid.shape == (10, 20) and log_odds.shape == (15, 10, 20) and log_odds.dtype == torch.float64
    observed = (log_odds != 0).any(dim=0)
    assert not bool(observed[:, 15:].any())  # the right quarter is never observed
    assert bool(observed[:, 0].all())  # the dense block (p = 0.9 per loop) is observed
    assert not bool(observed[4:6, 1:5].any())  # the interior hole is not
    mags = log_odds[log_odds != 0].abs()
    assert float(mags.min()) >= 2.0 and float(mags.max()) <= 6.0
    _, again, _ = bench.synthetic_problem(10, 20, 15, seed=3)
    torch.testing.assert_close(again, log_odds, rtol=0.0, atol=0.0)
    assert set(kw) == {"lengthscale", "variance", "mean_a11", "mean_a22"}


def test_estep_agrees_with_hmmlearn_on_the_subset():
    pytest.importorskip("hmmlearn")
    r = bench.bench_estep(300, 12, 25, seed=1)
    assert r["baseline_cells"] == 25 and r["cells"] >= 289
    assert r["max_abs_xi_difference"] < 1e-9
    assert r["speedup"] == pytest.approx(r["torchmap_cell_loops_per_s"] / r["hmmlearn_cell_loops_per_s"], rel=1e-12)


def test_time_to_reach_uses_the_relative_tolerance():
    run = {"stamps": [(0.1, -200.0), (0.2, -100.0002), (0.3, -100.00001)], "history": [-100.00001], "total_s": 0.4}
    assert bench._time_to_reach(run, -100.0) == (0.3, 3)  # 1e-6 relative of 100 = 1e-4
    assert bench._time_to_reach(run, -90.0) == (None, None)


def test_solvers_section_tiny():
    pytest.importorskip("torchmap.estimate")
    r = bench.bench_solvers(6, 8, 8, paper_max_iter=3, seed=0)
    assert r["paper"]["iterations"] >= 1
    for k in ("em_dense", "map_dense", "em_fft"):
        assert r[k]["time_to_paper_objective_s"] is not None, k  # 3 paper steps are easy to beat
        assert r[k]["last_minus_paper_relative"] >= -bench.OBJECTIVE_RTOL


def test_dense_vs_fft_section_tiny():
    pytest.importorskip("torchmap.estimate")
    r = bench.bench_dense_vs_fft(5, 6, 8, n_iter=2, seed=0)
    assert r["iterations"] == 2 and r["fft_speedup"] > 0
    # The same function of the same data after the same iterations: close, not yet equal.
    assert abs(r["objective_relative_difference"]) < 1e-2
    assert math.isfinite(r["max_abs_logit_a11_difference_observed"])


def test_main_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    results = bench.main(["--quick", "--sections", "pipeline", "--json", str(out)])
    loaded = json.loads(out.read_text())
    assert loaded["quick"] is True and "pipeline" in loaded and loaded["wall_s"] >= 0
    assert results["estep"] == {"skipped": "not requested (--sections)"}
    assert "pipeline" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["--sections", "nonsense"])
