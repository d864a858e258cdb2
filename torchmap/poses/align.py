"""Map-based refinement of each loop's poses (ours; beyond the paper's Section 6.3).

The loop-closure smoother knows only the commanded wheel speeds and the mark at both ends of
a loop, so between the marks its poses drift by about a centimetre (the paper's replica;
more on longer tracks), which smears every object face over two or three 1 cm cells. The IR
readings themselves say where the robot was: a reading of a wall that the other loops put at
a known place fixes the pose across that wall. This module finds, for every loop at once,
the maximum a posteriori trajectory given

- the motion model with its process noise (eq 79): P_{k+1} = F(P_k, u_k) + W_k, W_k ~ N(0, R),
  optimised over whitened noise w_k = R^(-1/2) W_k (so the prior term is |w|^2 / 2);
- the marks at both ends (eq 80): P_0 ~ N(z_start - offset, Q_start), z_end ~ N(P_K + offset, Q_end);
- every hit reading: its end point e lies on a surface of the map the *other* loops predict
  for this loop (:func:`torchmap.model.posterior.step_posteriors` with ``"leave_one_out"``, so a loop
  is never aligned to its own evidence). The surface is the 0.5 level set of the bilinearly
  interpolated occupancy probability g(x) = p(x) - 1/2; the distance of e to it is taken to
  first order, d = g(e) / |grad g(e)|, and the reading's likelihood is the robust mixture
  ``c(e) exp(-d^2 / (2 s^2)) + kappa`` with s the range noise and c the share of the cell's
  neighbourhood that was ever observed (unknown space neither attracts nor repels).

The level set of the interpolated field between a free and an occupied cell centre lies on
their common border, where the obstacle's surface is on a grid whose cells are labelled by
their centres, so the alignment has no half-cell bias. Dynamic objects are handled by the
leave-one-out prediction: a box present in loop t is predicted present from its chain and
the loops around t.

All loops are padded to the longest and optimised together by LBFGS (strong Wolfe) through
the rollout, with autograd. The rollout has no loop over steps: the heading is a running sum
of the heading changes and noise, the positions running sums of the rotated increments
(:func:`torchmap.poses.motion.integrate_steps`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchmap.inference.lbfgs import LBFGS
from torchmap.model.grid import Grid
from torchmap.poses.motion import diff_drive_step, integrate_steps, step_increments, wrap_angle

__all__ = ["LoopTrack", "align_loops", "bilinear_sample", "remove_mean_correction"]


@dataclass
class LoopTrack:
    """What :func:`align_loops` needs of one loop.

    Attributes:
        controls: (K, 2) commanded wheel speeds (v_left, v_right)  # [unit/s]
        dt: (K,) step lengths  # [s]
        init: (K+1, 3) starting trajectory (the smoother's means)  # [unit, unit, rad]
        z_start, z_end: (3,) mark observations at poses 0 and K
        start_cov, end_cov: (3, 3) their covariances (Q)
        ranges: (P, B) range readings at poses 0..P-1 (P <= K+1)  # [unit]
        hit: (P, B) bool, the reading is an obstacle (not a no-return or invalid reading)
        anchor: (K+1, 3) the smoother's trajectory, whose mean over loops the alignment keeps
            (see :func:`align_loops`); None = ``init``
    """

    controls: torch.Tensor
    dt: torch.Tensor
    init: torch.Tensor
    z_start: torch.Tensor
    z_end: torch.Tensor
    start_cov: torch.Tensor
    end_cov: torch.Tensor
    ranges: torch.Tensor
    hit: torch.Tensor
    anchor: torch.Tensor | None = None


def _observe(pose: torch.Tensor, offset: torch.Tensor, frame: str) -> torch.Tensor:
    """Mark observation of poses (..., 3): P + offset (world frame) or P + Rot(phi) offset (body)."""
    if frame == "world":
        return pose + offset
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    ox, oy = offset[0], offset[1]
    return torch.stack([pose[..., 0] + c * ox - s * oy, pose[..., 1] + s * ox + c * oy, pose[..., 2] + offset[2]], -1)


def _mahalanobis(r: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """(L,) r^T cov^-1 r for r (L, 3) with headings already wrapped, cov (L, 3, 3)."""
    return (r * torch.linalg.solve(cov, r.unsqueeze(-1)).squeeze(-1)).sum(-1)


def align_loops(
    tracks: list[LoopTrack],
    occupancy: torch.Tensor,
    known: torch.Tensor,
    grid: Grid,
    beam_angles: torch.Tensor,
    mounts: torch.Tensor,
    *,
    motion_noise: torch.Tensor,
    wheel_base: float,
    mark_offset: torch.Tensor,
    offset_frame: str = "world",
    range_sd: float = 0.5,
    outlier: float = 0.01,
    max_iter: int = 60,
    anchor_sd: float | None = 0.02,
) -> tuple[list[torch.Tensor], dict]:
    """MAP trajectories of loops given their controls, marks and hit readings against the map.

    Args:
        tracks: one :class:`LoopTrack` per loop
        occupancy: (L, H, W) p(occupied) the map predicts for each loop (leave-one-out)
        known: (H, W) or (L, H, W) float in [0, 1]: 1 where the map has evidence
        grid: the grid of ``occupancy``
        beam_angles: (B,) beam angles relative to the sensor heading  # [rad]
        mounts: (B, 3) sensor poses on the robot  # [unit, unit, rad]
        motion_noise: (3, 3) R per step
        wheel_base: W  # [unit]
        mark_offset: (3,) offset of eq 80; ``offset_frame`` "world" or "body"
        range_sd: s, standard deviation of a reading about the surface  # [unit]
        outlier: kappa, the floor of a reading's likelihood (readings far from any predicted
            surface, e.g. of an object the map does not expect, cost -log kappa at most)
        max_iter: LBFGS iterations
        anchor_sd: keep the mean over loops of each step's correction (aligned minus
            ``anchor``) near 0 within this standard deviation [unit; headings scaled by
            1 / range of 10 units]; None = no such term. The loops' errors about the commanded
            motion are independent and zero-mean, so averaged over many loops the smoother's
            trajectory is already right; what the map can fix is each loop's own deviation.
            Without the term the alternation of map fits and alignments may drift as a whole
            (the map follows the poses, the poses the map): measured on the replica worlds,
            the position error rose again over later rounds.
    Returns:
        (poses, stats): poses a list of (K+1, 3) refined trajectories (float64, detached);
        stats with the objective before / after, the mean |shift| of the positions, the
        number of hit readings used and of those within 2 s of a surface before / after.
    Raises:
        ValueError: no track, shapes that disagree, non-positive ``range_sd``.
    """
    if not tracks:
        raise ValueError("align_loops needs at least one loop")
    if not range_sd > 0:
        raise ValueError(f"range_sd must be positive, got {range_sd!r}")
    f64 = torch.float64
    L = len(tracks)
    H, W = grid.shape
    occ = torch.as_tensor(occupancy, dtype=f64)
    if occ.shape != (L, H, W):
        raise ValueError(f"occupancy must be (L, H, W) = ({L}, {H}, {W}), got {tuple(occ.shape)}")
    kn = torch.as_tensor(known, dtype=f64)
    kn = kn.expand(L, H, W) if kn.shape == (H, W) else kn
    if kn.shape != (L, H, W):
        raise ValueError(f"known must be (H, W) or (L, H, W), got {tuple(kn.shape)}")
    K = [int(t.controls.shape[0]) for t in tracks]
    Kmax = max(K)
    B = int(beam_angles.shape[0])
    P = [int(t.ranges.shape[0]) for t in tracks]
    Pmax = max(P)
    for t, k, p in zip(tracks, K, P):
        if t.init.shape != (k + 1, 3) or p > k + 1 or t.ranges.shape[1] != B or t.hit.shape != t.ranges.shape:
            raise ValueError("each track needs init (K+1, 3), ranges and hit (P <= K+1, B)")

    # --- padded batch ----------------------------------------------------------------------
    u = torch.zeros(L, Kmax, 2, dtype=f64)
    dt = torch.ones(L, Kmax, dtype=f64)  # padded steps: zero speed for any dt, pose unchanged
    step_mask = torch.zeros(L, Kmax, dtype=f64)
    init = torch.zeros(L, Kmax + 1, 3, dtype=f64)
    z = torch.zeros(L, Pmax, B, dtype=f64)
    hit = torch.zeros(L, Pmax, B, dtype=torch.bool)
    for i, (t, k, p) in enumerate(zip(tracks, K, P)):
        u[i, :k] = torch.as_tensor(t.controls, dtype=f64)
        dt[i, :k] = torch.as_tensor(t.dt, dtype=f64)
        step_mask[i, :k] = 1.0
        init[i, : k + 1] = torch.as_tensor(t.init, dtype=f64)
        init[i, k + 1 :] = init[i, k]
        z[i, :p] = torch.as_tensor(t.ranges, dtype=f64).nan_to_num(0.0)
        hit[i, :p] = torch.as_tensor(t.hit)
    k_end = torch.tensor(K)
    anchor = torch.zeros(L, Kmax + 1, 3, dtype=f64)
    for i, (t, k) in enumerate(zip(tracks, K)):
        a_ = torch.as_tensor(t.init if t.anchor is None else t.anchor, dtype=f64)
        anchor[i, : k + 1] = a_
        anchor[i, k + 1 :] = a_[-1]
    pose_mask = torch.cat([torch.ones(L, 1, dtype=f64), step_mask], dim=1)  # (L, Kmax+1) real poses
    n_at = pose_mask.sum(0).clamp_min(1.0)  # loops that reach each step
    z_start = torch.stack([torch.as_tensor(t.z_start, dtype=f64) for t in tracks])
    z_end = torch.stack([torch.as_tensor(t.z_end, dtype=f64) for t in tracks])
    q_start = torch.stack([torch.as_tensor(t.start_cov, dtype=f64) for t in tracks])
    q_end = torch.stack([torch.as_tensor(t.end_cov, dtype=f64) for t in tracks])
    offset = torch.as_tensor(mark_offset, dtype=f64)
    R = torch.as_tensor(motion_noise, dtype=f64)
    R_root = torch.linalg.cholesky(R)
    mounts = torch.as_tensor(mounts, dtype=f64)
    angles = torch.as_tensor(beam_angles, dtype=f64)

    # Initial whitened noise reproducing the starting trajectory exactly.
    with torch.no_grad():
        pred = diff_drive_step(init[:, :-1], u, dt, wheel_base)  # (L, Kmax, 3)
        noise0 = (init[:, 1:] - pred) * step_mask[..., None]
        w0 = torch.linalg.solve_triangular(R_root, noise0.reshape(-1, 3).T, upper=False).T.reshape(L, Kmax, 3)
    start0 = init[:, 0].clone()

    # --- the map's surface field (per loop), sampled at the hit readings only ----------------
    g = (occ - 0.5)[:, None]  # (L, 1, H, W)
    # central-difference gradient per world unit (one-sided at the borders)
    gx = torch.gradient(g, dim=3)[0] / grid.resolution
    gy = torch.gradient(g, dim=2)[0] / grid.resolution
    field = torch.cat([g, gx, gy, kn[:, None]], dim=1).permute(0, 2, 3, 1).contiguous()  # (L, H, W, 4)
    x0, y0 = grid.origin
    # Only hit readings enter the likelihood: the readings' geometry is gathered for them once
    # (about a quarter of all readings on the paper's track), not computed for every reading.
    hit_loop, hit_pose, hit_beam = hit.nonzero(as_tuple=True)  # (N,) each
    z_hit = z[hit_loop, hit_pose, hit_beam]
    hit_row = hit_loop * (Kmax + 1) + hit_pose  # the reading's pose in the (L * (Kmax + 1), 3) trajectory
    mount_x, mount_y = mounts[hit_beam, 0], mounts[hit_beam, 1]
    beam_dir = mounts[hit_beam, 2] + angles[hit_beam]  # the beam's heading on the robot
    n_hits = int(hit_loop.numel())
    s2 = float(range_sd) ** 2

    # The steps' increments do not depend on the poses: the rollout is running sums over steps.
    chord, half, dphi = step_increments(u, dt, wheel_base)  # (L, Kmax) each

    def trajectory(start, w):
        noise = (w @ R_root.T) * step_mask[..., None]  # (L, Kmax, 3)
        return integrate_steps(start, chord, half, dphi, noise)  # (L, Kmax+1, 3)

    def surface_terms(traj):
        pr = traj.reshape(-1, 3).index_select(0, hit_row)  # (N, 3) the pose of each hit reading
        c, s = torch.cos(pr[:, 2]), torch.sin(pr[:, 2])
        sx = pr[:, 0] + c * mount_x - s * mount_y
        sy = pr[:, 1] + s * mount_x + c * mount_y
        th = pr[:, 2] + beam_dir
        ex, ey = sx + z_hit * torch.cos(th), sy + z_hit * torch.sin(th)
        # cell-centre coordinates: cell (i, j) has its centre at (j, i)
        val = bilinear_sample(field, hit_loop, (ex - x0) / grid.resolution - 0.5, (ey - y0) / grid.resolution - 0.5)
        gv, gdx, gdy, kv = val.unbind(-1)
        d2 = gv * gv / (gdx * gdx + gdy * gdy + 1e-12)
        inlier = kv.clamp(0.0, 1.0) * torch.exp(-0.5 * d2 / s2)
        return torch.log(inlier + outlier).sum(), (d2 < 4.0 * s2).sum()

    def objective(x):
        start = start0 + x[: L * 3].reshape(L, 3)
        w = x[L * 3 :].reshape(L, Kmax, 3)
        traj = trajectory(start, w)
        # Pose 0 read from the trajectory (it is ``start``), so that the start mark's gradient
        # joins the other terms of pose 0 in the order of a step-by-step rollout's autograd.
        r0 = z_start - _observe(traj[:, 0], offset, offset_frame)
        r0 = torch.cat([r0[:, :2], wrap_angle(r0[:, 2:])], dim=1)
        end = traj[torch.arange(L), k_end]
        r1 = z_end - _observe(end, offset, offset_frame)
        r1 = torch.cat([r1[:, :2], wrap_angle(r1[:, 2:])], dim=1)
        prior = 0.5 * (w * w).sum() + 0.5 * _mahalanobis(r0, q_start).sum() + 0.5 * _mahalanobis(r1, q_end).sum()
        loglik, n_near = surface_terms(traj)
        if anchor_sd is not None:
            d = (traj - anchor) * pose_mask[..., None]
            d = torch.cat([d[..., :2], 10.0 * d[..., 2:]], dim=-1)  # a heading error of 0.1 rad ~ 1 unit at 10 units
            mean_d = d.sum(0) / n_at[:, None]  # (Kmax+1, 3)
            prior = prior + 0.5 * (n_at[:, None] * mean_d * mean_d).sum() / float(anchor_sd) ** 2
        return prior - loglik, n_near, traj

    x = torch.cat([torch.zeros(L * 3, dtype=f64), w0.reshape(-1)]).requires_grad_(True)
    with torch.no_grad():
        j0, near0, _ = objective(x)
    opt = LBFGS(x, lr=1.0, max_iter=int(max_iter), history_size=20, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure():
        opt.zero_grad()
        j, _, _ = objective(x)
        j.backward()
        return j

    opt.step(closure)
    with torch.no_grad():
        j1, near1, traj = objective(x)
    out = [traj[i, : k + 1].detach().clone() for i, k in enumerate(K)]
    shift = torch.cat([(o[:, :2] - torch.as_tensor(t.init, dtype=f64)[:, :2]).norm(dim=1) for o, t in zip(out, tracks)])
    stats = {"objective_before": float(j0), "objective_after": float(j1), "hit_readings": n_hits,
             "near_surface_before": int(near0), "near_surface_after": int(near1),
             "mean_shift": float(shift.mean()), "max_shift": float(shift.max()), "iterations": int(opt.state[x]["n_iter"])
             if x in opt.state else 0}
    return out, stats


def bilinear_sample(field: torch.Tensor, batch: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of per-batch grids at scattered points, zero outside the grid.

    The same values as ``torch.nn.functional.grid_sample(..., mode="bilinear",
    padding_mode="zeros", align_corners=False)`` at the same points, for points that each
    name their own batch entry (so batches need not hold equally many points), and
    differentiable in ``fx``, ``fy`` and ``field``.

    Args:
        field: (L, H, W, C) grids, C channels per cell
        batch: (N,) int64, the grid of each point, in [0, L)
        fx, fy: (N,) column and row coordinates; cell (i, j) has its centre at (fx, fy) = (j, i)
    Returns:
        (N, C) the interpolated channels
    """
    L, H, W, C = field.shape
    flat = field.reshape(L * H * W, C)
    with torch.no_grad():
        j0, i0 = torch.floor(fx), torch.floor(fy)
    tx, ty = fx - j0, fy - i0  # the corners' weights follow the point (gradient); the corners do not
    j0, i0 = j0.to(torch.int64), i0.to(torch.int64)
    out = None
    for di, wy in ((0, 1.0 - ty), (1, ty)):
        for dj, wx in ((0, 1.0 - tx), (1, tx)):
            i, j = i0 + di, j0 + dj
            inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
            idx = ((batch * H + i.clamp(0, H - 1)) * W + j.clamp(0, W - 1))
            term = flat.index_select(0, idx) * (wy * wx * inside).unsqueeze(-1)
            out = term if out is None else out + term
    return out


def remove_mean_correction(aligned: list[torch.Tensor], reference: list[torch.Tensor], *,
                           points: int = 512) -> list[torch.Tensor]:
    """Hold the loops' average correction at zero along the loop (the alignment's gauge).

    Between its two marks, every loop can move against a map that the other loops made, and
    all loops together with the map: a common shift of every trajectory at the same place of
    the track changes no loop's fit to the others, and the rounds let it grow (measured on the
    paper world: the mean x error of the poses by the first box after the mark was +0.005 cm at
    the smoother, +0.09 after one round, +0.43 after three). The smoother's poses are unbiased
    on average over loops (the marks pin them), so the average of the corrections over loops, at
    each fraction of the loop, is that drift; it is subtracted from every loop. What stays is
    what the alignment is for: each loop's difference from the others.

    Args:
        aligned: T (K_t + 1, 3) aligned trajectories (x, y, phi)  # [unit, unit, rad]
        reference: the T (K_t + 1, 3) trajectories they started from (the smoother's)
        points: loop fractions at which the mean correction is tabulated
    Returns:
        T (K_t + 1, 3) trajectories
    """
    if len(aligned) != len(reference):
        raise ValueError(f"aligned and reference must hold the same loops, got {len(aligned)} and {len(reference)}")
    if not aligned:
        return []
    u = np.linspace(0.0, 1.0, points)
    corrections, fractions = [], []
    total = np.zeros((points, 3))
    for a, r in zip(aligned, reference):
        if a.shape != r.shape or a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"aligned and reference trajectories must be (K + 1, 3) of one shape, got {tuple(a.shape)}"
                             f" and {tuple(r.shape)}")
        c = (a - r).detach().cpu().numpy().astype(np.float64)
        c[:, 2] = np.remainder(c[:, 2] + np.pi, 2.0 * np.pi) - np.pi
        f = np.linspace(0.0, 1.0, c.shape[0])
        corrections.append(c)
        fractions.append(f)
        total += np.stack([np.interp(u, f, c[:, d]) for d in range(3)], axis=1)
    mean = total / len(aligned)  # (points, 3)
    out = []
    for a, f in zip(aligned, fractions):
        m = np.stack([np.interp(f, u, mean[:, d]) for d in range(3)], axis=1)
        out.append(a - torch.as_tensor(m, dtype=a.dtype, device=a.device))
    return out

