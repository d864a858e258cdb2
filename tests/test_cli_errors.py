"""What a new user hits first, on the command lines of torchmap.fit and torchmap.export: bad
input is one line on stderr and exit status 2, with nothing of the failed run left behind
(and nothing that was there before removed); Ctrl-C names the command that resumes (exit
130); --resume without a checkpoint says so; every output file gets the mode of the umask;
every progress bar names its stage.
"""

import contextlib
import io
import json
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmap
from torchmap.cli import export, fit
from torchmap.pipeline import export as ros_export
from torchmap.model.dynmap import DynamicMap
from torchmap.model.grid import Grid

import waiting  # tests/waiting.py

SMALL = str(Path(torchmap.__file__).parent / "configs" / "small.toml")
# The reduced config without the alignment rounds: the shortest whole run (a few seconds).
QUICK = ["--config", SMALL, "--quiet", "--set", "run.threads=1", "--set", "align.range_sd=[]"]


def _one_line(capsys, *needles) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


# --------------------------------------------------------------------------------------
# torchmap.fit: recordings that cannot give a map
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    from torchmap.readers.loops import split_loops
    from torchmap.sim import World, simulate
    from torchmap.readers.telemetry import encode_samples

    d = tmp_path_factory.mktemp("recordings")
    (d / "empty.tm1").write_bytes(b"")
    (d / "random.tm1").write_bytes(np.random.default_rng(5).bytes(100_000))
    one = simulate(World.paper(), loops=1, seed=1).samples
    assert len(split_loops(one)[0]) == 1
    (d / "one_loop.tm1").write_bytes(encode_samples(one))
    (d / "folder.tm1").mkdir()
    return d


BAD_RECORDINGS = {
    "empty.tm1": "is empty",
    "random.tm1": "holds no valid TM1 sample",
    "one_loop.tm1": "holds only 1 complete loop",
    "folder.tm1": "is a directory, not a file",
}


@pytest.mark.parametrize("name", sorted(BAD_RECORDINGS))
def test_bad_recording_is_one_line_and_leaves_no_out_folder(recordings, name, tmp_path, capsys):
    out = tmp_path / "new" / "run"
    assert fit.main([*QUICK, "--telemetry", str(recordings / name), "--out", str(out)]) == 2
    _one_line(capsys, "torchmap.fit:", BAD_RECORDINGS[name], name)
    assert not (tmp_path / "new").exists()  # the folders this run made are gone


def test_bad_recording_keeps_what_the_out_folder_held(recordings, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "config.toml").write_text("# an earlier run's config\n")
    assert fit.main([*QUICK, "--telemetry", str(recordings / "one_loop.tm1"), "--out", str(out)]) == 2
    _one_line(capsys, "only 1 complete loop")
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "notes.txt"]  # no checkpoint/ left
    assert (out / "config.toml").read_text() == "# an earlier run's config\n"
    assert (out / "notes.txt").read_text() == "mine"


def test_recording_with_other_sensor_count_is_one_line(recordings, tmp_path, capsys):
    from torchmap.readers.samples import RobotSamples
    from torchmap.sim import World, simulate
    from torchmap.readers.telemetry import encode_samples

    s = simulate(World.paper(), loops=2, seed=1).samples
    three = RobotSamples(seq=s.seq, t=s.t, wheel_speed=s.wheel_speed, mark=s.mark,
                         ir_adc=np.concatenate([s.ir_adc, s.ir_adc[:, :1]], axis=1), meta=dict(s.meta, sensors=3))
    path = tmp_path / "three.tm1"
    path.write_bytes(encode_samples(three))
    assert fit.main([*QUICK, "--telemetry", str(path), "--out", str(tmp_path / "out")]) == 2
    _one_line(capsys, "3 IR readings per sample")
    assert not (tmp_path / "out").exists()


def test_empty_samples_construct():
    # The reader's empty result: zero samples, with the sensor count of the default header.
    from torchmap.readers.samples import RobotSamples
    from torchmap.readers.telemetry import decode_bytes

    s, counts = decode_bytes(b"")
    assert len(s) == 0 and s.ir_adc.shape == (0, 2) and counts["samples"] == 0
    assert RobotSamples(seq=[], t=[], wheel_speed=np.zeros((0, 2)), ir_adc=[], mark=[]).ir_adc.shape == (0, 0)


def test_carmen_log_without_scans_is_one_line(tmp_path, capsys):
    log = tmp_path / "junk.log"
    log.write_bytes(np.random.default_rng(6).bytes(20_000))
    out = tmp_path / "out"
    assert fit.main(["--config", str(Path(torchmap.__file__).parent / "configs" / "carmen.toml"), "--quiet",
                     "--set", f"input.path={json.dumps(str(log))}", "--out", str(out)]) == 2
    _one_line(capsys, "input error", "scan", "junk.log")
    assert not out.exists()


# --------------------------------------------------------------------------------------
# torchmap.fit: output folders and configs that cannot be used
# --------------------------------------------------------------------------------------
def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "README.md"
    f.write_text("not a folder")
    assert fit.main([*QUICK, "--out", str(f)]) == 2
    _one_line(capsys, "run.out", "is a file, not a directory")
    assert fit.main([*QUICK, "--out", str(f / "x")]) == 2
    _one_line(capsys, "run.out", "which is a file")
    assert f.read_text() == "not a folder"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
def test_out_that_cannot_be_created(capsys):
    assert fit.main([*QUICK, "--out", "/proc/x"]) == 2
    _one_line(capsys, "run.out", "/proc/x")


def test_config_is_a_directory(tmp_path, capsys):
    assert fit.main(["--config", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    _one_line(capsys, "--config", "is a directory")
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    assert fit.main(["--config", str(bad), "--out", str(tmp_path / "out")]) == 2
    _one_line(capsys, "binary.toml")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------
# --resume without a checkpoint, and Ctrl-C
# --------------------------------------------------------------------------------------
@pytest.fixture
def no_run(monkeypatch):
    """fit.run replaced by a stub that records its calls (what main does around it is tested)."""
    calls = []

    def stub(cfg, *, resume=False):
        calls.append((cfg.run.out, resume))
        return {}

    monkeypatch.setattr(fit, "run", stub)
    return calls


def test_resume_without_checkpoint_says_so_and_starts(no_run, tmp_path, capsys):
    missing, empty, full = tmp_path / "missing", tmp_path / "empty", tmp_path / "full"
    (empty / "checkpoint").mkdir(parents=True)
    (full / "checkpoint").mkdir(parents=True)
    (full / "checkpoint" / "grids.npz").write_bytes(b"x")
    assert fit.main([*QUICK, "--out", str(missing), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "--resume" in err and "does not exist; starting from scratch" in err
    assert fit.main([*QUICK, "--out", str(empty), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "--resume" in err and "is empty; starting from scratch" in err
    assert fit.main([*QUICK, "--out", str(full), "--resume"]) == 0
    assert "--resume" not in capsys.readouterr().err  # a checkpoint: nothing to say
    assert [resume for _, resume in no_run] == [True, True, True]


def test_ctrl_c_names_the_resume_command(monkeypatch, tmp_path, capsys):
    def interrupted(cfg, *, resume=False):
        raise KeyboardInterrupt

    monkeypatch.setattr(fit, "run", interrupted)
    out = tmp_path / "my run"  # a space: the printed command must quote it
    args = [*QUICK, "--out", str(out)]
    assert fit.main(args) == 130
    err = _one_line(capsys, "interrupted", "--resume")
    command = err.strip().split(": ", 2)[-1]
    assert shlex.split(command) == ["python", "-m", "torchmap.fit", *args, "--resume"]
    assert fit.main([*args, "--resume"]) == 130  # already resuming: the same command again
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert shlex.split(err.split(": ", 2)[-1]) == ["python", "-m", "torchmap.fit", *args, "--resume"]


def test_sigint_during_a_fit(tmp_path):
    """The real thing: SIGINT to ``python -m torchmap.fit`` once its fit is checkpointing."""
    out = tmp_path / "run"
    # A fit that cannot end by itself (tol 0, a huge cap), checkpointed every iteration.
    args = [*QUICK, "--out", str(out), "--set", "fit.max_iter=1000000", "--set", "fit.tol=0",
            "--set", "run.checkpoint_every=1"]
    proc = subprocess.Popen([sys.executable, "-m", "torchmap.fit", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
    try:
        # the forward model's first fit (the per-cell counts) checkpoints as fit_state_counts.pt
        waiting.wait_for(lambda: any((out / "checkpoint").glob("fit_state*.pt")) or proc.poll() is not None,
                         120.0, "the first fit checkpoint")
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)  # a swallowed SIGINT stops at the next iteration (torchmap.pipeline.interrupt)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert shlex.split(err.strip().split(": ", 2)[-1]) == ["python", "-m", "torchmap.fit", *args, "--resume"]
    assert any((out / "checkpoint").glob("fit_state*.pt")) and (out / "config.toml").is_file()
    assert not list(out.rglob("*.tmp"))


# --------------------------------------------------------------------------------------
# A whole short run: --resume on a missing folder, umask 002, labelled bars
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("short") / "run"
    args = ["--config", SMALL, "--out", str(out), "--resume", "--set", "run.threads=1", "--set", "run.progress=true",
            "--set", "align.range_sd=[1.5]", "--set", "align.fit_max_iter=2", "--set", "align.max_iter=2",
            "--set", "fit.max_iter=2"]
    err = io.StringIO()
    old = os.umask(0o002)
    try:
        with contextlib.redirect_stderr(err):  # tqdm and the notices write to sys.stderr
            rc = fit.main(args)
    finally:
        os.umask(old)
    assert rc == 0, err.getvalue()
    return out, err.getvalue()


def test_short_run_resume_notice(short_run):
    _, err = short_run
    notices = [line for line in err.splitlines() if line.startswith("torchmap.fit:")]
    assert len(notices) == 1 and "does not exist; starting from scratch" in notices[0], notices


def test_fit_outputs_honour_the_umask(short_run):
    out, _ = short_run
    files = [p for p in out.rglob("*") if p.is_file()]
    names = {str(p.relative_to(out)) for p in files}
    assert {"map.npz", "report.json", "report.md", "config.toml", "checkpoint/grids.npz"} <= names
    assert any(n.startswith("figures/") for n in names)
    for p in files:
        assert p.stat().st_mode & 0o777 == 0o664, (p, oct(p.stat().st_mode))


def test_every_bar_names_its_stage(short_run):
    _, err = short_run
    bars = {m.group(1) for m in re.finditer(r"(?:^|[\r\n])([^\r\n:|]+):\s+\d+%\|", err)}
    # the forward beam model's fits: the counts that give the first beliefs, then its sweeps
    assert {"per-loop grids", "alignment round 1/1 fit, counts (EM)", "alignment round 1/1 fit, sweep 1/2 (EM)",
            "alignment round 1/1 fit, sweep 2/2 (EM)", "fit, sweep 1/2 (EM)", "fit, sweep 2/2 (EM)"} <= bars, bars
    assert not bars & {"EM", "MAP", "paper LSM", "independent EM", "loops"}, bars  # no bar without its stage


# --------------------------------------------------------------------------------------
# torchmap.export
# --------------------------------------------------------------------------------------
@pytest.fixture
def run_dir(tmp_path):
    grid = Grid(origin=(0.0, 0.0), resolution=2.0, shape=(5, 7))
    g = torch.Generator().manual_seed(3)
    dm = DynamicMap(grid, torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g) + 1,
                    torch.full((5, 7), 0.5), torch.zeros(2, 5, 7), torch.rand(5, 7, generator=g) < 0.7,
                    meta={"solver": "test", "unit": "cm"})
    d = tmp_path / "run"
    d.mkdir()
    dm.save(d / "map.npz")
    (d / "report.json").write_text(json.dumps({"config": {"input": {"unit": "cm"}}}))
    return d


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_export_honours_the_umask(run_dir, tmp_path, umask, capsys):
    old = os.umask(umask)
    try:
        assert export.main([str(run_dir), "--ros", str(tmp_path / "ros" / "map"), "--layers", "duration,class"]) == 0
    finally:
        os.umask(old)
    files = sorted((tmp_path / "ros").iterdir())
    assert len(files) == 6
    for p in files:
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, (p, oct(p.stat().st_mode))


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
def test_export_to_a_place_that_cannot_be_written(run_dir, tmp_path, capsys):
    assert export.main([str(run_dir), "--ros", "/proc/x/map"]) == 2
    _one_line(capsys, "torchmap.export:", "/proc/x/map")
    (tmp_path / "file").write_text("x")
    assert export.main([str(run_dir), "--ros", str(tmp_path / "file" / "map")]) == 2
    _one_line(capsys, "is a file, not a directory")


def test_export_failing_midway_leaves_nothing_half_written(run_dir, tmp_path, monkeypatch, capsys):
    (tmp_path / "ros").mkdir()
    old = tmp_path / "ros" / "map_class.pgm"  # an earlier export's file: kept
    old.write_bytes(b"earlier")
    real = ros_export.atomic_write_text

    def full_disk_on_second_yaml(path, text, **kw):
        if Path(path).name == "map_duration.yaml":
            raise OSError(28, "No space left on device")
        return real(path, text, **kw)

    monkeypatch.setattr(ros_export, "atomic_write_text", full_disk_on_second_yaml)
    assert export.main([str(run_dir), "--ros", str(tmp_path / "ros" / "map"), "--layers", "duration,class"]) == 2
    _one_line(capsys, "No space left on device")
    assert [p.name for p in (tmp_path / "ros").iterdir()] == ["map_class.pgm"] and old.read_bytes() == b"earlier"
    assert export.main([str(run_dir), "--ros", str(tmp_path / "new" / "deeper" / "map"), "--layers", "duration"]) == 2
    capsys.readouterr()
    assert not (tmp_path / "new").exists()  # the folders the export made are gone too


def test_export_of_a_broken_map(tmp_path, capsys):
    d = tmp_path / "run"
    d.mkdir()
    (d / "map.npz").write_bytes(b"not a zip file")
    assert export.main([str(d), "--ros", str(tmp_path / "map")]) == 2
    _one_line(capsys, "is not a readable torchmap map")


# --------------------------------------------------------------------------------------
# torchmap.fit: inputs cut short or partly unreadable are a warning, not silence
# --------------------------------------------------------------------------------------
def _tiny_carmen_lines(n_windows: int = 6, n_beams: int = 31) -> list[str]:
    """A laser at the origin in a round room (2 m), a ring at 1 m in odd 10 s windows."""
    lines = ["# hand-made CARMEN log"]
    for k in range(n_windows):
        r = 1.0 if k % 2 else 2.0
        for j in range(4):
            t = 10.0 * k + 2.0 * j
            lines.append(f"FLASER {n_beams} " + " ".join(f"{r:.3f}" for _ in range(n_beams))
                         + f" 0.0 0.0 0.0 0.0 0.0 0.0 {t:.3f} host {t:.3f}")
    return lines


def _carmen_args(log: Path, out: Path) -> list[str]:
    return ["--config", str(Path(torchmap.__file__).parent / "configs" / "carmen.toml"), "--quiet",
            "--set", f"input.path={json.dumps(str(log))}", "--out", str(out), "--set", "input.window=10.0",
            "--set", "sensor.max_range=3.0", "--set", "grid.margin=2.5", "--set", "heldout.enabled=false",
            "--set", "fit.map_max_iter=5"]


def _warning_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("torchmap.fit: warning:")]


def test_truncated_gzip_log_is_a_warning_on_stderr_and_in_the_report(tmp_path, capfd):
    import gzip

    data = gzip.compress(("\n".join(_tiny_carmen_lines()) + "\n").encode())
    log = tmp_path / "cut.log.gz"
    log.write_bytes(data[: len(data) - 40])  # the gzip trailer and the last scans' bytes gone
    out = tmp_path / "out"
    assert fit.main(_carmen_args(log, out)) == 0
    warned = _warning_lines(capfd.readouterr().err)
    assert len(warned) == 1, warned
    assert str(log) in warned[0] and "gzip stream cut short" in warned[0]
    report = json.loads((out / "report.json").read_text())
    assert report["carmen_counts"]["truncated_gzip"] == 1
    assert report["input_warnings"] == [warned[0].removeprefix("torchmap.fit: warning: ")]
    md = (out / "report.md").read_text()
    assert "## Input warnings" in md and f"- **Warning:** {report['input_warnings'][0]}" in md


def test_malformed_lines_are_one_warning_with_their_count(tmp_path, capfd):
    lines = _tiny_carmen_lines()
    lines[3] = "FLASER 31 1.0 1.0"  # cut short
    lines[5] = lines[5].replace(" 0.0 0.0 0.0 0.0", " nan 0.0 0.0 0.0", 1)  # a NaN pose
    lines[1] = lines[1].replace("2.000", "two", 1)  # not a number
    lines.append("FLASER 7 " + "1.0 " * 7 + "0 0 0 0 0 0 1.0 host 1.0")  # another beam count
    log = tmp_path / "bad.log"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert fit.main(_carmen_args(log, out)) == 0
    warned = _warning_lines(capfd.readouterr().err)
    assert warned == [f"torchmap.fit: warning: {log}: 4 FLASER lines skipped (1 FLASER line with a wrong token "
                      "count, 1 FLASER field not a number, 1 FLASER field NaN or inf, 1 another beam count than the "
                      "log's most common)"]
    md = (out / "report.md").read_text()
    assert "## Input warnings" in md and "4 FLASER lines skipped" in md


def test_clean_log_gives_no_warning_and_metres_on_every_axis(tmp_path, capfd, monkeypatch):
    from torchmap.pipeline import figures

    labels, save = {}, figures.save_figure

    def keep_labels(fig, path, **kw):
        labels[path.stem] = [(a.get_xlabel(), a.get_ylabel()) for a in fig.axes]
        return save(fig, path, **kw)

    monkeypatch.setattr(figures, "save_figure", keep_labels)
    log = tmp_path / "clean.log"
    log.write_text("\n".join(_tiny_carmen_lines()) + "\n")
    out = tmp_path / "out"
    assert fit.main(_carmen_args(log, out)) == 0
    assert _warning_lines(capfd.readouterr().err) == []
    assert json.loads((out / "report.json").read_text())["input_warnings"] == []
    md = (out / "report.md").read_text()
    assert "Input warnings" not in md and " cells of 0.25 m, lower-left corner at " in md and "lengths in m" in md
    maps = [k for k in labels if k.startswith(("fig1", "fig2", "stationary"))]
    assert len(maps) == 10, labels
    for name in maps:  # every map of a lidar run is in metres
        assert labels[name][0] == ("x [m]", "y [m]"), (name, labels[name])


def test_recording_with_corrupt_lines_is_a_warning(tmp_path, capfd):
    from torchmap.sim import World, simulate
    from torchmap.readers.telemetry import encode_samples

    lines = encode_samples(simulate(World.paper(), loops=3, seed=1).samples).splitlines(keepends=True)
    lines[10] = lines[10][:-9] + b"\n"  # cut short before its checksum
    lines[20] = lines[20].replace(b",", b";", 1)  # the checksum no longer matches
    lines[30] = b"\xff\xfe garbage\n"
    path = tmp_path / "corrupt.tm1"
    path.write_bytes(b"".join(lines))
    out = tmp_path / "out"
    assert fit.main([*QUICK, "--telemetry", str(path), "--out", str(out)]) == 0
    warned = _warning_lines(capfd.readouterr().err)
    assert len(warned) == 1 and str(path) in warned[0], warned
    assert "3 lines skipped" in warned[0] and "(truncated)" in warned[0] and "(bad_checksum)" in warned[0]
    assert "(non_ascii)" in warned[0]
    assert "3 samples missing in 3 gaps" in warned[0]
    md = (out / "report.md").read_text()
    assert "## Input warnings" in md and "3 lines skipped" in md
