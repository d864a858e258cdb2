"""The fit CLI on a CARMEN lidar log: outputs, held-out scores of the three models, config errors.

The log is written by the test: a laser fixed at the origin in a round room of radius 2 m,
with a ring of obstacle at 1 m that is present in every other 10 s window. One malformed
line (a cut-short FLASER) checks that the reader's counts reach report.json.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from torchmap.model.dynmap import DynamicMap
from torchmap.cli.fit import main
from torchmap.evaluation.heldout import MODELS

CARMEN = str(Path(__file__).resolve().parent.parent / "configs" / "carmen.toml")
N_BEAMS = 91
N_WINDOWS = 8


def _flaser(t: float, ranges: list[float], pose=(0.0, 0.0, 0.0)) -> str:
    x, y, th = pose
    r = " ".join(f"{v:.3f}" for v in ranges)
    return f"FLASER {len(ranges)} {r} {x} {y} {th} {x} {y} {th} {t:.3f} host {t:.3f}"


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory) -> Path:
    lines = ["# tiny hand-made CARMEN log", "PARAM robot_width 0.5"]
    for k in range(N_WINDOWS):
        r = 1.0 if k % 2 else 2.0  # the obstacle ring at 1 m is there in odd windows only
        for j in range(4):  # four scans per 10 s window: the ring's cells are confident labels
            lines.append(_flaser(10.0 * k + 2.0 * j, [r] * N_BEAMS))
    lines.append("FLASER 19 1.0 1.0 1.0")  # cut short: counted as wrong_count, skipped
    path = tmp_path_factory.mktemp("carmen") / "tiny.log"
    path.write_text("\n".join(lines) + "\n")
    return path


def _args(log: Path, out: Path, *extra: str) -> list[str]:
    return ["--config", CARMEN, "--out", str(out), "--quiet", "--set", f"input.path={json.dumps(str(log))}",
            "--set", "input.window=10.0", "--set", "sensor.max_range=3.0", "--set", "grid.margin=2.5",
            "--set", "grid.resolution=0.25", *extra]


@pytest.fixture(scope="module")
def tiny_run(tiny_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit_carmen") / "run"
    assert main(_args(tiny_log, out)) == 0
    return out


def test_outputs_exist_and_reload(tiny_run):
    out = tiny_run
    for name in ("map.npz", "report.json", "report.md", "config.toml"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    figures = report["extra"]["figures"]
    names = {Path(f).stem for f in figures}
    for want in ("fig14_20_a11_observed", "fig15_21_a22_observed", "fig24_classes", "fig25_expected_duration",
                 "fig12_free_observations", "fig13_occupied_observations", "heldout_logloss"):
        assert want in names, want
    assert any(n.startswith("stationary") or "stationary" in n for n in names), names
    for rel in figures:
        assert imread(out / rel).shape[0] > 50
    dm = DynamicMap.load(out / "map.npz")
    with np.load(out / "map.npz", allow_pickle=False) as z:
        counts_free, counts_occ, labels = z["counts_free"], z["counts_occ"], z["labels"]
        assert "truth_labels" not in z.files  # no ground truth on a real log
    np.testing.assert_array_equal(labels, dm.classify().numpy())
    np.testing.assert_array_equal(dm.observed.numpy(), (counts_free + counts_occ) > 0)
    # The ring at 1 m is hit in the 4 odd windows and passed through in the 4 even ones.
    i, j = dm.grid.ij_of(torch.tensor([1.0 + 0.01, 0.01]))
    assert counts_occ[int(i), int(j)] == 4 and counts_free[int(i), int(j)] == 4
    assert "observed" not in report or report["observed"] is None  # no truth tables


def test_report_has_heldout_and_reader_counts(tiny_run):
    report = json.loads((tiny_run / "report.json").read_text())
    assert set(report["heldout"]) == set(MODELS)
    for name in MODELS:
        h = report["heldout"][name]
        assert set(h) == {"auc", "logloss", "brier", "n"}
        assert h["n"] > 0 and 0 <= h["brier"] <= 1 and h["logloss"] > 0
    # Every model is scored on the same cells: the confident observations of windows 4..7.
    assert len({report["heldout"][m]["n"] for m in MODELS}) == 1
    assert report["extra"]["heldout_protocol"]["n_train"] == N_WINDOWS // 2
    counts = report["carmen_counts"]
    assert counts["scans"] == 4 * N_WINDOWS and counts["wrong_count"] == 1 and counts["other_messages"] == 1
    md = (tiny_run / "report.md").read_text()
    assert "## Held-out prediction" in md
    for name in MODELS:
        assert f"| {name} |" in md
    # A cell that alternates every window: the static grid, which averages the past, predicts
    # about 1/2 there, so a model that learnt the alternation must beat it in log-loss.
    assert report["heldout"]["grf"]["logloss"] < report["heldout"]["static"]["logloss"]


def test_empty_input_path_is_a_config_error(tmp_path, capsys):
    status = main(["--config", CARMEN, "--out", str(tmp_path / "x"), "--quiet"])
    assert status == 2
    err = capsys.readouterr().err
    assert "input.path" in err and "CARMEN" in err
    assert not (tmp_path / "x").exists()  # nothing written before the config is checked


def test_missing_log_is_a_config_error(tmp_path, capsys):
    status = main(["--config", CARMEN, "--out", str(tmp_path / "x"), "--quiet", "--set",
                   f"input.path={json.dumps(str(tmp_path / 'nope.log'))}"])
    assert status == 2
    assert "input.path" in capsys.readouterr().err


def test_predict_bma_against_a_hand_computed_model_average():
    # (torchmap.evaluation.heldout.predict_bma; kept here with the CLI that uses it.) One cell, three windows.
    from torchmap.evaluation.predictors import predict_bma, predict_static

    L = torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64).reshape(3, 1, 1)
    p_model = torch.tensor([0.5, 0.8, 0.3], dtype=torch.float64).reshape(3, 1, 1)
    p_static = predict_static(L)
    sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731

    def evidence(p, t):  # prod_{s<t} [p_s sig(L_s) + (1 - p_s) sig(-L_s)]
        out = 1.0
        for s in range(t):
            ls, ps = float(L[s]), float(p[s])
            out *= ps * sig(ls) + (1 - ps) * sig(-ls)
        return out

    want = []
    for t in range(3):
        em, es = evidence(p_model, t), evidence(p_static, t)
        w = em / (em + es)  # prior odds 1
        want.append(w * float(p_model[t]) + (1 - w) * float(p_static[t]))
    got = predict_bma(L, p_model, p_static).reshape(-1)
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64), rtol=1e-12, atol=1e-12)
    assert abs(float(got[0]) - 0.5) < 1e-15  # no past: both models weigh 1/2 and both say 1/2


def test_too_few_steps_for_held_out_is_said_not_a_traceback(tmp_path, capsys):
    # tests/data/carmen_small.log gives two 120 s windows: one training window, and an HMM fit
    # needs two, so the held-out scores are skipped with a message and the map is still written.
    log = Path(__file__).resolve().parent / "data" / "carmen_small.log"
    out = tmp_path / "two"
    assert main(["--config", CARMEN, "--out", str(out), "--quiet", "--set", f"input.path={json.dumps(str(log))}",
                 "--set", "run.figures=false", "--set", "input.window=120.0"]) == 0
    assert "held-out scores skipped" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert "heldout" not in report and "held-out scores skipped" in report["extra"]["heldout_skipped"]
    assert (out / "map.npz").is_file()
