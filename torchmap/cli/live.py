"""``python -m torchmap.live``: the map while the robot drives, replayed from a lidar log.

The command replays a CARMEN log or a ROS bag (``input.source = "carmen"`` or ``"rosbag"``) in
time order. It reads the input, puts the run's grid around its scans and cuts them into steps
exactly as ``python -m torchmap.fit`` does (torchmap.sources.lidar: ``input.step``,
``input.window``); the grid and the steps therefore come from the whole input, which is what a
replay can know. Then, step by step, it builds the evidence of that step's scans only
(:func:`torchmap.sources.lidar.step_grids`), scores the mapper's one-step prediction of it on
the step's confident cells (|L| > ``heldout.threshold``: a held-out score, the step was not yet
used), feeds it to :class:`torchmap.inference.online.OnlineMapper` (emission "learned", the
config's prior and solver, a warm refit every ``--every`` steps) and writes, atomically:

* ``DIR/map.npz``: the DynamicMap (``DynamicMap.load`` reads it) plus ``p_now`` (H, W)
  P(occupied now | steps so far), ``forecast_k{K}`` (H, W) for each ``--forecast K``,
  ``steps`` (the number of steps fed) and ``t_end`` (the last scan's time [s]);
* ``DIR/map.pgm`` / ``DIR/map.yaml``: the ROS map_server pair of the stationary occupancy
  (torchmap.pipeline.export.export_ros);
* ``DIR/live.png``: the stationary occupancy and ``p_now``, axes in the input's unit.

The first step has no map yet (a fit needs two steps): it prints its line and writes nothing.
At the end of the input one full refit (to the solver's tolerance) gives the final map.
Each step prints one line: step, time, seconds of the update (evidence, filter and refit),
the held-out log-loss [nats] ("-" for a step with no confident cell) and the number of
cells it was scored on.

A bad config (an unknown key, a wrong value, a missing input) exits with status 2 and one line
naming the key. Ctrl-C lets the current step's files be written whole and exits with status
130; ``DIR`` then holds the map of the last finished step.

Not offered: following a growing telemetry recording (``input.source = "telemetry"``); this
command replays lidar logs only.

Example::

    python -m torchmap.live --config configs/carmen.toml --set input.path=data/carmen/fhw-corrected.log.gz \\
        --out runs/live --forecast 1 --forecast 5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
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
from torchmap.evaluation.scores import log_loss
from torchmap.inference.online import OnlineMapper
from torchmap.io import save_figure
from torchmap.pipeline.components import fit_components
from torchmap.pipeline.export import export_ros
from torchmap.pipeline.figures import plot_probability_map
from torchmap.pipeline.interrupt import check, sigint_guard
from torchmap.pipeline.run import save_map
from torchmap.sources import InputError
from torchmap.sources.carmen import read_scans as read_carmen_scans
from torchmap.sources.lidar import prepare_scans, step_grids, step_plan
from torchmap.sources.rosbag import read_scans as read_rosbag_scans

__all__ = ["main", "replay", "LIVE_SOURCES"]

PROG = "torchmap.live"

#: input.source -> read(cfg) -> (LaserScans, reader counts): the inputs the command replays.
LIVE_SOURCES = {"carmen": read_carmen_scans, "rosbag": read_rosbag_scans}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.live",
        description="Replay a CARMEN log or a ROS bag (input.source = \"carmen\" or \"rosbag\") in time order and "
                    "keep the dynamic map up to date after every step: DIR/map.npz (with p_now and forecasts), "
                    "DIR/map.pgm + map.yaml (ROS map_server) and DIR/live.png. Not offered: following a growing "
                    "telemetry recording (input.source = \"telemetry\").",
    )
    p.add_argument("--config", metavar="FILE", default=None, help="TOML run config (e.g. configs/carmen.toml)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory (overrides run.out)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config value (TOML literal; repeatable)")
    p.add_argument("--forecast", metavar="K", action="append", type=int, default=[],
                   help="also write forecast_kK, P(occupied K steps after the last), to map.npz (repeatable)")
    p.add_argument("--every", metavar="N", type=int, default=1,
                   help="refit the parameters every N steps (warm, capped at --refit-iter iterations; default 1)")
    p.add_argument("--refit-iter", metavar="I", type=int, default=10,
                   help="iteration cap of each warm refit (default 10)")
    return p


def _resolve_config(args: argparse.Namespace) -> Config:
    if args.config is not None and Path(args.config).is_dir():
        raise ConfigError(f"--config: {str(args.config)!r} is a directory, not a TOML file")
    for name, value, least in (("--every", args.every, 1), ("--refit-iter", args.refit_iter, 1)):
        if value < least:
            raise ConfigError(f"{name} must be an integer >= {least}, got {value}")
    bad = [k for k in args.forecast if k < 0]
    if bad:
        raise ConfigError(f"--forecast: K must be >= 0, got {bad[0]}")
    overrides = [*args.overrides, f"run.out={json.dumps(str(args.out))}"]
    try:
        cfg = load_config(args.config, overrides)
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"--config: cannot read {str(args.config)!r}: {getattr(err, 'strerror', None) or err}") from None
    if cfg.input.source not in LIVE_SOURCES:
        raise ConfigError(f"input.source: the live command replays {sorted(LIVE_SOURCES)} inputs, got "
                          f"{cfg.input.source!r} (following a telemetry recording is not offered)")
    sources.check(cfg)  # the source's keys, and the input exists and opens
    fit_components(cfg, emission="learned")  # the prior and solver the refits use, checked now
    out = Path(cfg.run.out)
    for q in (out, *out.parents):
        if q.exists():
            if not q.is_dir():
                raise ConfigError(f"run.out: {str(out)!r} lies on a file, not a directory")
            break
    return cfg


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
    a0, a1 = fig.subplots(1, 2)
    plot_probability_map(a0, dynmap.stationary(), mapper.grid, hide=~dynmap.observed,
                         title=f"stationary occupancy, step {steps}", label="P(occupied), stationary", unit=unit)
    plot_probability_map(a1, p_now, mapper.grid, hide=~dynmap.observed, title=f"p_now, t = {t_end:.1f} s", label="P(occupied now)",
                         unit=unit)
    save_figure(fig, out / "live.png")


def replay(cfg: Config, *, forecasts=(), every: int = 1, refit_iter: int = 10,
           on_step: Callable[[int, OnlineMapper], None] | None = None, log: Callable[[str], None] = print) -> OnlineMapper:
    """Replay the config's lidar input step by step into an OnlineMapper, writing ``run.out`` after each.

    Args:
        cfg: a resolved config with ``input.source`` in :data:`LIVE_SOURCES`
        forecasts: horizons K >= 0 [steps] of the ``forecast_k{K}`` layers
        every: refit every this many steps; refit_iter: each warm refit's iteration cap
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
    scans, _, grid, range_info, _, warnings = prepare_scans(cfg, lambda: LIVE_SOURCES[cfg.input.source](cfg),
                                                            prog=PROG)
    for line in warnings:
        print(f"{PROG}: {line}", file=sys.stderr)
    windows, step_info, model = step_plan(cfg, scans, max_range=range_info["modelling_range"], prog=PROG)
    emission, prior, solver = fit_components(cfg, emission="learned")
    mapper = OnlineMapper(grid, emission=emission, prior=prior, solver=solver, refit_every=every,
                          refit_iter=refit_iter)
    out.mkdir(parents=True, exist_ok=True)
    unit, n, threshold = cfg.input.unit, len(windows), cfg.heldout.threshold
    t0 = float(scans.t[0]) if scans.n_scans else 0.0
    t_end = 0.0
    log(f"{PROG}: {n} steps of {step_info['description']} on a {grid.H} x {grid.W} grid; outputs in {out}")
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
        if mapper.map is not None:
            with _hold_sigint():
                _write_outputs(out, mapper, forecasts, unit, steps=k + 1, t_end=t_end)
        if on_step is not None:
            on_step(k + 1, mapper)
    check()
    start = time.perf_counter()
    mapper.refit(max_iter=0)  # the end of the input: one full refit to the solver's tolerance
    log(f"final fit on {mapper.stored} steps  {time.perf_counter() - start:7.3f} s")
    with _hold_sigint():
        _write_outputs(out, mapper, forecasts, unit, steps=n, t_end=t_end)
    if on_step is not None:
        on_step(n, mapper)
    return mapper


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
    try:
        with sigint_guard():
            replay(cfg, forecasts=tuple(args.forecast), every=args.every, refit_iter=args.refit_iter)
    except (ConfigError, InputError) as err:
        kind = "config error" if isinstance(err, ConfigError) else "input error"
        print(f"{PROG}: {kind}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {cfg.run.out} holds the map of the last finished step", file=sys.stderr)
        return 130
    print(f"outputs in {cfg.run.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
