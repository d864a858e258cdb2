"""``python -m torchmap.live``: the map while the robot drives.

Two kinds of input, each mapped step by step into
:class:`torchmap.inference.online.OnlineMapper` (the chains' filtered state, a warm refit every
``--every`` steps), with the map written after every step:

**A robot's loops** (``input.source = "sim"`` or ``"telemetry"``, or ``--port``): the samples
are read as they arrive (the simulator's run, a TM1 recording, a recording that is still being
written with ``--follow``, or a serial port with ``--port URL``, recorded to
``DIR/recording.tm1`` as it is mapped, raw bytes flushed to disk as they arrive); each loop is
handed on when the mark that closes it is seen (torchmap.readers.loop_stream), smoothed,
aligned to the current map (not with ``--no-align``) and turned into evidence
(torchmap.sources.loop_feed). A step is a
loop. Inputs that are read as they grow (``--follow``, ``--port``) end after ``--idle``
seconds without new bytes, or at ``run.loops`` loops. A simulated run also prints, at the end,
the live map's precision / recall per class against the simulator's truth.

**A lidar log** (``input.source = "carmen"`` or ``"rosbag"``), replayed in time order: the run's
grid is put around its scans and they are cut into steps exactly as ``python -m torchmap.fit``
does (torchmap.sources.lidar: ``input.step``, ``input.window``); the grid and the steps
therefore come from the whole input, which is what a replay can know. Each step's evidence is
built from that step's scans only (:func:`torchmap.sources.lidar.step_grids`).

For both, each step's evidence is first scored against the mapper's one-step prediction of it
on the step's confident cells (|L| > ``heldout.threshold``: a held-out score, the step was not
yet used), then fed to the mapper (emission "learned", or "paper" when ``emission.model`` says
so, or ``--emission``; the config's prior and solver). After each step, atomically:

* ``DIR/map.npz``: the DynamicMap (``DynamicMap.load`` reads it) plus ``p_now`` (H, W)
  P(occupied now | steps so far), ``forecast_k{K}`` (H, W) for each ``--forecast K``,
  ``steps`` (the number of steps fed) and ``t_end`` (the last sample's or scan's time [s]);
* ``DIR/map.pgm`` / ``DIR/map.yaml``: the ROS map_server pair of the stationary occupancy
  (torchmap.pipeline.export.export_ros);
* ``DIR/live.png``: the stationary occupancy and ``p_now``, axes in the input's unit (and, with
  ``--show`` where a display exists, the same two panels in a window, redrawn each step);
* ``DIR/steps.jsonl``: one JSON line per step (its times, the held-out log-loss, refit or not),
  appended and flushed as each step ends; a robot input's last line says how it ended
  (``final``, ``finish``, ``end_s`` [s], ``loops``, and a simulated run's ``truth`` scores).

The first step has no map yet (a fit needs two steps): it prints its line and writes no map.
At the end of the input, a robot's loops are mapped again as ``python -m torchmap.fit`` maps
them (``--finish batch``, the default: :func:`consolidate`), so the final map is the batch
map of the same loops; ``--finish refit``, and every lidar input, end with one full refit of
the live evidence (to the solver's tolerance) instead. During a lidar replay the steps' refits
leave the never-observed cells' predictive variance NaN, so they are "unknown" until that final
refit (on the shared logs' grids the variance was two thirds of a step).
Each step prints one line: step, time, seconds of the update, the held-out log-loss [nats]
("-" for a step with no confident cell) and the number of cells it was scored on.

A bad config (an unknown key, a wrong value, a missing input) exits with status 2 and one line
naming the key. Ctrl-C lets the current step's files be written whole and exits with status
130; ``DIR`` then holds the map of the last finished step (and with ``--port`` the recording,
fsynced, up to the interruption).

Examples::

    python -m torchmap.live --out runs/live                      # the paper's experiment, simulated, loop by loop
    python -m torchmap.live --port /dev/ttyACM0 --out runs/robot # a robot on the serial link
    python -m torchmap.live --set input.source='"telemetry"' --set input.path=run1.tm1 --follow --out runs/live
    python -m torchmap.live --config configs/carmen.toml --set input.path=data/carmen/fhw-corrected.log.gz \\
        --out runs/live --forecast 1 --forecast 5
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import torch
from matplotlib.figure import Figure

from torchmap import sources
from torchmap.config import Config, ConfigError, load_config
from torchmap.evaluation.metrics import evaluate_map, identifiable_cells
from torchmap.evaluation.scores import log_loss
from torchmap.inference.online import OnlineMapper
from torchmap.io import jsonable, save_figure
from torchmap.model.thresholds import ClassThresholds
from torchmap.pipeline.components import fit_components
from torchmap.pipeline.export import export_ros
from torchmap.pipeline.figures import plot_probability_map
from torchmap.pipeline.foxglove import FoxglovePublisher, FoxgloveUnavailableError, map_layers, require_sdk
from torchmap.pipeline.interrupt import check, sigint_guard
from torchmap.pipeline.report import class_scores_line
from torchmap.pipeline.run import fit_source, save_map, start_run
from torchmap.readers.follow import FollowError
from torchmap.readers.loop_stream import LoopStream
from torchmap.readers.record import RecorderError, RecorderThread
from torchmap.sources import InputError
from torchmap.sources import robot
from torchmap.sources.carmen import read_scans as read_carmen_scans
from torchmap.sources.lidar import prepare_scans, step_grids, step_plan
from torchmap.sources.loop_feed import LIVE_EMISSIONS, LoopFeed, format_step
from torchmap.sources.rosbag import read_scans as read_rosbag_scans
from torchmap.sources.sample_chunks import RecordingChunks, simulated_chunks
from torchmap.sources.telemetry import recording_warnings

__all__ = ["main", "replay", "replay_loops", "truth_scores", "LIVE_SOURCES", "ROBOT_SOURCES"]

PROG = "torchmap.live"

#: input.source -> read(cfg) -> (LaserScans, reader counts): the lidar inputs the command replays.
LIVE_SOURCES = {"carmen": read_carmen_scans, "rosbag": read_rosbag_scans}
#: The robot inputs, mapped loop by loop as their marks arrive.
ROBOT_SOURCES = ("sim", "telemetry")
#: Seconds of simulated samples per chunk handed to the loop stream (as a link would deliver them).
SIM_CHUNK_S = 1.0
#: what a robot input's end does (``--finish``): the batch's mapping of every loop, or a refit
FINISHES = ("batch", "refit")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.live",
        description="Keep the dynamic map up to date while the data arrive: a robot's loops (the simulated "
                    "paper experiment by default, a TM1 recording, a growing one with --follow, a serial port with "
                    "--port) or a lidar log replayed in time order (input.source = \"carmen\" or \"rosbag\"). "
                    "After every step: DIR/map.npz (with p_now and forecasts), DIR/map.pgm + map.yaml "
                    "(ROS map_server), DIR/live.png and DIR/steps.jsonl.",
    )
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML run config (default: the paper's experiment, simulated; e.g. configs/carmen.toml)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory (overrides run.out)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config value (TOML literal; repeatable)")
    p.add_argument("--forecast", metavar="K", action="append", type=int, default=[],
                   help="also write forecast_kK, P(occupied K steps after the last), to map.npz (repeatable)")
    p.add_argument("--every", metavar="N", type=int, default=1,
                   help="refit the parameters every N steps (warm, capped at --refit-iter iterations; default 1)")
    p.add_argument("--refit-iter", metavar="I", type=int, default=10,
                   help="iteration cap of each warm refit (default 10)")
    p.add_argument("--port", metavar="URL", default=None,
                   help="map a robot on this serial port or pyserial URL (socket://host:port), recording its bytes "
                        "to --record (input.source becomes \"telemetry\")")
    p.add_argument("--baud", metavar="N", type=int, default=9600, help="baud rate of --port (default 9600)")
    p.add_argument("--record", metavar="FILE", default=None,
                   help="where --port records (default DIR/recording.tm1; must not exist)")
    p.add_argument("--follow", action="store_true",
                   help="input.path is a recording still being written: read it as it grows")
    p.add_argument("--idle", metavar="S", type=float, default=30.0,
                   help="with --follow / --port: end after S seconds without new bytes (default 30)")
    p.add_argument("--emission", choices=LIVE_EMISSIONS, default=None,
                   help="the observation model: \"learned\" per-cell hit rates (default; \"paper\" when "
                        "emission.model is), \"paper\" log-odds, or \"forward\" (robot inputs: the forward beam "
                        "model, mean-field passes per loop)")
    p.add_argument("--no-align", dest="align", action="store_false",
                   help="robot inputs: build each loop's evidence at its smoothed poses, without aligning it to the "
                        "current map first (faster per loop; more false dynamics: docs/results.md \"Live map\")")
    p.add_argument("--finish", choices=FINISHES, default="batch",
                   help="robot inputs, at the end of the input: \"batch\" (default) maps every loop again as "
                        "python -m torchmap.fit does (the follower fitted on all loops, every loop smoothed, the "
                        "alignment rounds, the config's emission; checkpoints in DIR/checkpoint), or \"refit\": "
                        "one full refit of the live evidence (faster, the live map's classes)")
    p.add_argument("--foxglove-mcap", metavar="FILE", default=None,
                   help="also write the map's layers after every step to this MCAP file, one foxglove.Grid topic per "
                        "layer (pip install \"torchmap[foxglove]\")")
    p.add_argument("--foxglove-port", metavar="N", type=int, default=None,
                   help="also serve them on a Foxglove WebSocket at ws://127.0.0.1:N (0: a free port)")
    p.add_argument("--show", action="store_true",
                   help="also show the map in a matplotlib window, redrawn after every step (where a display exists)")
    return p


def _resolve_config(args: argparse.Namespace) -> Config:
    if args.config is not None and Path(args.config).is_dir():
        raise ConfigError(f"--config: {str(args.config)!r} is a directory, not a TOML file")
    for name, value, least in (("--every", args.every, 1), ("--refit-iter", args.refit_iter, 1), ("--baud", args.baud, 1)):
        if value < least:
            raise ConfigError(f"{name} must be an integer >= {least}, got {value}")
    if not (math.isfinite(args.idle) and args.idle >= 0):
        raise ConfigError(f"--idle must be a number of seconds >= 0, got {args.idle}")
    bad = [k for k in args.forecast if k < 0]
    if bad:
        raise ConfigError(f"--forecast: K must be >= 0, got {bad[0]}")
    if args.port is not None and args.follow:
        raise ConfigError("--port and --follow: --port already follows the recording it writes")
    if args.foxglove_port is not None and not 0 <= args.foxglove_port <= 65535:
        raise ConfigError(f"--foxglove-port must be a port number in 0..65535 (0: a free one), got {args.foxglove_port}")
    if args.foxglove_mcap is not None or args.foxglove_port is not None:
        try:
            require_sdk()  # the optional extra: checked before any work
        except FoxgloveUnavailableError as err:
            raise ConfigError(f"--foxglove-mcap / --foxglove-port: {err}") from None
    if args.record is not None and args.port is None:
        raise ConfigError("--record is where --port records; give --port too")
    overrides = [*args.overrides, f"run.out={json.dumps(str(args.out))}"]
    if args.port is not None:
        record = args.record or str(Path(args.out) / "recording.tm1")
        if Path(record).exists():
            raise ConfigError(f"--record: {record!r} exists; the recording is never overwritten (choose another --out "
                              "or --record)")
        overrides += ['input.source="telemetry"', f"input.path={json.dumps(record)}"]
    try:
        cfg = load_config(args.config, overrides)
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"--config: cannot read {str(args.config)!r}: {getattr(err, 'strerror', None) or err}") from None
    if cfg.input.source not in LIVE_SOURCES and cfg.input.source not in ROBOT_SOURCES:
        raise ConfigError(f"input.source: the live command maps {sorted((*ROBOT_SOURCES, *LIVE_SOURCES))} inputs, "
                          f"got {cfg.input.source!r}")
    if args.follow and cfg.input.source != "telemetry":
        raise ConfigError(f"--follow reads a growing TM1 recording: input.source must be \"telemetry\", got "
                          f"{cfg.input.source!r}")
    if args.port is not None or args.follow:
        sources.validate(cfg)  # the recording need not exist yet
    else:
        sources.check(cfg)  # the source's keys, and the input exists and opens
    if args.emission == "forward" and cfg.input.source in LIVE_SOURCES:
        raise ConfigError("--emission forward: the forward beam model is offered online for a robot's loops only")
    fit_components(cfg, emission="paper" if args.emission == "forward" else live_emission(cfg, args.emission))
    out = Path(cfg.run.out)
    for q in (out, *out.parents):
        if q.exists():
            if not q.is_dir():
                raise ConfigError(f"run.out: {str(out)!r} lies on a file, not a directory")
            break
    return cfg


def live_emission(cfg: Config, choice: str | None = None) -> str:
    """The emission the live map fits: ``choice`` (``--emission``) when given, else "learned", or
    "paper" when ``emission.model`` says so. The batch default, the forward beam model, has an
    online form for a robot's loops only (``--emission forward``); measured online it gave more
    false dynamics on the static world than the counts (docs/results.md "Live map")."""
    if choice is not None:
        return choice
    return "paper" if cfg.emission.model == "paper" else "learned"


@contextlib.contextmanager
def _hold_sigint():
    """SIGINT during the block waits until it ends (one step's files are written whole), then raises."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if got:
        raise KeyboardInterrupt


def _figure(fig: Figure, mapper: OnlineMapper, p_now: torch.Tensor, unit: str, *, steps: int, t_end: float) -> None:
    """The two panels of live.png (stationary occupancy, p_now) drawn on ``fig``."""
    dynmap = mapper.map
    fig.clear()
    a0, a1 = fig.subplots(1, 2)
    plot_probability_map(a0, dynmap.stationary(), mapper.grid, hide=~dynmap.observed,
                         title=f"stationary occupancy, step {steps}", label="P(occupied), stationary", unit=unit)
    plot_probability_map(a1, p_now, mapper.grid, hide=~dynmap.observed, title=f"p_now, t = {t_end:.1f} s",
                         label="P(occupied now)", unit=unit)


def _write_outputs(out: Path, mapper: OnlineMapper, forecasts, unit: str, *, steps: int, t_end: float) -> None:
    """map.npz (DynamicMap + p_now, forecast_k*), map.pgm / map.yaml and live.png, each atomically."""
    dynmap = mapper.map
    p_now = mapper.filtered()
    extra = {"p_now": p_now.numpy(), "steps": torch.tensor(steps), "t_end": torch.tensor(float(t_end))}
    for k in forecasts:
        extra[f"forecast_k{k}"] = mapper.forecast(k).numpy()
    save_map(out / "map.npz", dynmap, **extra)
    export_ros(dynmap, out / "map", unit=unit)
    fig = Figure(figsize=(11, 4.5))
    _figure(fig, mapper, p_now, unit, steps=steps, t_end=t_end)
    save_figure(fig, out / "live.png")


def has_display() -> bool:
    """Whether a matplotlib window can open here: macOS / Windows, or a DISPLAY / WAYLAND_DISPLAY."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class _Window:
    """The ``--show`` window: live.png's two panels, redrawn after every step (pyplot, interactive)."""

    def __init__(self) -> None:
        import matplotlib.pyplot as plt  # only here: the rest of the command draws off screen

        self.plt = plt
        plt.ion()
        self.fig = plt.figure(figsize=(11, 4.5), num="torchmap.live")

    def draw(self, mapper: OnlineMapper, unit: str, *, steps: int, t_end: float) -> None:
        _figure(self.fig, mapper, mapper.filtered(), unit, steps=steps, t_end=t_end)
        self.fig.canvas.draw_idle()
        self.plt.pause(0.001)  # let the GUI event loop paint it


class _Outputs:
    """Everything written after a step: the map files (atomically), the window, the step log line."""

    def __init__(self, out: Path, forecasts, unit: str, *, show: bool, log: Callable[[str], None], grid=None,
                 foxglove: dict | None = None) -> None:
        self.out, self.forecasts, self.unit = out, tuple(forecasts), unit
        out.mkdir(parents=True, exist_ok=True)
        self.publisher = None
        if foxglove and (foxglove.get("mcap_path") is not None or foxglove.get("port") is not None):
            try:
                self.publisher = FoxglovePublisher(grid, unit=unit, **foxglove)
            except (OSError, ValueError, ImportError) as err:  # a taken port, a bad path, no SDK
                raise ConfigError(f"--foxglove-mcap / --foxglove-port: {err}") from None
            if self.publisher.url:
                log(f"{PROG}: Foxglove WebSocket at {self.publisher.url}")
        self.window = None
        if show:
            if has_display():
                self.window = _Window()
            else:
                log(f"{PROG}: --show: no display here (no DISPLAY / WAYLAND_DISPLAY); {out / 'live.png'} is redrawn instead")
        self.steps_log = open(out / "steps.jsonl", "w", encoding="utf-8")

    def step(self, record: dict) -> None:
        """Append one step's JSON line, flushed (a crash keeps every finished step's line)."""
        self.steps_log.write(json.dumps(jsonable(record, finite=True), allow_nan=False) + "\n")
        self.steps_log.flush()

    def write(self, mapper: OnlineMapper, *, steps: int, t_end: float) -> None:
        with _hold_sigint():
            _write_outputs(self.out, mapper, self.forecasts, self.unit, steps=steps, t_end=t_end)
            if self.publisher is not None:
                self.publisher.publish(steps, t_end, map_layers(mapper.map, mapper.filtered(),
                                                                {k: mapper.forecast(k) for k in self.forecasts}))
        if self.window is not None:
            self.window.draw(mapper, self.unit, steps=steps, t_end=t_end)

    def close(self) -> None:
        self.steps_log.close()
        if self.publisher is not None:
            self.publisher.close()


def replay(cfg: Config, *, forecasts=(), every: int = 1, refit_iter: int = 10, show: bool = False,
           foxglove: dict | None = None, emission: str | None = None,
           on_step: Callable[[int, OnlineMapper], None] | None = None, log: Callable[[str], None] = print) -> OnlineMapper:
    """Replay the config's lidar input step by step into an OnlineMapper, writing ``run.out`` after each.

    Args:
        cfg: a resolved config with ``input.source`` in :data:`LIVE_SOURCES`
        forecasts: horizons K >= 0 [steps] of the ``forecast_k{K}`` layers
        every: refit every this many steps; refit_iter: each warm refit's iteration cap
        show: also draw the map in a matplotlib window (where a display exists)
        foxglove: keywords of :class:`torchmap.pipeline.foxglove.FoxglovePublisher` (``mcap_path``,
            ``port``): each step's layers published there too; None: not published
        emission: "learned" or "paper" (:func:`live_emission`'s choice when None)
        on_step: called as ``on_step(step, mapper)`` after each step's files are written
            (step counts from 1; the final full refit is reported as step ``n_steps`` again)
        log: where the progress lines go
    Returns:
        the mapper after the final full refit
    Raises:
        InputError: unreadable input, no usable scan, fewer than two steps.
        KeyboardInterrupt: Ctrl-C (the files on disk are those of the last finished step).
    """
    out = Path(cfg.run.out)
    scans, _, grid, range_info, _, _ = prepare_scans(cfg, lambda: LIVE_SOURCES[cfg.input.source](cfg),
                                                            prog=PROG)
    windows, step_info, model = step_plan(cfg, scans, max_range=range_info["modelling_range"], prog=PROG)
    emission, prior, solver = fit_components(cfg, emission=live_emission(cfg, emission))
    # The steps' refits leave the never-observed cells' predictive variance NaN ("unknown"
    # until the final refit): on the shared logs' grids it was two thirds of a step.
    mapper = OnlineMapper(grid, emission=emission, prior=prior, solver=solver, refit_every=every,
                          refit_iter=refit_iter, fit_options={"predict_variance": False})
    outputs = _Outputs(out, forecasts, cfg.input.unit, show=show, log=log, grid=grid, foxglove=foxglove)
    n, threshold = len(windows), cfg.heldout.threshold
    t0 = float(scans.t[0]) if scans.n_scans else 0.0
    t_end = 0.0
    log(f"{PROG}: {n} steps of {step_info['description']} on a {grid.H} x {grid.W} grid; outputs in {out}")
    try:
        for k, window in enumerate(windows):
            check()  # a Ctrl-C swallowed elsewhere stops here, between steps
            start = time.perf_counter()
            L, hits, passes, _ = step_grids(cfg, scans, window, grid, model)
            p = mapper.predict_next()  # before the step is used: a held-out prediction of it
            confident = L.abs() > threshold
            loss = log_loss(p[confident], (L[confident] > 0).to(p.dtype))
            refitted = mapper.update(L, hits, passes)
            seconds = time.perf_counter() - start
            if len(window):
                t_end = float(scans.t[window].max()) - t0
            note = "refit" if refitted else ("no map yet (a fit needs two steps)" if mapper.map is None else "filter")
            shown = "-" if math.isnan(loss) else f"{loss:.4f}"  # "-": no confident cell in this step
            log(f"step {k + 1}/{n}  t {t_end:8.1f} s  update {seconds:7.3f} s  held-out log-loss {shown} "
                f"({int(confident.sum())} cells)  {note}")
            outputs.step({"step": k + 1, "t_end": t_end, "seconds": seconds, "log_loss": loss,
                          "scored": int(confident.sum()), "refit": refitted})
            if mapper.map is not None:
                outputs.write(mapper, steps=k + 1, t_end=t_end)
            if on_step is not None:
                on_step(k + 1, mapper)
        check()
        start = time.perf_counter()
        mapper.refit(max_iter=0, predict_variance=True)  # the end of the input: one full refit to the solver's tolerance
        log(f"final fit on {mapper.stored} steps  {time.perf_counter() - start:7.3f} s")
        outputs.write(mapper, steps=n, t_end=t_end)
        if on_step is not None:
            on_step(n, mapper)
    finally:
        outputs.close()
    return mapper


def _robot_chunks(cfg: Config, *, follow: bool, idle: float, stop: threading.Event | None):
    """(chunks of RobotSamples, grid, world, truth, reader) of a robot input; reader is the
    RecordingChunks of a recording (its parser counts), None for the simulator."""
    if cfg.input.source == "sim":
        world, run = sources.sim.simulate(cfg)
        return simulated_chunks(run.samples, SIM_CHUNK_S), robot.grid_for(cfg, world), world, run.truth, None
    reader = RecordingChunks(cfg.input.path, idle=idle if follow else 0.0, stop=stop,
                             wait_for_file=idle if follow else 0.0)
    return reader, robot.grid_for(cfg, None), None, None, reader


def truth_scores(feed: LoopFeed, truth, cfg: Config) -> tuple[dict, torch.Tensor]:
    """(the live map's confusion blocks against the simulator's truth, as report.json's, with
    "identifiable"; the (H, W) bool identifiable cells of the live run's evidence)."""
    return map_scores(feed.mapper.map, feed.mapper.evidence(), truth, cfg)


def map_scores(dynmap, evidence, truth, cfg: Config) -> tuple[dict, torch.Tensor]:
    """(``dynmap``'s confusion blocks against the simulator's truth, with "identifiable"; the
    (H, W) bool cells identifiable from ``evidence``, the steps the map was fed)."""
    grid = evidence.grid
    labels = truth.labels(grid).cpu()
    occupancy = truth.occupancy(grid).cpu()[: evidence.T]
    identifiable = identifiable_cells(evidence.seen, occupancy, labels)
    thresholds = ClassThresholds(**dataclasses.asdict(cfg.classify))
    return evaluate_map(dynmap, labels, thresholds, identifiable=identifiable), identifiable


def consolidate(cfg: Config, feed: LoopFeed, *, world=None, truth=None) -> dict:
    """The end of a robot input: every loop fed mapped again as ``python -m torchmap.fit`` maps them.

    A loop mapped live had only the loops before it: the follower fitted on the first loops,
    its poses aligned to the map of its time, its evidence fitted with the live emission. At
    the end all of them are there, so the batch's stages run once on the same loops (the
    follower fitted on all of them, every loop smoothed, the alignment rounds against
    leave-one-out maps, the config's emission with its sweeps; :func:`torchmap.pipeline.run.fit_source`),
    checkpointed in ``run.out/checkpoint``, and the feed serves that map from then on
    (:meth:`~torchmap.sources.loop_feed.LoopFeed.adopt`).

    Args:
        cfg: the live run's config
        feed: the LoopFeed after its last loop (at least two loops)
        world, truth: the simulated world and its SimTruth (the alignment's pose errors), or None
    Returns:
        ``{"seconds": wall [s], "align": one stats dict per alignment round}``
    """
    start = time.perf_counter()
    ctx = start_run(cfg)
    source = robot.loops_run(ctx, feed.grid, feed.loops, None, world=world, truth=truth)
    evidence, dynmap, _, stats = fit_source(ctx, source)
    feed.adopt(dynmap, evidence, None)
    return {"seconds": time.perf_counter() - start, "align": stats}


def replay_loops(cfg: Config, *, forecasts=(), every: int = 1, refit_iter: int = 10, align: bool = True,
                 follow: bool = False, idle: float = 30.0, stop: threading.Event | None = None, show: bool = False,
                 foxglove: dict | None = None, emission: str | None = None, finish: str = "batch",
                 on_step: Callable[[int, OnlineMapper], None] | None = None,
                 log: Callable[[str], None] = print) -> LoopFeed:
    """Map a robot input loop by loop as its samples arrive, writing ``run.out`` after each loop.

    Args:
        cfg: a resolved config with ``input.source`` in :data:`ROBOT_SOURCES`
        forecasts, every, refit_iter, show, foxglove, on_step, log: as :func:`replay`
        emission: "learned", "paper" or "forward" (:func:`live_emission`'s choice when None)
        align: align each new loop to the current map (``align.range_sd``, coarse to fine, with the
            causal gauge of :class:`~torchmap.sources.loop_feed.LoopFeed`)
        follow: ``input.path`` is still being written: read it as it grows, until ``idle``
            seconds [s] pass without new bytes (or ``stop`` is set)
        stop: set it to end the input after the current read (the ``--port`` recorder's end)
        finish: the end of the input: "batch" (:func:`consolidate`: every loop mapped again as
            the batch command maps them) or "refit" (:meth:`LoopFeed.finish`: one full refit of
            the live evidence); ``on_step`` is called once more after it
    Returns:
        the LoopFeed after the end (its ``mapper``, ``loops`` and ``poses``)
    Raises:
        InputError: an unreadable recording, fewer than two loops.
        KeyboardInterrupt: Ctrl-C (the files on disk are those of the last finished loop).
        ValueError: an unknown ``finish`` (before any input is read).
    """
    if finish not in FINISHES:
        raise ValueError(f"finish must be one of {FINISHES}, got {finish!r}")
    out = Path(cfg.run.out)
    chunks, grid, world, truth, reader = _robot_chunks(cfg, follow=follow, idle=idle, stop=stop)
    feed = LoopFeed(cfg, grid, world=world, emission=live_emission(cfg, emission),
                    align=None if align else False, every=every,  # None: LoopFeed's rule (range_sd, no oracle poses)
                    refit_iter=refit_iter, truth_poses=None if truth is None else truth.poses)
    stream = LoopStream(max_loops=cfg.run.loops)
    outputs = _Outputs(out, forecasts, cfg.input.unit, show=show, log=log, grid=grid, foxglove=foxglove)
    what = "the simulated experiment" if cfg.input.source == "sim" else f"{cfg.input.path}" + (
        f" (followed; ends after {idle:g} s without new bytes)" if follow else "")
    log(f"{PROG}: mapping {what} loop by loop (at most {cfg.run.loops}) on a {grid.H} x {grid.W} grid, emission "
        f"{feed.emission!r}, {'aligned to the map' if feed.align else 'smoothed poses'}; outputs in {out}")
    t0 = None

    def take(loops) -> None:
        nonlocal t0
        for loop in loops:
            check()
            info = feed.add(loop)
            t0 = float(feed.loops[0].samples.t[0]) if t0 is None else t0
            t_end = float(loop.samples.t[-1]) - t0
            log(format_step(info, cfg.run.loops, t_end) + ("" if feed.mapper.map is not None else
                                                            "  (no map yet: a fit needs two loops)"))
            outputs.step({**info, "t_end": t_end, "start_seq": loop.start_seq, "end_seq": loop.end_seq})
            if feed.mapper.map is not None:
                outputs.write(feed.mapper, steps=info["step"], t_end=t_end)
            if on_step is not None:
                on_step(info["step"], feed.mapper)

    try:
        try:
            for chunk in chunks:
                check()
                take(stream.feed(chunk))
                if stream.full:
                    break
            take(stream.finish())
        except FollowError as err:
            raise InputError(f"input.path: {err}") from None
        if reader is not None:
            recording_warnings(cfg.input.path, reader.counts, prog=PROG)  # printed on stderr
        if len(feed.loops) < 2:
            raise InputError(f"only {len(feed.loops)} complete loop(s) between marks arrived; a map needs at least 2")
        check()
        if finish == "batch":
            log(f"{PROG}: end of input: mapping the {len(feed.loops)} loops again as torchmap.fit does")
            seconds = consolidate(cfg, feed, world=world, truth=truth)["seconds"]
            log(f"batch map of {feed.mapper.stored} loops  {seconds:7.3f} s")
        else:
            seconds = feed.finish()  # one full refit to the solver's tolerance
            log(f"final fit on {feed.mapper.stored} loops  {seconds:7.3f} s")
        n = len(feed.loops)
        t_end = float(feed.loops[-1].samples.t[-1]) - (t0 or 0.0)
        outputs.write(feed.mapper, steps=n, t_end=t_end)
        final = {"final": True, "finish": finish, "end_s": seconds, "loops": n}
        if truth is not None:
            scores, _ = truth_scores(feed, truth, cfg)
            log(f"{'final' if finish == 'batch' else 'live'} map against the simulator's truth, "
                f"{class_scores_line(scores['identifiable'], 'identifiable')}")
            final["truth"] = {k: scores[k] for k in ("identifiable", "observed")}
        outputs.step(final)
        if on_step is not None:
            on_step(n, feed.mapper)
    finally:
        outputs.close()
    return feed


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.live``; returns the exit status (0; 2 on a bad config
    or input, with one line naming the key; 130 on Ctrl-C, the last finished step's map kept)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    try:
        cfg = _resolve_config(args)
    except ConfigError as err:
        print(f"{PROG}: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted before any work", file=sys.stderr)
        return 130
    if cfg.run.threads:  # 0 = torch's default
        torch.set_num_threads(cfg.run.threads)
    common = dict(forecasts=tuple(args.forecast), every=args.every, refit_iter=args.refit_iter, show=args.show,
                  foxglove={"mcap_path": args.foxglove_mcap, "port": args.foxglove_port}, emission=args.emission)
    recorder = None
    try:
        with sigint_guard():
            if cfg.input.source in LIVE_SOURCES:
                replay(cfg, **common)
            else:
                if args.port is not None:
                    Path(cfg.input.path).parent.mkdir(parents=True, exist_ok=True)
                    recorder = RecorderThread(args.port, cfg.input.path, baudrate=args.baud).start()
                replay_loops(cfg, **common, align=args.align, follow=args.follow or args.port is not None,
                             idle=args.idle, finish=args.finish)
    except (ConfigError, InputError, RecorderError) as err:
        kind = {ConfigError: "config error", InputError: "input error"}.get(type(err), "port error")
        print(f"{PROG}: {kind}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {cfg.run.out} holds the map of the last finished step", file=sys.stderr)
        return 130
    finally:
        if recorder is not None:
            recorder.stop()
    print(f"outputs in {cfg.run.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
