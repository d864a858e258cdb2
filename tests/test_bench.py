"""Tests of ``python benchmarks/bench.py`` at tiny sizes: what each section computes (the same answers
as independent fits, ratios of spans timed on a scripted clock, the JSON schema); no timing thresholds."""

from __future__ import annotations

import json

import pytest
import torch

import bench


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


class SquareClock:
    """Stands in for ``time`` in bench.py: call n of perf_counter() returns n^2 ms, so each
    span the bench measures is known from the call count alone and no two spans are equal."""

    def __init__(self):
        self.calls = 0

    def t(self, n):
        return n * n * 1e-3

    def perf_counter(self):
        value = self.t(self.calls)
        self.calls += 1
        return value


#: bench_estep's interleaved candidates, in the order of each round
ESTEP_CALLS = ["copy_pairs_f64", "copy_pairs_f32", "copy_ratio_f64", "copy_ratio_f32", "clone_pairs_f64",
               "pairs_f64", "pairs_f32", "pairs_f64_full_gamma", "scaled_f64", "scaled_f32", "scale_emission"]


def test_estep_agrees_with_hmmlearn_on_the_subset(monkeypatch):
    pytest.importorskip("hmmlearn")
    clock = SquareClock()
    monkeypatch.setattr(bench, "time", clock)
    r = bench.bench_estep(300, 12, 25, seed=1, repeats=4)
    assert r["baseline_cells"] == 25 and r["cells"] == 17 * 17 and r["T"] == 12  # H = 17, W = 300 // 17
    # the baseline and the candidate compute the same answer on the subset
    assert r["max_abs_xi_difference"] < 1e-9
    # 4 rounds of the 11 candidates (two clock calls each), then the torch recursions and the
    # hmmlearn loop once: the clock's spans grow, so each candidate's best is its first round's
    assert clock.calls == 2 * 11 * 4 + 4
    span = {k: clock.t(2 * i + 1) - clock.t(2 * i) for i, k in enumerate(ESTEP_CALLS)}
    t_rec, t_ref = clock.t(89) - clock.t(88), clock.t(91) - clock.t(90)
    assert set(r["floors"]) == set(bench.ESTEP_FLOORS)
    for k, f in r["floors"].items():
        assert f["time_s"] == pytest.approx(span[k], rel=1e-12) and f["what"] == bench.ESTEP_FLOORS[k]
    floors = {"pairs_f64": "copy_pairs_f64", "pairs_f32": "copy_pairs_f32", "pairs_f64_full_gamma": "clone_pairs_f64",
              "scaled_f64": "copy_ratio_f64", "scaled_f32": "copy_ratio_f32", "scale_emission": "copy_pairs_f64"}
    assert set(r["rows"]) == set(floors)
    for k, row in r["rows"].items():
        assert row["floor"] == floors[k], k  # every figure names its floor
        assert row["time_s"] == pytest.approx(span[k], rel=1e-12)
        assert row["time_over_floor"] == pytest.approx(span[k] / span[floors[k]], rel=1e-12)
        assert row["cell_loops_per_s"] == pytest.approx(289 * 12 / span[k], rel=1e-12)
    assert r["torch_recursions_s"] == pytest.approx(t_rec, rel=1e-12)
    assert r["pairs_f64_vs_torch_recursions"] == pytest.approx(t_rec / span["pairs_f64"], rel=1e-12)
    assert r["hmmlearn_cell_loops_per_s"] == pytest.approx(25 * 12 / t_ref, rel=1e-12)
    assert r["speedup_vs_hmmlearn"] == pytest.approx((289 / span["pairs_f64"]) / (25 / t_ref), rel=1e-12)
    assert r["max_abs_xi_difference_scaled_vs_torch"] < 1e-9
    assert r["max_abs_xi_difference_native_vs_torch"] < 1e-9  # the two E-steps agree
    # float32 against float64: close, and measured (not zero: float32 arithmetic)
    assert 0 < r["max_abs_gamma0_difference_f32_vs_f64"] < 1e-5
    assert 0 < r["max_abs_xi_difference_f32_vs_f64"] < 1e-4


def test_estep_difference_is_measured_not_assumed(monkeypatch):
    """max_abs_xi_difference is a real comparison: a baseline fed other transitions shows it."""
    pytest.importorskip("hmmlearn")
    from hmmlearn import _hmmc

    real = _hmmc.compute_log_xi_sum
    monkeypatch.setattr(_hmmc, "compute_log_xi_sum", lambda fwd, a, bwd, frame: real(fwd, a.T.copy(), bwd, frame))
    assert bench.bench_estep(64, 10, 8, seed=2)["max_abs_xi_difference"] > 1e-3


def test_time_to_reach_uses_the_relative_tolerance():
    run = {"stamps": [(0.1, -200.0), (0.2, -100.0002), (0.3, -100.00001)], "history": [-100.00001], "total_s": 0.4}
    assert bench._time_to_reach(run, -100.0) == (0.3, 3)  # 1e-6 relative of 100 = 1e-4
    assert bench._time_to_reach(run, -90.0) == (None, None)


def test_solvers_section_tiny():
    pytest.importorskip("torchmap.inference.fit")
    r = bench.bench_solvers(6, 8, 8, paper_max_iter=3, seed=0)
    assert r["paper"]["iterations"] >= 1
    for k in ("em_dense", "map_dense", "em_fft"):
        assert r[k]["time_to_paper_objective_s"] is not None, k  # 3 paper steps are easy to beat
        assert r[k]["last_minus_paper_relative"] >= -bench.OBJECTIVE_RTOL


def test_dense_vs_fft_section_tiny(monkeypatch):
    pytest.importorskip("torchmap.inference.fit")
    from torchmap.inference.fit import fit_map

    # The test's own fits of the section's problem (synthetic_problem at seed + 1), counting the
    # callbacks that timestamp an objective (one perf_counter call each in the bench).
    grid, log_odds, kw = bench.synthetic_problem(5, 6, 8, seed=1)
    own = {}
    for prior in ("dense", "fft"):
        stamps = []
        m = fit_map(log_odds, grid, solver="em", prior=prior, max_iter=2, tol=0.0, **kw,
                    callback=lambda st: stamps.append(1) if st["history"]["history"] else None)
        own[prior] = (m, len(stamps))
    clock = SquareClock()
    monkeypatch.setattr(bench, "time", clock)
    r = bench.bench_dense_vs_fft(5, 6, 8, n_iter=2, seed=0)
    assert r["iterations"] == 2 and r["cells"] == 30 and r["T"] == 8
    (m_d, c_d), (m_f, c_f) = own["dense"], own["fft"]
    assert r["observed_cells"] == int(m_d.observed.sum())
    # both fits' objectives are the ones the same fits give here, and the difference is theirs
    f_d, f_f = m_d.history["em"]["history"][-1], m_f.history["em"]["history"][-1]
    assert r["dense_objective"] == f_d and r["fft_objective"] == f_f
    assert r["objective_relative_difference"] == pytest.approx((f_f - f_d) / abs(f_d), rel=1e-12)
    obs = m_d.observed
    assert r["max_abs_logit_a11_difference_observed"] == pytest.approx(
        float((m_d.logit_a11 - m_f.logit_a11)[obs].abs().max()), rel=1e-12)
    # The same function of the same data after the same iterations: close, not yet equal.
    assert 0 < abs(r["objective_relative_difference"]) < 1e-2
    # times from the clock: dense = calls 0 .. c_d + 1, FFT = calls c_d + 2 .. c_d + c_f + 3
    assert clock.calls == c_d + c_f + 4
    dense_s = clock.t(c_d + 1) - clock.t(0)
    fft_s = clock.t(c_d + c_f + 3) - clock.t(c_d + 2)
    assert r["dense_time_s"] == pytest.approx(dense_s, rel=1e-12)
    assert r["fft_time_s"] == pytest.approx(fft_s, rel=1e-12)
    assert r["fft_speedup"] == pytest.approx(dense_s / fft_s, rel=1e-12)


def test_em_section_tiny(monkeypatch):
    """bench_em: its fits are the ones fit_map gives here (objectives, iterations, the
    differences of the maps), and its times and ratios are the spans of the scripted clock."""
    pytest.importorskip("torchmap.inference.fit")
    from torchmap.inference.fit import fit_map

    grid, log_odds, kw = bench.synthetic_problem(6, 7, 10, seed=2)
    own = {"map": fit_map(log_odds, grid, solver="map", prior="dense", **kw),
           "em": fit_map(log_odds, grid, solver="em", prior="dense", **kw),
           "em_autograd": fit_map(log_odds, grid, solver="em", prior="dense", options={"precondition": False}, **kw)}
    clock = SquareClock()
    monkeypatch.setattr(bench, "time", clock)
    r = bench.bench_em(6, 7, 10, seed=2)
    assert r["cells"] == 42 and r["T"] == 10 and r["observed_cells"] == int(own["map"].observed.sum())
    for name, m in own.items():
        solver = "map" if name == "map" else "em"
        assert r[name]["objective"] == m.history[solver]["history"][-1], name
        assert r[name]["iterations"] == m.meta["iterations"], name
    assert r["em"]["mstep_iterations"] == own["em"].meta["mstep_iterations"] > 0
    assert r["em_autograd"]["mstep_iterations"] is None  # the autograd M-step does not count them
    obs = own["map"].observed

    def max_diff(a, b):
        return max(float((a.a11 - b.a11)[obs].abs().max()), float((a.a22 - b.a22)[obs].abs().max()))

    assert r["em_vs_map_max_abs_a_difference"] == pytest.approx(max_diff(own["em"], own["map"]), rel=1e-12)
    assert r["em_vs_em_autograd_max_abs_a_difference"] == pytest.approx(max_diff(own["em"], own["em_autograd"]),
                                                                       rel=1e-12)
    f_map, f_em = r["map"]["objective"], r["em"]["objective"]
    assert r["em_minus_map_objective_relative"] == pytest.approx((f_em - f_map) / abs(f_map), rel=1e-12)
    # the timed fits are calls 0-1 (map), 2-3 (em), 4-5 (em_autograd): fit_map reads no clock of bench's
    assert clock.calls == 6
    t_map, t_em, t_ag = (clock.t(1) - clock.t(0)), (clock.t(3) - clock.t(2)), (clock.t(5) - clock.t(4))
    assert r["map"]["time_s"] == pytest.approx(t_map, rel=1e-12)
    assert r["em_time_over_map"] == pytest.approx(t_em / t_map, rel=1e-12)
    assert r["em_autograd_time_over_em"] == pytest.approx(t_ag / t_em, rel=1e-12)
    assert "em_autograd" not in bench.bench_em(6, 7, 10, seed=2, autograd=False)


def test_whiten_section_tiny():
    """Both CG solves reach the tolerance and agree with each other; the preconditioned one in
    fewer iterations; to_logit's adjoint backward gives autograd's gradient; each ratio is the
    quotient of the two times it names."""
    r = bench.bench_whiten(16, repeats=1)
    assert r["cells"] == 256 and r["plain"]["relative_residual"] <= 1e-10
    assert r["preconditioned"]["relative_residual"] <= 1e-10
    assert r["preconditioned"]["iterations"] < r["plain"]["iterations"]
    assert r["cg_time_ratio"] == pytest.approx(r["plain"]["time_s"] / r["preconditioned"]["time_s"], rel=1e-12)
    assert r["to_logit_time_ratio"] == pytest.approx(r["to_logit_autograd_s"] / r["to_logit_adjoint_s"], rel=1e-12)
    assert r["solution_max_relative_difference"] < 1e-6
    assert r["to_logit_grad_max_abs_difference"] < 1e-12


def test_main_writes_json(tmp_path, capsys, monkeypatch):
    """The JSON file: its schema, the sections not asked for, the pipeline section's arithmetic
    (torchmap.cli.fit.run stubbed: a real fit is tested in test_fit.py; here its report's timings are
    the stub's) and wall_s from the scripted clock."""
    pytest.importorskip("hmmlearn")
    import torchmap.cli.fit
    from torchmap.config import load_config

    seen = {}

    def fake_run(cfg):
        seen["cfg"] = cfg
        return {"timings": {"simulate": 1.0, "poses_and_grids": 5.0, "fit": 2.0, "total": 8.0}}

    monkeypatch.setattr(torchmap.cli.fit, "run", fake_run)
    clock = SquareClock()
    monkeypatch.setattr(bench, "time", clock)
    out = tmp_path / "bench.json"
    results = bench.main(["--quick", "--sections", "estep,pipeline", "--json", str(out)])
    loaded = json.loads(out.read_text())
    assert loaded == json.loads(json.dumps(results, default=str))  # the file is the returned results
    assert set(loaded) == {"command", "machine", "quick", "estep", "solvers", "dense_vs_fft", "scaling",
                           "pipeline", "em", "whiten", "section_s", "wall_s", "cpu_s"}
    assert loaded["command"] == "python benchmarks/bench.py --quick --sections estep,pipeline --json " + str(out)
    assert set(loaded["machine"]) == {"platform", "python", "torch", "threads", "cpus"}
    assert loaded["machine"]["torch"] == torch.__version__ and loaded["quick"] is True
    for name in ("solvers", "dense_vs_fft", "scaling", "em", "whiten"):
        assert loaded[name] == {"skipped": "not requested (--sections)"}, name
    assert set(loaded["estep"]) == {"cells", "T", "baseline_cells", "repeats", "native", "floors", "rows",
                                    "torch_recursions_s", "hmmlearn_s", "pairs_f64_vs_torch_recursions",
                                    "hmmlearn_cell_loops_per_s", "speedup_vs_hmmlearn", "max_abs_xi_difference",
                                    "max_abs_xi_difference_native_vs_torch", "max_abs_xi_difference_scaled_vs_torch",
                                    "max_abs_xi_difference_f32_vs_f64", "max_abs_gamma0_difference_f32_vs_f64",
                                    "max_abs_loglik_difference_f32_vs_f64"}
    assert loaded["estep"]["cells"] == 70 * 71 and loaded["estep"]["baseline_cells"] == 200  # --quick sizes
    assert loaded["estep"]["repeats"] == 3
    assert loaded["pipeline"] == {"config": "paper (10 loops, no figures, one alignment round)", "total [s]": 8.0, "fit [s]": 2.0,
                                  "poses_and_grids [s]": 5.0, "fit share of total": 0.25}
    cfg = seen["cfg"]  # the quick run: the paper config, 10 loops, no figures, one round, no progress bar
    assert cfg.run.loops == 10 and cfg.run.figures is False and cfg.run.progress is False
    assert tuple(cfg.align.range_sd) == (1.5,)
    assert cfg.sim.world == load_config(None, []).sim.world
    # main's own span: call 0 (start) to its last call; each section is timed by two calls
    # around it (the estep section's own 70: 3 rounds of 11 candidates, the torch recursions,
    # the hmmlearn loop; the stubbed pipeline none)
    assert clock.calls == 76 and loaded["wall_s"] == pytest.approx(clock.t(75) - clock.t(0), rel=1e-12)
    assert set(loaded["section_s"]) == {"estep", "pipeline"}
    assert loaded["section_s"]["estep"]["wall"] == pytest.approx(clock.t(72) - clock.t(1), rel=1e-12)
    assert loaded["section_s"]["pipeline"]["wall"] == pytest.approx(clock.t(74) - clock.t(73), rel=1e-12)
    assert loaded["cpu_s"] >= loaded["section_s"]["estep"]["cpu"] >= 0.0
    text = capsys.readouterr().out
    assert "pipeline" in text and "E-step throughput" in text and f"wrote {out}" in text
    with pytest.raises(SystemExit):
        bench.main(["--sections", "nonsense"])


def test_scaling_section_runs_its_child_process():
    """bench_scaling's child script end to end at one tiny size (a fresh interpreter)."""
    pytest.importorskip("torchmap.inference.fit")
    r = bench.bench_scaling([30], 3, max_iter=1, seed=0)
    (row,) = r["rows"]
    assert "error" not in row, row
    assert row["cells"] == 30 and row["T"] == 3 and row["iterations"] == 1 and row["converged"] is False
    assert set(row["timings"]) >= {"setup_s", "solve_s", "total_s"}
    assert row["maxrss_kib"] > 50_000  # a process that imported torch
    assert row["peak_rss_gib"] == pytest.approx(row["maxrss_kib"] / 2**20, rel=1e-12)
    assert row["time_ratio_to_smallest"] == row["cells_ratio_to_smallest"] == row["rss_ratio_to_smallest"] == 1.0


def test_scaling_rows_ratios_and_errors(monkeypatch):
    """The rows bench_scaling assembles from its children's output: sizes rounded to H x W,
    ratios to the smallest successful size, a failed child and a timed-out child as errors."""
    import subprocess

    pytest.importorskip("torchmap.inference.fit")
    outputs = {  # child's H, W (from the code it is given) -> what it prints or does
        (5, 5): {"fit_s": 2.0, "iterations": 3, "converged": False, "timings": {}, "maxrss_kib": 1000},
        (7, 7): "fail",
        (10, 10): {"fit_s": 6.0, "iterations": 3, "converged": True, "timings": {}, "maxrss_kib": 2500},
        (12, 12): "timeout",
    }
    calls = []

    def fake_run(argv, capture_output, text, timeout):
        code = argv[-1]
        hw = tuple(int(code.split(f"synthetic_problem(")[1].split(",")[i]) for i in (0, 1))
        calls.append((hw, timeout))
        what = outputs[hw]
        if what == "timeout":
            raise subprocess.TimeoutExpired(argv, timeout)
        if what == "fail":
            return subprocess.CompletedProcess(argv, 1, stdout="", stderr="Traceback ...\nMemoryError: boom\n")
        return subprocess.CompletedProcess(argv, 0, stdout="log line\n" + json.dumps(what) + "\n", stderr="")

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    r = bench.bench_scaling([25, 49, 100, 150], 7, max_iter=3, seed=4, timeout_s=11)
    assert [hw for hw, _ in calls] == [(5, 5), (7, 7), (10, 10), (12, 12)] and {t for _, t in calls} == {11}
    a, b, c, d = r["rows"]
    assert b == {"cells": 49, "error": "MemoryError: boom"}
    assert d == {"cells": 144, "error": "timed out after 11 s"}
    assert a["cells"] == 25 and c["cells"] == 100 and a["T"] == c["T"] == 7
    assert a["time_ratio_to_smallest"] == 1.0 and c["time_ratio_to_smallest"] == 3.0
    assert c["cells_ratio_to_smallest"] == 4.0 and c["rss_ratio_to_smallest"] == 2.5
    assert c["peak_rss_gib"] == 2500 / 2**20 and c["converged"] is True
