"""A robot's loops -> poses -> per-loop evidence: the half the sim and telemetry sources share.

The robot (simulated or recorded) sends samples (torchmap.readers.samples); :func:`split_loops` cuts
them at the marks into loops, and :class:`LoopMapper` turns each loop into poses (the unscented
loop-closure smoother, torchmap.poses.smoother, with the mark observations of
torchmap.poses.markmodel) and those into one step of evidence (torchmap.sensing.step_evidence). :func:`loops_run` assembles the
:class:`~torchmap.sources.base.SourceRun`: the per-loop evidence (checkpointed every few loops
for ``--resume``), loop 0's poses for Figures 10-11, the map-based pose alignment as the fit's
refinement (torchmap.sources.alignment) and the pose-consistency diagnostic.
"""

from __future__ import annotations

import json
import math

import numpy as np
import torch

from torchmap.config import Config, ConfigError
from torchmap.io import atomic_savez
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.poses.align import LoopTrack
from torchmap.poses.consistency import closure_nis, closure_summary, loop_consistency, pooled_consistency
from torchmap.poses.follower import (
    fit_follower,
    follower_windows,
    mark_check,
    mark_population,
    quantisation_variance,
    track_step_noise,
    window_steps,
)
from torchmap.poses.markmodel import loop_mark_observations
from torchmap.poses.motion import wrap_angle
from torchmap.poses.smoother import predict_loop, smooth_loop_full, smooth_loops
from torchmap.readers.loops import split_loops as split_at_marks
from torchmap.sensing.beam import READING_KEYS, BeamModel, ScanLayout
from torchmap.sensing.forward_model import loop_rays
from torchmap.sensing.irsensor import SharpIR, adc_u16_to_volts
from torchmap.sensing.step_evidence import loop_evidence
from torchmap.sources.alignment import AlignRounds
from torchmap.sources.base import LoopPoses, RunContext, SourceRun, Truth, progress

__all__ = ["LoopMapper", "mark_geometry", "grid_for", "split_loops", "per_loop_grids", "loops_run"]

_CHECKPOINT_LOOPS_EVERY = 10  # per-loop grids checkpointed every this many loops
# Fewer detections leave the follower's gains, and with them the offset at the mark, to a
# handful of commands: with 2-3 loops on the paper world the fit's heading offset reads
# 0.02-0.16 rad with standard errors as large. The fixed spreads are used instead.
_MIN_FOLLOWER_LOOPS = 10


def mark_geometry(cfg: Config, world=None) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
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


def grid_for(cfg: Config, world=None):
    """The run's Grid: the world's own (``grid.from_world``, a simulated run) or the [grid] section's."""
    if cfg.grid.from_world and world is not None and world.grid is not None:
        return world.grid
    return Grid(origin=cfg.grid.origin, resolution=cfg.grid.resolution, shape=cfg.grid.shape)


class LoopMapper:
    """Smoothed poses and the log-odds grid of one loop, with the config's parameters."""

    truth_poses = None  # (N, 3) the simulator's true poses when mapping with pose.oracle_poses

    def __init__(self, cfg: Config, grid, world=None):
        e, p = cfg.sensor, cfg.pose
        self.cfg, self.grid = cfg, grid
        self.model = BeamModel(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                               p_free_pass=e.p_free_pass, min_range=e.min_range, max_range=e.max_range)
        self.layout = ScanLayout.ir_pair(angle=math.radians(cfg.robot.ir_angle_deg), offset=cfg.robot.ir_offset)
        self.sharp = SharpIR(coef=e.sharp_coef, power=e.sharp_power)
        f64 = torch.float64
        mark, offset = mark_geometry(cfg, world)
        self.mark = torch.tensor(mark, dtype=f64)
        self.kw = dict(motion_noise=torch.diag(torch.tensor(p.motion_noise, dtype=f64)),
                       mark_noise=torch.diag(torch.tensor(p.mark_noise, dtype=f64)),
                       wheel_base=cfg.robot.wheel_base, mark_offset=torch.tensor(offset, dtype=f64),
                       alpha=p.alpha, beta=p.beta, kappa=p.kappa, offset_frame=p.offset_frame)
        self.pose_points = int(p.pose_points) if p.pose_points.isdigit() else p.pose_points

    def ranges(self, loop) -> torch.Tensor:
        """(K+1, S) distances [cm] from the loop's raw read_u16 values through the calibration."""
        volts = adc_u16_to_volts(loop.readings, vref=self.cfg.sensor.adc_vref, bits=self.cfg.sensor.adc_bits)
        with np.errstate(divide="ignore"):
            return torch.as_tensor(self.sharp.distance(volts), dtype=torch.float64)

    def prepare(self, loops) -> None:
        """Fit the line follower to the commands before every detection (torchmap.poses.follower).

        Call once with all loops before any pose is computed. With ``pose.mark_spread =
        "estimate"`` (detection model) the mark observations then take the detections' mean
        (cross-track, heading) offset and covariance from the fit; a component the commands
        do not determine keeps ``pose.mark_cross_sd`` / ``pose.mark_heading_sd`` and no
        offset. With ``"fixed"`` the fit is made only for the report's mark check. A fit that
        cannot be made (fewer than 10 loops, loops shorter than three steps, degenerate
        commands) leaves the fixed values, and says why in :attr:`follower_report`.
        """
        p = self.cfg.pose
        self.mark_states = {}  # detection seq -> (mean (2,), cov (2, 2)) of (cross-track, heading)
        self.follower = None
        self.follower_report = {"mark_spread": p.mark_spread}
        self.__dict__.pop("_smoothed", None)
        if p.mark_model != "detection":
            self.follower_report["note"] = "pose.mark_model is not \"detection\": no follower fit"
            return
        if len(loops) < _MIN_FOLLOWER_LOOPS:
            self.follower_report["error"] = (f"no follower fit: {len(loops)} loops, at least "
                                             f"{_MIN_FOLLOWER_LOOPS} needed to fit the follower's gains")
            return
        try:
            controls, dts = [lp.controls for lp in loops], [lp.dt for lp in loops]
            n = window_steps(controls, dts, p.follower_window)
            u, d = follower_windows(controls, dts, n)
            meta = loops[0].samples.meta or {}
            fit = fit_follower(u, d, wheel_base=self.cfg.robot.wheel_base,
                               step_noise=track_step_noise(self.kw["motion_noise"], float(self.mark[2])),
                               command_var_floor=quantisation_variance(meta.get("vscale"), self.cfg.robot.wheel_base))
        except (ValueError, torch.linalg.LinAlgError) as err:  # LinAlgError: degenerate commands
            self.follower_report["error"] = f"no follower fit: {err}"
            return
        # The observed point's cross-track error: the wheel axis's (world-frame offset), or the
        # sensors' point ahead of it by the body-frame offset (e + o_x psi).
        lift = torch.eye(2, dtype=torch.float64)
        if p.offset_frame == "body":
            lift[0, 1] = float(self.kw["mark_offset"][0])
        means = fit.state_mean @ lift.T
        covs = lift @ fit.state_cov @ lift.T
        pop = mark_population(means, covs, lift @ fit.offset_cov @ lift.T)
        mean = torch.tensor(pop["mean"], dtype=torch.float64)
        cov = torch.tensor(pop["cov"], dtype=torch.float64)
        fixed = torch.tensor([p.mark_cross_sd, p.mark_heading_sd], dtype=torch.float64) ** 2
        for i, ok in enumerate(pop["identified"]):
            if not ok:
                mean[i] = 0.0
                cov[i, :] = 0.0
                cov[:, i] = 0.0
                cov[i, i] = fixed[i]
        self.follower, self.follower_lift = fit, lift
        self.follower_states = {int(lp.end_seq): (means[t], covs[t]) for t, lp in enumerate(loops)}
        self.follower_report.update(fit=fit.to_dict(), window=p.follower_window, population=pop,
                                    estimate={"offset": mean.tolist(), "cov": cov.tolist(),
                                              "cross_sd": float(cov[0, 0].sqrt()), "heading_sd": float(cov[1, 1].sqrt()),
                                              "correlation": float(cov[0, 1] / (cov[0, 0] * cov[1, 1]).sqrt())
                                              if float(cov[0, 0] * cov[1, 1]) > 0 else 0.0})
        if p.mark_spread == "estimate":
            self.mark_states = {seq: (mean, cov) for seq in self.follower_states}
            self.mark_states[None] = (mean, cov)  # detections without a window of their own

    def mark_state(self, seq: int):
        """(mean (2,), cov (2, 2)) of (cross-track, heading) at the detection ``seq`` the mark
        model uses, or None for ``pose.mark_cross_sd`` / ``pose.mark_heading_sd``."""
        states = self.__dict__.get("mark_states")
        if states is None:
            if self.cfg.pose.mark_spread == "estimate" and self.cfg.pose.mark_model == "detection":
                raise RuntimeError("LoopMapper.prepare(loops) must run before poses with "
                                   "pose.mark_spread = \"estimate\"")
            return None
        return states.get(int(seq), states.get(None))

    def observations(self, loop):
        """The loop's two mark observations under ``pose.mark_model`` (torchmap.poses.markmodel)."""
        p = self.cfg.pose
        return loop_mark_observations(self.mark, loop.controls, loop.dt, model=p.mark_model,
                                      mark_noise=self.kw["mark_noise"], cross_sd=p.mark_cross_sd,
                                      heading_sd=p.mark_heading_sd,
                                      placed_start=p.mark_start_placed and loop.start_seq == 0,
                                      start_state=self.mark_state(loop.start_seq),
                                      end_state=self.mark_state(loop.end_seq))

    def poses(self, loop, smooth: bool = True, full: bool = False):
        """(mean (K+1, 3), cov (K+1, 3, 3)) of the loop; ``full``: the SmoothedLoop and the end observation."""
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

    def smooth(self, loops) -> None:
        """Smooth every loop not yet smoothed, all at once (torchmap.poses.smoother.smooth_loops),
        into the cache :meth:`poses` reads; the same numbers as one loop at a time up to round-off."""
        cache = self.__dict__.setdefault("_smoothed", {})
        todo = [lp for lp in loops if (lp.start_seq, lp.end_seq) not in cache]
        if not todo:
            return
        obs = [self.observations(lp) for lp in todo]
        kw = dict(self.kw, mark_noise=torch.stack([o.end_noise for o in obs]),
                  start_noise=torch.stack([o.start_noise for o in obs]))
        smoothed = smooth_loops([torch.as_tensor(lp.controls, dtype=torch.float64) for lp in todo],
                                [torch.as_tensor(lp.dt, dtype=torch.float64) for lp in todo],
                                [o.z_start for o in obs], [o.z_end for o in obs], **kw)
        for lp, res in zip(todo, smoothed):
            cache[(lp.start_seq, lp.end_seq)] = res

    def consistency(self, loops, truth_poses=None) -> dict:
        """Is the pose covariance honest? (torchmap.poses.consistency; JSON-ready)

        Args:
            loops: the loops to smooth again (about 0.1 s each)
            truth_poses: (N, 3) true pose per sample (a simulated run's ``truth.poses``,
                indexed by ``seq``), or None for a real robot

        Returns:
            ``{"mark_model", "closure": loop-closure NIS and innovations, "follower",
            "mark_check"}`` (:meth:`mark_report`; :meth:`prepare` is run on ``loops`` if it
            was not) plus, with the truth, ``"pooled"`` (NEES, ellipse coverage, median
            position error over every step) and ``"per_loop"`` lists.
        """
        if "mark_states" not in self.__dict__:
            self.prepare(loops)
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
        out.update(self.mark_report())
        if per_loop:
            out.update(pooled_consistency(per_loop))
        return out

    def mark_report(self) -> dict:
        """The follower fit and the mark check (torchmap.poses.follower.mark_check; no truth needed).

        Returns:
            ``{"follower": fit, population and the estimate, "mark_check": the mark model's
            NEES at the end detections the follower was fitted to, with the truth replaced by
            the commands' posterior}``; without a fit only ``"follower"`` with the reason.
        """
        report = dict(self.__dict__.get("follower_report") or {"note": "LoopMapper.prepare was not run"})
        states = self.__dict__.get("follower_states")
        if self.__dict__.get("follower") is None or not states:
            return {"follower": report}
        p = self.cfg.pose
        fixed = (torch.zeros(2, dtype=torch.float64),
                 torch.diag(torch.tensor([p.mark_cross_sd, p.mark_heading_sd], dtype=torch.float64) ** 2))
        seqs = list(states)  # the fit's detections, in its order
        used = [self.mark_state(seq) or fixed for seq in seqs]
        try:
            check = mark_check(torch.stack([states[q][0] for q in seqs]), torch.stack([states[q][1] for q in seqs]),
                               torch.stack([u[0] for u in used]), torch.stack([u[1] for u in used]),
                               components=report["population"]["identified"], fit=self.follower,
                               transform=self.follower_lift)
        except ValueError as err:  # a zero spread in the mark model: nothing to normalise by
            check = {"error": str(err)}
        check["mark_spread"] = p.mark_spread
        return {"follower": report, "mark_check": check}

    def track(self, loop, init: torch.Tensor):
        """The loop as torchmap.poses.align needs it, starting from the trajectory ``init`` (K+1, 3),
        anchored (over all loops) at its smoothed trajectory."""
        obs = self.observations(loop)
        ranges = self.ranges(loop)
        if not self.cfg.sensor.use_closing_sample:
            ranges = ranges[:-1]
        return LoopTrack(controls=torch.as_tensor(loop.controls, dtype=torch.float64),
                         dt=torch.as_tensor(loop.dt, dtype=torch.float64), init=init, z_start=obs.z_start,
                         z_end=obs.z_end, start_cov=obs.start_noise, end_cov=obs.end_noise, ranges=ranges,
                         hit=self.model.readings(ranges).hit, anchor=self.poses(loop)[0])

    def _beam_poses(self, loop, poses: torch.Tensor | None):
        """(mean (K, 3), cov (K, 3, 3) or None, pose point set, ranges (K, 2)) of the loop's readings:
        its smoothed poses, or ``poses`` taken as exact, or the truth with ``pose.oracle_poses``."""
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
        return mean, cov, pose_points, ranges

    def evidence(self, loop, seed: int, poses: torch.Tensor | None = None):
        """The loop's LoopEvidence (hits, passes, the paper's log-odds) at its smoothed poses,
        or at ``poses`` (K+1, 3) taken as exact (map-aligned poses, ``align.pose_points``)."""
        mean, cov, pose_points, ranges = self._beam_poses(loop, poses)
        gen = torch.Generator().manual_seed(seed)  # only used by a sampled pose point set
        return loop_evidence(self.grid, mean, cov, ranges, self.layout.beam_angles, self.layout.mounts, self.model,
                             pose_points=pose_points, hit_rule=self.cfg.sensor.hit_rule, generator=gen,
                             pass_margin=self.cfg.sensor.pass_margin)

    def rays(self, loops, poses=None):
        """The forward beam model's rays of every loop (step t = loop t), at the mean poses
        :meth:`evidence` uses (the smoothed ones, or ``poses[t]`` (K+1, 3) per loop), each with
        the smoother's pose covariance projected on its direction (the model learns how much
        of it is left after an alignment; none with the simulator's true poses).

        Returns:
            torchmap.sensing.forward_model.Rays
        """
        means, covs, ranges, steps = [], [], [], []
        for t, loop in enumerate(loops):
            mean, _, _, rng = self._beam_poses(loop, None if poses is None else poses[t])
            cov = self.poses(loop)[1][: mean.shape[0]]
            if self.truth_poses is not None:
                cov = torch.zeros_like(cov)
            means.append(mean)
            covs.append(cov)
            ranges.append(rng)
            steps.append(torch.full((mean.shape[0],), t, dtype=torch.int64))
        return loop_rays(self.grid, torch.cat(means), torch.cat(ranges), self.layout.beam_angles, self.layout.mounts,
                         self.model, torch.cat(steps), pose_cov=torch.cat(covs))


def split_loops(cfg: Config, samples):
    """(loops, report) of ``loops.split_loops``, at most ``run.loops`` loops kept."""
    loops, loop_report = split_at_marks(samples)
    if len(loops) > cfg.run.loops:
        loops = loops[: cfg.run.loops]
    return loops, loop_report


def per_loop_grids(ctx: RunContext, grid, loops, mapper: LoopMapper, truth_poses=None):
    """The run's Evidence (per-loop hits, passes and log-odds) and summed reading counts,
    resuming from a partial checkpoint (``ctx.ckpt / "grids.npz"``).

    Args:
        ctx: the run (config, checkpoint folder, fingerprint, resume)
        grid: the Grid (H, W)
        loops: the T loops, one step each
        mapper: the run's LoopMapper (its smoothed loops are kept for the later stages)
        truth_poses: (N, 3) the simulator's true poses, used with ``pose.oracle_poses``
    Returns:
        (Evidence (T, H, W), reading counts {readings, valid, hits, no_return, ...}, number of
        loops taken from the checkpoint)
    """
    cfg = ctx.cfg
    path = ctx.ckpt / "grids.npz"
    T = len(loops)
    H, W = grid.shape
    arrays = {name: np.zeros((T, H, W), dtype=np.float64) for name in ("log_odds", "hits", "passes")}
    counts: dict[str, int] = {}
    done = 0
    if ctx.resume and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) == ctx.fingerprint and z["log_odds"].shape[1:] == (H, W) and "hits" in z:
                done = min(int(z["done"]), T)
                for name, a in arrays.items():
                    a[:done] = z[name][:done]
                counts = json.loads(str(z["counts"]))
    mapper.truth_poses = truth_poses if cfg.pose.oracle_poses else None
    for t in progress(range(done, T), T - done, "per-loop grids", cfg.run.progress):
        ev = mapper.evidence(loops[t], seed=cfg.run.seed * 100003 + t)
        arrays["log_odds"][t], arrays["hits"][t], arrays["passes"][t] = ev.log_odds.numpy(), ev.hits.numpy(), ev.passes.numpy()
        for k in READING_KEYS:
            counts[k] = counts.get(k, 0) + int(ev.stats.get(k, 0))
        if (t + 1) % _CHECKPOINT_LOOPS_EVERY == 0 or t + 1 == T:
            # zlib level 1: the growing checkpoint is rewritten every 10 loops (level 6 took 1 s of the run)
            atomic_savez(path, compresslevel=1, **{k: a[: t + 1] for k, a in arrays.items()}, done=np.int64(t + 1),
                         fingerprint=np.array(ctx.fingerprint), counts=np.array(json.dumps(counts)))
    meta = {"source": cfg.input.source, "unit": cfg.input.unit, "step": "loop", "hit_rule": cfg.sensor.hit_rule,
            "pose_points": cfg.pose.pose_points}
    evidence = Evidence(grid, torch.from_numpy(arrays["log_odds"]), torch.from_numpy(arrays["hits"]),
                        torch.from_numpy(arrays["passes"]), meta)
    return evidence, counts, done


def loops_run(ctx: RunContext, grid, loops, loop_report, *, world=None, truth=None, report: dict | None = None) -> SourceRun:
    """The SourceRun of a robot's loops (stage "poses_and_grids").

    Args:
        ctx: the run
        grid: the Grid
        loops: at least two loops (torchmap.readers.loops.Loop), one step each
        loop_report: the splitter's report (its ``summary`` goes to report.json "loop_report"), or
            None (loops cut elsewhere, e.g. by the live command's LoopStream)
        world: the simulated world, or None for a recording
        truth: the simulator's SimTruth, or None
        report: the source's own top-level report entries (a recording's "telemetry_counts")
    Returns:
        the SourceRun: per-loop evidence, loop 0's poses, the alignment rounds as refinement
        (unless ``align.range_sd`` is empty or ``pose.oracle_poses``), the pose consistency as
        a diagnostic, and the truth of a simulated run.
    """
    cfg = ctx.cfg
    truth_poses = None if truth is None else truth.poses
    mapper = LoopMapper(cfg, grid, world)  # one mapper: every stage reads its smoothed loops
    mapper.prepare(loops)  # the follower's state at the mark, from the commands before it
    mapper.smooth(loops)  # every loop's smoothed poses, in one batch
    evidence, reading_counts, loops_resumed = per_loop_grids(ctx, grid, loops, mapper, truth_poses)
    ctx.lap("poses_and_grids")

    refine = None
    if cfg.align.range_sd and not cfg.pose.oracle_poses:
        refine = AlignRounds(mapper, loops, truth_poses)
    # Loop 0's poses before and after the loop closure (Figures 10-11), saved in map.npz so that
    # `python -m torchmap.plot` can redraw them without re-running anything.
    true_xy = None
    if truth is not None:
        s0 = loops[0].samples.seq  # sample indices of loop 0 (seq counts samples from 0 in the simulator)
        true_xy = truth.poses[s0.astype(np.int64), :2]
    poses = LoopPoses(predicted=mapper.poses(loops[0], smooth=False), smoothed=mapper.poses(loops[0]),
                      true_xy=true_xy, mark=mapper.mark[:2].tolist())
    sim_truth = None
    if truth is not None:
        sim_truth = Truth(labels=truth.labels(grid).cpu(), occupancy=truth.occupancy(grid).cpu(), poses=truth.poses,
                          world=world)
    return SourceRun(
        evidence=evidence,
        report={**(report or {}), **({} if loop_report is None else {"loop_report": loop_report.summary})},
        extra={"reading_counts": reading_counts, "loops_resumed_from_checkpoint": loops_resumed},
        truth=sim_truth,
        poses=poses,
        refine=refine,
        # Is the smoother's pose covariance honest? NEES and ellipse coverage against the truth of
        # a simulated run; the loop-closure NIS also for a recording (no truth needed).
        diagnostics={"pose_consistency": lambda: mapper.consistency(loops, truth_poses)},
        paper=True,
        rays=mapper.rays(loops) if cfg.emission.model == "forward" and refine is None else None,
    )
