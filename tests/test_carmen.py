"""Tests for torchmap.readers.carmen: the FLASER reader, time windows, per-window grids."""

import gzip
import math
import shutil
from pathlib import Path

import pytest
import torch

from torchmap.readers.carmen import carmen_beam_angles, read_carmen
from torchmap.readers.steps import window_indices
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model
from torchmap.model.grid import Grid

DATA = Path(__file__).parent / "data"
SMALL = DATA / "carmen_small.log"
LOG181 = DATA / "carmen_181.log"


# --------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------
def test_reader_counts_every_kind_of_line_exactly():
    scans, counts = read_carmen(SMALL)
    # The file is documented line by line in tests/data: 17 lines, 11 FLASER.
    assert counts == {
        "lines": 17,
        "comments": 3,  # two '#' lines and one blank line
        "other_messages": 3,  # PARAM, ODOM, ODOM
        "flaser": 11,
        "scans": 4,
        "wrong_count": 3,  # 4 ranges for n = 5, n = 'five', the truncated last line
        "non_numeric": 1,  # 'abc' among the ranges
        "non_finite": 2,  # NaN range, inf heading
        "other_beam_count": 1,  # one 181-beam scan among 5-beam ones
        "truncated_gzip": 0,
    }
    assert scans.n_scans == 4 and scans.n_beams == 5
    assert scans.meta["time_field"] == "ipc_timestamp"


def test_reader_values_sorted_by_time():
    scans, _ = read_carmen(SMALL)
    # The t = 5 scan comes late in the file: scans are sorted by time.
    torch.testing.assert_close(scans.t, torch.tensor([5.0, 10.0, 12.5, 130.0]), rtol=0.0, atol=0.0)
    torch.testing.assert_close(
        scans.pose,
        torch.tensor([[-1.0, -1.0, 3.14159], [0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [3.0, 4.0, -1.5]]),
        rtol=0.0,
        atol=0.0,
    )
    torch.testing.assert_close(scans.ranges[1], torch.tensor([1.0, 2.0, 3.0, 4.0, 50.0]), rtol=0.0, atol=0.0)
    torch.testing.assert_close(scans.ranges[0], torch.tensor([0.5, 0.6, 0.7, 0.8, 0.9]), rtol=0.0, atol=0.0)
    assert scans.max_reading == 50.0
    # 5 beams over -90..+90 degrees, both ends included: 45 degree steps.
    torch.testing.assert_close(
        scans.angles, torch.deg2rad(torch.tensor([-90.0, -45.0, 0.0, 45.0, 90.0])), rtol=0.0, atol=1e-15
    )


def test_reader_181_beams_are_one_degree_apart():
    scans, counts = read_carmen(LOG181)
    assert counts["scans"] == 2 and counts["other_beam_count"] == 0
    assert scans.ranges.shape == (2, 181)
    torch.testing.assert_close(scans.angles, torch.deg2rad(torch.arange(-90.0, 90.5, 1.0)), rtol=0.0, atol=1e-14)
    torch.testing.assert_close(scans.ranges[0, 180], torch.tensor(3.8), rtol=0.0, atol=1e-12)


def test_carmen_beam_angles_180_step_is_pi_over_179():
    a = carmen_beam_angles(180)
    assert a.shape == (180,)
    torch.testing.assert_close(a[0], torch.tensor(-math.pi / 2), rtol=0.0, atol=1e-15)
    torch.testing.assert_close(a[-1], torch.tensor(math.pi / 2), rtol=0.0, atol=1e-15)
    torch.testing.assert_close(a.diff(), torch.full((179,), math.pi / 179), rtol=0.0, atol=1e-14)
    with pytest.raises(ValueError, match="n_beams"):
        carmen_beam_angles(1)


def test_reader_gzip_equals_plain(tmp_path):
    gz = tmp_path / "small.log.gz"
    with open(SMALL, "rb") as src, gzip.open(gz, "wb") as dst:
        shutil.copyfileobj(src, dst)
    a, ca = read_carmen(SMALL)
    b, cb = read_carmen(gz)
    assert ca == cb
    torch.testing.assert_close(a.ranges, b.ranges, rtol=0.0, atol=0.0)
    torch.testing.assert_close(a.pose, b.pose, rtol=0.0, atol=0.0)


def test_reader_truncated_gzip_keeps_what_was_read(tmp_path):
    # A long log compressed, then cut: the reader keeps the complete lines before the cut.
    lines = [f"FLASER 3 1.0 2.0 3.0 {i}.0 0.0 0.0 0.0 0.0 0.0 {i}.5 host {i}.5" for i in range(2000)]
    blob = gzip.compress(("\n".join(lines) + "\n").encode())
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(blob[: len(blob) // 2])
    scans, counts = read_carmen(cut)
    assert counts["truncated_gzip"] == 1
    assert 0 < counts["scans"] < 2000
    # Whatever was read is a prefix of the log, intact.
    torch.testing.assert_close(scans.t, torch.arange(counts["scans"], dtype=torch.float64) + 0.5, rtol=0.0, atol=0.0)


def test_reader_rejects_missing_file(tmp_path):
    with pytest.raises(ValueError, match="path"):
        read_carmen(tmp_path / "nope.log")


def test_reader_empty_log(tmp_path):
    p = tmp_path / "empty.log"
    p.write_text("# nothing\nODOM 0 0 0 0 0 0 1.0 h 1.0\n")
    scans, counts = read_carmen(p)
    assert counts["scans"] == 0 and counts["flaser"] == 0
    assert scans.ranges.shape == (0, 180) and math.isnan(scans.max_reading)


# --------------------------------------------------------------------------------------
# Windows
# --------------------------------------------------------------------------------------
def test_window_indices_hand_timestamps():
    t = torch.tensor([100.0, 101.0, 109.99, 110.0, 135.0, 131.0, 102.0])
    # window 10 s from t0 = 100: [100,110) -> 0,1,2,6 ; [110,120) -> 3 ; [120,130) empty ; [130,140) -> 4,5
    w = window_indices(t, 10.0)
    assert [x.tolist() for x in w] == [[0, 1, 2, 6], [3], [], [4, 5]]
    w = window_indices(t, 10.0, keep_empty=False)
    assert [x.tolist() for x in w] == [[0, 1, 2, 6], [3], [4, 5]]
    assert [x.tolist() for x in window_indices(t, 1000.0)] == [[0, 1, 2, 3, 4, 5, 6]]
    assert window_indices(torch.zeros(0), 5.0) == []


def test_window_indices_bad_input():
    with pytest.raises(ValueError, match="window"):
        window_indices(torch.tensor([0.0, 1.0]), 0.0)
    with pytest.raises(ValueError, match="t must"):
        window_indices(torch.tensor([[0.0, 1.0]]), 1.0)
    with pytest.raises(ValueError, match="t must"):
        window_indices(torch.tensor([0.0, float("nan")]), 1.0)


def test_window_indices_partition_random(seed):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(500, generator=g, dtype=torch.float64) * 1000.0
    w = window_indices(t, 37.0)
    allidx = torch.cat(w)
    assert sorted(allidx.tolist()) == list(range(500))
    t0 = float(t.min())
    for k, idx in enumerate(w):
        assert bool(((t[idx] >= t0 + 37.0 * k) & (t[idx] < t0 + 37.0 * (k + 1))).all())


# --------------------------------------------------------------------------------------
# Grids
# --------------------------------------------------------------------------------------
def test_grid_for_scans_covers_poses_plus_margin():
    scans, _ = read_carmen(SMALL)
    g = grid_for_scans(scans, resolution=0.5, margin=2.0)
    x_min, x_max, y_min, y_max = g.extent
    assert x_min == pytest.approx(-3.0) and y_min == pytest.approx(-3.0)
    assert x_max >= 5.0 and y_max >= 6.0 and x_max < 5.5 and y_max < 6.5
    with pytest.raises(ValueError, match="resolution"):
        grid_for_scans(scans, resolution=0.0)


def test_lidar_beam_model_defaults():
    m = lidar_beam_model()
    assert m.max_range == 15.0 and m.min_range == 0.05
    assert m.log_odds_hit == pytest.approx(math.log(0.7 / 0.3))
    assert m.log_odds_pass == pytest.approx(math.log(0.4 / 0.6))


def _one_beam_scans(ranges, poses, t):
    from torchmap.readers.carmen import LaserScans

    return LaserScans(
        t=torch.as_tensor(t, dtype=torch.float64),
        pose=torch.as_tensor(poses, dtype=torch.float64),
        ranges=torch.as_tensor(ranges, dtype=torch.float64),
        angles=carmen_beam_angles(3),
        max_reading=50.0,
    )


def test_build_window_grids_hand_case():
    """Three beams (-90, 0, +90 deg) from the centre of a 1 m grid, hand-counted log-odds."""
    pytest.importorskip("torchmap.sensing.step_evidence")
    grid = Grid(origin=(-5.0, -5.0), resolution=1.0, shape=(10, 10))
    model = lidar_beam_model(max_range=3.7)
    # Scan 0 at (0.5, 0.5) heading +x: beam 0 (-90 deg) range 2.0 hits (0.5, -1.5);
    # beam 1 (0 deg) range 50 = no return: free to 3.7 m, (0.5..4.2, 0.5);
    # beam 2 (+90 deg) range 1.0 hits (0.5, 1.5). Scan 1 (window 1) repeats beam 1 only usefully.
    scans = _one_beam_scans(
        ranges=[[2.0, 50.0, 1.0], [0.01, 3.0, 0.01]],
        poses=[[0.5, 0.5, 0.0], [0.5, 0.5, 0.0]],
        t=[0.0, 10.0],
    )
    windows = window_indices(scans.t, 6.0)  # [0, 6) and [6, 12)
    L, stats = build_window_grids(scans, windows, grid, model)
    assert L.shape == (2, 10, 10)
    assert stats["n_scans"] == [1, 1]
    lp, lh = model.log_odds_pass, model.log_odds_hit
    expect0 = torch.zeros(10, 10)

    def cell(x, y):
        i, j = grid.ij_of(torch.tensor([x, y]))
        return int(i), int(j)

    # The start cell is passed by all three beams.
    expect0[cell(0.5, 0.5)] = 3 * lp
    expect0[cell(0.5, -0.5)] += lp
    expect0[cell(0.5, -1.5)] += lh
    for x in (1.5, 2.5, 3.5):  # free ray of 3.7 m ends at x = 4.2, inside cell x in [4, 5)
        expect0[cell(x, 0.5)] += lp
    expect0[cell(4.5, 0.5)] += lp
    expect0[cell(0.5, 1.5)] += lh
    torch.testing.assert_close(L[0], expect0, rtol=0.0, atol=1e-12)
    # Window 1: readings of 0.01 m are below min_range and dropped; beam 1 hits at 3.0 m.
    expect1 = torch.zeros(10, 10)
    expect1[cell(0.5, 0.5)] = lp
    for x in (1.5, 2.5):
        expect1[cell(x, 0.5)] += lp
    expect1[cell(3.5, 0.5)] += lh
    torch.testing.assert_close(L[1], expect1, rtol=0.0, atol=1e-12)
    assert stats["readings"]["below_min"] == 2 and stats["readings"]["no_return"] == 1
    assert stats["readings"]["hits"] == 3
    torch.testing.assert_close(stats["observations"][1], (expect1 != 0).to(torch.int64), rtol=0, atol=0)


def test_build_window_grids_chunking_and_beam_step_agree(seed):
    pytest.importorskip("torchmap.sensing.step_evidence")
    g = torch.Generator().manual_seed(seed)
    n, B = 12, 9
    poses = torch.cat([torch.rand(n, 2, generator=g) * 4.0 - 2.0, torch.rand(n, 1, generator=g) * 6.0], dim=1)
    ranges = torch.rand(n, B, generator=g, dtype=torch.float64) * 5.0 + 0.2
    from torchmap.readers.carmen import LaserScans

    scans = LaserScans(t=torch.arange(n, dtype=torch.float64), pose=poses, ranges=ranges,
                       angles=carmen_beam_angles(B), max_reading=50.0)
    grid = Grid.covering(-6.0, -6.0, 6.0, 6.0, 0.25)
    model = lidar_beam_model(max_range=4.0)
    windows = window_indices(scans.t, 4.0)
    a, _ = build_window_grids(scans, windows, grid, model, scan_chunk=64)
    b, _ = build_window_grids(scans, windows, grid, model, scan_chunk=1)
    torch.testing.assert_close(a, b, rtol=0.0, atol=1e-10)
    # Beam subsampling equals a log holding only every second beam.
    sub = LaserScans(t=scans.t, pose=poses, ranges=ranges[:, ::2], angles=scans.angles[::2], max_reading=50.0)
    c, st = build_window_grids(scans, windows, grid, model, beam_step=2)
    d, _ = build_window_grids(sub, windows, grid, model)
    assert st["n_beams"] == 5
    torch.testing.assert_close(c, d, rtol=0.0, atol=1e-12)
    with pytest.raises(ValueError, match="beam_step"):
        build_window_grids(scans, windows, grid, model, beam_step=0)


# --------------------------------------------------------------------------------------
# Steps without usable timestamps
# --------------------------------------------------------------------------------------
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"


def _write_log(path, times, poses, n_beams=5):
    lines = ["# hand-written log"]
    for t, (x, y, th) in zip(times, poses):
        r = " ".join(["2.0"] * n_beams)
        lines.append(f"FLASER {n_beams} {r} {x} {y} {th} {x} {y} {th} {t} host {t}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_timestamp_report_kinds():
    from torchmap.readers.steps import timestamp_report

    ok = timestamp_report(torch.arange(100, dtype=torch.float64) * 3.0, 120.0)
    assert ok["usable"] and ok["orderable"] and ok["reason"] is None and ok["resolution"] == 3.0
    assert ok["n_windows"] == 3
    zero = timestamp_report(torch.zeros(50), 120.0)
    assert not zero["usable"] and "all 50 timestamps are 0" in zero["reason"]
    equal = timestamp_report(torch.full((40,), 1.01893e9), 120.0)
    assert not equal["usable"] and "equal" in equal["reason"]
    # 6 significant digits: 1.13486e+09 / 1.13487e+09 for hundreds of scans
    low = timestamp_report(torch.tensor([1.13486e9] * 200 + [1.13487e9] * 200), 120.0)
    assert not low["usable"] and "low-precision" in low["reason"] and low["resolution"] == 1e4
    coarse = timestamp_report(torch.arange(10, dtype=torch.float64) * 500.0, 120.0)
    assert not coarse["usable"] and "too coarse" in coarse["reason"]
    short = timestamp_report(torch.arange(10, dtype=torch.float64), 120.0)
    assert not short["usable"] and "single window" in short["reason"]


def test_scan_count_steps_by_hand():
    from torchmap.readers.steps import scan_count_indices

    # 7 scans of 3: a last step of 1 (< 3 / 2) is merged into the one before.
    assert [x.tolist() for x in scan_count_indices(7, 3)] == [[0, 1, 2], [3, 4, 5, 6]]
    assert [x.tolist() for x in scan_count_indices(8, 3)] == [[0, 1, 2], [3, 4, 5], [6, 7]]
    assert [x.tolist() for x in scan_count_indices(2, 5)] == [[0, 1]]
    with pytest.raises(ValueError, match="per_step"):
        scan_count_indices(5, 0)


def test_pass_steps_by_hand():
    """Out along a 10 m corridor, back, and out again: x = 0..10, 9..0, 1..10 (scan i at 1 m steps).

    radius 1.5 m, min travel 5 m. Going out nothing is revisited. Coming back, scan 12 (x = 8)
    is 1 m from scan 7 after 5 m of travel (not > 5); scan 13 (x = 7) is on scan 7 after 6 m:
    scan 13 opens step 2. In step 2 the robot reaches x = 0 (scan 20) and turns; scan 22
    (x = 2) is 1 m from scan 17 after 5 m (no); scan 23 (x = 3) is on scan 17 after 6 m:
    scan 23 opens step 3.
    """
    from torchmap.readers.steps import pass_indices

    xs = list(range(0, 11)) + list(range(9, -1, -1)) + list(range(1, 11))  # 31 poses
    pose = torch.tensor([[float(x), 0.0, 0.0] for x in xs])
    steps = pass_indices(pose, radius=1.5, min_travel=5.0, min_scans=1)
    starts = [int(s[0]) for s in steps]
    assert starts == [0, 13, 23]
    assert sum(s.numel() for s in steps) == 31
    # The robot never comes back: one step.
    line = torch.tensor([[float(x), 0.0, 0.0] for x in range(20)])
    assert len(pass_indices(line, radius=1.5, min_travel=5.0)) == 1
    # A short last step is merged into the one before.
    merged = pass_indices(pose[:25], radius=1.5, min_travel=5.0, min_scans=3)
    assert [int(s[0]) for s in merged] == [0, 13]


@pytest.mark.parametrize("kind", ["zero", "low_precision"])
def test_unusable_timestamps_say_so_and_offer_working_steps(tmp_path, kind):
    from torchmap.readers.steps import step_indices

    n = 60
    xs = [float(x % 20) if (x // 20) % 2 == 0 else float(19 - x % 20) for x in range(n)]  # back and forth
    times = [0.0] * n if kind == "zero" else ["1.13486e+09"] * 30 + ["1.13487e+09"] * 30
    path = _write_log(tmp_path / "log.log", times, [(x, 0.0, 0.0) for x in xs])
    scans, _ = read_carmen(path)
    assert scans.meta["order"] == "file" and not scans.meta["timestamps"]["orderable"]
    torch.testing.assert_close(scans.pose[:, 0], torch.tensor(xs, dtype=torch.float64), rtol=0, atol=0)  # file order
    with pytest.raises(ValueError, match="cannot cut time windows.*passes.*scans"):
        step_indices(scans, step="time", window=120.0)
    steps, info = step_indices(scans, step="auto", window=120.0, scans_per_step=10)
    assert info["kind"] == "scans" and "timestamps unusable" in info["message"]
    assert len(steps) == 6 and [s.numel() for s in steps] == [10] * 6
    steps, info = step_indices(scans, step="passes", pass_radius=1.5, pass_min_travel=5.0)
    assert info["kind"] == "passes" and len(steps) >= 2
    assert torch.equal(torch.cat(steps), torch.arange(n))
    # And the steps make working evidence grids.
    grid = grid_for_scans(scans, resolution=0.5, margin=3.0)
    L, st = build_window_grids(scans, steps, grid, lidar_beam_model(max_range=3.0))
    assert L.shape[0] == len(steps) and bool((L != 0).any(dim=(1, 2)).all())


def test_too_few_steps_is_a_clear_error(tmp_path):
    from torchmap.readers.steps import step_indices

    path = _write_log(tmp_path / "one.log", [1.0, 2.0, 3.0], [(0.0, 0.0, 0.0)] * 3)
    scans, _ = read_carmen(path)
    with pytest.raises(ValueError, match="single window"):
        step_indices(scans, step="time", window=120.0)
    with pytest.raises(ValueError, match="at least 2"):
        step_indices(scans, step="scans", scans_per_step=10)


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/carmen (the eight Radish logs) is not present")
def test_shared_logs_timestamps_as_documented():
    from torchmap.readers.steps import timestamp_report

    want_unusable = {"csail": "low-precision", "belgioioso": "equal", "orebro": "are 0"}
    for name in ("aces", "fhw", "acapulco", "edmonton", "freiburg-101", "csail", "belgioioso", "orebro"):
        scans, _ = read_carmen(SHARED / f"{name}-corrected.log.gz")
        rep = timestamp_report(scans.t, 120.0)
        if name in want_unusable:
            assert not rep["usable"] and want_unusable[name] in rep["reason"], (name, rep)
            assert scans.meta["order"] == "file"
        else:
            assert rep["usable"], (name, rep)


def test_fit_cli_on_a_log_without_timestamps_cuts_scan_steps(tmp_path, capsys):
    """The CLI on an all-zero-timestamp log: says so on stderr and fits 40-scan steps."""
    import json

    from torchmap.cli.fit import main

    n_beams, lines = 31, ["# zero timestamps"]
    for k in range(6 * 8):  # 6 steps of 8 scans; a ring at 1 m present in odd steps
        r = 1.0 if (k // 8) % 2 else 2.0
        lines.append(f"FLASER {n_beams} " + " ".join([f"{r:.3f}"] * n_beams) + " 0 0 0 0 0 0 0 host 0")
    log = tmp_path / "zero.log"
    log.write_text("\n".join(lines) + "\n")
    config = Path(__file__).resolve().parent.parent / "configs" / "carmen.toml"
    out = tmp_path / "run"
    status = main(["--config", str(config), "--out", str(out), "--quiet", "--set", f"input.path={json.dumps(str(log))}",
                   "--set", "input.scans_per_step=8", "--set", "input.window=120.0", "--set", "sensor.max_range=3.0",
                   "--set", "grid.margin=2.5",
                   "--set", "fit.map_max_iter=10", "--set", "run.figures=false"])
    assert status == 0
    assert "timestamps unusable (all 48 timestamps are 0)" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["extra"]["evidence"]["step_kind"] == "scans"
    assert report["extra"]["scans_per_window"] == [8] * 6
    # input.step = "time" refuses with the alternatives named: one line, exit 2, no traceback.
    status = main(["--config", str(config), "--out", str(tmp_path / "run2"), "--quiet", "--set",
                   f"input.path={json.dumps(str(log))}", "--set", 'input.step="time"'])
    err = capsys.readouterr().err
    assert status == 2 and "cannot cut time windows" in err and 'input.step = "passes"' in err
    assert "Traceback" not in err


# --------------------------------------------------------------------------------------
# input.window = "auto"
# --------------------------------------------------------------------------------------
def test_min_steps_for_leaves_training_and_test_steps():
    from torchmap.readers.steps import min_steps_for

    assert min_steps_for(0.5) == 10
    for f in (0.05, 0.1, 0.15, 0.2, 0.5, 0.9, 0.95, 0.99):
        T = min_steps_for(f)
        n_train = min(T - 1, max(1, int(T * f)))  # the pipeline's split
        assert T >= 10 and n_train >= 2 and T - n_train >= 1, (f, T)
        # the fewest: one step less is too few (or below 10)
        assert T == 10 or min(T - 2, max(1, int((T - 1) * f))) < 2, (f, T)
    assert min_steps_for(0.1) == 20 and min_steps_for(0.05) == 40
    with pytest.raises(ValueError, match="train_fraction"):
        min_steps_for(1.0)


def test_auto_window_by_hand():
    from torchmap.readers.steps import auto_window

    # One scan every 3 s for 600 s (201 scans): 120 s gives 6 steps, 90 s 7, 60 s 11 >= 10.
    t = torch.arange(201, dtype=torch.float64) * 3.0
    w, info = auto_window(t, min_steps=10)
    assert w == 60.0 and info["reached"] and info["tried"] == [[120.0, 6], [90.0, 7], [60.0, 11]]
    # 3 minutes at 2 scans/s: 20 s (10 steps: [0, 20), ..., [180, 200) holds the last scan).
    w, info = auto_window(torch.arange(361, dtype=torch.float64) * 0.5, min_steps=10)
    assert w == 20.0 and [20.0, 10] in info["tried"]
    # Empty windows do not count: scans only in the first and the last minute of an hour.
    gap = torch.cat([torch.arange(0, 60, 1.0), torch.arange(3540, 3600, 1.0)]).to(torch.float64)
    w, info = auto_window(gap, min_steps=10)
    assert w == 10.0 and info["tried"][-1] == [10.0, 12]
    # Too short for 10 steps: the window giving the most (the shortest candidate above the 1 s stamps).
    w, info = auto_window(torch.arange(6, dtype=torch.float64), min_steps=10)
    assert w == 2.0 and not info["reached"] and "no window" in info["reason"]
    w, info = auto_window(torch.zeros(5), min_steps=10)
    assert w is None and "unusable" in info["reason"]


def test_auto_scans_per_step_by_hand():
    from torchmap.readers.steps import auto_scans_per_step, scan_count_indices

    # 237 scans (orebro): 40 per step give 6 steps; 24 give 9 full steps + 21 (>= 12, kept) = 10.
    per, info = auto_scans_per_step(237, min_steps=10, max_per_step=40)
    assert per == 24 and info["reached"] and len(scan_count_indices(237, 24)) == 10
    assert len(scan_count_indices(237, 25)) == 9
    per, info = auto_scans_per_step(406, min_steps=10, max_per_step=40)  # csail: 40 already give 10
    assert per == 40
    per, info = auto_scans_per_step(7, min_steps=10, max_per_step=40)
    assert per == 1 and not info["reached"]


def test_step_indices_auto_window_and_explicit_keys(tmp_path):
    from torchmap.readers.steps import step_indices

    times = [3.0 * k for k in range(201)]
    scans, _ = read_carmen(_write_log(tmp_path / "t.log", times, [(0.1 * k, 0.0, 0.0) for k in range(201)]))
    steps, info = step_indices(scans, step="auto", window="auto")
    assert info["kind"] == "time" and info["window"] == 60.0 and info["n_steps"] == 11 == len(steps)
    assert info["auto"]["choice"] == "60 s" and info["description"] == "window of 60 s"
    steps, info = step_indices(scans, step="time", window=120.0)  # a number of seconds still works
    assert info["window"] == 120.0 and len(steps) == 6 and info["auto"] is None
    # An explicit scan count is kept as given; "auto" only sizes the fallback of step = "auto".
    steps, info = step_indices(scans, step="scans", window="auto", scans_per_step=40)
    assert info["scans_per_step"] == 40 and len(steps) == 5 and info["auto"] is None
    zero, _ = read_carmen(_write_log(tmp_path / "z.log", [0.0] * 237, [(0.0, 0.0, 0.0)] * 237))
    steps, info = step_indices(zero, step="auto", window="auto", scans_per_step=40)
    assert info["kind"] == "scans" and info["scans_per_step"] == 24 and len(steps) == 10
    assert '"auto" windows' in info["message"] and info["auto"]["choice"] == "24 scans"
    for bad in ("automatic", 0.0, -5.0, float("nan")):
        with pytest.raises(ValueError, match="window"):
            step_indices(scans, window=bad)


# --------------------------------------------------------------------------------------
# The laser's range_max from a pile-up of readings
# --------------------------------------------------------------------------------------
def _room_log(tmp_path, *, no_return_value=8.19, range_max=8.0, seed=0):
    from torchmap.sim.lidar import simulate_lidar, write_carmen_log

    run = simulate_lidar(duration=60.0, scan_rate=2.0, n_beams=91, fov=math.pi, range_max=range_max, seed=seed)
    return run, write_carmen_log(run, tmp_path / "room.log", no_return_value=no_return_value)


def test_pile_up_at_the_maximum_is_detected(tmp_path):
    from torchmap.readers.range_max import detect_range_max, range_max_tolerance

    run, path = _room_log(tmp_path)
    scans, _ = read_carmen(path)
    d = detect_range_max(scans.ranges, scans.pose)
    n_inf = int(torch.isposinf(torch.as_tensor(run.ranges)).sum())  # the no-returns, printed as 8.19
    assert d["detected"] and d["value"] == 8.19 and d["tolerance"] == range_max_tolerance(8.19)
    assert range_max_tolerance(8.19) == pytest.approx(0.01638, rel=1e-12) and range_max_tolerance(2.0) == 0.01
    # The pile-up holds the no-returns only: readings clipped to the simulated 8.0 m lie 0.19 m
    # below 8.19, outside the 1.6 cm tolerance.
    assert d["count"] == n_inf and d["above"] == 0 and d["contrast"] > 10 and d["pose_spread"] > 1.0
    # Without poses the motion test is skipped, the rest holds.
    assert detect_range_max(scans.ranges)["detected"]


def test_what_is_not_a_pile_up():
    from torchmap.readers.range_max import detect_range_max

    g = torch.Generator().manual_seed(0)
    # A corridor: the laser moves along a wall 1.16 m away; the most common values are common
    # distances, with many longer readings above them.
    near = (1.16 + 0.01 * torch.randint(-3, 4, (200, 60), generator=g)).to(torch.float64)
    far = 2.0 + 10.0 * torch.rand(200, 120, generator=g, dtype=torch.float64)
    d = detect_range_max(torch.cat([near, far], dim=1))
    assert not d["detected"]
    # The top of the data, but no spike: readings spread evenly over 4-5 m (every 1 cm value about
    # 1 % of the readings), as a laser in a round hall of radius 4-5 m would read.
    even = torch.randint(400, 501, (200, 180), generator=g).to(torch.float64) / 100
    d = detect_range_max(even, torch.rand(200, 3, generator=g, dtype=torch.float64) * 10)
    assert not d["detected"] and d["value"] == 5.0 and d["contrast"] < 10 and "common distance" in d["reason"]
    # Readings printed at 1 cm over a spread of distances, no value repeated 0.1 % of the time.
    spread = (torch.rand(100, 180, generator=g, dtype=torch.float64) * 30.0 * 100).round() / 100 + 0.5
    assert not detect_range_max(spread)["detected"]
    # A laser that does not move in a round room: one distance in every beam, like a no-return, but
    # read from one pose.
    ring = torch.full((40, 91), 2.0, dtype=torch.float64)
    d = detect_range_max(ring, torch.zeros(40, 3, dtype=torch.float64))
    assert not d["detected"] and "fixed distance" in d["reason"]
    # The same from a moving laser is taken (nothing in the values tells them apart).
    moving = torch.stack([torch.arange(40.0), torch.zeros(40), torch.zeros(40)], dim=1).to(torch.float64)
    assert detect_range_max(ring, moving)["detected"]
    # Too few readings to say.
    assert not detect_range_max(torch.full((1, 10), 8.19, dtype=torch.float64))["detected"]


def test_fit_on_a_log_whose_maximum_is_below_max_range(tmp_path, capsys):
    """The CLI on a room log with no-returns at 8.19 m and sensor.max_range = 15 m: the warning,
    the report lines, and no hit at 8.19 m; with input.laser_range_max above every reading the
    rule is off and the no-returns come back as hits (what the rule removes)."""
    import json

    import numpy as np

    from torchmap.cli.fit import main

    run, path = _room_log(tmp_path)
    config = Path(__file__).resolve().parent.parent / "configs" / "carmen.toml"
    base = ["--config", str(config), "--quiet", "--set", f"input.path={json.dumps(str(path))}",
            "--set", "run.figures=false", "--set", "fit.map_max_iter=5", "--set", "heldout.enabled=false",
            "--set", "grid.margin=9.0", "--set", "grid.resolution=0.5"]
    assert main(base + ["--out", str(tmp_path / "on")]) == 0
    err = capsys.readouterr().err
    assert "warning: sensor.max_range = 15 m exceeds the laser's range_max of 8.19 m (detected" in err
    report = json.loads((tmp_path / "on" / "report.json").read_text())
    li = report["lidar_input"]
    n_inf = int(np.isposinf(run.ranges).sum())
    assert li["range_max"]["source"] == "detected" and li["range_max"]["exceeds"]
    assert li["readings"]["at_laser_range_max"] == li["readings"]["hits_removed"] == n_inf
    assert li["readings"]["hits"] == int(np.isfinite(run.ranges).sum())
    assert li["range_max"]["modelling_range"] == pytest.approx(8.19 - 0.01638, rel=0, abs=1e-12)
    md = (tmp_path / "on" / "report.md").read_text()
    assert "## Lidar input" in md and "**Warning:** sensor.max_range = 15 m exceeds" in md
    assert "Detected: " in md and "| of which below sensor.max_range (hits without the range_max rule) |" in md
    assert main(base + ["--out", str(tmp_path / "off"), "--set", "input.laser_range_max=1000.0"]) == 0
    off = json.loads((tmp_path / "off" / "report.json").read_text())["lidar_input"]
    assert not off["range_max"]["exceeds"] and off["readings"]["hits"] == li["readings"]["hits"] + n_inf


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/carmen (the eight Radish logs) is not present")
def test_shared_logs_range_max_and_auto_steps():
    """Each log's no-return value is found, and "auto" keeps 120 s where a log has 10 steps of it."""
    from torchmap.readers.range_max import detect_range_max
    from torchmap.readers.steps import step_indices

    want = {"aces": (50.0, "window of 120 s"), "fhw": (51.05, "window of 120 s"),
            "acapulco": (51.15, "window of 120 s"), "edmonton": (51.15, "window of 60 s"),
            "freiburg-101": (81.91, "window of 90 s"), "csail": (81.91, "40 scans"),
            "belgioioso": (81.91, "40 scans"), "orebro": (32.767, "24 scans")}
    for name, (value, desc) in want.items():
        scans, _ = read_carmen(SHARED / f"{name}-corrected.log.gz")
        d = detect_range_max(scans.ranges, scans.pose)
        assert d["detected"] and d["value"] == value, (name, d)
        steps, info = step_indices(scans, window="auto")
        assert info["description"] == desc and len(steps) >= 10, (name, info["description"], len(steps))
