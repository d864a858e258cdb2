"""The live command on a simulated lidar log: per-step outputs, agreement with the API, Ctrl-C, bad config.

The robot inputs (simulator, recordings, a serial port) are tests/test_live_robot.py.

The log is written by torchmap.sim.lidar (a laser driving an ellipse in a static room, few
beams, a coarse grid) so that the whole replay takes seconds.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmap.cli.live as live
from torchmap.config import load_config
from torchmap.inference.fit import fit_map
from torchmap.inference.online import OnlineMapper
from live_outputs import record_written_maps
from torchmap.model.dynmap import UNKNOWN, DynamicMap
from torchmap.model.forecast import chain_forecast
from torchmap.pipeline.components import fit_components
from torchmap.readers.carmen import read_carmen
from torchmap.sim.lidar import simulate_lidar, write_carmen_log
from torchmap.sources.lidar import prepare_scans, window_evidence

CARMEN = str(Path(__file__).resolve().parent.parent / "configs" / "carmen.toml")
FORECASTS = (1, 4)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    run = simulate_lidar(duration=40.0, scan_rate=2.0, n_beams=31, fov=math.pi, range_max=5.0, seed=3)
    return write_carmen_log(run, tmp_path_factory.mktemp("live") / "room.log")


def _sets(log: Path) -> list[str]:
    sets = [f"input.path={json.dumps(str(log))}", "input.window=5.0", "sensor.max_range=4.0",
            "grid.margin=1.0", "grid.resolution=0.5", "run.threads=1"]
    return [a for s in sets for a in ("--set", s)]


def _args(log: Path, out: Path, *extra: str) -> list[str]:
    return ["--config", CARMEN, "--out", str(out), *_sets(log), *[a for k in FORECASTS for a in ("--forecast", str(k))],
            *extra]


@pytest.fixture(scope="module")
def live_run(sim_log, tmp_path_factory):
    """The command's run, with what map.npz held after every step."""
    out = tmp_path_factory.mktemp("live_run") / "out"
    mp = pytest.MonkeyPatch()
    seen = record_written_maps(mp)
    try:
        assert live.main(_args(sim_log, out)) == 0
    finally:
        mp.undo()
    return out, seen


def _evidence(log: Path):
    """The run's evidence built the batch way (sources.lidar.window_evidence), and its config."""
    cfg = load_config(CARMEN, [s for s in _sets(log) if s != "--set"])
    scans, _, grid, info, _, _ = prepare_scans(cfg, lambda: read_carmen(cfg.input.path))
    evidence, _ = window_evidence(cfg, scans, grid, max_range=info["modelling_range"])
    return cfg, evidence


def test_every_step_writes_a_loadable_map(live_run):
    out, seen = live_run
    steps = [s for s, _, _ in seen]
    n = steps[-1]
    assert n >= 6
    # no map after step 1 (a fit needs two steps), then every step, then the final full refit
    assert steps == [*range(2, n + 1), n]
    for s, dm, arrays in seen:
        assert int(arrays["steps"]) == s
        assert arrays["p_now"].shape == dm.shape
        assert all(f"forecast_k{k}" in arrays for k in FORECASTS)
    for name in ("map.npz", "map.pgm", "map.yaml", "live.png"):
        assert (out / name).is_file(), name
    assert not list(out.glob("*.tmp*"))


def test_the_steps_leave_the_variance_to_the_final_refit(live_run):
    # the steps' refits skip the predictive variance of never-observed cells (NaN: "unknown";
    # tests/test_online.py checks the FFT prior's case); the final refit computes it
    _, seen = live_run
    for _, dm, _ in seen[:-1]:
        missing = torch.isnan(dm.logit_variance).any(dim=0)
        assert not bool((missing & dm.observed).any())
        assert bool((dm.classify()[missing] == UNKNOWN).all())
    final = seen[-1][1]
    assert bool(torch.isfinite(final.logit_variance).all())


def test_final_map_agrees_with_the_api_and_a_batch_fit(live_run, sim_log):
    out, seen = live_run
    cfg, evidence = _evidence(sim_log)
    emission, prior, solver = fit_components(cfg, emission="learned")
    mapper = OnlineMapper(evidence.grid, emission=emission, prior=prior, solver=solver, refit_every=1, refit_iter=10)
    for t in range(evidence.T):
        mapper.update(evidence.log_odds[t], evidence.hits[t], evidence.passes[t])
    mapper.refit(max_iter=0)
    final = DynamicMap.load(out / "map.npz")
    for name in ("logit_a11", "logit_a22", "rho"):
        torch.testing.assert_close(getattr(final, name), getattr(mapper.map, name).to(torch.float64),
                                   rtol=1e-12, atol=1e-12)
    assert torch.equal(final.classify(), mapper.map.classify())
    with np.load(out / "map.npz", allow_pickle=False) as z:
        torch.testing.assert_close(torch.from_numpy(z["p_now"]), mapper.filtered(), rtol=1e-12, atol=1e-12)

    batch = fit_map(evidence, evidence.grid, emission=emission, prior=prior, solver=solver, dtype=torch.float64)
    observed = batch.observed & final.observed
    assert int(observed.sum()) > 50
    agree = (batch.classify() == final.classify())[observed].to(torch.float64).mean()
    assert float(agree) >= 0.98, float(agree)


def test_forecasts_are_chain_forecasts_of_p_now(live_run):
    _, seen = live_run
    for _, dm, arrays in seen[-2:]:
        p_now = torch.from_numpy(arrays["p_now"])
        for k in FORECASTS:
            expect = chain_forecast(p_now, dm.a11, dm.a22, k)
            torch.testing.assert_close(torch.from_numpy(arrays[f"forecast_k{k}"]), expect, rtol=1e-12, atol=1e-12)


def test_progress_lines(sim_log, tmp_path, capsys):
    assert live.main(_args(sim_log, tmp_path / "o", "--every", "3")) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step ")]
    assert len(lines) >= 6
    losses = [ln.split("held-out log-loss ")[1].split()[0] for ln in lines]
    scored = [float(v) for v in losses if v != "-"]
    assert len(scored) >= 4 and all(math.isfinite(v) and v > 0 for v in scored)
    assert "refit" in lines[2] and "filter" in lines[3]


def test_interrupt_leaves_the_map_of_two_steps(sim_log, tmp_path, monkeypatch, capsys):
    calls = []

    def fire_before_step_three():
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(live, "check", fire_before_step_three)
    out = tmp_path / "o"
    assert live.main(_args(sim_log, out)) == 130
    assert "interrupted" in capsys.readouterr().err
    dm = DynamicMap.load(out / "map.npz")
    with np.load(out / "map.npz", allow_pickle=False) as z:
        assert int(z["steps"]) == 2
        assert z["p_now"].shape == dm.shape
    assert (out / "map.yaml").is_file() and (out / "live.png").is_file()


def test_bad_config_key_exits_2_naming_it(sim_log, tmp_path, capsys):
    assert live.main(_args(sim_log, tmp_path / "o", "--set", "grid.no_such_key=1")) == 2
    err = capsys.readouterr().err
    assert "no_such_key" in err and "config error" in err
    assert not (tmp_path / "o").exists()


def test_follow_is_for_recordings_only(sim_log, tmp_path, capsys):
    assert live.main(_args(sim_log, tmp_path / "o", "--follow")) == 2
    assert "--follow" in capsys.readouterr().err
