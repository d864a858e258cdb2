"""Per-loop log-odds grids: one loop's poses and range readings -> L (H, W) (eqs 1, 74/75, 97).

For each beam reading z and cell c the paper's beam model gives p(z | m_c = occ) and
p(z | m_c = free) at a known pose. With an uncertain pose (Section 5) the likelihood is mixed
over a weighted set of pose points P_i, *separately* for the two states and per (beam, cell)::

    p(z | occ)  = sum_i w_i p(z | occ,  P_i)        (0.5 where P_i's beam misses the cell)
    p(z | free) = sum_i w_i p(z | free, P_i)
    L[c]        = sum over beams of  log p(z | occ) - log p(z | free)

The weights must be positive: the paper's eq 97 uses the smoother's alpha = 1e-5 weights
(central weight about -1e10), and a mixture with those leaves [0, 1] as soon as one point's
beam crosses a cell border the others do not. Here the default point set is the scaled
sigma points with alpha = 1, beta = 0, kappa = 0 ("merwe1"): ``Wm_0 = 0`` and six points of
weight 1/6 at ``mean +- sqrt(3) S_i`` (S S^T = cov). Those six carry the pose mean and
covariance exactly; the zero-weight central point is dropped (it would add nothing). A pose
whose covariance is exactly zero uses its mean alone with weight 1, so a loop with zero
covariance gives bit for bit the plain, known-pose model.

L = 0 exactly for cells no beam reached: the paper's "not observed" (end of Section 3.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from torchmap.sensing.beam import BeamModel, compose_poses, ray_segments, traverse_entries, traverse_steps
from torchmap.model.grid import Grid
from torchmap.poses.sigma import MerweSigmaPoints, check_covariance

__all__ = ["POSE_POINTS", "HIT_RULES", "LoopEvidence", "pose_point_set", "loop_evidence", "loop_log_odds", "stack_loops"]

#: Named pose point sets accepted by ``pose_points`` (an int n means n random samples).
POSE_POINTS = ("merwe1", "mean")


def pose_point_set(
    pose_mean: torch.Tensor,
    pose_cov: torch.Tensor | None,
    pose_points: str | int = "merwe1",
    *,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Positive-weight pose points for the mixture of eq 74/75.

    Args:
        pose_mean: (P, 3) pose means (x, y, phi)  # [unit, unit, rad]
        pose_cov: (P, 3, 3) symmetric PSD covariances, or None (= zero covariance)
        pose_points: "merwe1" (the 7 scaled sigma points of alpha = 1, beta = 0, kappa = 0:
            the centre with weight 0, which :func:`loop_log_odds` skips, and 6 points of
            weight 1/6), "mean" (the mean alone, weight 1; the
            covariance is ignored), or an int n >= 1 (n Gaussian samples, weights 1/n, drawn
            with ``generator``)
        generator: random generator for the sampled set
    Returns:
        points: (P, K, 3) pose points
        weights: (P, K) non-negative weights, each row sums to 1; zero weights mark unused
            points (poses with exactly zero covariance keep only point 0 = the mean)
    Raises:
        ValueError: bad shapes, non-finite means, a covariance that is not symmetric PSD, or
            an unknown ``pose_points``.
    """
    mean = torch.as_tensor(pose_mean, dtype=torch.float64)
    if mean.ndim != 2 or mean.shape[-1] != 3:
        raise ValueError(f"pose_mean must be (P, 3) poses (x, y, phi), got shape {tuple(mean.shape)}")
    if not bool(torch.isfinite(mean).all()):
        raise ValueError("pose_mean must be finite (found NaN or inf)")
    P = mean.shape[0]
    if isinstance(pose_points, bool) or not (pose_points in POSE_POINTS or isinstance(pose_points, int)):
        raise ValueError(f"pose_points must be one of {POSE_POINTS} or a positive int, got {pose_points!r}")
    if isinstance(pose_points, int) and pose_points < 1:
        raise ValueError(f"pose_points as a sample count must be >= 1, got {pose_points}")
    if pose_points == "mean":
        return mean[:, None, :], torch.ones(P, 1, dtype=torch.float64)
    if pose_cov is None:
        cov = torch.zeros(P, 3, 3, dtype=torch.float64)
    else:
        cov = torch.as_tensor(pose_cov, dtype=torch.float64)
        if cov.shape != (P, 3, 3):
            raise ValueError(f"pose_cov must be (P, 3, 3) = ({P}, 3, 3) or None, got shape {tuple(cov.shape)}")
        cov = check_covariance(cov, "pose_cov")  # symmetrised; ValueError if not PSD
    zero = (cov == 0).flatten(1).all(dim=1)  # (P,)

    if pose_points == "merwe1":
        sp = MerweSigmaPoints(3, alpha=1.0, beta=0.0, kappa=0.0)
        pts = sp.points(mean, cov)  # (P, 7, 3); point 0 the mean, Wm_0 = 0
        w = sp.Wm.to(mean).expand(P, -1).clone()  # (P, 7) = [0, 1/6, ..., 1/6]
    else:
        n = int(pose_points)
        eig, vec = torch.linalg.eigh(cov)
        root = vec * eig.clamp_min(0.0).sqrt()[:, None, :]  # (P, 3, 3), root root^T = cov
        z = torch.randn(P, n, 3, dtype=torch.float64, generator=generator)
        pts = mean[:, None, :] + z @ root.transpose(-1, -2)  # (P, n, 3)
        # Point 0 of a zero-covariance pose is then the mean exactly (root = 0).
        w = torch.full((P, n), 1.0 / n, dtype=torch.float64)
    # Zero covariance: the mean alone, weight 1 (exactly the known-pose model).
    w_zero = torch.zeros_like(w)
    w_zero[:, 0] = 1.0
    pts = torch.where(zero[:, None, None], mean[:, None, :], pts)
    w = torch.where(zero[:, None], w_zero, w)
    return pts, w


#: How a hit reading is attributed to a cell. "end" (the paper): the cell that holds the
#: reading's end point. "entry" (ours): the cell along the ray whose *entry* point is nearest
#: the reading, i.e. the most likely first occupied cell under a forward model in which a
#: reading measures the distance to the surface of the first occupied cell. The two differ by
#: half a cell on average: a surface at the boundary of two cells ends half the noisy readings
#: inside the free cell in front of it, which the "end" rule then calls hit and the "entry"
#: rule correctly calls passed (measured on the paper's replica, docs/design.md
#: "Finding the objects: what we measured and what we built").
HIT_RULES = ("end", "entry")


@dataclass(frozen=True)
class LoopEvidence:
    """What the beams of one step (loop or window) said about every cell.

    Attributes:
        hits: (H, W) float64 pose-weighted number of readings whose obstacle was
            attributed to the cell (sum over readings of the weight of the pose points whose
            ray put the hit there; an integer count with known poses)
        passes: (H, W) float64 pose-weighted number of readings whose ray crossed the cell
            before its obstacle (or along a no-return beam)
        log_odds: (H, W) float64 the paper's summed log-odds of the fixed beam model with the
            pose mixture of eq 74/97 (0 where no beam reached)
        stats: reading counts and traversal statistics, see :func:`loop_evidence`
    """

    hits: torch.Tensor
    passes: torch.Tensor
    log_odds: torch.Tensor
    stats: dict


def loop_evidence(
    grid: Grid,
    pose_mean: torch.Tensor,
    pose_cov: torch.Tensor | None,
    ranges: torch.Tensor,
    beam_angles: torch.Tensor,
    mounts: torch.Tensor,
    model: BeamModel,
    *,
    pose_points: str | int = "merwe1",
    hit_rule: str = "end",
    generator: torch.Generator | None = None,
    max_chunk_entries: int = 1_000_000,
    pass_margin: float = 0.0,
) -> LoopEvidence:
    """One step's evidence grids with pose uncertainty mixed in (eqs 1, 74/75/97).

    Every valid reading is traced from every pose point of its pose (all rays of the step at
    once, in chunks of readings). Each ray marks one hit cell (``hit_rule``; none for a
    no-return beam) and the cells it crosses before it as passed; cells past the hit cell are
    not observed by that ray. Per cell, ``hits`` and ``passes`` sum the weights of the rays that
    hit / passed it. ``log_odds`` is the paper's: per (reading, cell) the weighted
    probabilities of the points whose ray reached the cell are summed, the rest of the weight
    counts 0.5, and the log-ratio of the two mixtures is summed over readings.

    Args:
        grid: the grid
        pose_mean: (P, 3) robot poses (x, y, phi) at the P readings  # [unit, unit, rad]
        pose_cov: (P, 3, 3) pose covariances (symmetric PSD), or None for known poses
        ranges: (P, B) range readings  # [unit]; NaN, negative and < min_range readings are
            dropped and counted, >= max_range (or +inf) are free beams of max_range
        beam_angles: (B,) beam angles relative to the sensor heading  # [rad]
        mounts: (B, 3) or (3,) sensor poses on the robot  # [unit, unit, rad]
        model: the inverse sensor model and range rules
        pose_points: the pose point set, see :func:`pose_point_set`
        hit_rule: one of :data:`HIT_RULES`
        generator: random generator for a sampled point set
        max_chunk_entries: bound on (rays x cells per ray) handled at once; sets the memory
            (measured: about 250 bytes per entry at the peak with pose points, so the
            default adds about 0.3 GB)
        pass_margin: the conservative rule of dynamic-point removal (DUFOMap, Duberg et al.,
            RA-L 2024): only space seen empty with a margin for pose and range error testifies;
            a cell the ray leaves less than this far before its reading is not counted as
            passed (nor hit, unless it is the hit cell)  # [unit]; 0 = off
    Returns:
        LoopEvidence; ``stats`` holds the reading counts of :meth:`BeamModel.readings`
        (``readings``, ``valid``, ``hits``, ``no_return``, ``nan``, ``negative``,
        ``below_min``) and ``observations`` (H, W) int64 (number of readings whose rays
        touched each cell), ``rays`` (rays traced), ``points_per_pose`` (K),
        ``zero_cov_poses``, ``entries`` (traced (reading, cell) pairs), ``mixed_p_min`` /
        ``mixed_p_max`` (range of the mixed probabilities, NaN if none), ``hit_rule``.
    Raises:
        ValueError: inconsistent shapes, non-finite poses / angles / mounts, a covariance
            that is not PSD, a bad ``pose_points``, ``hit_rule`` or ``max_chunk_entries``.
    """
    if not isinstance(model, BeamModel):
        raise ValueError(f"model must be a torchmap.sensing.beam.BeamModel, got {type(model).__name__}")
    if hit_rule not in HIT_RULES:
        raise ValueError(f"hit_rule must be one of {HIT_RULES}, got {hit_rule!r}")
    if int(max_chunk_entries) != max_chunk_entries or max_chunk_entries < 1:
        raise ValueError(f"max_chunk_entries must be a positive integer, got {max_chunk_entries!r}")
    mean = torch.as_tensor(pose_mean, dtype=torch.float64)
    z = torch.as_tensor(ranges, dtype=torch.float64)
    angles = torch.as_tensor(beam_angles, dtype=torch.float64)
    if mean.ndim != 2 or mean.shape[-1] != 3:
        raise ValueError(f"pose_mean must be (P, 3) poses (x, y, phi), got shape {tuple(mean.shape)}")
    P = mean.shape[0]
    if angles.ndim != 1 or not bool(torch.isfinite(angles).all()):
        raise ValueError(f"beam_angles must be a finite (B,) tensor, got shape {tuple(angles.shape)}")
    B = angles.shape[0]
    if z.shape != (P, B):
        raise ValueError(f"ranges must be (P, B) = ({P}, {B}) readings, got shape {tuple(z.shape)}")
    m = torch.as_tensor(mounts, dtype=torch.float64)
    if m.shape == (3,):
        m = m.expand(B, 3)
    if m.shape != (B, 3) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"mounts must be finite, (3,) or (B, 3) = ({B}, 3), got shape {tuple(m.shape)}")

    n_cells = grid.n_cells
    L = torch.zeros(n_cells, dtype=torch.float64)
    hits = torch.zeros(n_cells, dtype=torch.float64)
    passes = torch.zeros(n_cells, dtype=torch.float64)
    obs = torch.zeros(n_cells, dtype=torch.int64)
    pts, w = pose_point_set(mean, pose_cov, pose_points, generator=generator)  # (P, K, 3), (P, K)
    K = pts.shape[1]
    readings = model.readings(z)
    stats = dict(readings.counts)
    stats.update(
        points_per_pose=K,
        zero_cov_poses=P if pose_cov is None else int((torch.as_tensor(pose_cov) == 0).flatten(1).all(1).sum()),
        rays=0,
        entries=0,
        mixed_p_min=math.nan,
        mixed_p_max=math.nan,
        hit_rule=hit_rule,
    )

    def result() -> LoopEvidence:
        stats["observations"] = obs.view(grid.shape)
        return LoopEvidence(hits=hits.view(grid.shape), passes=passes.view(grid.shape), log_odds=L.view(grid.shape),
                            stats=stats)

    # Rays = (valid reading, pose point of positive weight), ordered by reading.
    ray_mask = readings.valid[:, :, None] & (w[:, None, :] > 0)  # (P, B, K)
    rp, rb, rk = ray_mask.nonzero(as_tuple=True)  # (R,) each
    R = int(rp.numel())
    stats["rays"] = R
    if R == 0:
        return result()
    reading_id = rp * B + rb  # (R,) non-decreasing
    ray_w = w[rp, rk]  # (R,)
    ray_hit = readings.hit[rp, rb]
    ray_z = readings.length[rp, rb]  # (R,) the reading (max_range for no-return beams)
    # The "entry" rule looks a little past the reading for the cell the obstacle may begin in:
    # the next cell's entry is at most one cell diagonal (sqrt 2 resolutions) beyond it.
    reach = ray_z + (1.5 * grid.resolution if hit_rule == "entry" else 0.0) * ray_hit
    sensor = compose_poses(pts[rp, rk], m[rb])  # (R, 3)
    start, end = ray_segments(sensor, angles[rb], reach)  # (R, 2) each
    all_unit = bool((ray_w == 1.0).all())  # one ray per reading: no mixing needed

    # Traversal work per ray: 1 + |di| + |dj| cells (at most H + W + 3 after clipping).
    i0, j0 = grid.ij_of(start)
    i1, j1 = grid.ij_of(end)
    width = ((i1 - i0).abs() + (j1 - j0).abs() + 1).clamp_max(grid.H + grid.W + 3)  # (R,)
    # Order readings by their longest ray (rays of one reading stay together) so that each
    # chunk pads its rays to a similar length: lidar scans mix 1 m returns and 50 m free rays.
    n_readings = P * B
    reading_width = torch.zeros(n_readings, dtype=torch.int64).scatter_reduce_(0, reading_id, width, "amax")
    order = torch.argsort(reading_width[reading_id] * n_readings + reading_id)
    reading_id, ray_w, ray_hit, ray_z, reach = reading_id[order], ray_w[order], ray_hit[order], ray_z[order], reach[order]
    start, end = start[order], end[order]

    # Chunk over whole readings so each (reading, cell) mixture is complete in one chunk,
    # with (rays in the chunk) x (widest ray) <= max_chunk_entries.
    boundaries = torch.nonzero(reading_id[1:] != reading_id[:-1]).flatten() + 1  # ray index of each new reading
    starts = torch.cat([torch.zeros(1, dtype=torch.int64), boundaries, torch.tensor([R])])  # (Q+1,)
    width_q = reading_width[reading_id[starts[:-1]]]  # (Q,) non-decreasing
    n_q = starts.numel() - 1
    lo_q = 0
    p_lo, p_hi = math.inf, -math.inf
    # (pass, hit) probabilities as float64 tensors (python floats would give float32 in where).
    po = torch.tensor([model.p_occ_pass, model.p_occ_hit], dtype=torch.float64)
    pf = torch.tensor([model.p_free_pass, model.p_free_hit], dtype=torch.float64)
    lr_table = torch.log(po) - torch.log(pf)
    while lo_q < n_q:
        a = int(starts[lo_q])
        # the most readings from lo_q on whose padded size fits (cost grows with hi_q)
        cost = (starts[lo_q + 1 :] - a) * width_q[lo_q:]  # (Q - lo_q,)
        hi_q = lo_q + max(1, int((cost <= max_chunk_entries).sum()))
        b = int(starts[hi_q])
        lo_q = hi_q
        if hit_rule == "entry":
            flat, n_events, entry = traverse_entries(grid, start[a:b], end[a:b])  # (r, E+1) x2, (r,)
            # Hit slot: the slot whose entry distance is nearest the reading (no-return beams:
            # past the end, so every slot up to the end is passed).
            gap = (entry * reach[a:b, None] - ray_z[a:b, None]).abs()  # inf past n_events
            hit_slot = torch.where(ray_hit[a:b], gap.argmin(dim=1), n_events + 1)
        else:
            # Slot n_events of a row is its end cell: the hit cell of a ray with a hit.
            flat, n_events = traverse_steps(grid, start[a:b], end[a:b])
            hit_slot = torch.where(ray_hit[a:b], n_events, n_events + 1)
        slot = torch.arange(flat.shape[1])
        seen = (slot[None, :] <= hit_slot[:, None]) & (flat >= 0)  # (r, E+1) cells this ray observed
        if pass_margin > 0:
            # a cell the ray leaves within pass_margin of the reading testifies to nothing
            _, _, entry_m = traverse_entries(grid, start[a:b], end[a:b]) if hit_rule != "entry" else (None, None, entry)
            leave = torch.cat([entry_m[:, 1:], torch.full_like(entry_m[:, :1], math.inf)], dim=1) * reach[a:b, None]
            near = ray_hit[a:b, None] & (leave > ray_z[a:b, None] - pass_margin) & (slot[None, :] != hit_slot[:, None])
            seen = seen & ~near
        cell = flat[seen]  # (n,) entries in row-major order
        if cell.numel() == 0:
            continue
        is_hit = (slot[None, :] == hit_slot[:, None])[seen]  # (n,)
        we = ray_w[a:b, None].expand_as(flat)[seen]  # (n,) weight of each entry's ray
        hits.index_add_(0, cell, we * is_hit)
        passes.index_add_(0, cell, we * ~is_hit)
        stats["entries"] += int(cell.numel())
        if all_unit:
            # One ray per reading, so each (reading, cell) pair occurs once and the mixture is
            # the plain model: L = n_pass log-odds_pass + n_hit log-odds_hit per cell.
            L.index_add_(0, cell, lr_table[is_hit.long()])
            obs += torch.bincount(cell, minlength=n_cells)
            used = is_hit.unique().long()
            p_lo = min(p_lo, float(torch.minimum(po[used], pf[used]).min()))
            p_hi = max(p_hi, float(torch.maximum(po[used], pf[used]).max()))
            continue
        p_occ = po[is_hit.long()]  # (n,)
        p_free = pf[is_hit.long()]
        rows = seen.nonzero()[:, 0]  # ray of each entry
        key = reading_id[a:b][rows] * n_cells + cell
        ukey, inv = torch.unique(key, return_inverse=True)
        s_w = torch.zeros(ukey.numel(), dtype=torch.float64).index_add_(0, inv, we)
        s_occ = torch.zeros_like(s_w).index_add_(0, inv, we * p_occ)
        s_free = torch.zeros_like(s_w).index_add_(0, inv, we * p_free)
        # Points whose ray missed the cell count 0.5 / 0.5 with their weight.
        rest = 0.5 * (1.0 - s_w).clamp_min(0.0)
        mix_occ, mix_free, cell_u = s_occ + rest, s_free + rest, ukey % n_cells
        L.index_add_(0, cell_u, torch.log(mix_occ) - torch.log(mix_free))
        obs.index_add_(0, cell_u, torch.ones_like(cell_u))
        p_lo = min(p_lo, float(torch.minimum(mix_occ, mix_free).min()))
        p_hi = max(p_hi, float(torch.maximum(mix_occ, mix_free).max()))
    if stats["entries"]:
        stats["mixed_p_min"], stats["mixed_p_max"] = p_lo, p_hi
    return result()


def loop_log_odds(
    grid: Grid,
    pose_mean: torch.Tensor,
    pose_cov: torch.Tensor | None,
    ranges: torch.Tensor,
    beam_angles: torch.Tensor,
    mounts: torch.Tensor,
    model: BeamModel,
    *,
    pose_points: str | int = "merwe1",
    hit_rule: str = "end",
    generator: torch.Generator | None = None,
    max_chunk_entries: int = 1_000_000,
) -> tuple[torch.Tensor, dict]:
    """The paper's log-odds grid of one loop: :func:`loop_evidence`'s ``log_odds`` and stats.

    Returns:
        L: (H, W) float64 log-odds, exactly 0 where no beam reached; stats as
        :func:`loop_evidence`.
    """
    ev = loop_evidence(grid, pose_mean, pose_cov, ranges, beam_angles, mounts, model, pose_points=pose_points,
                       hit_rule=hit_rule, generator=generator, max_chunk_entries=max_chunk_entries)
    return ev.log_odds, ev.stats


def stack_loops(loops: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stack per-loop log-odds grids into the (T, H, W) tensor ``fit_map`` takes.

    Args:
        loops: T >= 1 tensors of shape (H, W), all the same shape
    Returns:
        (T, H, W) float64
    Raises:
        ValueError: empty list, or grids that are not 2-D of one shape.
    """
    loops = [torch.as_tensor(x) for x in loops]
    if not loops:
        raise ValueError("loops must be a non-empty list of (H, W) grids")
    shape = loops[0].shape
    for t, x in enumerate(loops):
        if x.ndim != 2 or x.shape != shape:
            raise ValueError(f"loops must all be (H, W) = {tuple(shape)} grids; loop {t} has shape {tuple(x.shape)}")
    return torch.stack([x.to(torch.float64) for x in loops], dim=0)
