"""The live command on a robot's loops: the simulator, a TM1 recording (whole and followed as it
grows) and a serial port (a pseudo-terminal the simulated robot writes to), against the batch fit.

The run is torchmap/configs/small.toml (the paper's world, 3 loops, a 3 cm grid, a short fit),
so that each replay takes seconds.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmap.cli.live as live
from live_outputs import record_written_maps
from torchmap.config import load_config
from torchmap.inference.fit import fit_map
from torchmap.model.dynmap import DynamicMap
from torchmap.model.forecast import chain_forecast
from torchmap.pipeline.components import fit_components
from torchmap.readers.loops import split_loops
from torchmap.readers.telemetry import encode_samples, read_recording, stream_samples
from torchmap.sources.sim import simulate

SMALL = str(Path(__file__).resolve().parent.parent / "torchmap" / "configs" / "small.toml")
SETS = ["--set", "run.loops=4", "--set", 'pose.mark_spread="fixed"']


def _cfg(*overrides):
    return load_config(SMALL, ["run.loops=4", 'pose.mark_spread="fixed"', *overrides])


def _live(tmp_path_factory, *extra):
    """The live command on the simulated experiment, with what map.npz held after every loop
    (``(steps, DynamicMap, arrays)`` each)."""
    out = tmp_path_factory.mktemp("robot_live") / "out"
    mp = pytest.MonkeyPatch()
    seen = record_written_maps(mp)
    feeds = []
    replay = live.replay_loops
    mp.setattr(live, "replay_loops", lambda *a, **k: feeds.append(replay(*a, **k)) or feeds[-1])
    try:
        assert live.main(["--config", SMALL, *SETS, "--out", str(out), "--forecast", "2", *extra]) == 0
    finally:
        mp.undo()
    return out, seen, feeds[0]


@pytest.fixture(scope="module")
def sim_live(tmp_path_factory):
    """The defaults loop by loop (the per-cell counts, each loop aligned to the map), a refit at the end."""
    return _live(tmp_path_factory, "--finish", "refit")


@pytest.fixture(scope="module")
def sim_live_batch(tmp_path_factory):
    """The defaults, the end included: every loop mapped again as the batch command maps them."""
    return _live(tmp_path_factory)


@pytest.fixture(scope="module")
def sim_live_forward(tmp_path_factory):
    """The forward beam model's messages, loop by loop, swept again at the end."""
    return _live(tmp_path_factory, "--emission", "forward", "--finish", "refit")


@pytest.fixture(scope="module")
def sim_live_counts(tmp_path_factory):
    """The per-cell counts emission at the smoothed poses: the batch fit's first evidence, loop by loop."""
    return _live(tmp_path_factory, "--no-align", "--set", 'emission.model="learned"', "--finish", "refit")


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory):
    """python -m torchmap.fit on the same run: its per-loop evidence is the oracle of the wiring."""
    from torchmap.cli.fit import main as fit_main

    out = tmp_path_factory.mktemp("robot_batch") / "out"
    assert fit_main(["--config", SMALL, *SETS, "--out", str(out), "--quiet"]) == 0
    with np.load(out / "checkpoint" / "grids.npz", allow_pickle=False) as z:
        grids = {k: torch.from_numpy(z[k]) for k in ("log_odds", "hits", "passes")}
    return {**grids, "out": out}


def test_every_loop_writes_its_map_and_a_step_line(sim_live):
    out, seen, feed = sim_live
    assert [s for s, _, _ in seen] == [2, 3, 4, 4]  # loop 1 has no map yet; the final refit rewrites loop 4
    for steps, _, z in seen:
        assert int(z["steps"]) == steps and z["p_now"].shape == (24, 30)
        assert np.all((z["p_now"] >= 0) & (z["p_now"] <= 1))
    lines = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines()]
    assert [x.get("step") for x in lines[:-1]] == [1, 2, 3, 4] and lines[-1]["final"]
    assert lines[0]["log_loss"] == pytest.approx(np.log(2.0), abs=1e-12)  # before any map: p = 1/2 everywhere
    assert all(x["log_loss"] < np.log(2.0) for x in lines[2:4])  # later loops are predicted
    block = lines[-1]["truth"]["identifiable"]
    assert block["recall"]["free"] > 0.8 and block["recall"]["occupied"] > 0.5
    assert (out / "map.yaml").is_file() and (out / "live.png").is_file()
    dm = DynamicMap.load(out / "map.npz")
    expect = chain_forecast(torch.from_numpy(seen[-1][2]["p_now"]), dm.a11, dm.a22, 2)
    torch.testing.assert_close(torch.from_numpy(seen[-1][2]["forecast_k2"]), expect, rtol=1e-12, atol=1e-12)


def test_loops_and_evidence_are_the_batch_fits(sim_live_counts, batch_run):
    _, _, feed = sim_live_counts
    cfg = _cfg()
    _, run = simulate(cfg)
    batch_loops, _ = split_loops(run.samples)
    assert [(lp.start_seq, lp.end_seq) for lp in feed.loops] == [(lp.start_seq, lp.end_seq) for lp in batch_loops[:4]]
    ev = feed.mapper.evidence()
    for name in ("log_odds", "hits", "passes"):
        assert torch.equal(getattr(ev, name), batch_run[name]), name


def test_the_end_maps_every_loop_as_the_batch_command_does(sim_live_batch, batch_run):
    # Oracle: python -m torchmap.fit on the same run. The end of the live input runs the batch's
    # stages on the loops the live map took (the follower on all of them, the smoother, the
    # alignment rounds, the forward sweeps): the same map, layer for layer.
    out, seen, feed = sim_live_batch
    assert [s for s, _, _ in seen] == [2, 3, 4, 4]
    live_map, batch_map = DynamicMap.load(out / "map.npz"), DynamicMap.load(batch_run["out"] / "map.npz")
    for name in ("logit_a11", "logit_a22", "rho"):
        torch.testing.assert_close(getattr(live_map, name), getattr(batch_map, name), rtol=0.0, atol=1e-9, msg=name)
    assert torch.equal(live_map.classify(), batch_map.classify())
    assert feed.mapper.stored == 4 and feed.mapper.parameters_from == "warm_start"
    # p_now: the chains filtered over the batch map's evidence with its parameters; at the last
    # step the filtered state is the smoothed one, which forward-backward gives (another code path)
    from torchmap.model.posterior import step_posteriors
    final = seen[-1][2]
    assert not np.array_equal(final["p_now"], seen[-2][2]["p_now"])
    smoothed = step_posteriors(live_map, feed.mapper.evidence(), "smoothed")[-1]
    observed = live_map.observed
    torch.testing.assert_close(torch.from_numpy(final["p_now"])[observed], smoothed[observed], rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("which", ["sim_live", "sim_live_counts", "sim_live_forward"])
def test_final_map_agrees_with_a_batch_fit_of_the_same_evidence(which, request):
    out, _, feed = request.getfixturevalue(which)
    cfg = _cfg()
    emission, prior, solver = fit_components(cfg, emission="paper" if feed.emission == "forward" else feed.emission)
    ev = feed.mapper.evidence()
    batch = fit_map(ev, ev.grid, emission=emission, prior=prior, solver=solver, dtype=torch.float64)
    final = DynamicMap.load(out / "map.npz")
    observed = batch.observed & final.observed
    assert int(observed.sum()) > 200
    agree = (batch.classify() == final.classify())[observed].to(torch.float64).mean()
    # The forward path's final map is the end sweep's warm fit, the batch one a cold fit: the small
    # config's 8 em iterations leave them further apart than two fits of the same start.
    assert float(agree) >= (0.95 if feed.emission == "forward" else 0.98), float(agree)


def _recording(tmp_path, bad_lines=0) -> tuple[Path, bytes]:
    _, run = simulate(_cfg())
    data = encode_samples(run.samples)
    if bad_lines:
        lines = data.splitlines(keepends=True)
        for k in range(bad_lines):  # corrupt lines: a wrong checksum, garbage
            i = 50 + 97 * k
            lines[i] = lines[i][:-6] + b"0000\n" if k % 2 else b"#!garbage\x07\n"
        data = b"".join(lines)
    path = tmp_path / "run.tm1"
    path.write_bytes(data)
    return path, data


def _telemetry_args(path, out, *extra):
    return ["--config", SMALL, *SETS, "--set", 'input.source="telemetry"', "--set", f"input.path={json.dumps(str(path))}",
            "--out", str(out), *extra]


def _arrays(out):
    with np.load(out / "map.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _untimed(x):
    """A JSON value without its "timings" entries (at any depth): wall clocks differ run to run."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k != "timings"}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def _same_maps(a, b):
    """Every layer bit for bit; the fit's meta apart from its timings."""
    assert sorted(a) == sorted(b)
    for k in a:
        if k == "meta":
            assert _untimed(json.loads(str(a[k]))) == _untimed(json.loads(str(b[k])))
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_followed_recording_maps_as_the_finished_one(tmp_path, capsys):
    path, data = _recording(tmp_path, bad_lines=4)
    assert live.main(_telemetry_args(path, tmp_path / "whole")) == 0
    err = capsys.readouterr().err
    warnings = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and warnings[0].startswith("torchmap.live: warning:")  # counted and skipped
    assert "4 lines skipped" in warnings[0] and "non_ascii" in warnings[0] and "truncated" in warnings[0]
    growing = tmp_path / "growing.tm1"

    def write_slowly():
        with open(growing, "wb", buffering=0) as fh:
            for a in range(0, len(data), 4096):
                fh.write(data[a: a + 4096])
                time.sleep(0.002)

    t = threading.Thread(target=write_slowly, daemon=True)
    t.start()
    assert live.main(_telemetry_args(growing, tmp_path / "followed", "--follow", "--idle", "2")) == 0
    t.join()
    _same_maps(_arrays(tmp_path / "whole"), _arrays(tmp_path / "followed"))


class _Master:
    """The robot's end of a pseudo-terminal, as stream_samples' port."""

    def __init__(self, fd):
        self.fd = fd

    def write(self, data):
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]

    def flush(self):
        pass

    def close(self):
        pass


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal (POSIX)")
def test_the_simulated_robot_on_a_pseudo_terminal_is_mapped_as_it_drives(tmp_path):
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    _, run = simulate(_cfg())
    out = tmp_path / "port"

    def send():  # once the recorder has opened the port (opening a serial port drops what came before)
        while not (out / "recording.tm1").exists():
            time.sleep(0.01)
        stream_samples(run.samples, "pty", rate_factor=0, open_port=lambda *a, **k: _Master(master))

    sender = threading.Thread(target=send, daemon=True)
    try:
        sender.start()
        code = live.main(["--config", SMALL, *SETS, "--port", os.ttyname(slave), "--idle", "3", "--out", str(out)])
        sender.join(10)
    finally:
        os.close(master)
        os.close(slave)
    assert code == 0
    recorded, counts = read_recording(out / "recording.tm1")
    sent, _ = read_recording_bytes(encode_samples(run.samples))
    assert recorded.equals(sent) and counts["bad_checksum"] == 0
    steps = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines()]
    assert [x.get("step") for x in steps] == [1, 2, 3, 4, None]
    assert steps[-1]["final"] and steps[-1]["finish"] == "batch" and steps[-1]["loops"] == 4
    assert steps[-1]["end_s"] > 0 and "truth" not in steps[-1]  # a recording has no truth
    # the map of the port equals the replay of what it recorded
    assert live.main(_telemetry_args(out / "recording.tm1", tmp_path / "replay")) == 0
    _same_maps(_arrays(out), _arrays(tmp_path / "replay"))


def read_recording_bytes(data: bytes):
    from torchmap.readers.telemetry import decode_bytes

    return decode_bytes(data)


def test_interrupt_keeps_the_map_of_the_last_finished_loop(tmp_path, monkeypatch, capsys):
    out = tmp_path / "o"

    def fire_after_loop_three():
        if (out / "map.npz").is_file() and int(np.load(out / "map.npz")["steps"]) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(live, "check", fire_after_loop_three)
    assert live.main(["--config", SMALL, *SETS, "--out", str(out)]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert int(_arrays(out)["steps"]) == 3
    assert len((out / "steps.jsonl").read_text().splitlines()) == 3


@pytest.mark.parametrize("extra, needle", [
    (["--record", "x.tm1"], "--record"),
    (["--port", "/dev/torchmap-no-such-port"], "port error"),
    (["--port", "loop://", "--follow"], "--follow"),
    (["--idle", "-1"], "--idle"),
])
def test_bad_live_options_exit_2_naming_them(tmp_path, capsys, extra, needle):
    assert live.main(["--config", SMALL, *SETS, "--out", str(tmp_path / "o"), *extra]) == 2
    assert needle in capsys.readouterr().err


def test_an_existing_recording_is_never_overwritten(tmp_path, capsys):
    record = tmp_path / "keep.tm1"
    record.write_bytes(b"precious")
    assert live.main(["--config", SMALL, *SETS, "--out", str(tmp_path / "o"), "--port", "loop://",
                      "--record", str(record)]) == 2
    assert "exists" in capsys.readouterr().err and record.read_bytes() == b"precious"


def test_each_map_is_published_to_an_mcap_file(tmp_path):
    pytest.importorskip("foxglove")
    reader = pytest.importorskip("mcap.reader")
    out, path = tmp_path / "o", tmp_path / "live.mcap"
    assert live.main(["--config", SMALL, *SETS, "--out", str(out), "--forecast", "1", "--foxglove-mcap", str(path)]) == 0
    with open(path, "rb") as fh:
        r = reader.make_reader(fh)
        per_topic = {}
        for schema, channel, message in r.iter_messages():
            assert schema.name == "foxglove.Grid"
            per_topic.setdefault(channel.topic, []).append(message.log_time)
    assert {"/torchmap/occupancy", "/torchmap/p_now", "/torchmap/class", "/torchmap/forecast_k1"} <= set(per_topic)
    stamps = per_topic["/torchmap/p_now"]
    assert len(stamps) == 4 and stamps == sorted(stamps)  # loops 2, 3, 4 and the final refit


def test_the_defaults_align_each_loop(sim_live):
    _, _, feed = sim_live
    assert feed.emission == "learned" and feed.align
    lines = [json.loads(x) for x in (sim_live[0] / "steps.jsonl").read_text().splitlines() if '"step"' in x]
    assert [x["aligned"] for x in lines] == [False, False, True, True]  # from the first map on (two loops)
    shifts = [x["shift"] for x in lines[2:]]
    assert all(0.0 < v < 3.0 for v in shifts)  # [cm]: a correction, not a jump across the 3 cm cells


def test_the_forward_messages_are_log_odds_swept_again_at_the_end(sim_live_forward):
    _, _, feed = sim_live_forward
    assert feed.emission == "forward" and len(feed.forward.history) == feed.forward.sweeps
    # per-step log-odds (no counts), finite, non-zero where the rays went
    ev = feed.mapper.evidence()
    assert ev.hits is None and torch.isfinite(ev.log_odds).all() and (ev.log_odds != 0).sum() > 300


def test_show_without_a_display_says_so_and_with_one_draws_every_step(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(live.sys, "platform", "linux")
    assert live.main(["--config", SMALL, *SETS, "--no-align", "--out", str(tmp_path / "a"), "--show"]) == 0
    assert "--show: no display here" in capsys.readouterr().out
    import matplotlib

    matplotlib.use("Agg")  # a window's code path, drawn off screen
    drawn = []
    monkeypatch.setattr(live, "has_display", lambda: True)
    draw = live._Window.draw

    def spy(self, mapper, unit, *, steps, t_end):
        draw(self, mapper, unit, steps=steps, t_end=t_end)
        drawn.append((steps, len(self.fig.axes)))

    monkeypatch.setattr(live._Window, "draw", spy)
    assert live.main(["--config", SMALL, *SETS, "--no-align", "--out", str(tmp_path / "b"), "--show"]) == 0
    assert [s for s, _ in drawn] == [2, 3, 4, 4] and all(n >= 2 for _, n in drawn)  # two panels (+ colour bars)
    import matplotlib.pyplot as plt

    plt.close("all")


def test_the_live_robot_script_scores_the_live_and_the_batch_maps(tmp_path, capsys):
    # scripts/live_robot.py on three loops of the paper world: the live map at its last loop,
    # after the end (the batch's stages again: the batch map's classes everywhere) and the batch.
    import importlib.util
    path = Path(__file__).resolve().parent.parent / "scripts" / "live_robot.py"
    spec = importlib.util.spec_from_file_location("live_robot_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main(["--worlds", "paper", "--loops", "3", "--out", str(tmp_path)]) == 0
    (result,) = json.loads((tmp_path / "live_robot.json").read_text())
    assert result["loops"] == 3 and result["finish"] == "batch"
    assert result["final"]["agreement_identifiable"] == 1.0 and result["final"]["agreement_cells"] > 1000
    assert result["final"]["pr"] == result["batch"]["pr"]
    assert 0.5 < result["last_loop"]["agreement_identifiable"] <= 1.0
    assert result["end_s"] > 0 and result["update_cpu_s"]["median"] > 0
    assert "| paper | live, after the end (batch) |" in capsys.readouterr().out


def test_an_unknown_finish_is_refused_before_any_input_is_read(tmp_path, monkeypatch):
    def no_input(*a, **k):
        raise AssertionError("the input was opened")

    monkeypatch.setattr(live, "_robot_chunks", no_input)
    with pytest.raises(ValueError, match="finish"):
        live.replay_loops(_cfg(f"run.out={json.dumps(str(tmp_path / 'o'))}"), finish="later")
