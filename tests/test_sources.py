"""The sources' registry and contract: names, config checks, a config read without torch, and
a new source that is one registry entry and goes through the pipeline unchanged."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchmap.config import ConfigError, load_config
from torchmap.sources import SOURCES, Source, SourceRun, validate


def test_registry_holds_the_four_sources_and_validate_checks_against_it():
    assert list(SOURCES) == ["sim", "telemetry", "carmen", "rosbag"]
    assert all(isinstance(s, Source) and s.name == name for name, s in SOURCES.items())
    with pytest.raises(ConfigError, match=r'input\.source must be "sim", "telemetry", "carmen" or "rosbag"'):
        validate(load_config(None, ['input.source="bogus"']))
    # each source checks its own keys
    with pytest.raises(ConfigError, match=r"input\.path must be a CARMEN log"):
        validate(load_config(None, ['input.source="carmen"']))
    with pytest.raises(ConfigError, match=r"input\.path must be a recording file"):
        validate(load_config(None, ["input.source=telemetry"]))
    with pytest.raises(ConfigError, match=r"input\.unit must be \"m\""):
        validate(load_config(None, ['input.source="rosbag"', 'input.path="x.bag"']))
    validate(load_config(None))  # the default, "sim", needs no input.path
    # the pipeline validates before any work
    from torchmap.pipeline.run import run

    with pytest.raises(ConfigError, match=r"input\.source must be"):
        run(load_config(None, ['input.source="bogus"', 'run.out="/nonexistent/never/written"']))


def test_config_imports_no_torch():
    code = ("import sys, torchmap.config; torchmap.config.load_config(None); "
            "bad = sorted(m for m in ('torch', 'numpy', 'matplotlib') if m in sys.modules); "
            "sys.exit('imported: ' + ', '.join(bad) if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def _toy_evidence():
    """6 steps on a 4 x 5 grid: a cell hit in every step, one passed in every step, one hit in
    every other step, one seen once; the rest never observed."""
    from torchmap.model.evidence import Evidence
    from torchmap.model.grid import Grid

    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 5))
    T = 6
    hits = torch.zeros(T, 4, 5, dtype=torch.float64)
    passes = torch.zeros_like(hits)
    hits[:, 1, 1] = 3.0
    passes[:, 2, 3] = 4.0
    hits[::2, 0, 4] = 2.0
    passes[1::2, 0, 4] = 2.0
    passes[3, 3, 0] = 1.0
    log_odds = 2.0 * hits - 1.5 * passes
    return Evidence(grid, log_odds, hits, passes, {"source": "toy", "step": "step"})


def test_a_new_source_is_one_registry_entry(tmp_path, monkeypatch):
    from torchmap.evaluation.metrics import observation_counts
    from torchmap.model.dynmap import DynamicMap
    from torchmap.pipeline.run import run

    evidence = _toy_evidence()
    calls = []

    def load(ctx):
        calls.append(ctx.cfg.input.source)
        ctx.lap("read_toy")
        return SourceRun(evidence=evidence, report={"toy_counts": {"steps": 6}}, extra={"reading_counts": {"hits": 1}})

    monkeypatch.setitem(SOURCES, "toy", Source("toy", load=load))
    out = tmp_path / "toy"
    cfg = load_config(None, ['input.source="toy"', f"run.out={json.dumps(str(out))}", "run.progress=false",
                             "fit.map_max_iter=20"])
    report = run(cfg)
    assert calls == ["toy"]
    assert report == json.loads((out / "report.json").read_text())
    assert report["toy_counts"] == {"steps": 6} and report["extra"]["reading_counts"] == {"hits": 1}
    assert list(report["timings"]) == ["read_toy", "fit", "write_outputs", "total"]  # no truth, no Table 1, no held-out
    assert report["extra"]["align"] == [] and report["table1"] == [] and report["iterations"]["T"] == 6
    assert report["observed"] is None and "heldout" not in report
    # the map and its arrays are of exactly this evidence
    dm = DynamicMap.load(out / "map.npz")
    assert dm.shape == (4, 5)
    torch.testing.assert_close(dm.observed, evidence.observed, rtol=0, atol=0)
    with np.load(out / "map.npz") as z:
        counts_free, counts_occ = observation_counts(evidence.log_odds)
        np.testing.assert_array_equal(z["counts_free"], counts_free.numpy())
        np.testing.assert_array_equal(z["counts_occ"], counts_occ.numpy())
        assert not any(k.startswith("pose_") for k in z.files) and "truth_labels" not in z.files
    figures = report["extra"]["figures"]
    assert "figures/stationary_occupancy.png" in figures  # not the paper's experiment
    assert not any("fig10" in f or "fig16" in f or f == "figures/world.png" for f in figures)
    assert "## Held-out prediction" not in (out / "report.md").read_text()
