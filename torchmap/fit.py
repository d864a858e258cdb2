"""``python -m torchmap.fit``: the paper's experiment end to end, one stage per module.

Stages (each timed into the report)::

    simulate (or read a telemetry recording)  -> torchmap.sim / torchmap.telemetry
    split loops at the marks                  -> torchmap.loops.split_loops
    smooth poses + per-loop log-odds grids    -> torchmap.smoother.smooth_loop, torchmap.loopgrid.loop_log_odds
    fit, predict                              -> torchmap.estimate.fit_map (GP prediction included)
    classify, evaluate                        -> DynamicMap.classify, torchmap.evaluate
    write                                     -> map.npz, report.json/.md, figures/*.png, config.toml

Everything about the config (unknown keys, wrong types, bad values, missing files) is checked
before any work; the exit status is 2 and the message names the key. ``--resume`` reuses the
checkpoints in ``OUT/checkpoint/``: the per-loop grids (saved every few loops and at the end)
and the fit state (saved every ``run.checkpoint_every`` iterations through ``fit_map``'s
callback); a checkpoint written under a different config is refused, not mixed in.
``--resume`` with no checkpoint (a missing or empty ``OUT/checkpoint/``) says so on one line
and starts from scratch.

A recording or log that cannot give a map (empty, not telemetry, fewer than two loops) and an
output folder that cannot be written are errors too (exit status 2, one line), and the run
then removes what it created (never what the folder held before). Ctrl-C stops a run with one
line that names the command that resumes it (exit status 130); every output file is written
atomically with the mode the umask gives (torchmap.io).

Example::

    python -m torchmap.fit --out runs/paper
    python -m torchmap.fit --config torchmap/configs/small.toml --set run.loops=5 --solver paper
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchmap.config import Config, ConfigError, config_to_dict, config_to_toml, load_config
from torchmap.io import atomic_savez, atomic_write_bytes, atomic_write_json, atomic_write_text

__all__ = ["main", "run"]

_CHECKPOINT_LOOPS_EVERY = 10  # per-loop grids checkpointed every this many loops


class InputError(RuntimeError):
    """The input (a recording, a log) cannot give a map: one line and exit status 2 from main()."""


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.fit",
        description="Fit an HMM dynamic map with a GRF prior to the paper's experiment (or a recording).",
    )
    p.add_argument("--config", metavar="FILE", default=None, help="TOML run config (default: the packaged paper.toml)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (overrides run.out)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config value (TOML literal; repeatable)")
    p.add_argument("--solver", default=None, help='fit.solver: "em", "map", "paper" or "independent"')
    p.add_argument("--device", default=None, help='run.device: "cpu" or "cuda"')
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint/ (same --out and config); without a checkpoint there, "
                        "say so and start from scratch")
    p.add_argument("--telemetry", metavar="FILE", default=None,
                   help="read a telemetry recording instead of simulating (input.source = telemetry)")
    p.add_argument("--quiet", action="store_true", help="no progress bars (run.progress = false)")
    return p


def _resolve_config(args: argparse.Namespace) -> Config:
    overrides = list(args.overrides)
    # Dedicated flags are shorthands for --set and go last, so they win.
    if args.solver is not None:
        overrides.append(f"fit.solver={json.dumps(args.solver)}")
    if args.device is not None:
        overrides.append(f"run.device={json.dumps(args.device)}")
    if args.out is not None:
        overrides.append(f"run.out={json.dumps(str(args.out))}")
    if args.telemetry is not None:
        overrides += ["input.source=\"telemetry\"", f"input.path={json.dumps(str(args.telemetry))}"]
    if args.quiet:
        overrides.append("run.progress=false")
    if args.config is not None and Path(args.config).is_dir():
        raise ConfigError(f"--config: {str(args.config)!r} is a directory, not a TOML file")
    try:
        cfg = load_config(args.config, overrides)
    except (OSError, UnicodeDecodeError) as err:  # unreadable, or not text
        raise ConfigError(f"--config: cannot read {str(args.config)!r}: {getattr(err, 'strerror', None) or err}") from None
    _check_runnable(cfg)
    _check_out(cfg.run.out)
    return cfg


def _check_out(out: str) -> None:
    """run.out must be a folder or creatable as one: no existing file on its path."""
    p = Path(out)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                what = "is a file" if q == p else f"lies under {str(q)!r}, which is a file"
                raise ConfigError(f"run.out: {out!r} {what}, not a directory")
            return


def _check_input_file(path: str, what: str) -> None:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"input.path: {what} {path!r} is a directory, not a file")
    if not p.is_file():
        raise ConfigError(f"input.path: {what} {path!r} does not exist")


def _check_runnable(cfg: Config) -> None:
    """Checks that need the file system or this CLI's scope; still before any work."""
    if cfg.input.source == "sim" and not Path(cfg.sim.world).is_file():
        raise ConfigError(f"sim.world: world file {cfg.sim.world!r} does not exist")
    if cfg.input.source == "sim":
        import torchmap.sim as sim

        try:
            world = sim.World.from_toml(cfg.sim.world)
        except (ValueError, OSError) as err:
            raise ConfigError(f"sim.world: {err}") from None
        _mark_geometry(cfg, world)  # a pose.mark that contradicts the world is an error now
    if cfg.input.source == "telemetry":
        _check_input_file(cfg.input.path, "recording")
    if cfg.input.source == "carmen":
        _check_input_file(cfg.input.path, "CARMEN log")
    if cfg.input.source == "rosbag":  # the bag opens and holds the topics, before any work
        from torchmap.rosbag import bag_topics, check_topics

        try:
            topics = bag_topics(cfg.input.path)
        except ImportError as err:
            raise ConfigError(f"input.source: {err}") from None
        except ValueError as err:
            raise ConfigError(f"input.path: {err}") from None
        try:
            check_topics(topics, cfg.input.scan_topic, cfg.input.pose_source)
        except ValueError as err:
            raise ConfigError(f"input.scan_topic / input.pose_source: {err}") from None
    if cfg.run.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"run.device: {cfg.run.device!r} requested but CUDA is not available")
    if cfg.fit.solver == "paper" and cfg.prior.kind != "dense" and cfg.prior.kind != "auto":
        raise ConfigError('prior.kind: the "paper" solver needs the dense prior ("dense" or "auto")')
    _prior_name(cfg)
    pp = cfg.pose.pose_points
    if not (pp in ("merwe1", "mean") or (pp.isdigit() and int(pp) >= 1)):
        raise ConfigError(f'pose.pose_points must be "merwe1", "mean" or a positive sample count such as "16", got {pp!r}')


def _mark_geometry(cfg: Config, world=None) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The pose observed at the mark and the observation offset of eq 80, in the world frame.

    For a simulated run with ``pose.mark_from_world`` (the default) the mark position and the
    driving direction there come from the world file, and a world-frame ``pose.mark_offset``
    (stated for the heading of ``pose.mark``: the paper's (-4.75, 0, 0) at -pi) is rotated to
    the world's heading. Otherwise ``pose.mark`` is used as given; in a simulated run it must
    then agree with the world (1e-6 cm, 1e-6 rad), or this raises naming both.

    Returns:
        (mark (x, y, phi), mark_offset (dx, dy, dphi))  # [unit, unit, rad]
    Raises:
        ConfigError: ``pose.mark_from_world = false`` and a pose.mark that is not the world's.
    """
    mark, offset = tuple(cfg.pose.mark), tuple(cfg.pose.mark_offset)
    if world is None:
        return mark, offset
    wx, wy = (float(v) for v in world.track.mark)
    wphi = float(world.track.mark_heading)
    if cfg.pose.mark_from_world:
        if cfg.pose.offset_frame == "world":
            turn = wphi - mark[2]
            c, s = math.cos(turn), math.sin(turn)
            offset = (c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2])
        return (wx, wy, wphi), offset
    dphi = math.remainder(mark[2] - wphi, 2.0 * math.pi)
    if abs(mark[0] - wx) > 1e-6 or abs(mark[1] - wy) > 1e-6 or abs(dphi) > 1e-6:
        raise ConfigError(
            f"pose.mark {list(mark)} is not the mark of the world {cfg.sim.world!r} ({[wx, wy, wphi]}); "
            "set pose.mark_from_world = true or give the world's mark"
        )
    return mark, offset


def _prior_name(cfg: Config) -> str:
    """The prior name to pass to fit_map: ``prior.kind`` if the estimator knows it.

    "auto" falls back to "dense" when no FFT prior is registered with the estimator (and
    always for the "paper" solver, which is dense only); "fft" without one is a config error.
    """
    from torchmap import estimate

    try:
        import torchmap.fftprior  # noqa: F401  (may register "fft" / "auto" with the estimator)
    except ImportError:
        pass
    kind = cfg.prior.kind
    if cfg.fit.solver == "paper" or cfg.fit.solver == "independent":
        return "dense"
    if kind in estimate.PRIORS:
        return kind
    if kind == "auto":
        return "dense"
    raise ConfigError(f"prior.kind: {kind!r} is not available in torchmap.estimate (known: {sorted(estimate.PRIORS)})")


def _fingerprint(cfg: Config) -> str:
    """Hash of everything that changes the per-loop grids or the fit (not output paths or bars)."""
    d = config_to_dict(cfg)
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("out", "progress", "figures", "name")}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------
def _simulate(cfg: Config):
    import torchmap.sim as sim

    world = sim.World.from_toml(cfg.sim.world)
    angle = math.radians(cfg.robot.ir_angle_deg)
    fx, fy = cfg.robot.ir_offset
    s = cfg.sim
    run = sim.simulate(
        world, loops=cfg.run.loops, seed=cfg.run.seed, dt=s.dt, speed=s.speed, lookahead=s.lookahead,
        max_wheel_speed=s.max_wheel_speed, wheel_base=cfg.robot.wheel_base, head_offset=s.head_offset,
        motion_noise=tuple(s.motion_noise), ir_mounts=((fx, fy, angle), (fx, fy, -angle)),
        ir_noise_volts=s.ir_noise_volts, ir_noise_rel=s.ir_noise_rel, ir_far_distance=s.ir_far_distance,
        ir_coef=cfg.sensor.sharp_coef, ir_power=cfg.sensor.sharp_power, adc_vref=cfg.sensor.adc_vref,
        max_loop_factor=s.max_loop_factor,
    )
    return world, run


def _grid(cfg: Config, world):
    from torchmap.grid import Grid

    if cfg.grid.from_world and world is not None and world.grid is not None:
        return world.grid
    return Grid(origin=cfg.grid.origin, resolution=cfg.grid.resolution, shape=cfg.grid.shape)


class _LoopMapper:
    """Smoothed poses and the log-odds grid of one loop, with the config's parameters."""

    truth_poses = None  # (N, 3) the simulator's true poses when mapping with pose.oracle_poses

    def __init__(self, cfg: Config, grid, world=None):
        from torchmap.beam import BeamModel, ScanLayout
        from torchmap.irsensor import SharpIR

        e, p = cfg.sensor, cfg.pose
        self.cfg, self.grid = cfg, grid
        self.model = BeamModel(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                               p_free_pass=e.p_free_pass, min_range=e.min_range, max_range=e.max_range)
        self.layout = ScanLayout.ir_pair(angle=math.radians(cfg.robot.ir_angle_deg), offset=cfg.robot.ir_offset)
        self.sharp = SharpIR(coef=e.sharp_coef, power=e.sharp_power)
        f64 = torch.float64
        mark, offset = _mark_geometry(cfg, world)
        self.mark = torch.tensor(mark, dtype=f64)
        self.kw = dict(motion_noise=torch.diag(torch.tensor(p.motion_noise, dtype=f64)),
                       mark_noise=torch.diag(torch.tensor(p.mark_noise, dtype=f64)),
                       wheel_base=cfg.robot.wheel_base, mark_offset=torch.tensor(offset, dtype=f64),
                       alpha=p.alpha, beta=p.beta, kappa=p.kappa, offset_frame=p.offset_frame)
        self.pose_points = int(p.pose_points) if p.pose_points.isdigit() else p.pose_points

    def ranges(self, loop) -> torch.Tensor:
        """(K+1, S) distances [cm] from the loop's raw read_u16 values through the calibration."""
        from torchmap.irsensor import adc_u16_to_volts

        volts = adc_u16_to_volts(loop.readings, vref=self.cfg.sensor.adc_vref, bits=self.cfg.sensor.adc_bits)
        with np.errstate(divide="ignore"):
            return torch.as_tensor(self.sharp.distance(volts), dtype=torch.float64)

    def observations(self, loop):
        """The loop's two mark observations under ``pose.mark_model`` (torchmap.markmodel)."""
        from torchmap.markmodel import loop_mark_observations

        p = self.cfg.pose
        return loop_mark_observations(self.mark, loop.controls, loop.dt, model=p.mark_model,
                                      mark_noise=self.kw["mark_noise"], cross_sd=p.mark_cross_sd,
                                      heading_sd=p.mark_heading_sd,
                                      placed_start=p.mark_start_placed and loop.start_seq == 0)

    def poses(self, loop, smooth: bool = True, full: bool = False):
        """(mean (K+1, 3), cov (K+1, 3, 3)) of the loop; ``full``: the SmoothedLoop and the end observation."""
        from torchmap.smoother import predict_loop, smooth_loop_full

        u = torch.as_tensor(loop.controls, dtype=torch.float64)
        dt = torch.as_tensor(loop.dt, dtype=torch.float64)
        obs = self.observations(loop)
        kw = dict(self.kw, mark_noise=obs.end_noise, start_noise=obs.start_noise)
        if full or smooth:
            # Smoothed once per loop and kept: the grids, the alignment and the consistency
            # report all read the same smoothed loop (smooth_loop returns exactly these).
            key = (loop.start_seq, loop.end_seq)
            cache = self.__dict__.setdefault("_smoothed", {})
            if key not in cache:
                cache[key] = smooth_loop_full(u, dt, obs.z_start, obs.z_end, **kw)
            res = cache[key]
            return (res, obs.z_end) if full else (res.mean, res.cov)
        return predict_loop(u, dt, obs.z_start, **kw)

    def consistency(self, loops, truth_poses=None) -> dict:
        """Is the pose covariance honest? (torchmap.consistency; JSON-ready)

        Args:
            loops: the loops to smooth again (about 0.1 s each)
            truth_poses: (N, 3) true pose per sample (a simulated run's ``truth.poses``,
                indexed by ``seq``), or None for a real robot

        Returns:
            ``{"mark_model", "closure": loop-closure NIS and innovations}`` plus, with the
            truth, ``"pooled"`` (NEES, ellipse coverage, median position error over every
            step) and ``"per_loop"`` lists.
        """
        from torchmap.consistency import closure_nis, closure_summary, loop_consistency, pooled_consistency
        from torchmap.motion import wrap_angle

        per_loop, nis, innovations, covs = [], [], [], []
        for loop in loops:
            res, z_end = self.poses(loop, full=True)
            nu = z_end - res.predicted_mark
            nu[2] = wrap_angle(nu[2])
            nis.append(closure_nis(nu, res.predicted_mark_cov))
            innovations.append(nu)
            covs.append(res.predicted_mark_cov)
            if truth_poses is not None:
                truth = torch.as_tensor(np.asarray(truth_poses)[loop.samples.seq.astype(np.int64)], dtype=torch.float64)
                per_loop.append(loop_consistency(res.mean, res.cov, truth))
        out = {"mark_model": self.cfg.pose.mark_model,
               "closure": closure_summary(nis, torch.stack(innovations), torch.stack(covs))}
        if per_loop:
            out.update(pooled_consistency(per_loop))
        return out

    def track(self, loop, init: torch.Tensor):
        """The loop as torchmap.align needs it, starting from the trajectory ``init`` (K+1, 3),
        anchored (over all loops) at its smoothed trajectory."""
        from torchmap.align import LoopTrack

        obs = self.observations(loop)
        ranges = self.ranges(loop)
        if not self.cfg.sensor.use_closing_sample:
            ranges = ranges[:-1]
        return LoopTrack(controls=torch.as_tensor(loop.controls, dtype=torch.float64),
                         dt=torch.as_tensor(loop.dt, dtype=torch.float64), init=init, z_start=obs.z_start,
                         z_end=obs.z_end, start_cov=obs.start_noise, end_cov=obs.end_noise, ranges=ranges,
                         hit=self.model.readings(ranges).hit, anchor=self.poses(loop)[0])

    def evidence(self, loop, seed: int, poses: torch.Tensor | None = None):
        """The loop's LoopEvidence (hits, passes, the paper's log-odds) at its smoothed poses,
        or at ``poses`` (K+1, 3) taken as exact (map-aligned poses, ``align.pose_points``)."""
        from torchmap.loopgrid import loop_evidence

        if poses is None:
            mean, cov = self.poses(loop)
            pose_points = self.pose_points
        else:
            mean, cov = poses, None
            pp = self.cfg.align.pose_points
            pose_points = int(pp) if pp.isdigit() else pp
        if self.truth_poses is not None:  # pose.oracle_poses: the simulator's truth, known exactly
            mean = torch.as_tensor(np.asarray(self.truth_poses)[loop.samples.seq.astype(np.int64)], dtype=torch.float64)
            cov = None
        ranges = self.ranges(loop)
        if not self.cfg.sensor.use_closing_sample:
            # The closing mark sample opens the next loop (and is read in its world): one loop only.
            mean, ranges = mean[:-1], ranges[:-1]
            cov = None if cov is None else cov[:-1]
        gen = torch.Generator().manual_seed(seed)  # only used by a sampled pose point set
        return loop_evidence(self.grid, mean, cov, ranges, self.layout.beam_angles, self.layout.mounts, self.model,
                             pose_points=pose_points, hit_rule=self.cfg.sensor.hit_rule, generator=gen)


def _bar(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False)


def _per_loop_grids(cfg, grid, loops, ckpt_dir: Path, fingerprint: str, resume: bool, world=None, truth_poses=None,
                    mapper=None):
    """The run's Evidence (per-loop hits, passes and log-odds) and summed reading counts,
    resuming from a partial checkpoint."""
    from torchmap.evidence import Evidence

    path = ckpt_dir / "grids.npz"
    T = len(loops)
    H, W = grid.shape
    arrays = {name: np.zeros((T, H, W), dtype=np.float64) for name in ("log_odds", "hits", "passes")}
    counts: dict[str, int] = {}
    done = 0
    if resume and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) == fingerprint and z["log_odds"].shape[1:] == (H, W) and "hits" in z:
                done = min(int(z["done"]), T)
                for name, a in arrays.items():
                    a[:done] = z[name][:done]
                counts = json.loads(str(z["counts"]))
    mapper = mapper or _LoopMapper(cfg, grid, world)
    mapper.truth_poses = truth_poses if cfg.pose.oracle_poses else None
    for t in _bar(range(done, T), T - done, "per-loop grids", cfg.run.progress):
        ev = mapper.evidence(loops[t], seed=cfg.run.seed * 100003 + t)
        arrays["log_odds"][t], arrays["hits"][t], arrays["passes"][t] = ev.log_odds.numpy(), ev.hits.numpy(), ev.passes.numpy()
        for k in ("readings", "valid", "hits", "no_return", "nan", "negative", "below_min"):
            counts[k] = counts.get(k, 0) + int(ev.stats.get(k, 0))
        if (t + 1) % _CHECKPOINT_LOOPS_EVERY == 0 or t + 1 == T:
            atomic_savez(path, **{k: a[: t + 1] for k, a in arrays.items()}, done=np.int64(t + 1),
                         fingerprint=np.array(fingerprint), counts=np.array(json.dumps(counts)))
    meta = {"source": cfg.input.source, "unit": cfg.input.unit, "step": "loop", "hit_rule": cfg.sensor.hit_rule,
            "pose_points": cfg.pose.pose_points}
    evidence = Evidence(grid, torch.from_numpy(arrays["log_odds"]), torch.from_numpy(arrays["hits"]),
                        torch.from_numpy(arrays["passes"]), meta)
    return evidence, counts, done


def _emission_kwargs(cfg: Config) -> dict:
    """fit_map's emission arguments from the [emission] section."""
    e = cfg.emission
    if e.model == "paper":
        return {"emission": "paper"}
    return {"emission": e.model, "emission_options": {"init": (e.init_q_occ, e.init_q_free), "prior_occ": e.prior_occ,
                                                      "prior_free": e.prior_free}}


def _fit(cfg, grid, evidence, ckpt_dir: Path, fingerprint: str, resume: bool, prior=None, state_name: str = "fit_state.pt",
         warm=None, max_iter: int | None = None, label: str = "fit"):
    """``fit_map`` with the config's settings and checkpoints; ``label`` names the stage on its bar."""
    from torchmap.estimate import fit_map

    f = cfg.fit
    options: dict = {}
    if f.solver == "em":
        options["mstep_max_iter"] = f.em_mstep_max_iter
    elif f.solver == "paper":
        options.update(halt_at=f.paper_halt_at, fake_more_than=f.paper_fake_more_than, fake_n=f.paper_fake_n)
    elif f.solver == "map":
        options["emission_every"] = cfg.emission.every
    if max_iter is None:
        max_iter = f.max_iter or (f.map_max_iter if f.solver == "map" else None)  # None: the solver's default
    tol = f.tol if f.tol >= 0 else (f.map_tol if f.solver == "map" else None)
    resumable = f.solver in ("em", "map")
    state_path = ckpt_dir / state_name
    state = None
    if resume and resumable and state_path.is_file():
        saved = torch.load(state_path, weights_only=True)
        if saved.get("fingerprint") == fingerprint:
            state = saved["state"]

    def callback(st: dict) -> None:
        if resumable and int(st.get("iteration", 0)) % cfg.run.checkpoint_every == 0:
            buf = io.BytesIO()
            torch.save({"fingerprint": fingerprint, "state": st}, buf)
            atomic_write_bytes(state_path, buf.getvalue())

    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.run.dtype]
    q = cfg.prior
    dynmap = fit_map(
        evidence, grid, solver=f.solver, lengthscale=q.lengthscale, variance=q.variance, mean_a11=q.mean_a11,
        mean_a22=q.mean_a22, init_a=q.init_a, max_iter=max_iter, tol=tol,
        device=cfg.run.device, dtype=dtype, progress=label if cfg.run.progress else False,
        prior=_prior_name(cfg) if prior is None else prior, callback=callback,
        state=state, options=options, **_emission_kwargs(cfg), warm_start=warm if state is None and resumable else None,
    )
    return dynmap, state is not None


def _history(dynmap) -> tuple[dict, list]:
    """The main convergence history (a ConvergenceMonitor dict) and its values."""
    for value in dynmap.history.values():
        if isinstance(value, dict) and isinstance(value.get("history"), list):
            return value, value["history"]
    return {}, []


def _save_map(path: Path, dynmap, **extra) -> None:
    """map.npz: the DynamicMap's own file format (DynamicMap.load reads it) plus extra arrays."""
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        dm_path = Path(tmp) / "map.npz"
        dynmap.save(dm_path)
        with np.load(dm_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    clash = set(arrays) & set(extra)
    if clash:
        raise ValueError(f"extra arrays {sorted(clash)} would overwrite DynamicMap fields")
    atomic_savez(path, **arrays, **extra)


def _pose_error(poses, loops, truth_poses) -> dict:
    """Median and 90th percentile of the position error of trajectories against the simulator's truth."""
    err = torch.cat([(p[:, :2] - torch.as_tensor(np.asarray(truth_poses)[loop.samples.seq.astype(np.int64), :2])).norm(dim=1)
                     for p, loop in zip(poses, loops)])
    return {"median": float(err.median()), "p90": float(torch.quantile(err, 0.9))}


def _align_rounds(cfg, grid, loops, evidence, world, ckpt, fingerprint, resume, lap, truth_poses=None, mapper=None):
    """Fit, align every loop's poses to the map the other loops predict, rebuild the evidence
    at the aligned poses and refit (warm-started), once per entry of ``align.range_sd`` (torchmap.align).

    Each round's aligned poses are checkpointed (``align_round{r}.pt``); ``--resume`` starts
    after the last finished round and resumes the final fit from its own checkpoint.

    Returns:
        (evidence, dynmap, per-round stats, whether the last fit resumed from a checkpoint)
    """
    from torchmap.align import align_loops
    from torchmap.evidence import Evidence
    from torchmap.posterior import step_posteriors

    mapper = mapper or _LoopMapper(cfg, grid, world)
    a = cfg.align
    poses = [mapper.poses(loop)[0] for loop in loops]
    stats = []
    dynmap = None

    def rebuild(r):
        parts = [mapper.evidence(loop, seed=cfg.run.seed * 100003 + t, poses=p) for t, (loop, p) in enumerate(zip(loops, poses))]
        return Evidence.stack(grid, [e.log_odds for e in parts], [e.hits for e in parts], [e.passes for e in parts],
                              dict(evidence.meta, aligned_rounds=r + 1, pose_points=a.pose_points))

    first = 0
    if resume:
        for r in range(len(a.range_sd) - 1, -1, -1):
            path = ckpt / f"align_round{r}.pt"
            if path.is_file():
                saved = torch.load(path, weights_only=True)
                if saved.get("fingerprint") == fingerprint and len(saved["poses"]) == len(loops):
                    poses, stats, first = list(saved["poses"]), list(saved["stats"]), r + 1
                    evidence = rebuild(r)
                    break
    for r, range_sd in enumerate(a.range_sd):
        if r < first:
            continue
        dynmap, _ = _fit(cfg, grid, evidence, ckpt, fingerprint, resume, state_name=f"fit_state_round{r}.pt", warm=dynmap,
                         max_iter=a.fit_max_iter, label=f"alignment round {r + 1}/{len(a.range_sd)} fit")
        lap(f"fit_round{r}")
        occupancy = step_posteriors(dynmap, evidence, "leave_one_out")
        known = evidence.observed.to(torch.float64)
        tracks = [mapper.track(loop, init) for loop, init in zip(loops, poses)]
        poses, st = align_loops(tracks, occupancy, known, grid, mapper.layout.beam_angles, mapper.layout.mounts,
                                motion_noise=mapper.kw["motion_noise"], wheel_base=cfg.robot.wheel_base,
                                mark_offset=mapper.kw["mark_offset"], offset_frame=cfg.pose.offset_frame,
                                range_sd=range_sd, outlier=a.outlier, max_iter=a.max_iter,
                                anchor_sd=a.anchor_sd if a.anchor_sd > 0 else None)
        if truth_poses is not None:
            st["position_error_before"] = _pose_error([t.init for t in tracks], loops, truth_poses)
            st["position_error_after"] = _pose_error(poses, loops, truth_poses)
        stats.append(st)
        buf = io.BytesIO()
        torch.save({"fingerprint": fingerprint, "poses": poses, "stats": stats}, buf)
        atomic_write_bytes(ckpt / f"align_round{r}.pt", buf.getvalue())
        lap(f"align_round{r}")
        evidence = rebuild(r)
        lap(f"evidence_round{r}")
    dynmap, resumed = _fit(cfg, grid, evidence, ckpt, fingerprint, resume, warm=dynmap)
    return evidence, dynmap, stats, resumed


# --------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------
class _StageClock:
    """Seconds per pipeline stage: ``lap(name)`` closes the stage that ran since the last lap."""

    def __init__(self, timings: dict[str, float]) -> None:
        self.timings = timings
        self.clock = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = now - self.clock
        self.clock = now


def _start_run(cfg: Config):
    """Output folder, checkpoint folder, the resolved config written next to the outputs, the
    config fingerprint that checkpoints are matched against, and the stage clock."""
    out = Path(cfg.run.out)
    ckpt = out / "checkpoint"
    try:
        ckpt.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.toml", config_to_toml(cfg))
    except OSError as err:  # e.g. --out /proc/x, a read-only or full disk
        raise ConfigError(f"run.out: cannot write to {cfg.run.out!r}: {err.strerror or err}") from None
    timings: dict[str, float] = {}
    return out, ckpt, _fingerprint(cfg), timings, _StageClock(timings)


def _check_loops(cfg: Config, samples, loops, counts: dict | None) -> None:
    """InputError unless the input gave at least two loops of the two IR sensors the config maps."""
    if cfg.input.source != "telemetry":
        if len(loops) < 2:
            raise InputError(f"only {len(loops)} loop(s) found between marks; an HMM needs at least 2")
        return
    name = f"input.path: recording {cfg.input.path!r}"
    if len(samples) == 0:
        if os.path.getsize(cfg.input.path) == 0:
            raise InputError(f"{name} is empty")
        bad = ", ".join(f"{v} {k}" for k, v in (counts or {}).items() if v and k not in ("lines", "samples"))
        raise InputError(f"{name} holds no valid TM1 sample ({(counts or {}).get('lines', 0)} lines"
                         f"{': ' + bad if bad else ''}); is it a torchmap.record recording?")
    if samples.n_sensors != 2:
        raise InputError(f"{name} has {samples.n_sensors} IR readings per sample; the config maps a pair (2)")
    if len(loops) < 2:
        raise InputError(f"{name} holds only {len(loops)} complete loop(s) between marks ({len(samples)} samples); "
                         "an HMM needs at least 2")


def run(cfg: Config, *, resume: bool = False) -> dict:
    """Run every stage with a resolved config; returns the report dict (also written to disk).

    Args:
        cfg: a config from :func:`torchmap.config.load_config` (already validated)
        resume: reuse ``OUT/checkpoint/`` when it was written under the same config
    Returns:
        the content of ``report.json``
    """
    from torchmap.dynmap import FREE, ClassThresholds
    from torchmap.evaluate import evaluate_map, free_point_traces, identifiable_cells, observation_counts, table1_free_points
    from torchmap.loops import split_loops
    from torchmap.plots import render_all
    from torchmap.report import write_report

    if cfg.run.threads > 0:
        # Many tiny ops (3x3 sigma-point algebra per step): extra threads only add hand-offs.
        torch.set_num_threads(cfg.run.threads)
    if cfg.input.source in LIDAR_SOURCES:
        return _run_carmen(cfg, resume=resume)
    out, ckpt, fingerprint, timings, lap = _start_run(cfg)

    # --- input -------------------------------------------------------------------------
    world, sim_run, telemetry_counts = None, None, None
    if cfg.input.source == "sim":
        world, sim_run = _simulate(cfg)
        samples = sim_run.samples
        lap("simulate")
    else:
        from torchmap.telemetry import read_recording

        samples, telemetry_counts = read_recording(cfg.input.path)
        lap("read_telemetry")
    grid = _grid(cfg, world)

    loops, loop_report = split_loops(samples)
    if len(loops) > cfg.run.loops:
        loops = loops[: cfg.run.loops]
    _check_loops(cfg, samples, loops, telemetry_counts)
    lap("split_loops")

    # --- per-loop grids ----------------------------------------------------------------
    mapper = _LoopMapper(cfg, grid, world)  # one mapper: every stage reads its smoothed loops
    evidence, reading_counts, loops_resumed = _per_loop_grids(
        cfg, grid, loops, ckpt, fingerprint, resume, world, truth_poses=None if sim_run is None else sim_run.truth.poses,
        mapper=mapper)
    L = evidence.log_odds
    lap("poses_and_grids")

    # --- fit + predict -----------------------------------------------------------------
    align_stats = []
    if cfg.align.range_sd and not cfg.pose.oracle_poses:
        evidence, dynmap, align_stats, fit_resumed = _align_rounds(
            cfg, grid, loops, evidence, world, ckpt, fingerprint, resume, lap,
            truth_poses=None if sim_run is None else sim_run.truth.poses, mapper=mapper)
        L = evidence.log_odds
    else:
        dynmap, fit_resumed = _fit(cfg, grid, evidence, ckpt, fingerprint, resume)
    lap("fit")

    # --- classify + evaluate -----------------------------------------------------------
    thresholds = ClassThresholds(**dataclasses.asdict(cfg.classify))
    pred = dynmap.classify(thresholds).cpu()
    counts_free, counts_occ = observation_counts(L)
    truth = sim_run.truth.labels(grid).cpu() if sim_run is not None else None
    evaluation, evidence_summary = {}, None
    if truth is not None:
        occupancy = sim_run.truth.occupancy(grid).cpu()
        # the "identifiable" block needs the truth of exactly the loops that were fitted
        identifiable = identifiable_cells(evidence.seen, occupancy, truth) if occupancy.shape == L.shape else None
        evaluation = evaluate_map(dynmap, truth, thresholds, identifiable=identifiable)
        if identifiable is not None:
            from torchmap.evaluate import evidence_block
            from torchmap.posterior import step_log_odds

            evidence_summary = evidence_block(step_log_odds(dynmap, evidence), evidence.seen, occupancy, truth,
                                                    cells=identifiable, hits=evidence.hits)
    observed = dynmap.observed.cpu()
    candidates = observed & (truth == FREE) if truth is not None else observed
    table1 = table1_free_points(counts_free, counts_occ, cfg.evaluate.table1_targets,
                                candidates=candidates if cfg.evaluate.table1_observed_only else None)
    traces = None
    if table1:
        flat = torch.tensor([p["flat"] for p in table1])
        traces = free_point_traces(L.reshape(L.shape[0], -1)[:, flat], init_a=cfg.prior.init_a, iterations=100)
        a11, a22 = dynmap.a11.reshape(-1).cpu(), dynmap.a22.reshape(-1).cpu()
        for k, p in enumerate(table1):
            p.update(a11=float(a11[p["flat"]]), a22=float(a22[p["flat"]]),
                     a11_independent=float(traces["a11"][-1, k]), a22_independent=float(traces["a22"][-1, k]))
    lap("classify_evaluate")

    # --- write -------------------------------------------------------------------------
    extra_arrays = {"counts_free": counts_free.numpy(), "counts_occ": counts_occ.numpy(), "labels": pred.numpy()}
    if truth is not None:
        extra_arrays["truth_labels"] = truth.numpy()
    # Loop 0's poses before and after the loop closure (Figures 10-11), saved so that
    # `python -m torchmap.plot` can redraw them without re-running anything.
    predicted, smoothed = mapper.poses(loops[0], smooth=False), mapper.poses(loops[0])
    extra_arrays.update(
        pose_predicted_mean=np.asarray(predicted[0]), pose_predicted_cov=np.asarray(predicted[1]),
        pose_smoothed_mean=np.asarray(smoothed[0]), pose_smoothed_cov=np.asarray(smoothed[1]),
    )
    true_xy = None
    if sim_run is not None:
        s0 = loops[0].samples.seq  # sample indices of loop 0 (seq counts samples from 0 in the simulator)
        true_xy = sim_run.truth.poses[s0.astype(np.int64), :2]
        extra_arrays["pose_true_xy"] = np.asarray(true_xy)
    _save_map(out / "map.npz", dynmap, **extra_arrays)
    figures = []
    if cfg.run.figures:
        history_dict, values = _history(dynmap)
        figures = render_all(
            out / "figures", grid=grid, dynmap=dynmap,
            counts_free=counts_free, counts_occ=counts_occ, truth_labels=truth, labels=pred,
            predicted_poses=predicted, smoothed_poses=smoothed,
            true_xy=true_xy, traces=traces, table1=table1, history_values=values,
            history_name=history_dict.get("name", "objective"), world=world, mark=mapper.mark[:2].tolist(),
        )
    lap("write_outputs")
    history_dict, _ = _history(dynmap)
    meta = dynmap.meta
    iterations = {"total": meta.get("iterations"), "converged": meta.get("converged"),
                  "n_observed": meta.get("n_observed"), "T": meta.get("T")}
    extra = {
        "solver": meta.get("solver"), "prior": meta.get("prior"), "grid": grid.to_dict(),
        "reading_counts": reading_counts, "loops_resumed_from_checkpoint": loops_resumed,
        "fit_resumed_from_checkpoint": fit_resumed, "fit_timings": meta.get("timings"),
        "figures": [str(p.relative_to(out)) for p in figures], "n_faked_cells": meta.get("n_faked_cells"),
        "emission": meta.get("emission"), "evidence": evidence.meta, "align": align_stats,
    }
    extra["solver_history"] = dynmap.history  # every monitor and trace the solver kept
    # Is the smoother's pose covariance honest? NEES and ellipse coverage against the truth of a
    # simulated run; the loop-closure NIS also for a recording (no truth needed).
    extra["pose_consistency"] = mapper.consistency(loops, sim_run.truth.poses if sim_run is not None else None)
    lap("pose_consistency")
    if traces is not None:
        extra["table1_traces"] = {k: v.tolist() for k, v in traces.items()}
    timings["total"] = sum(timings.values())
    write_report(out, evaluation=evaluation, timings=timings, config_dict=config_to_dict(cfg), table1=table1,
                 iterations=iterations, history=history_dict, telemetry_counts=telemetry_counts,
                 loop_report=loop_report.summary, extra=extra, evidence=evidence_summary)
    return json.loads((out / "report.json").read_text())


# --------------------------------------------------------------------------------------
# A CARMEN lidar log: windows instead of loops, held-out prediction instead of truth
# --------------------------------------------------------------------------------------
def _carmen_prior(cfg: Config, L: torch.Tensor, grid):
    """``fit_map``'s prior for a lidar map: the configured one, but never the pathwise variance.

    With "auto" / "fft" on a lidar-sized map (tens of thousands of observed cells) the FFT
    prior's pathwise predictive variance (64 posterior samples) costs several times the fit;
    the map's variance layer is then NaN, which no output of this run uses.
    """
    name = _prior_name(cfg)
    if name not in ("auto", "fft"):
        return name
    from torchmap import fftprior
    from torchmap.grf import OUKernel

    n_obs = int((L != 0).any(dim=0).sum())
    if name == "auto" and n_obs <= fftprior.AUTO_DENSE_MAX_CELLS:
        return "dense"
    kernel = OUKernel(lengthscale=cfg.prior.lengthscale, variance=cfg.prior.variance)
    return fftprior.FFTGRFPrior(grid, kernel, 0.0, variance_samples=0)


def _carmen_window_grids(cfg: Config, scans, grid):
    """(T, H, W) log-odds of the windows, one tqdm step per window; stats of build_window_grids."""
    from torchmap.carmen import build_window_grids, lidar_beam_model, step_indices

    e = cfg.sensor
    model = lidar_beam_model(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                             p_free_pass=e.p_free_pass, min_range=e.min_range, max_range=e.max_range)
    i = cfg.input
    try:
        windows, step_info = step_indices(scans, step=i.step, window=i.window, keep_empty=i.keep_empty_windows,
                                          scans_per_step=i.scans_per_step, pass_radius=i.pass_radius,
                                          pass_min_travel=i.pass_min_travel)
    except ValueError as err:  # unusable timestamps for step = "time", or fewer than 2 steps
        raise InputError(str(err)) from None
    if step_info["message"]:
        print(f"torchmap.fit: {step_info['message']}", file=sys.stderr)
    H, W = grid.shape
    L = torch.zeros(len(windows), H, W, dtype=torch.float64)
    hits, passes = torch.zeros_like(L), torch.zeros_like(L)
    observations = torch.zeros(H, W, dtype=torch.int64)
    readings: dict[str, int] = {}
    n_scans, n_beams = [], 0
    for k in _bar(range(len(windows)), len(windows), "per-window grids", cfg.run.progress):
        Lk, st = build_window_grids(scans, [windows[k]], grid, model, beam_step=cfg.input.beam_step,
                                    hit_rule=cfg.sensor.hit_rule)
        L[k], hits[k], passes[k] = Lk[0], st["hits"][0], st["passes"][0]
        observations += st["observations"][0]
        for key, v in st["readings"].items():
            readings[key] = readings.get(key, 0) + v
        n_scans += st["n_scans"]
        n_beams = st["n_beams"]
    from torchmap.evidence import Evidence

    meta = {"source": "carmen", "unit": cfg.input.unit, "step": step_info["description"],
            "step_kind": step_info["kind"], "step_message": step_info["message"],
            "hit_rule": cfg.sensor.hit_rule, "pose_points": "mean"}
    evidence = Evidence(grid, L, hits, passes, meta)
    return evidence, {"n_scans": n_scans, "n_beams": n_beams, "readings": readings, "observations": observations}


def _heldout_markdown(heldout: dict, protocol: dict) -> str:
    lines = [
        "",
        "## Held-out prediction",
        "",
        f"Fitted on windows 0..{protocol['n_train'] - 1} of {protocol['n_windows']}; every later window t is "
        f"predicted from windows < t ({protocol['predictor']} predictor) and scored on its cells with "
        f"|L_t| > {protocol['threshold']:g}; predictions clipped to [{protocol['eps']:g}, 1 - {protocol['eps']:g}].",
        "",
        "| model | AUC | log-loss [nats] | Brier | n |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, h in heldout.items():
        lines.append(f"| {name} | {h['auc']:.4f} | {h['logloss']:.4f} | {h['brier']:.4f} | {h['n']} |")
    return "\n".join(lines) + "\n"


def _read_carmen(i):
    from torchmap.carmen import read_carmen

    return read_carmen(i.path)


def _read_rosbag(i):
    from torchmap.rosbag import read_rosbag

    return read_rosbag(i.path, scan_topic=i.scan_topic, pose_source=i.pose_source, map_frame=i.map_frame,
                       base_frame=i.base_frame, pose_tolerance=i.pose_tolerance, min_scan_interval=i.min_scan_interval)


#: The lidar sources by ``input.source``: each reads the [input] section into
#: (torchmap.carmen.LaserScans, reader counts); everything after that is _run_carmen's.
LIDAR_SOURCES = {"carmen": _read_carmen, "rosbag": _read_rosbag}


def _run_carmen(cfg: Config, *, resume: bool = False) -> dict:
    """The lidar path: read -> windows -> per-window grids -> fit (all windows) -> held-out -> write.

    The map written is fitted on every window; the held-out scores come from separate fits on
    the first ``heldout.train_fraction`` of the windows only (torchmap.heldout), so no
    parameter behind a score has seen the window it predicts. ``--resume`` reuses a fit
    checkpoint of the full map; the window grids take about a second and are always rebuilt.
    """
    from torchmap.carmen import grid_for_scans
    from torchmap.dynmap import ClassThresholds
    from torchmap.evaluate import observation_counts
    from torchmap.heldout import heldout_evaluation, plot_heldout_logloss
    from torchmap.plots import render_all, save_figure
    from torchmap.report import write_report

    out, ckpt, fingerprint, timings, lap = _start_run(cfg)

    try:
        scans, reader_counts = LIDAR_SOURCES[cfg.input.source](cfg.input)
    except ValueError as err:  # a bag without the map frame, ...: bad input, one line
        raise InputError(str(err)) from None
    if scans.n_scans == 0:
        raise InputError(f"no usable scan in {cfg.input.path!r} (reader counts: {reader_counts})")
    grid = grid_for_scans(scans, resolution=cfg.grid.resolution, margin=cfg.grid.margin)
    lap("read_carmen")
    evidence, grid_stats = _carmen_window_grids(cfg, scans, grid)
    L = evidence.log_odds
    lap("window_grids")

    dynmap, fit_resumed = _fit(cfg, grid, evidence, ckpt, fingerprint, resume, prior=_carmen_prior(cfg, L, grid))
    lap("fit")

    heldout = None
    if cfg.heldout.enabled:
        T = L.shape[0]
        n_train = min(T - 1, max(1, int(T * cfg.heldout.train_fraction)))
        f, q = cfg.fit, cfg.prior
        grf_solver = f.solver if f.solver in ("em", "map") else "map"
        grf_kwargs = {"max_iter": f.max_iter or (f.map_max_iter if grf_solver == "map" else None),
                      "tol": f.tol if f.tol >= 0 else (f.map_tol if grf_solver == "map" else None),
                      "prior": _carmen_prior(cfg, L[:n_train], grid)}
        heldout = heldout_evaluation(
            L, grid, n_train=n_train, threshold=cfg.heldout.threshold, eps=cfg.heldout.eps,
            fit_kwargs={"lengthscale": q.lengthscale, "variance": q.variance, "mean_a11": q.mean_a11,
                        "mean_a22": q.mean_a22, "init_a": q.init_a},
            grf_solver=grf_solver, model_kwargs={"grf": grf_kwargs},
            grf_options={"mstep_max_iter": f.em_mstep_max_iter} if grf_solver == "em" else None,
            predictor=cfg.heldout.predictor, progress=cfg.run.progress,
        )
        heldout.pop("maps")
    lap("heldout")

    thresholds = ClassThresholds(**dataclasses.asdict(cfg.classify))
    pred = dynmap.classify(thresholds).cpu()
    counts_free, counts_occ = observation_counts(L)
    _save_map(out / "map.npz", dynmap, counts_free=counts_free.numpy(), counts_occ=counts_occ.numpy(),
              labels=pred.numpy(), observations=grid_stats["observations"].numpy())
    figures = []
    history_dict, values = _history(dynmap)
    if cfg.run.figures:
        figures = render_all(out / "figures", grid=grid, dynmap=dynmap, labels=pred, counts_free=counts_free,
                             counts_occ=counts_occ, history_values=values,
                             history_name=history_dict.get("name", "objective"))
        from matplotlib.figure import Figure

        from torchmap.plots import plot_probability_map

        # Not in render_all: the simulated run's figures follow the paper, which has no stationary map.
        fig = Figure(figsize=(6.0, 4.5))
        plot_probability_map(fig.add_subplot(1, 1, 1), dynmap.stationary().cpu(), grid, hide=~dynmap.observed.cpu(),
                             label="P(occupied)", title="stationary occupancy (eq 6), observed space")
        figures.append(save_figure(fig, out / "figures" / "stationary_occupancy.png"))
        if heldout is not None:
            fig = Figure(figsize=(6.0, 3.5))
            plot_heldout_logloss(fig.add_subplot(1, 1, 1), heldout["per_window"], title="held-out log-loss per window")
            figures.append(save_figure(fig, out / "figures" / "heldout_logloss.png"))
    lap("write_outputs")

    meta = dynmap.meta
    iterations = {"total": meta.get("iterations"), "converged": meta.get("converged"),
                  "n_observed": meta.get("n_observed"), "T": meta.get("T")}
    extra = {
        "solver": meta.get("solver"), "prior": meta.get("prior"), "grid": grid.to_dict(),
        "reading_counts": grid_stats["readings"], "scans_per_window": grid_stats["n_scans"],
        "beams_per_scan": grid_stats["n_beams"], "fit_resumed_from_checkpoint": fit_resumed,
        "fit_timings": meta.get("timings"), "figures": [str(p.relative_to(out)) for p in figures],
        "solver_history": dynmap.history, "emission": meta.get("emission"), "evidence": evidence.meta,
    }
    if heldout is not None:
        extra["heldout_per_window"] = heldout["per_window"]
        extra["heldout_protocol"] = heldout["protocol"]
        extra["heldout_fit_seconds"] = heldout["fit_seconds"]
    timings["total"] = sum(timings.values())
    write_report(out, evaluation={}, timings=timings, config_dict=config_to_dict(cfg), table1=[],
                 iterations=iterations, history=history_dict, extra=extra)
    # The report writer knows the simulated run's blocks; the reader counts and the held-out
    # scores are this path's own top-level entries, and the held-out table ends report.md.
    report = json.loads((out / "report.json").read_text())
    report["carmen_counts"] = reader_counts
    if heldout is not None:
        report["heldout"] = heldout["heldout"]
        atomic_write_text(out / "report.md", (out / "report.md").read_text()
                          + _heldout_markdown(heldout["heldout"], heldout["protocol"]))
    atomic_write_json(out / "report.json", report)
    return report


class _OutputGuard:
    """What the output folder held before a run, so that a run that fails on its input removes
    exactly what it created: the folder if the run made it, else its new config.toml (an old
    one gets its content back) and a checkpoint folder the run made; nothing else is touched."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)
        self.root = None  # the topmost folder on the path that does not exist yet
        for q in (self.out.absolute(), *self.out.absolute().parents):
            if os.path.lexists(q):
                break
            self.root = q
        self.had_ckpt = (self.out / "checkpoint").exists()
        cfg_path = self.out / "config.toml"
        self.config = cfg_path.read_bytes() if self.root is None and cfg_path.is_file() else None

    def undo(self) -> None:
        import shutil

        if self.root is not None:
            shutil.rmtree(self.root, ignore_errors=True)
            return
        cfg_path = self.out / "config.toml"
        if self.config is not None:
            atomic_write_bytes(cfg_path, self.config)
        elif cfg_path.is_file():
            cfg_path.unlink()
        if not self.had_ckpt:
            shutil.rmtree(self.out / "checkpoint", ignore_errors=True)


def _resume_notice(out: str) -> None:
    """--resume on a folder without a checkpoint: one line, and the run starts from scratch."""
    ckpt = Path(out) / "checkpoint"
    why = "does not exist" if not ckpt.is_dir() else "is empty" if not any(ckpt.iterdir()) else None
    if why:
        print(f"torchmap.fit: --resume: {str(ckpt)!r} {why}; starting from scratch", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.fit`` and ``torchmap-fit``; returns the exit status
    (0; 2 on a bad config, input or output folder, with one line and nothing left half-written;
    130 on Ctrl-C, with the command that resumes)."""
    import shlex

    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    try:
        cfg = _resolve_config(args)
    except ConfigError as err:
        print(f"torchmap.fit: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchmap.fit: interrupted before any work", file=sys.stderr)
        return 130
    if args.resume:
        _resume_notice(cfg.run.out)
    guard = _OutputGuard(cfg.run.out)
    try:
        report = run(cfg, resume=args.resume)
    except (ConfigError, InputError) as err:
        guard.undo()
        kind = "config error" if isinstance(err, ConfigError) else "input error"
        print(f"torchmap.fit: {kind}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = argv if args.resume else [*argv, "--resume"]
        print(f"torchmap.fit: interrupted; checkpoints are in {str(Path(cfg.run.out) / 'checkpoint')!r}; continue "
              f"with the same --out and config: {shlex.join(['python', '-m', 'torchmap.fit', *again])}", file=sys.stderr)
        return 130
    block = report.get("observed")
    if report.get("heldout"):
        h = report["heldout"]
        print("held-out log-loss: " + ", ".join(f"{m} {v['logloss']:.4f}" for m, v in h.items())
              + f"; outputs in {cfg.run.out}")
    elif block:
        print(f"observed accuracy {100 * block['accuracy']:.1f} % over {block['cells']} cells; "
              f"all cells {100 * report['all']['accuracy']:.1f} %; outputs in {cfg.run.out}")
    else:
        print(f"outputs in {cfg.run.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
