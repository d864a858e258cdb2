"""Forward beam model: each reading is explained by the cells along its ray (ours).

The per-cell emissions (:mod:`torchmap.model.emission`) give every reading to one cell: the cell it
ended in is "hit", the cells before it "passed". A face lying on a cell border, a little range
noise or a pose error then puts some readings of a wall into the free cell in front of it, and
a per-cell chain can explain those hits only by that cell switching: the false "dynamic" ring
in front of every object. Here a reading is a measurement of the whole ray instead (the
beam_range_finder model of Probabilistic Robotics, ch. 6, on a grid):

- the beam crosses the cells of its ray in order; a cell in state s stops it with probability
  q_s (q_occ for an occupied cell, q_free for a free one, shared by all cells);
- a beam stopped by cell j reads the distance to a surface somewhere in that cell, with
  Gaussian range noise: ``f_j(r) = [Phi((r - d0_j) / sigma) - Phi((r - d1_j) / sigma)] / (d1_j - d0_j)``,
  the density of (uniform over the cell's chord [d0_j, d1_j]) + N(0, sigma^2);
- with probability eps the reading is junk, uniform over [0, max_range] (a spurious return
  that says nothing about any cell);
- a beam that no cell stops reads "no return" (max range).

So ``p(r | m) = eps u + (1 - eps) sum_j [prod_{i<j} (1 - q_{m_i})] q_{m_j} f_j(r)`` for a
finite reading (u = 1 / max_range) and ``(1 - eps) prod_i (1 - q_{m_i})`` for a no-return.

**Inference: structured mean field.** The cells' states are coupled through the rays; the
variational posterior keeps each cell's whole chain (its forward-backward posterior) and
factorises over cells, q(m) = prod_c q_c(m_c,0..T-1). Coordinate ascent on the evidence lower
bound then gives each cell, per step and state, the *expected* log-likelihood of the readings
that reached it with the other cells of each ray at their current marginals,

    e_{c,t}(s) = sum over readings r of step t reaching c of  E_{q(m_-c)}[ log p(r | m_c = s, m_-c) ],

which is an ordinary per-step emission: the batched forward-backward (and the map / em
solvers) run on it unchanged (:func:`ray_messages` returns it as log-odds ``e(occ) - e(free)``).
Per reading the expectation is exact over the ``window`` cells around the reading (all 2^w
joint states enumerated: w = 3 cells by default, the cell holding the reading and its two
neighbours on the ray), and the cells before the window enter through their expected log
transmission, ``log p <= E``'s Jensen side: the bound stays a lower bound of the exact mean-field
bound, which is a lower bound of the log-likelihood. Cells past the window are not observed
by the reading (its range says nothing about them).

Why this removes the false dynamics: a reading just in front of a face costs the free cell in
front only the geometry's odds f_front / f_face (a few, not the 10^8 of log(q_occ / q_free)
when q_free is near 0), and a reading with no plausible cell at all is junk, not a certain
occupation. The passes enter the same likelihood: a free cell that every beam crosses on its
way to the face pays log(1 - q_occ) for being occupied, per beam.

**Parameters** q_occ, q_free, sigma and eps are shared by all cells and learned by EM from the
responsibilities under the same mean field (:func:`update_parameters`: closed form for the
rates and eps, a one-dimensional search for sigma), with Beta priors on the rates as
:class:`torchmap.model.emission.LearnedHitRate`'s.

Units: distances and sigma in the grid's unit; cells are flat indices of the grid.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Sequence

import torch

from torchmap.sensing.beam import BeamModel, compose_poses, ray_segments, traverse_entries
from torchmap.model.grid import Grid

__all__ = [
    "Rays",
    "ForwardParams",
    "RayMessages",
    "trace_rays",
    "loop_rays",
    "log_reading_density",
    "SURFACES",
    "ray_messages",
    "update_parameters",
]

#: The cells a reading "sees" beyond the one it ended in: the traced ray runs this many cells
#: past the reading, so the window can hold the cell behind it.
LOOKAHEAD_CELLS = 2.0


@dataclass
class Rays:
    """The rays of a run (or of one step), as one flat list of (ray, cell) entries.

    Attributes:
        step: (R,) int64 step (loop or window) of each ray
        reading: (R,) float64 the range read  # [unit]; max_range for a no-return
        no_return: (R,) bool the beam read no return (nothing stopped it before max range)
        offsets: (R + 1,) int64 the entries of ray k are ``offsets[k]:offsets[k + 1]``
        cell: (E,) int64 flat cell index of each entry, in the order the ray crosses them
        d0: (E,) float64 distance from the sensor at which the ray enters the cell  # [unit]
        d1: (E,) float64 distance at which it leaves it (the traced end for the last cell)
        max_range: the sensor's maximum range (the junk readings' support)  # [unit]
        pose_var: (R,) float64 variance of the sensor's position along the ray (the pose
            covariance projected on the beam direction)  # [unit^2]; None = known poses
    """

    step: torch.Tensor
    reading: torch.Tensor
    no_return: torch.Tensor
    offsets: torch.Tensor
    cell: torch.Tensor
    d0: torch.Tensor
    d1: torch.Tensor
    max_range: float
    pose_var: torch.Tensor | None = None

    def __post_init__(self) -> None:
        R = self.step.shape[0]
        if self.pose_var is None:
            self.pose_var = torch.zeros(R, dtype=torch.float64)
        for name in ("reading", "no_return", "pose_var"):
            if getattr(self, name).shape != (R,):
                raise ValueError(f"Rays.{name} must be ({R},), got {tuple(getattr(self, name).shape)}")
        if self.offsets.shape != (R + 1,):
            raise ValueError(f"Rays.offsets must be ({R + 1},), got {tuple(self.offsets.shape)}")
        E = int(self.offsets[-1]) if R else 0
        for name in ("cell", "d0", "d1"):
            if getattr(self, name).shape != (E,):
                raise ValueError(f"Rays.{name} must be ({E},), got {tuple(getattr(self, name).shape)}")
        if not self.max_range > 0:
            raise ValueError(f"Rays.max_range must be > 0, got {self.max_range!r}")

    @property
    def n_rays(self) -> int:
        return int(self.step.shape[0])

    @property
    def n_entries(self) -> int:
        return int(self.cell.shape[0])

    def ray_of_entry(self) -> torch.Tensor:
        """(E,) int64 the ray each entry belongs to."""
        counts = self.offsets[1:] - self.offsets[:-1]
        return torch.repeat_interleave(torch.arange(self.n_rays, dtype=torch.int64), counts)

    @classmethod
    def concat(cls, parts: Sequence["Rays"]) -> "Rays":
        """The rays of several steps (or chunks) as one set; ``max_range`` must agree."""
        parts = list(parts)
        if not parts:
            raise ValueError("Rays.concat needs at least one part")
        ranges = {p.max_range for p in parts}
        if len(ranges) != 1:
            raise ValueError(f"rays with different max_range cannot be joined: {sorted(ranges)}")
        sizes = torch.tensor([0] + [p.n_entries for p in parts], dtype=torch.int64).cumsum(0)
        offsets = torch.cat([parts[0].offsets[:1]] + [p.offsets[1:] + sizes[k] for k, p in enumerate(parts)])
        cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
        return cls(step=cat("step"), reading=cat("reading"), no_return=cat("no_return"), offsets=offsets,
                   cell=cat("cell"), d0=cat("d0"), d1=cat("d1"), max_range=parts[0].max_range,
                   pose_var=cat("pose_var"))


def trace_rays(
    grid: Grid,
    sensor: torch.Tensor,
    angle: torch.Tensor,
    reading: torch.Tensor,
    no_return: torch.Tensor,
    step: torch.Tensor,
    max_range: float,
    *,
    lookahead: float | None = None,
    max_chunk_entries: int = 2_000_000,
    pose_var: torch.Tensor | None = None,
) -> Rays:
    """Trace rays through the grid with the entry and exit distance of every cell.

    A finite reading is traced ``lookahead`` past the reading (the cell behind the one it ended
    in may have stopped it, range noise aside); a no-return to ``max_range``. Cells outside the
    grid are left out.

    Args:
        grid: the grid
        sensor: (R, 3) sensor poses in the world (x, y, phi)  # [unit, unit, rad]
        angle: (R,) beam angle relative to the sensor's heading  # [rad]
        reading: (R,) range read  # [unit] (for a no-return: max_range)
        no_return: (R,) bool
        step: (R,) int64 step of each ray
        max_range: the sensor's maximum range  # [unit]
        lookahead: how far past a finite reading to trace  # [unit]; default
            ``LOOKAHEAD_CELLS`` resolutions
        max_chunk_entries: bound on (rays x cells per ray) traced at once (memory)
        pose_var: (R,) variance of the sensor position along each ray  # [unit^2]; None = 0
    Returns:
        Rays (their order: sorted by traced length, so that chunks pad little)
    """
    sensor = torch.as_tensor(sensor, dtype=torch.float64)
    angle = torch.as_tensor(angle, dtype=torch.float64)
    reading = torch.as_tensor(reading, dtype=torch.float64)
    no_return = torch.as_tensor(no_return, dtype=torch.bool)
    step = torch.as_tensor(step, dtype=torch.int64)
    R = reading.shape[0]
    if sensor.shape != (R, 3) or angle.shape != (R,) or no_return.shape != (R,) or step.shape != (R,):
        raise ValueError("sensor must be (R, 3) and angle, no_return, step (R,) for R readings")
    if lookahead is None:
        lookahead = LOOKAHEAD_CELLS * grid.resolution
    reach = torch.where(no_return, torch.full_like(reading, float(max_range)), reading + lookahead)
    start, end = ray_segments(sensor, angle, reach)
    i0, j0 = grid.ij_of(start)
    i1, j1 = grid.ij_of(end)
    width = ((i1 - i0).abs() + (j1 - j0).abs() + 1).clamp_max(grid.H + grid.W + 3)
    order = torch.argsort(width, stable=True)
    pv = torch.zeros(R, dtype=torch.float64) if pose_var is None else torch.as_tensor(pose_var, dtype=torch.float64)
    sensor, angle, reading, no_return, step = sensor[order], angle[order], reading[order], no_return[order], step[order]
    pv = pv[order]
    reach, start, end, width = reach[order], start[order], end[order], width[order]

    cells, d0s, d1s, counts = [], [], [], []
    a = 0
    while a < R:
        # as many rays as fit, padded to the widest of the chunk (rays are sorted by width)
        fits = (torch.arange(a + 1, R + 1) - a) * width[a:] <= max_chunk_entries
        b = a + max(1, int(fits.sum()))
        flat, n_events, entry = traverse_entries(grid, start[a:b], end[a:b])  # (r, E+1) x2
        dist = entry * reach[a:b, None]  # entry distances, inf past the end
        exit_ = torch.cat([dist[:, 1:], torch.full_like(dist[:, :1], math.inf)], dim=1)
        slot = torch.arange(flat.shape[1])
        last = slot[None, :] == n_events[:, None]
        exit_ = torch.where(last, reach[a:b, None].expand_as(exit_), exit_)
        keep = (slot[None, :] <= n_events[:, None]) & (flat >= 0)
        cells.append(flat[keep])
        d0s.append(dist[keep])
        d1s.append(exit_[keep])
        counts.append(keep.sum(dim=1))
        a = b
    count = torch.cat(counts) if counts else torch.zeros(0, dtype=torch.int64)
    offsets = torch.zeros(R + 1, dtype=torch.int64)
    offsets[1:] = count.cumsum(0)
    cat = lambda xs, dt: torch.cat(xs) if xs else torch.zeros(0, dtype=dt)  # noqa: E731
    return Rays(step=step, reading=reading, no_return=no_return, offsets=offsets, cell=cat(cells, torch.int64),
                d0=cat(d0s, torch.float64), d1=cat(d1s, torch.float64), max_range=float(max_range), pose_var=pv)


def loop_rays(
    grid: Grid,
    pose: torch.Tensor,
    ranges: torch.Tensor,
    beam_angles: torch.Tensor,
    mounts: torch.Tensor,
    model: BeamModel,
    step: int | torch.Tensor,
    *,
    lookahead: float | None = None,
    pose_cov: torch.Tensor | None = None,
) -> Rays:
    """The rays of readings at their mean poses (one step's, or several steps' at once).

    Args:
        grid: the grid
        pose: (P, 3) robot poses at the P readings  # [unit, unit, rad]
        ranges: (P, B) readings  # [unit]; the range rules of ``model`` apply (invalid readings
            dropped, >= max_range a no-return)
        beam_angles: (B,) beam angles relative to their sensor's heading  # [rad]
        mounts: (B, 3) or (3,) sensor poses on the robot
        model: the range rules (min_range, max_range)
        step: the step index of these readings, or (P,) int64 the step of each pose
        lookahead: see :func:`trace_rays`
        pose_cov: (P, 3, 3) pose covariances, or None (known poses): each ray carries the
            variance of its sensor's position along its direction, u^T Sigma_xy u
    Returns:
        Rays of the valid readings
    """
    pose = torch.as_tensor(pose, dtype=torch.float64)
    z = torch.as_tensor(ranges, dtype=torch.float64)
    angles = torch.as_tensor(beam_angles, dtype=torch.float64)
    m = torch.as_tensor(mounts, dtype=torch.float64)
    if m.shape == (3,):
        m = m.expand(angles.shape[0], 3)
    if pose.ndim != 2 or pose.shape[1] != 3 or z.shape != (pose.shape[0], angles.shape[0]):
        raise ValueError(f"pose must be (P, 3) and ranges (P, B), got {tuple(pose.shape)} and {tuple(z.shape)}")
    readings = model.readings(z)
    p, b = readings.valid.nonzero(as_tuple=True)
    sensor = compose_poses(pose[p], m[b])
    steps = torch.as_tensor(step, dtype=torch.int64).expand(pose.shape[0])
    pose_var = None
    if pose_cov is not None:
        cov = torch.as_tensor(pose_cov, dtype=torch.float64)[p, :2, :2]  # (R, 2, 2)
        direction = sensor[:, 2] + angles[b]
        u = torch.stack([torch.cos(direction), torch.sin(direction)], dim=-1)  # (R, 2)
        pose_var = torch.einsum("ri,rij,rj->r", u, cov, u).clamp_min(0.0)
    return trace_rays(grid, sensor, angles[b], readings.length[p, b], ~readings.hit[p, b], steps[p], model.max_range,
                      lookahead=lookahead, pose_var=pose_var)


@dataclass(frozen=True)
class ForwardParams:
    """The forward model's shared parameters.

    Attributes:
        q_occ: probability that an occupied cell stops a beam that reaches it
        q_free: probability that a free cell stops it (a spurious return from free space)
        sigma: range noise standard deviation at range 0  # [unit]
        sigma_rel: its growth with the range: sd(r) = sqrt(sigma^2 + (sigma_rel r)^2) (a
            triangulating IR sensor's noise grows with the distance; a lidar's barely)
        pose_scale: the share of the pose covariance's spread along the ray that the reading
            still carries (the eq 74/97 pose uncertainty, as a range spread; below 1 when the
            poses used are better than the covariance says, e.g. after alignment):
            sd^2 = sigma^2 + (sigma_rel r)^2 + pose_scale^2 u^T Sigma u
        eps: probability that a finite reading is junk (uniform over [0, max_range])
    """

    q_occ: float = 0.5
    q_free: float = 0.01
    sigma: float = 0.5
    sigma_rel: float = 0.0
    pose_scale: float = 0.0
    eps: float = 0.01

    def noise_sd(self, r: torch.Tensor, pose_var: torch.Tensor | float = 0.0) -> torch.Tensor:
        """(...) sd of a reading at range r from a sensor whose position along the ray has
        variance pose_var  # [unit]"""
        return torch.sqrt(self.sigma**2 + (self.sigma_rel * r) ** 2 + self.pose_scale**2 * pose_var)

    def __post_init__(self) -> None:
        if not (0.0 < self.q_free < self.q_occ < 1.0):
            raise ValueError(f"ForwardParams needs 0 < q_free < q_occ < 1, got {self.q_occ!r}, {self.q_free!r}")
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ValueError(f"ForwardParams.sigma must be > 0, got {self.sigma!r}")
        for name in ("sigma_rel", "pose_scale"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"ForwardParams.{name} must be >= 0, got {v!r}")
        if not (0.0 < self.eps < 1.0):
            raise ValueError(f"ForwardParams.eps must be in (0, 1), got {self.eps!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _log_diff_ndtr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """log(Phi(a) - Phi(b)) for a >= b, accurate in both tails."""
    # In the upper tail Phi(a) and Phi(b) are both near 1: use Phi(-b) - Phi(-a) instead.
    upper = b > 0
    hi = torch.where(upper, -b, a)
    lo = torch.where(upper, -a, b)
    lhi, llo = torch.special.log_ndtr(hi), torch.special.log_ndtr(lo)
    return lhi + torch.log1p(-torch.exp((llo - lhi).clamp_max(0.0)))


#: Where a cell that stops a beam puts the surface the reading measures: "entry" (where the ray
#: enters the cell: the reading ~ N(d0, sd^2); the forward model of the entry hit rule) or
#: "chord" (anywhere along the ray's chord through the cell, uniformly: U(d0, d1) + N(0, sd^2)).
SURFACES = ("entry", "chord")


def log_reading_density(r: torch.Tensor, d0: torch.Tensor, d1: torch.Tensor, sigma,
                        surface: str = "chord") -> torch.Tensor:
    """log f(r): density of a reading from the surface of a cell the ray crosses over [d0, d1].

    ``surface = "chord"``: a surface uniform in [d0, d1] plus N(0, sigma^2) noise (for a chord
    shorter than 1e-9 sigma, the normal density at d0); "entry": N(d0, sigma^2).

    Args:
        r, d0, d1: broadcastable tensors  # [unit]; d1 >= d0
        sigma: range noise std, a float or a tensor broadcastable against r  # [unit]
        surface: one of :data:`SURFACES`
    Returns:
        log density  # [1 / unit]
    """
    if surface == "entry":
        sd = torch.as_tensor(sigma, dtype=torch.as_tensor(r).dtype)
        a = (r - d0) / sd
        return -0.5 * a * a - torch.log(sd * math.sqrt(2.0 * math.pi))
    if surface != "chord":
        raise ValueError(f"surface must be one of {SURFACES}, got {surface!r}")
    chord = d1 - d0
    short = chord < 1e-9 * sigma
    a = (r - d0) / sigma
    b = (r - d1) / sigma
    safe_chord = torch.where(short, torch.ones_like(chord), chord)
    band = _log_diff_ndtr(a, torch.where(short, a - 1.0, b)) - torch.log(safe_chord)
    point = -0.5 * a * a - torch.log(torch.as_tensor(sigma, dtype=a.dtype) * math.sqrt(2.0 * math.pi))
    return torch.where(short, point, band)


@dataclass
class RayMessages:
    """What one mean-field sweep over the rays gives.

    Attributes:
        e_occ, e_free: (T * N,) float64 per (step, cell) expected log-likelihood of the readings
            that reached the cell given its state (flat index ``t * N + cell``); 0 where none
        seen: (T * N,) bool the (step, cell) pairs some reading observed
        expected_loglik: sum over readings of E_q[log p(r | m)] (the bound's data term)
        stats: sufficient statistics of :func:`update_parameters` and counts for the report
    """

    e_occ: torch.Tensor
    e_free: torch.Tensor
    seen: torch.Tensor
    expected_loglik: float
    stats: dict

    def log_odds(self, T: int, shape: tuple[int, int]) -> torch.Tensor:
        """(T, H, W) per-step log-odds e_occ - e_free, exactly 0 where nothing was seen."""
        L = torch.where(self.seen, self.e_occ - self.e_free, torch.zeros_like(self.e_occ))
        return L.reshape(T, *shape)


def _segment_sum(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    return torch.zeros(n, dtype=values.dtype).index_add_(0, index, values)


def ray_messages(
    rays: Rays,
    occupancy: torch.Tensor,
    params: ForwardParams,
    *,
    window: int = 5,
    reach: float = 3.0,
    surface: str = "entry",
    min_responsibility: float = 0.05,
    chunk_entries: int = 1_000_000,
) -> RayMessages:
    """One mean-field sweep: every cell's per-step emission from the rays (module docstring).

    Args:
        rays: the run's rays
        occupancy: (T, N) float p(m_{c,t} = occupied) of every step and flat cell (the chains'
            smoothed posteriors; for cells no step observed, their stationary occupancy)
        params: the forward model's parameters
        window: the most cells around a finite reading whose joint states are enumerated
            (2^window combinations); >= 1
        reach: the window holds the cells within ``reach`` sigma of the reading (at most
            ``window`` of them, from the cell before the reading's own)
        surface: where a stopping cell's surface lies, one of :data:`SURFACES`
        min_responsibility: a cell past the one a reading ended in counts as observed by that
            reading only when it stopped the beam with at least this posterior probability
        chunk_entries: bound on the entries handled at once for the cells before the window
    Returns:
        RayMessages
    """
    occ = torch.as_tensor(occupancy, dtype=torch.float64)
    if occ.ndim != 2:
        raise ValueError(f"occupancy must be (T, N), got {tuple(occ.shape)}")
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    T, N = occ.shape
    occ_flat = occ.reshape(-1).clamp(1e-12, 1.0 - 1e-12)
    R, E = rays.n_rays, rays.n_entries
    q = torch.tensor([params.q_occ, params.q_free], dtype=torch.float64)  # state 0 occupied, 1 free
    log_q, log_1mq = torch.log(q), torch.log1p(-q)
    log_junk = math.log(params.eps) - math.log(rays.max_range)
    log_real = math.log1p(-params.eps)

    ray_e = rays.ray_of_entry()

    def per_entry(x: torch.Tensor) -> torch.Tensor:  # (R, ...) -> (E, ...): each entry's ray's value
        return x.index_select(0, ray_e)  # index_select: a plain gather, 3-4x faster than x[ray_e]

    key = per_entry(rays.step) * N + rays.cell  # (E,) flat (step, cell)
    mu = occ_flat.index_select(0, key)  # (E,)
    xbar = mu * log_1mq[0] + (1.0 - mu) * log_1mq[1]  # (E,) expected log transmission of each entry
    first = rays.offsets[:-1]  # (R,)
    n_of_ray = rays.offsets[1:] - first
    finite = ~rays.no_return

    # --- the window of each finite ray: the cells within `reach` sigma of the reading (a ray
    # that grazes a face crosses several cells within a few sigma of it), from the cell before
    # the one holding the reading (the last cell entered at or before it), at most `window` ---
    pos = torch.arange(E, dtype=torch.int64)
    r_e = per_entry(rays.reading)
    before = rays.d0 <= r_e
    k_star = torch.full((R,), -1, dtype=torch.int64).scatter_reduce_(
        0, ray_e, torch.where(before, pos, torch.full_like(pos, -1)), "amax")
    k_star = torch.where(k_star < 0, first, k_star)  # reading before the grid: the first cell
    sd_ray = params.noise_sd(rays.reading, rays.pose_var)  # (R,)
    band = reach * per_entry(sd_ray)
    near = rays.d1 > r_e - band  # cells not wholly before the reading's band
    w0 = torch.full((R,), E, dtype=torch.int64).scatter_reduce_(
        0, ray_e, torch.where(near, pos, torch.full_like(pos, E)), "amin")
    w0 = torch.minimum(torch.maximum(w0, k_star - 1), k_star)
    ahead = rays.d0 < r_e + band  # cells entered within the band
    w_last = torch.full((R,), -1, dtype=torch.int64).scatter_reduce_(
        0, ray_e, torch.where(ahead, pos, torch.full_like(pos, -1)), "amax")
    w_len = (torch.maximum(w_last, k_star) - w0 + 1).clamp(1, window)  # (R,)
    w0 = torch.where(finite, w0, rays.offsets[1:])  # no-return rays: every entry is a pass
    in_prefix = pos < per_entry(w0)  # (E,) the entry lies before its ray's window

    # expected log transmission through the cells before the window, per ray
    EX = _segment_sum(torch.where(in_prefix, xbar, torch.zeros_like(xbar)), ray_e, R)  # (R,)

    # window tensors (Rf, w): padding slots never stop the beam and transmit it (q = 0)
    fr = finite.nonzero().squeeze(-1)  # (Rf,)
    Rf = fr.numel()
    wpos = w0[fr, None] + torch.arange(window)[None, :]  # (Rf, w) entry index
    wvalid = (wpos < rays.offsets[fr + 1, None]) & (torch.arange(window)[None, :] < w_len[fr, None])
    wpos_safe = torch.where(wvalid, wpos, torch.zeros_like(wpos))
    r_f = rays.reading[fr]
    if E:
        logf = log_reading_density(r_f[:, None], rays.d0[wpos_safe], rays.d1[wpos_safe], sd_ray[fr, None], surface)
        mu_w = mu[wpos_safe]
    else:
        logf = torch.zeros(Rf, window, dtype=torch.float64)
        mu_w = torch.zeros(Rf, window, dtype=torch.float64)
    logf = torch.where(wvalid, logf, torch.full_like(logf, -math.inf))
    mu_w = torch.where(wvalid, mu_w, torch.zeros_like(mu_w))

    # joint states of the window: bit k of combination c set = slot k occupied (state 0)
    C = 1 << window
    bits = ((torch.arange(C)[:, None] >> torch.arange(window)[None, :]) & 1).bool()  # (C, w)
    state = (~bits).long()  # (C, w) 0 occupied, 1 free
    stop_lq = torch.where(wvalid[:, None, :], log_q[state][None], torch.full((1, C, window), -math.inf,
                                                                            dtype=torch.float64))  # (Rf, C, w)
    pass_lq = torch.where(wvalid[:, None, :], log_1mq[state][None], torch.zeros(1, C, window, dtype=torch.float64))
    log_T = torch.cumsum(pass_lq, dim=2) - pass_lq  # (Rf, C, w) log transmission to slot k within the window
    term = log_T + stop_lq + logf[:, None, :]  # (Rf, C, w) log P(stop at k, read r | combination)
    log_S = torch.logsumexp(term, dim=2)  # (Rf, C)
    log_mu = torch.log(mu_w.clamp_min(1e-300))
    log_1mmu = torch.log1p(-mu_w)
    logfac = torch.where(bits[None], log_mu[:, None, :], log_1mmu[:, None, :])  # (Rf, C, w)
    logfac = torch.where(wvalid[:, None, :], logfac, torch.where(bits[None], torch.tensor(-math.inf, dtype=torch.float64),
                                                                 torch.tensor(0.0, dtype=torch.float64)))
    log_P = logfac.sum(dim=2)  # (Rf, C)
    P = torch.exp(log_P)
    lj = torch.full_like(log_S, log_junk)
    G = torch.logaddexp(lj, log_real + EX[fr, None] + log_S)  # (Rf, C) log p(r | combination)

    # window cells: E over the other window cells given the cell's own state
    e_win = torch.zeros(Rf, window, 2, dtype=torch.float64)
    for k in range(window):  # window is a small constant (3): a loop over its slots, not over cells
        own = logfac[:, :, k]
        w_minus = torch.exp(torch.where(torch.isfinite(log_P), log_P - own, log_P))  # (Rf, C) P(m_-k)
        for s in (0, 1):
            sel = (state[:, k] == s)[None, :]
            e_win[:, k, s] = (torch.where(sel, w_minus, torch.zeros_like(w_minus)) * G).sum(dim=1)

    # responsibilities (for the parameters and the "observed" rule)
    rho_junk = torch.exp(lj - G)  # (Rf, C)
    rho_stop = torch.exp(log_real + EX[fr, None, None] + term - G[:, :, None])  # (Rf, C, w)
    junk = (P * rho_junk).sum(dim=1)  # (Rf,) posterior probability the reading is junk
    p_stop = P[:, :, None] * rho_stop  # (Rf, C, w) P(combination) x P(slot k stopped it | combination)
    omega = p_stop.sum(dim=1)  # (Rf, w) posterior probability slot k stopped it
    expected_finite = (P * G).sum(dim=1)  # (Rf,)
    stops = torch.zeros(2, dtype=torch.float64)
    passes = torch.zeros(2, dtype=torch.float64)
    # a window slot passed the beam when a later slot stopped it
    later = torch.flip(torch.cumsum(torch.flip(rho_stop, [2]), 2), [2]) - rho_stop  # (Rf, C, w)
    p_later = P[:, :, None] * later
    wvalid_f = wvalid[:, None, :].to(torch.float64)
    for s in (0, 1):
        sel = (state == s)[None].to(torch.float64)  # (1, C, w); float masks: a bool operand takes torch's slow casting loop
        stops[s] = (p_stop * sel).sum()
        passes[s] = (p_later * sel * wvalid_f).sum()

    # --- the cells before the window (and every cell of a no-return ray) -------------------
    e_occ = torch.zeros(T * N, dtype=torch.float64)
    e_free = torch.zeros(T * N, dtype=torch.float64)
    seen = torch.zeros(T * N, dtype=torch.bool)
    real_of_ray = torch.ones(R, dtype=torch.float64)
    real_of_ray[fr] = 1.0 - junk
    pidx = in_prefix.nonzero().squeeze(-1)
    ray_p = ray_e.index_select(0, pidx)  # (n_prefix,) the ray of each prefix entry
    # no-return rays: log p = log(1 - eps) + sum_i log(1 - q_{m_i}): exact, linear in each cell
    nr = pidx[rays.no_return.index_select(0, ray_p)]
    e_occ.index_add_(0, key[nr], torch.full((nr.numel(),), float(log_1mq[0]), dtype=torch.float64))
    e_free.index_add_(0, key[nr], torch.full((nr.numel(),), float(log_1mq[1]), dtype=torch.float64))
    seen[key[nr]] = True
    # finite rays: E over the window of log p with the cell's transmission set by its state
    fpre = pidx[finite.index_select(0, ray_p)]
    row_of_ray = torch.full((R,), -1, dtype=torch.int64)
    row_of_ray[fr] = torch.arange(Rf)
    for c0 in range(0, fpre.numel(), max(1, chunk_entries // (2 * C))):
        idx = fpre[c0 : c0 + max(1, chunk_entries // (2 * C))]
        ray_i, key_i = ray_e.index_select(0, idx), key.index_select(0, idx)
        row = row_of_ray.index_select(0, ray_i)
        base = log_real + (EX.index_select(0, ray_i) - xbar.index_select(0, idx))[:, None] + log_S.index_select(0, row)
        P_row, junk_floor = P.index_select(0, row), torch.full_like(base, log_junk)  # (n, C)
        for s, out in ((0, e_occ), (1, e_free)):
            g = torch.logaddexp(junk_floor, base + log_1mq[s])
            out.index_add_(0, key_i, (P_row * g).sum(dim=1))
        seen[key_i] = True
    mu_p, real_p = mu.index_select(0, pidx), real_of_ray.index_select(0, ray_p)
    passes[0] += (mu_p * real_p).sum()
    passes[1] += ((1.0 - mu_p) * real_p).sum()

    # window cells: those up to the reading's own cell are observed; past it, only a cell that
    # plausibly stopped the beam
    wkey = key[wpos_safe]  # (Rf, w)
    keep = wvalid & ((wpos <= k_star[fr, None]) | (omega >= min_responsibility))
    e_occ.index_add_(0, wkey[keep], e_win[..., 0][keep])
    e_free.index_add_(0, wkey[keep], e_win[..., 1][keep])
    seen[wkey[keep]] = True

    expected = float(expected_finite.sum()) + float(xbar[nr].sum()) + log_real * int(rays.no_return.sum())
    stats = {
        "stops": stops, "passes": passes, "junk": float(junk.sum()), "readings": R,
        "finite": int(Rf), "no_return": int(rays.no_return.sum()),
        # the sigma M-step: every window slot's reading, chord and posterior stopping weight
        "sigma_data": (r_f[:, None].expand_as(logf)[wvalid], rays.d0[wpos_safe][wvalid],
                       rays.d1[wpos_safe][wvalid], omega[wvalid], rays.pose_var[fr, None].expand_as(logf)[wvalid]),
        "surface": surface,
        "mean_junk": float(junk.mean()) if Rf else 0.0,
    }
    return RayMessages(e_occ=e_occ, e_free=e_free, seen=seen, expected_loglik=expected, stats=stats)


def _golden_max(obj, lo: float, hi: float, iters: int = 30) -> float:
    """argmax of a unimodal obj(x) over [lo, hi] (golden section on log x)."""
    a, b = math.log(lo), math.log(hi)
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = obj(math.exp(c)), obj(math.exp(d))
    for _ in range(iters):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = obj(math.exp(c))
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = obj(math.exp(d))
    return math.exp((a + b) / 2.0)


def _best_noise(r, d0, d1, w, pv, lo: float, hi: float, current: tuple[float, float, float],
                learn: Sequence[str], surface: str = "chord", rounds: int = 3) -> tuple[float, float, float]:
    """argmax over (sigma, sigma_rel, pose_scale) of sum w log f(r; d0, d1, sd) with
    sd^2 = sigma^2 + (sigma_rel r)^2 + pose_scale^2 pv, by alternating golden-section searches
    (sigma in [lo, hi], sigma_rel in [1e-5, 0.2], pose_scale in [1e-3, 3])."""
    if w.numel() == 0 or float(w.sum()) <= 0:
        return current
    keep = w > 1e-6
    r, d0, d1, w, pv = r[keep], d0[keep], d1[keep], w[keep], pv[keep]

    def obj(x: tuple[float, float, float]) -> float:
        sigma, rel, scale = x
        sd = torch.sqrt(sigma**2 + (rel * r) ** 2 + scale**2 * pv)
        return float((w * log_reading_density(r, d0, d1, sd, surface)).sum())

    x = list(current)
    best = obj(tuple(x))
    searches = [(0, lo, hi, "sigma"), (1, 1e-5, 0.2, "sigma_rel"), (2, 1e-3, 3.0, "pose_scale")]
    searches = [sr for sr in searches if sr[3] in learn and (sr[3] != "pose_scale" or float(pv.max()) > 0)]
    for _ in range(rounds if len(searches) > 1 else 1):
        for k, a, b, _name in searches:
            def along(v: float, k: int = k) -> float:
                y = list(x)
                y[k] = v
                return obj(tuple(y))

            v = _golden_max(along, a, b)
            if along(v) >= best:
                x[k], best = v, along(v)
    return tuple(x)


def update_parameters(
    messages: RayMessages,
    params: ForwardParams,
    *,
    resolution: float,
    prior_occ: tuple[float, float] = (1.0, 1.0),
    prior_free: tuple[float, float] = (1.0, 1.0),
    prior_eps: tuple[float, float] = (1.0, 1.0),
    learn: Sequence[str] = ("q_occ", "q_free", "sigma", "sigma_rel", "pose_scale", "eps"),
    sigma_bounds: tuple[float, float] = (0.02, 3.0),
) -> ForwardParams:
    """M-step of the shared parameters from one sweep's responsibilities.

    q_s = (stops_s + a_s - 1) / (stops_s + passes_s + a_s + b_s - 2) (Beta(a_s, b_s) priors),
    eps likewise from the readings' junk posteriors, (sigma, sigma_rel, pose_scale) maximising
    the expected log density of the readings given the cell that stopped them (sigma within
    ``sigma_bounds`` resolutions; pose_scale only for rays with a pose variance).

    Args:
        messages: the sweep's :class:`RayMessages`
        params: the current parameters (kept for what is not learned)
        resolution: the grid's cell size  # [unit]
        prior_occ, prior_free, prior_eps: Beta (a, b) priors, a, b >= 1
        learn: the parameters to update
        sigma_bounds: (low, high) bounds of sigma in cells
    Returns:
        the new ForwardParams
    """
    st = messages.stats
    new = {}
    for name, s, (a, b) in (("q_occ", 0, prior_occ), ("q_free", 1, prior_free)):
        if name in learn:
            num = float(st["stops"][s]) + a - 1.0
            den = float(st["stops"][s] + st["passes"][s]) + a + b - 2.0
            if den > 0:
                new[name] = min(max(num / den, 1e-9), 1.0 - 1e-9)
    if "eps" in learn:
        a, b = prior_eps
        den = st["readings"] + a + b - 2.0
        if den > 0:
            new["eps"] = min(max((st["junk"] + a - 1.0) / den, 1e-9), 0.5)
    if {"sigma", "sigma_rel", "pose_scale"} & set(learn):
        r, d0, d1, w, pv = st["sigma_data"]
        new["sigma"], new["sigma_rel"], new["pose_scale"] = _best_noise(
            r, d0, d1, w, pv, sigma_bounds[0] * resolution, sigma_bounds[1] * resolution,
            (params.sigma, params.sigma_rel, params.pose_scale), learn, st.get("surface", "chord"))
    out = replace(params, **new)
    if not out.q_free < out.q_occ:  # keep the states' meaning (an occupied cell stops more beams)
        out = replace(out, q_free=min(out.q_free, 0.5 * out.q_occ))
    return out
