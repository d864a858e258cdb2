"""End to end against the truth: a wiring mistake anywhere in the pipeline must fail here.

The unit tests check each module against an oracle of its own; these run the whole default
pipeline (simulator -> telemetry samples -> loops -> smoother -> evidence -> alignment ->
learned emission + GRF fit -> Table 2) and the lidar path (CARMEN log -> windows -> fit ->
held-out scores) and hold the results to floors.

Floors: measured on this configuration (seed 0) and set below the measurement by
about twice the spread we saw across the changes of this project's history that were *not*
wiring errors (0.01-0.03 on free recall and accuracy; 0.1-0.15 on the object classes, whose
cells are few: 35 occupied and 41 high-dynamic identifiable cells here). Measured when the
floors were set, simulated run: recall free 0.966, occupied 0.657, high dynamic 0.764,
identifiable accuracy 0.945. Wiring mistakes measured against them: the two IR sensors' sides
swapped -> occupied 0.00, high dynamic 0.07, accuracy 0.80; forward-predicted poses instead of
the loop-closed ones -> occupied 0.34, accuracy 0.90. With 12 loops the objects switching every
20 and 50 loops do not switch, so low-dynamic recall is not floored here (the full runs in
docs/results.md "Every world, every piece on and off" cover it).
With the forward beam model and the record classes (the defaults): recall free 0.979,
occupied 0.844, high dynamic 0.727, precision high dynamic 0.397, identifiable accuracy 0.961;
the static world (every object static, 12 loops) calls 1.8 % of its identifiable cells dynamic.
Lidar: the shipped FHW log on 0.5 m cells; measured GRF-HMM AUC 0.987, log-loss 0.092 against
the static grid's 0.176.
"""

import json
from pathlib import Path

import pytest
import torch

from torchmap.config import load_config
from torchmap.cli.fit import run

ROOT = Path(__file__).resolve().parent.parent
FHW = ROOT / "data" / "carmen" / "fhw-corrected.log.gz"
HD_PRECISION_MIN = 0.25  # measured 0.397 (high-dynamic precision, identifiable cells)
STATIC_DYNAMIC_MAX = 0.05  # measured 0.018 (share of the static world's identifiable cells called dynamic)


@pytest.fixture(scope="module")
def sim_report(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("e2e") / "paper12"
    cfg = load_config(None, [
        "run.loops=12", "run.figures=false", "run.progress=false", "run.threads=1", f"run.out={json.dumps(str(out))}",
        # one coarse alignment round and short fits: the same stages as the default, quicker
        "align.range_sd=[1.0]", "align.max_iter=30", "align.fit_max_iter=20", "fit.map_max_iter=40",
    ])
    return run(cfg)


def test_simulated_run_finds_the_objects(sim_report):
    ident = sim_report["identifiable"]
    recall = ident["recall"]
    print("identifiable recall", recall, "precision", ident["precision"], "accuracy", ident["accuracy"])
    assert ident["precision"]["high_dynamic"] >= HD_PRECISION_MIN
    assert recall["free"] >= 0.94
    assert recall["occupied"] >= 0.50
    assert recall["high_dynamic"] >= 0.60
    assert ident["accuracy"] >= 0.925
    assert sim_report["observed"]["accuracy"] >= 0.91


def test_simulated_run_poses_and_evidence_are_sane(sim_report):
    extra = sim_report["extra"]
    # the smoother's covariance covers the truth (NEES near 3, the 95 % ellipse ~95 %)
    pooled = extra["pose_consistency"]["pooled"]
    assert 1.5 <= pooled["mean_nees3"] <= 6.0 and pooled["coverage95_2d"] >= 0.85
    # the alignment moved the poses towards the truth, not away
    (a,) = extra["align"]
    assert a["position_error_after"]["median"] < a["position_error_before"]["median"]
    # a present object's cells read occupied far more often than free cells do
    ev = sim_report["evidence"]
    assert ev["occupied"]["present"]["occupied"] > 10 * ev["free"]["absent"]["occupied"]
    fwd = extra["forward_model"]["params"]  # the forward beam model's learned parameters
    assert fwd["q_occ"] > 0.2 and fwd["q_free"] < 0.05
    assert 0.05 < fwd["sigma"] < 1.0 and fwd["eps"] < 0.1  # range noise [cm] and junk share


@pytest.fixture(scope="module")
def static_report(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("e2e") / "static12"
    world = ROOT / "torchmap" / "configs" / "worlds" / "static.toml"
    cfg = load_config(None, [
        f"sim.world={json.dumps(str(world))}", "run.loops=12", "run.figures=false", "run.progress=false",
        "run.threads=1", f"run.out={json.dumps(str(out))}",
        "align.range_sd=[1.0]", "align.max_iter=30", "align.fit_max_iter=20", "fit.map_max_iter=40",
    ])
    return run(cfg)


def test_a_static_world_comes_out_static(static_report):
    # nothing moves: every cell called low or high dynamic is a false alarm
    ident = static_report["identifiable"]
    print("static world: called dynamic", ident["dynamic_share"], "precision", ident["precision"],
          "recall", ident["recall"])
    assert ident["true_dynamic_share"] == 0.0
    assert ident["dynamic_share"] <= STATIC_DYNAMIC_MAX
    assert ident["recall"]["free"] >= 0.97 and ident["recall"]["occupied"] >= 0.6


@pytest.mark.skipif(not FHW.is_file(), reason="data/carmen/fhw-corrected.log.gz is not in this checkout")
def test_lidar_log_held_out_scores(tmp_path):
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "carmen.toml", [
        f"input.path={json.dumps(str(FHW))}", f"run.out={json.dumps(str(tmp_path / 'fhw'))}", "grid.resolution=0.5",
        "run.figures=false", "run.progress=false", "run.threads=1", "fit.map_max_iter=40",
    ])
    h = run(cfg)["heldout"]
    print({m: (round(s["auc"], 4), round(s["logloss"], 4)) for m, s in h.items()})
    assert h["grf"]["auc"] >= 0.97
    assert h["grf"]["logloss"] <= 0.13
    assert h["grf"]["logloss"] < h["static"]["logloss"]
