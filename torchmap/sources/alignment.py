"""Map-based pose alignment rounds: the robot sources' refinement of the fit (torchmap.poses.align).

Fit, align every loop's poses to the map the other loops predict, rebuild the evidence at the
aligned poses and refit (warm-started), once per entry of ``align.range_sd``. The pipeline
calls :class:`AlignRounds` in place of its single fit when the source gives one
(:attr:`torchmap.sources.base.SourceRun.refine`).
"""

from __future__ import annotations

import io
from typing import Callable

import numpy as np
import torch

from torchmap.inference.forward_sweeps import ForwardSweeps
from torchmap.io import atomic_write_bytes
from torchmap.model.evidence import Evidence
from torchmap.model.posterior import step_posteriors
from torchmap.poses.align import align_loops, remove_mean_correction
from torchmap.sources.base import Refined, RunContext

__all__ = ["AlignRounds"]


def _pose_error(poses, loops, truth_poses) -> dict:
    """Median and 90th percentile of the position error of trajectories against the simulator's truth."""
    err = torch.cat([(p[:, :2] - torch.as_tensor(np.asarray(truth_poses)[loop.samples.seq.astype(np.int64), :2])).norm(dim=1)
                     for p, loop in zip(poses, loops)])
    return {"median": float(err.median()), "p90": float(torch.quantile(err, 0.9))}


class AlignRounds:
    """The alignment rounds of one run (a :class:`~torchmap.sources.base.Refinement`).

    Each round's aligned poses are checkpointed (``align_round{r}.pt``, each round's fit
    ``fit_state_round{r}.pt``); ``--resume`` starts after the last finished round and resumes
    the final fit from its own checkpoint (``fit_state.pt``).

    Args:
        mapper: the run's :class:`~torchmap.sources.robot.LoopMapper` (its smoothed loops are
            the first round's poses and the anchor)
        loops: the T loops the evidence was built from, in step order
        truth_poses: (N, 3) the simulator's true poses (position errors before / after each
            round in the stats), or None
    """

    def __init__(self, mapper, loops, truth_poses=None) -> None:
        self.mapper, self.loops, self.truth_poses = mapper, loops, truth_poses

    def __call__(self, ctx: RunContext, evidence, fit: Callable[..., tuple]) -> Refined:
        """Run every round and the final fit.

        Args:
            ctx: the run (config, checkpoint folder, fingerprint, resume, stage clock)
            evidence: the per-loop evidence at the smoothed poses (T, H, W)
            fit: the pipeline's fit, ``fit(evidence, *, state_name, warm, max_iter, label)``
        Returns:
            Refined(evidence at the last round's poses, the final map, whether the final fit
            resumed, one stats dict per round)
        """
        cfg, ckpt, fingerprint, lap = ctx.cfg, ctx.ckpt, ctx.fingerprint, ctx.lap
        mapper, loops, truth_poses = self.mapper, self.loops, self.truth_poses
        grid = evidence.grid
        a = cfg.align
        poses = [mapper.poses(loop)[0] for loop in loops]
        stats = []
        dynmap = None
        # emission.model = "forward": mean-field sweeps over the rays at each round's poses,
        # their beliefs and parameters carried from round to round.
        sweeps = ForwardSweeps.from_config(cfg.emission, grid) if cfg.emission.model == "forward" else None
        rays = mapper.rays(loops) if sweeps is not None else None

        def refit(ev, inner_max_iter=None, **kw):
            """(map, the evidence it was fitted on, resumed); ``inner_max_iter`` caps the sweeps'
            fits before the last (the forward model only)."""
            if sweeps is None:
                dm, resumed = fit(ev, **kw)
                return dm, ev, resumed
            return sweeps(fit, ev, rays, inner_max_iter=inner_max_iter, **kw)

        def rebuild(r):
            parts = [mapper.evidence(loop, seed=cfg.run.seed * 100003 + t, poses=p) for t, (loop, p) in enumerate(zip(loops, poses))]
            return Evidence.stack(grid, [e.log_odds for e in parts], [e.hits for e in parts], [e.passes for e in parts],
                                  dict(evidence.meta, aligned_rounds=r + 1, pose_points=a.pose_points))

        first = 0
        if ctx.resume:
            for r in range(len(a.range_sd) - 1, -1, -1):
                path = ckpt / f"align_round{r}.pt"
                if path.is_file():
                    saved = torch.load(path, weights_only=True)
                    if saved.get("fingerprint") == fingerprint and len(saved["poses"]) == len(loops):
                        poses, stats, first = list(saved["poses"]), list(saved["stats"]), r + 1
                        evidence = rebuild(r)
                        if sweeps is not None:
                            rays = mapper.rays(loops, poses)
                            sweeps.restore(saved["forward"])
                        break
        for r, range_sd in enumerate(a.range_sd):
            if r < first:
                continue
            # a round's map is read for its logits and rho only: no predictive variance
            dynmap, fitted, _ = refit(evidence, state_name=f"fit_state_round{r}.pt", warm=dynmap,
                                      max_iter=a.fit_max_iter, label=f"alignment round {r + 1}/{len(a.range_sd)} fit",
                                      predict_variance=False)
            lap(f"fit_round{r}")
            occupancy = step_posteriors(dynmap, fitted, "leave_one_out")
            known = fitted.observed.to(torch.float64)
            tracks = [mapper.track(loop, init) for loop, init in zip(loops, poses)]
            poses, st = align_loops(tracks, occupancy, known, grid, mapper.layout.beam_angles, mapper.layout.mounts,
                                    motion_noise=mapper.kw["motion_noise"], wheel_base=cfg.robot.wheel_base,
                                    mark_offset=mapper.kw["mark_offset"], offset_frame=cfg.pose.offset_frame,
                                    range_sd=range_sd, outlier=a.outlier, max_iter=a.max_iter,
                                    anchor_sd=a.anchor_sd if a.anchor_sd > 0 else None)
            if a.gauge == "mean":
                poses = remove_mean_correction(poses, [mapper.poses(loop)[0] for loop in loops])
            if truth_poses is not None:
                st["position_error_before"] = _pose_error([t.init for t in tracks], loops, truth_poses)
                st["position_error_after"] = _pose_error(poses, loops, truth_poses)
            stats.append(st)
            buf = io.BytesIO()
            torch.save({"fingerprint": fingerprint, "poses": poses, "stats": stats,
                        "forward": None if sweeps is None else sweeps.checkpoint()}, buf)
            atomic_write_bytes(ckpt / f"align_round{r}.pt", buf.getvalue())
            lap(f"align_round{r}")
            evidence = rebuild(r)
            rays = mapper.rays(loops, poses) if sweeps is not None else None
            lap(f"evidence_round{r}")
        # the final fit; with the forward model its sweeps before the last are fitted as the
        # rounds' fits are (align.fit_max_iter): their maps give the next sweep's beliefs only
        dynmap, fitted, resumed = refit(evidence, warm=dynmap, inner_max_iter=a.fit_max_iter)
        return Refined(evidence=fitted, dynmap=dynmap, resumed=resumed, stats=stats)
