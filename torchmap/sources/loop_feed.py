"""A robot's loops into the online mapper, one at a time: poses, alignment, evidence, filter, refit.

The batch robot sources (torchmap.sources.robot) see every loop before any pose is computed;
a live map gets them as the marks close them (torchmap.readers.loop_stream). For each new loop
:class:`LoopFeed`:

1. fits the line follower to the commands of the loops so far (:meth:`LoopMapper.prepare`; the
   fixed mark spreads until there are 10 loops, then refitted at 20, 40, 80, ... loops, each fit
   costing about a second) and smooths the new loop with
   the unscented loop-closure smoother, closed at its two marks;
2. once a map exists, aligns the new loop's trajectory to the occupancy the mapper predicts
   for it (:meth:`OnlineMapper.predict_next`: the map of the loops before, one transition
   ahead), coarse to fine over ``align.range_sd`` as the batch rounds do (at most
   ``align.live_max_iter`` LBFGS iterations a round), anchored at the
   smoother's trajectory (``align.anchor_sd`` when set). With ``align.gauge = "mean"`` the batch
   rounds' gauge is applied causally: the mean correction over the loops aligned so far (at each
   fraction of the loop) is the drift the loops share with the map, and is removed from the new
   loop. Without it each loop follows the map of the loops before and they drift together
   (docs/results.md "Live map");
3. builds the loop's evidence at those poses (:meth:`LoopMapper.evidence`), scores the
   mapper's one-step prediction of it on its confident cells (a held-out score: the loop was
   not used yet) and feeds it to the :class:`~torchmap.inference.online.OnlineMapper`
   (filter, and a warm refit on the schedule).

The emission is the per-cell counts ("learned", the live command's default), the paper's
log-odds, or the forward beam model ("forward"): its messages for the new loop from the map's
prediction of it and then from the loop's filtered state, and at :meth:`LoopFeed.finish` once
more for every loop from the final map, as the batch sweeps compute them.
"""

from __future__ import annotations

import math
import time

import torch

from torchmap.config import Config
from torchmap.evaluation.scores import log_loss
from torchmap.inference.online import OnlineMapper
from torchmap.pipeline.components import fit_components
from torchmap.inference.fit import fit_map
from torchmap.inference.forward_sweeps import ForwardSweeps
from torchmap.model.posterior import step_posteriors
from torchmap.poses.align import align_loops, remove_mean_correction
from torchmap.sensing.beam import READING_KEYS
from torchmap.sensing.forward_model import ray_messages, update_parameters
from torchmap.sources.robot import LoopMapper

__all__ = ["LoopFeed", "LIVE_EMISSIONS", "format_step"]

#: The follower is first fitted at this many loops (LoopMapper.prepare's minimum), then at twice as many, ...
FOLLOWER_FIRST = 10
#: The emission models a live map fits: the per-cell counts ("learned"), the inverse sensor
#: model ("paper") and the forward beam model ("forward", one mean-field pass per loop).
LIVE_EMISSIONS = ("forward", "learned", "paper")


def _power_of_two(k: int) -> bool:
    return k > 0 and k & (k - 1) == 0


class LoopFeed:
    """Loops in, an up-to-date dynamic map out.

    Args:
        cfg: a resolved config (``[pose]``, ``[sensor]``, ``[robot]``, ``[align]``, ``[prior]``, ``[fit]``)
        grid: the Grid of the map
        world: the simulated World (the mark geometry), or None for a robot's recording
        emission: the fit_map emission name, one of :data:`LIVE_EMISSIONS` (the config's
            ``emission.model`` when that is one of them, else "learned")
        align: align each new loop to the map (``align.range_sd`` non-empty and no oracle poses;
            None: when those hold), with the causal gauge (step 2 of the module docstring)
        every: refit every this many loops; refit_iter: iteration cap of a warm refit
        threshold: |L| above which a cell of the new loop is scored (``heldout.threshold``)
        truth_poses: (N, 3) the simulator's true poses with ``pose.oracle_poses``, else None
    """

    def __init__(self, cfg: Config, grid, *, world=None, emission: str | None = None, align: bool | None = None,
                 every: int = 1, refit_iter: int = 10, threshold: float | None = None, truth_poses=None) -> None:
        if emission is None:
            emission = cfg.emission.model if cfg.emission.model in LIVE_EMISSIONS else "learned"
        if emission not in LIVE_EMISSIONS:
            raise ValueError(f"emission must be one of {LIVE_EMISSIONS}, got {emission!r}")
        self.cfg, self.grid = cfg, grid
        self.loop_mapper = LoopMapper(cfg, grid, world)
        self.loop_mapper.truth_poses = truth_poses if cfg.pose.oracle_poses else None
        if align is None:
            align = bool(cfg.align.range_sd) and not cfg.pose.oracle_poses
        self.align = bool(align)
        self.threshold = cfg.heldout.threshold if threshold is None else float(threshold)
        # The forward model's messages are per-step log-odds, fitted as the batch sweeps fit them ("paper").
        spec, prior, solver = fit_components(cfg, emission="paper" if emission == "forward" else emission)
        self.emission = emission
        self.forward = ForwardSweeps.from_config(cfg.emission, grid) if emission == "forward" else None
        self.mapper = OnlineMapper(grid, emission=spec, prior=prior, solver=solver, refit_every=every,
                                   refit_iter=refit_iter)
        self.loops: list = []
        self.poses: list[torch.Tensor] = []  # (K+1, 3) the poses each loop's evidence was built at
        self._aligned: list[torch.Tensor] = []  # the alignment's own trajectories (before the gauge) ...
        self._smoothed: list[torch.Tensor] = []  # ... and the smoother's they started from
        self.counts: dict[str, int] = {}  # summed reading counts (readings, valid, hits, ...)

    def add(self, loop) -> dict:
        """Map one more loop (its ``index`` must be the number of loops fed so far).

        Returns:
            what the step did: ``step`` (from 1), ``seconds`` (the whole update; ``cpu_s``
            the process's CPU time in it, which other jobs on the machine do not inflate), ``poses_s``,
            ``align_s``, ``evidence_s``, ``update_s`` [s], ``aligned`` (bool), ``shift`` (mean
            |position correction| of the alignment [unit], or None), ``refit`` (bool),
            ``log_loss`` (held-out, nats; NaN without a confident cell), ``scored`` (cells)
        """
        if loop.index != len(self.loops):
            raise ValueError(f"loop.index must be {len(self.loops)} (loops are fed in order), got {loop.index}")
        start, cpu = time.perf_counter(), time.process_time()
        lm, cfg = self.loop_mapper, self.cfg
        self.loops.append(loop)
        n = len(self.loops)
        if n == 1 or (n % FOLLOWER_FIRST == 0 and _power_of_two(n // FOLLOWER_FIRST)):
            # The follower's mark state from the loops so far (the fixed spreads below
            # FOLLOWER_FIRST loops), refitted at 10, 20, 40, ... loops: a new loop's detections
            # take the fitted population's state, which more loops only sharpen.
            lm.prepare(self.loops)
        lm.smooth([loop])
        smoothed = lm.poses(loop)[0]
        t_poses = time.perf_counter()
        poses, shift = None, None
        p_next = self.mapper.predict_next()  # before the loop is used: the map's prediction of it
        aligned = self.align and self.mapper.map is not None
        if aligned:
            self._aligned.append(self._align(loop, smoothed, p_next))
            self._smoothed.append(smoothed)
            poses = self._aligned[-1]
            if cfg.align.gauge == "mean":
                # The batch gauge, causal: the mean correction over the loops aligned so far (at
                # each fraction of the loop) is the drift the loops and the map share; it goes.
                poses = remove_mean_correction(self._aligned, self._smoothed)[-1]
            shift = float((poses[:, :2] - smoothed[:, :2]).norm(dim=1).mean())
        t_align = time.perf_counter()
        ev = lm.evidence(loop, seed=cfg.run.seed * 100003 + loop.index, poses=poses)
        step_log_odds, hits, passes = ev.log_odds, ev.hits, ev.passes
        if self.forward is not None:
            step_log_odds, hits, passes = self._forward_log_odds(loop, poses, p_next), None, None
        for k in READING_KEYS:
            self.counts[k] = self.counts.get(k, 0) + int(ev.stats.get(k, 0))
        t_evidence = time.perf_counter()
        confident = ev.log_odds.abs() > self.threshold
        loss = log_loss(p_next[confident], (ev.log_odds[confident] > 0).to(p_next.dtype))
        refit = self.mapper.update(step_log_odds, hits, passes)
        end = time.perf_counter()
        self.poses.append(smoothed if poses is None else poses)
        return {"step": len(self.loops), "seconds": end - start, "cpu_s": time.process_time() - cpu,
                "poses_s": t_poses - start,
                "align_s": t_align - t_poses, "evidence_s": t_evidence - t_align, "update_s": end - t_evidence,
                "aligned": aligned, "shift": shift, "refit": refit, "log_loss": loss, "scored": int(confident.sum())}

    def _forward_log_odds(self, loop, poses, occupancy: torch.Tensor) -> torch.Tensor:
        """(H, W) the forward beam model's messages of the loop's readings (the batch sweeps'
        ``ray_messages``), in ``emission.forward_sweeps`` mean-field passes: the first with the
        map's prediction ``occupancy`` (H, W) of this loop's cells as the beliefs, each later one
        with the beliefs after this loop's messages so far, ``sigmoid(logit(occupancy) + L)`` (the
        filtered state of the newest step: the causal form of the batch's smoothed beliefs),
        damped as the batch sweeps are. The model's parameters take their M-step on each pass."""
        f, (H, W) = self.forward, self.grid.shape
        rays = self.loop_mapper.rays([loop], None if poses is None else [poses])
        prior_logit = torch.logit(occupancy.to(torch.float64).clamp(1e-12, 1.0 - 1e-12))
        beliefs, L = occupancy.to(torch.float64), None
        for _ in range(f.sweeps):
            msg = ray_messages(rays, beliefs.reshape(1, -1), f.params, window=f.window, reach=f.reach, surface=f.surface)
            f.params = update_parameters(msg, f.params, resolution=self.grid.resolution, **f.priors)
            new = msg.log_odds(1, (H, W))[0]
            L = new if L is None else torch.where(new != 0, f.damping * new + (1.0 - f.damping) * L, new)
            beliefs = torch.sigmoid(prior_logit + L)
        return L

    def _align(self, loop, smoothed: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
        """(K+1, 3) the loop's trajectory aligned to ``occupancy`` (H, W), coarse to fine."""
        lm, cfg, a = self.loop_mapper, self.cfg, self.cfg.align
        known = self.mapper.map.observed.to(torch.float64)
        init = smoothed
        for range_sd in a.range_sd:
            track = lm.track(loop, init)
            aligned, _ = align_loops([track], occupancy[None].to(torch.float64), known, self.grid,
                                     lm.layout.beam_angles, lm.layout.mounts, motion_noise=lm.kw["motion_noise"],
                                     wheel_base=cfg.robot.wheel_base, mark_offset=lm.kw["mark_offset"],
                                     offset_frame=cfg.pose.offset_frame, range_sd=range_sd, outlier=a.outlier,
                                     max_iter=a.live_max_iter, anchor_sd=a.anchor_sd if a.anchor_sd > 0 else None)
            init = aligned[0]
        return init

    def finish(self) -> float:
        """The end of the input: one full refit of the stored loops to the solver's tolerance; returns its seconds.

        With the forward model, every stored loop's messages were computed with the beliefs of
        their time (the first loops' with none). At the end, as the batch sweeps do, they are
        computed again from the smoothed posteriors of the refitted map (``emission.forward_sweeps``
        damped sweeps, each followed by a fit, at the poses the loops were mapped at), and the
        chains are filtered again over the new messages.
        """
        start = time.perf_counter()
        self.mapper.refit(max_iter=0)
        if self.forward is not None and self.mapper.stored == len(self.loops):
            self._sweep_again()
        return time.perf_counter() - start

    def adopt(self, dynmap, evidence, emission: str | None) -> None:
        """Serve another map of the same loops from now on: the end-of-input consolidation's.

        The chains are filtered again over ``evidence`` with ``dynmap``'s parameters, so
        ``p_now`` and the forecasts come from the new map; no refit.

        Args:
            dynmap: a DynamicMap on this feed's grid (the batch fit of every loop fed)
            evidence: the (T, H, W) Evidence it was fitted on, T = the loops fed
            emission: the emission ``dynmap`` was fitted with; None = the config's ("forward":
                its messages are fitted as fixed log-odds, "paper")
        """
        if evidence.T != len(self.loops):
            raise ValueError(f"evidence must hold the {len(self.loops)} loops fed, got {evidence.T} steps")
        model = self.cfg.emission.model if emission is None else emission
        self._serve(dynmap, evidence, fit_components(self.cfg, emission="paper" if model == "forward" else model))

    def _serve(self, dynmap, evidence, components: tuple) -> None:
        """A new OnlineMapper (``components``: emission, prior, solver) with ``dynmap``'s
        parameters, its chains filtered over ``evidence``, in place of the current one."""
        emission, prior, solver = components
        again = OnlineMapper(self.grid, emission=emission, prior=prior, solver=solver, refit_every=None,
                             refit_iter=self.mapper.refit_iter, warm_start=dynmap, dtype=self.mapper.dtype)
        again.extend(evidence)
        self.mapper = again

    def _sweep_again(self) -> None:
        f, m, grid = self.forward, self.mapper, self.grid
        stored = m.evidence()
        f.occupancy = step_posteriors(m.map, stored, "smoothed").reshape(stored.T, -1)
        f.log_odds = stored.log_odds
        rays = self.loop_mapper.rays(self.loops, self.poses)

        emission, prior, solver = m.components

        def fit(evidence, *, warm, max_iter, **_):  # the sweeps' fit callback (no checkpoints here)
            return fit_map(evidence, grid, emission=emission, prior=prior, solver=solver, dtype=m.dtype,
                           warm_start=warm, max_iter=max_iter), False

        dynmap, swept, _ = f(fit, stored, rays, warm=m.map)
        self._serve(dynmap, swept, m.components)


def format_step(info: dict, n: int | None, t_end: float | None = None) -> str:
    """The console line of one step (``info`` from :meth:`LoopFeed.add`)."""
    loss = info["log_loss"]
    shown = "-" if math.isnan(loss) else f"{loss:.4f}"
    of = f"/{n}" if n else ""
    when = f"  t {t_end:8.1f} s" if t_end is not None else ""
    align = f"  aligned {info['shift']:.2f}" if info["aligned"] else ""
    note = "refit" if info["refit"] else "filter"
    return (f"loop {info['step']}{of}{when}  update {info['seconds']:7.3f} s{align}  held-out log-loss {shown} "
            f"({info['scored']} cells)  {note}")
