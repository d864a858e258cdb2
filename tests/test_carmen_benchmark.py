"""scripts/carmen_benchmark.py's choice of logs and exit status (no benchmark is run here)."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import carmen_benchmark as cb  # noqa: E402


def test_default_finds_the_shipped_log_in_the_repository():
    found, missing = cb.resolve_logs(list(cb.LOGS), [cb.DATA])
    assert ROOT / "data" / "carmen" / "fhw-corrected.log.gz" in found
    assert len(found) + len(missing) == len(cb.LOGS)
    names = {line.split(":")[0] for line in missing}
    assert names == {name for name in cb.LOGS if not (cb.DATA / f"{name}-corrected.log.gz").is_file()}
    for line in missing:  # each names the paths it looked at
        assert str(cb.DATA / (line.split(":")[0] + "-corrected.log.gz")) in line


def test_names_files_and_folders(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "aces-corrected.log.gz").write_bytes(b"")
    (logs / "mine.log").write_text("")
    (logs / "notes.txt").write_text("")
    other = tmp_path / "other"
    other.mkdir()
    (other / "csail-corrected.log.gz").write_bytes(b"")
    empty = tmp_path / "empty"
    empty.mkdir()
    found, missing = cb.resolve_logs(["aces", "csail", "orebro", str(logs / "mine.log"), str(tmp_path / "nope.log"),
                                      str(logs), str(empty)], [logs, other])
    # in the order asked, each file once (the folder repeats aces and mine.log)
    assert found == [logs / "aces-corrected.log.gz", other / "csail-corrected.log.gz", logs / "mine.log"]
    assert len(missing) == 3
    assert missing[0].startswith("orebro: looked for ") and str(logs / "orebro-corrected.log.gz") in missing[0]
    assert str(other / "orebro-corrected.log.gz") in missing[0]
    assert missing[1] == f"{tmp_path / 'nope.log'}: no such file"
    assert missing[2].startswith(f"{empty}: a folder holding no")


def test_missing_logs_give_exit_status_1_and_name_them(tmp_path, capsys):
    status = cb.main(["--logs", "aces", "orebro", "--data", str(tmp_path), "--out", str(tmp_path / "out")])
    assert status == 1
    err = capsys.readouterr().err
    assert "2 of the requested logs not found (ran 0)" in err
    assert str(tmp_path / "aces-corrected.log.gz") in err and str(tmp_path / "orebro-corrected.log.gz") in err
    assert "--data DIR" in err
    md = (tmp_path / "out" / "benchmark.md").read_text()
    assert "Requested but not found" in md and "- orebro: looked for" in md


def test_only_present_logs_exit_0(tmp_path, monkeypatch):
    # run_log and the table are stubbed: this test is about which logs run and the exit status.
    ran = []
    monkeypatch.setattr(cb, "run_log", lambda path, args: ran.append(path) or {"log": path.name})
    monkeypatch.setattr(cb, "markdown", lambda results, args: f"{len(results)} logs\n")
    assert cb.main(["--logs", "fhw", "--out", str(tmp_path / "out")]) == 0
    assert ran == [cb.DATA / "fhw-corrected.log.gz"]
    assert (tmp_path / "out" / "benchmark.md").read_text() == "1 logs\n"
    assert cb.main(["--out", str(tmp_path / "default")]) == (1 if len(ran) - 1 < len(cb.LOGS) else 0)
    assert ran[1:] == cb.resolve_logs(list(cb.LOGS), [cb.DATA])[0]  # the default runs every log found


def test_the_online_row_in_the_table_with_its_whole_run_and_median_step_time():
    # a results entry as run_log writes it, from random predictions (the table only formats them)
    import argparse

    import torch

    from torchmap.evaluation.bootstrap import bootstrap_scores
    from torchmap.evaluation.scores import score_predictions

    g = torch.Generator().manual_seed(0)
    models = ["static", "grf", "grf_online"]
    labels = torch.rand(400, generator=g, dtype=torch.float64) < 0.3
    flat = {m: (0.6 * labels + 0.4 * torch.rand(400, generator=g, dtype=torch.float64)).clamp(0, 1) for m in models}
    groups = torch.arange(400) // 20
    boot = bootstrap_scores(flat, labels, groups, n_boot=50, seed=0, eps=1e-6)
    score = {m: {1: score_predictions(flat[m], labels, eps=1e-6)} for m in models}
    r = {"log": "toy", "T": 6, "steps": {"description": "window of 120 s"}, "n_scored": 400, "bootstrap": boot,
         "by_horizon": score, "by_training_coverage": {}, "unseen_in_training": 0.0, "choices": {"grf_online": "x"},
         "fit_seconds": {"static": 0.01, "grf": 3.0, "grf_online": 12.34}, "seconds": {"total": 20.0},
         "online": {"median_step_seconds": 1.26}}
    args = argparse.Namespace(models=models, level=0.95, block=20, resolution=0.25, n_boot=50, seed=0, horizons=1)
    md = cb.markdown([r], args)
    row = next(line for line in md.splitlines() if "| GRF-HMM online (torchmap) |" in line)
    assert row.endswith("| 12.3 (median step 1.26) |")
    assert "| GRF-HMM (torchmap) |" in md and "predicted (predict_next) before it is fed" in md
    assert "grf_online" in cb.ALL_MODELS and cb.LABELS["grf_online"] == "GRF-HMM online (torchmap)"


def test_online_cadences_option(tmp_path, monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(cb, "run_log", lambda path, args: seen.append(args.online_cadences) or {"log": path.name})
    monkeypatch.setattr(cb, "markdown", lambda results, args: "")
    assert cb.main(["--logs", "fhw", "--out", str(tmp_path / "a")]) == 0
    assert cb.main(["--logs", "fhw", "--out", str(tmp_path / "b"), "--online-cadences", "1,150", "3,5"]) == 0
    assert seen == [list(cb.ONLINE), [(1, 150), (3, 5)]]
    with pytest.raises(SystemExit):
        cb.main(["--logs", "fhw", "--out", str(tmp_path / "c"), "--online-cadences", "0,10"])
    assert "EVERY >= 1" in capsys.readouterr().err
