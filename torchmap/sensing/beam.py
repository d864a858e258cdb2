"""Beam model and exact ray traversal: range readings -> which cells a beam passed or hit.

Three pieces, kept apart so that each can be checked on its own:

* :func:`traverse` — exact Amanatides-Woo grid traversal of many segments at once;
* :class:`BeamModel` — the paper's inverse sensor model (Section 6.4) and the rules that turn
  raw range readings into beam lengths (max range -> free beam, invalid readings dropped and
  counted);
* :class:`ScanLayout` and :func:`beam_segments` — the generic scan geometry: sensor mounts on
  the robot, beam angles relative to each sensor's heading. The paper's two IR sensors at
  +-30 degrees and a 180-beam lidar are two layouts of the same code.

Units are the run's unit (cm for the paper's experiment, m for lidar logs) and radians.
Cells are flat indices ``i * W + j`` of :class:`torchmap.model.grid.Grid` (row i along y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchmap.model.grid import Grid
from torchmap.sensing.beam_params import BeamParams

__all__ = [
    "traverse",
    "traverse_steps",
    "traverse_entries",
    "BeamModel",
    "BeamReadings",
    "ScanLayout",
    "compose_poses",
    "sensor_poses",
    "ray_segments",
    "beam_segments",
    "READING_KEYS",
]

#: The keys of ``BeamReadings.counts`` (:meth:`BeamModel.readings`), which runs sum over steps.
READING_KEYS = ("readings", "valid", "hits", "no_return", "nan", "negative", "below_min")


# --------------------------------------------------------------------------------------
# Exact grid traversal
# --------------------------------------------------------------------------------------
def _axis_crossings(
    g0: torch.Tensor, g1: torch.Tensor, n_lines: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Crossings of one axis' grid lines by segments, in grid units (cell side = 1).

    The start and end cells are ``floor(g0)`` and ``floor(g1)``. Both are clamped to
    ``[-1, n_lines]`` (one cell outside the grid on each side): crossings of lines farther
    out happen while the segment is outside the grid on this axis, so they can change no
    in-grid cell, and clamping bounds the work by the grid size even for a pose far outside.

    Args:
        g0, g1: (B,) start / end coordinate along the axis, grid units from the origin
        n_lines: number of cells along the axis (W for x, H for y)
    Returns:
        c0: (B,) int64 clamped start cell index along the axis
        step: (B,) int64 +1 / -1 / 0, the direction of travel in cells
        n: (B,) int64 number of crossings
        t: (B, K) float64 parameter in [0, 1] of the k-th crossing (sorted), +inf padding
    """
    c0 = torch.floor(g0).to(torch.int64).clamp(-1, n_lines)
    c1 = torch.floor(g1).to(torch.int64).clamp(-1, n_lines)
    n = (c1 - c0).abs()  # (B,) number of crossings
    step = torch.sign(c1 - c0)
    k_max = int(n.max()) if n.numel() else 0
    k = torch.arange(1, k_max + 1, device=g0.device)  # (K,)
    # Moving up, the k-th line crossed is c0 + k; moving down it is c0 - k + 1 (the cell's own
    # lower line), so floor() of every point of the segment agrees with the cell we are in.
    line = c0[:, None] + torch.where(step[:, None] > 0, k[None, :], 1 - k[None, :])  # (B, K)
    delta = g1 - g0
    safe = torch.where(delta == 0, torch.ones_like(delta), delta)
    t = (line.to(g0.dtype) - g0[:, None]) / safe[:, None]  # (B, K)
    t = torch.where(k[None, :] <= n[:, None], t, torch.full_like(t, math.inf))
    return c0, step, n, t


def traverse(grid: Grid, start: torch.Tensor, end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact cell traversal (Amanatides-Woo) of B straight segments at once.

    Every cell the closed segment from ``start`` to ``end`` passes through is listed, in order
    from the start cell to the end cell, both included. Cells outside the grid are left out (a
    segment may start outside, cross the grid and leave). A point on a grid line belongs to
    the cell above / right of it (``floor`` convention of :meth:`Grid.ij_of`), so a segment
    running exactly along a grid line traverses the row above it / the column right of it.

    Tie rule at cell corners: when a segment crosses a vertical and a horizontal grid line at
    the same parameter (it passes exactly through a corner) the x step is taken first, so the
    diagonal neighbour is reached through the edge neighbour in the x direction. Every segment
    therefore visits exactly ``1 + |dj| + |di|`` cells (before clipping to the grid).

    All crossings are computed in closed form and the x and y crossings are merged per segment
    with ``searchsorted``; no Python loop over segments or steps.

    Args:
        grid: the grid
        start: (B, 2) world start points (x, y)  # [unit]
        end: (B, 2) world end points (x, y)  # [unit]
    Returns:
        cells: (B, S) int64 flat cell indices ``i * W + j`` in traversal order, -1 padding;
            S = max(counts) (S = 0 when no segment touches the grid)
        counts: (B,) int64 number of in-grid cells of each segment
    Raises:
        ValueError: if start / end are not (B, 2) of the same shape or hold NaN / inf.
    """
    start = torch.as_tensor(start)
    end = torch.as_tensor(end)
    if start.ndim != 2 or start.shape[-1] != 2 or start.shape != end.shape:
        raise ValueError(
            f"start and end must both be (B, 2) world points, got {tuple(start.shape)} and {tuple(end.shape)}"
        )
    dtype = start.dtype if start.is_floating_point() else torch.float64
    start = start.to(dtype)
    end = end.to(dtype)
    if not bool(torch.isfinite(start).all()):
        raise ValueError("start must hold finite numbers (found NaN or inf)")
    if not bool(torch.isfinite(end).all()):
        raise ValueError("end must hold finite numbers (found NaN or inf)")
    flat, n_events = traverse_steps(grid, start, end)
    keep = flat >= 0  # (B, E+1)

    # Compact the kept cells to the left, preserving order.
    counts = keep.sum(dim=1)
    B = flat.shape[0]
    S = int(counts.max()) if B else 0
    slot = torch.where(keep, keep.cumsum(1) - 1, S)  # (B, E+1); S is a spare column
    cells = torch.full((B, S + 1), -1, dtype=torch.int64, device=flat.device)
    cells.scatter_(1, slot, flat)
    return cells[:, :S], counts


def traverse_steps(grid: Grid, start: torch.Tensor, end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The traversal of :func:`traverse` before out-of-grid cells are squeezed out.

    Slot s of row b holds the cell after the s-th grid-line crossing of segment b (slot 0 the
    start cell, slot ``n_events[b]`` the end cell), or -1 where that cell lies outside the grid
    or s > n_events[b]. The grid builder uses this form: the hit cell is slot ``n_events``.
    Inputs must be finite float tensors of shape (B, 2) (checked by :func:`traverse`).

    Args:
        grid: the grid
        start: (B, 2) world start points  # [unit]
        end: (B, 2) world end points  # [unit]
    Returns:
        flat: (B, E+1) int64 flat cell indices or -1, E = max(n_events)
        n_events: (B,) int64 number of grid-line crossings (after clipping to one cell
            outside the grid on each side)
    """
    B = start.shape[0]
    device = start.device
    H, W = grid.shape
    x0, y0 = grid.origin
    r = grid.resolution
    # Grid units, computed exactly as Grid.ij_of does, so that the first / last cells agree
    # with grid.cell_of(start) / grid.cell_of(end).
    gx0, gy0 = (start[:, 0] - x0) / r, (start[:, 1] - y0) / r
    gx1, gy1 = (end[:, 0] - x0) / r, (end[:, 1] - y0) / r

    j0, sj, nx, tx = _axis_crossings(gx0, gx1, W)  # tx: (B, Kx)
    i0, si, ny, ty = _axis_crossings(gy0, gy1, H)  # ty: (B, Ky)
    n_events = nx + ny  # (B,)
    E = int(n_events.max()) if B else 0

    # Cells are tracked as indices q = (i + 1) (W + 2) + (j + 1) of the grid padded by one
    # cell on every side (where the clamped indices live), so one cumulative sum follows both
    # axes and one table look-up maps q to the flat index (or -1 outside the grid).
    Wp = W + 2
    table = torch.full(((H + 2) * Wp,), -1, dtype=torch.int64, device=device)
    table.view(H + 2, Wp)[1:-1, 1:-1] = torch.arange(H * W, device=device).view(H, W)

    # Merge the two sorted crossing lists. Position of the k-th x crossing in the merged order
    # = k + #(y crossings strictly before it); of the m-th y crossing = m + #(x crossings at or
    # before it). Ties therefore go to x first (the documented corner rule). Positions are
    # 1-based (slot 0 holds the start cell); padding crossings go to the spare slot E + 1.
    kx = torch.arange(1, tx.shape[1] + 1, device=device)
    ky = torch.arange(1, ty.shape[1] + 1, device=device)
    pos_x = kx + torch.searchsorted(ty, tx, right=False)  # (B, Kx)
    pos_y = ky + torch.searchsorted(tx, ty, right=True)  # (B, Ky)
    dq = torch.zeros(B, E + 2, dtype=torch.int64, device=device)  # q step of each event
    dq[:, 0] = (i0 + 1) * Wp + (j0 + 1)  # the start cell
    dq.scatter_(1, torch.where(kx <= nx[:, None], pos_x, E + 1), sj[:, None].expand_as(pos_x))
    dq.scatter_(1, torch.where(ky <= ny[:, None], pos_y, E + 1), (si * Wp)[:, None].expand_as(pos_y))
    q = dq[:, : E + 1].cumsum_(1)  # (B, E+1) padded-grid index after each event
    flat = table[q]  # (B, E+1), -1 outside the grid
    flat.masked_fill_(torch.arange(E + 1, device=device) > n_events[:, None], -1)  # past the end cell
    return flat, n_events


def _clamped_entry(g0: torch.Tensor, g1: torch.Tensor, n_lines: int) -> torch.Tensor:
    """(B,) parameter at which a segment enters the clamped start cell along one axis (0 if unclamped)."""
    delta = g1 - g0
    safe = torch.where(delta == 0, torch.ones_like(delta), delta)
    low = (g0 < -1.0) & (delta > 0)  # start clamped to cell -1, entered at line -1
    high = (g0 >= n_lines + 1.0) & (delta < 0)  # start clamped to cell n_lines, entered at line n_lines + 1
    t = torch.zeros_like(g0)
    t = torch.where(low, (-1.0 - g0) / safe, t)
    t = torch.where(high, (n_lines + 1.0 - g0) / safe, t)
    return t.clamp(0.0, 1.0)


def traverse_entries(grid: Grid, start: torch.Tensor, end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`traverse_steps` plus where the segment enters each slot's cell.

    The entry parameter of slot s is the parameter in [0, 1] along the segment of the s-th
    grid-line crossing (0 for the start cell), so ``entry * length`` is the distance from the
    start at which the segment enters that cell. A forward sensor model compares a range
    reading with these distances: the reading of an obstacle is the distance to the *entry*
    of the first occupied cell, not a point inside it (see ``HIT_RULES`` in
    torchmap.sensing.step_evidence).

    Args:
        grid: the grid
        start: (B, 2) world start points  # [unit]
        end: (B, 2) world end points  # [unit]
    Returns:
        flat: (B, E+1) int64 as :func:`traverse_steps`
        n_events: (B,) int64 as :func:`traverse_steps`
        entry: (B, E+1) float entry parameter of each slot; +inf past ``n_events``
    """
    flat, n_events = traverse_steps(grid, start, end)
    x0, y0 = grid.origin
    r = grid.resolution
    gx0, gy0 = (start[:, 0] - x0) / r, (start[:, 1] - y0) / r
    gx1, gy1 = (end[:, 0] - x0) / r, (end[:, 1] - y0) / r
    _, _, _, tx = _axis_crossings(gx0, gx1, grid.W)
    _, _, _, ty = _axis_crossings(gy0, gy1, grid.H)
    # Both lists are sorted with +inf padding, so the first n_events of their merged sort are
    # the crossings in traversal order (ties: equal parameters, whatever the corner rule).
    merged = torch.sort(torch.cat([tx, ty], dim=1), dim=1).values  # (B, Kx + Ky)
    E = flat.shape[1] - 1
    entry = torch.full(flat.shape, math.inf, dtype=start.dtype, device=start.device)
    # Slot 0 is the start cell, entered at 0 - unless the start lies more than one cell outside
    # the grid, where the traversal clamps it to the border cell just outside: the segment then
    # enters that cell where it crosses the clamped cell's outer line on each clamped axis.
    entry[:, 0] = torch.maximum(_clamped_entry(gx0, gx1, grid.W), _clamped_entry(gy0, gy1, grid.H))
    k = min(E, merged.shape[1])
    entry[:, 1 : k + 1] = merged[:, :k]
    # Crossings of the other axis' lines while still in the clamped (virtual) outside cells
    # happen before that entry; they stay outside cells, so order them from the clamped entry on.
    entry = torch.maximum(entry, entry[:, :1])
    entry.masked_fill_(torch.arange(E + 1, device=start.device) > n_events[:, None], math.inf)
    return flat, n_events, entry


# --------------------------------------------------------------------------------------
# Inverse sensor model
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BeamReadings:
    """Range readings turned into beams: what the grid builder traces.

    Attributes:
        length: (...) beam length to trace  # [unit]; max_range for no-return beams,
            0 for invalid readings (which are not traced)
        hit: (...) bool, the beam ends in an obstacle (its end cell gets the hit probabilities)
        valid: (...) bool, the reading is used at all
        counts: dict of int: ``readings`` (all), ``valid``, ``hits``, ``no_return``
            (>= max_range or +inf: free beam, no hit), ``nan``, ``negative``,
            ``below_min`` (finite, >= 0 and < min_range); the last three are dropped.
    """

    length: torch.Tensor
    hit: torch.Tensor
    valid: torch.Tensor
    counts: dict


@dataclass(frozen=True)
class BeamModel(BeamParams):
    """The paper's inverse sensor model (Section 6.4) and its range rules.

    Along one beam: the cells it passes before the hit cell get
    ``(p(z|occ), p(z|free)) = (p_occ_pass, p_free_pass)``; the hit cell (the cell holding the
    beam's end point) gets ``(p_occ_hit, p_free_hit)`` and is *not* one of the passed cells;
    cells beyond the hit or never reached get 0.5 / 0.5 (log-odds 0: not observed). A reading
    ``>= max_range`` (or +inf) is a free beam of length ``max_range`` with no hit. A reading
    below ``min_range``, a NaN or a negative reading is invalid: dropped and counted.

    Args:
        p_occ_hit: p(z | occupied) for the hit cell
        p_free_hit: p(z | free) for the hit cell
        p_occ_pass: p(z | occupied) for a cell the beam passes
        p_free_pass: p(z | free) for a cell the beam passes
        min_range: smallest valid reading  # [unit] (4 cm for the GP2Y0A41SK0F)
        max_range: largest reading with a hit; longer ones are no-return beams  # [unit]
    Raises:
        ValueError: a probability outside the open interval (0, 1), or ranges that are not
            ``0 <= min_range < max_range < inf``.
    """

    # the six fields and their defaults: BeamParams (torchmap.sensing.beam_params)

    def __post_init__(self) -> None:
        for name in ("p_occ_hit", "p_free_hit", "p_occ_pass", "p_free_pass"):
            v = float(getattr(self, name))
            if not (0.0 < v < 1.0):
                raise ValueError(f"{name} must be a probability in the open interval (0, 1), got {v!r}")
            object.__setattr__(self, name, v)
        lo, hi = float(self.min_range), float(self.max_range)
        if not (0.0 <= lo < hi < math.inf):
            raise ValueError(
                f"min_range and max_range must satisfy 0 <= min_range < max_range < inf, got {lo!r}, {hi!r}"
            )
        object.__setattr__(self, "min_range", lo)
        object.__setattr__(self, "max_range", hi)

    @property
    def log_odds_hit(self) -> float:
        """log p(z|occ) - log p(z|free) of the hit cell (6.21 for the paper's values)."""
        return math.log(self.p_occ_hit) - math.log(self.p_free_hit)

    @property
    def log_odds_pass(self) -> float:
        """log p(z|occ) - log p(z|free) of a passed cell (-4.82 for the paper's values)."""
        return math.log(self.p_occ_pass) - math.log(self.p_free_pass)

    def readings(self, ranges: torch.Tensor) -> BeamReadings:
        """Apply the range rules to raw readings.

        Args:
            ranges: (...) range readings  # [unit]; NaN, negative, +inf allowed (see class doc)
        Returns:
            BeamReadings with tensors of the same shape as ``ranges``.
        """
        z = torch.as_tensor(ranges)
        z = z.to(z.dtype if z.is_floating_point() else torch.float64)
        nan = torch.isnan(z)
        negative = z < 0  # includes -inf
        below = (z >= 0) & (z < self.min_range)
        valid = ~(nan | negative | below)
        no_return = valid & (z >= self.max_range)  # includes +inf
        hit = valid & ~no_return
        length = torch.where(hit, z, torch.zeros_like(z))
        length = torch.where(no_return, torch.full_like(z, self.max_range), length)
        counts = {
            "readings": int(z.numel()),
            "valid": int(valid.sum()),
            "hits": int(hit.sum()),
            "no_return": int(no_return.sum()),
            "nan": int(nan.sum()),
            "negative": int(negative.sum()),
            "below_min": int(below.sum()),
        }
        return BeamReadings(length=length, hit=hit, valid=valid, counts=counts)


# --------------------------------------------------------------------------------------
# Generic scan geometry
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScanLayout:
    """Where the beams of one scan point, relative to the robot.

    Beam b leaves the sensor whose pose on the robot is ``mounts[b] = (x, y, angle)`` (robot
    frame: x forward, y left, angle from the robot's heading) in the direction
    ``beam_angles[b]`` relative to that sensor's heading. In the world,
    ``sensor = pose (+) mount`` and the beam end is ``sensor (+) (range, 0, beam_angle)``.

    Args:
        beam_angles: (B,) beam angles relative to the sensor heading  # [rad]
        mounts: (B, 3) sensor pose of each beam in the robot frame  # [unit, unit, rad];
            a single (3,) mount is broadcast to all beams
    """

    beam_angles: torch.Tensor
    mounts: torch.Tensor

    def __post_init__(self) -> None:
        a = torch.as_tensor(self.beam_angles, dtype=torch.float64)
        if a.ndim != 1 or a.numel() == 0 or not bool(torch.isfinite(a).all()):
            raise ValueError(f"beam_angles must be a non-empty finite (B,) tensor, got shape {tuple(a.shape)}")
        m = _as_mounts(self.mounts, a.shape[0])
        object.__setattr__(self, "beam_angles", a)
        object.__setattr__(self, "mounts", m)

    @property
    def n_beams(self) -> int:
        return int(self.beam_angles.shape[0])

    @classmethod
    def ir_pair(cls, angle: float = math.pi / 6, offset: tuple[float, float] = (0.0, 0.0)) -> "ScanLayout":
        """The paper's robot: two IR sensors looking at +angle (left) and -angle (right).

        Args:
            angle: sensor heading off the robot's heading  # [rad] (paper: 30 degrees)
            offset: (forward, left) position of both sensors on the robot  # [unit];
                (0, 0) puts them at the robot's centre
        """
        fx, fy = float(offset[0]), float(offset[1])
        mounts = torch.tensor([[fx, fy, angle], [fx, fy, -angle]], dtype=torch.float64)
        return cls(beam_angles=torch.zeros(2, dtype=torch.float64), mounts=mounts)

    @classmethod
    def fan(
        cls,
        n_beams: int,
        fov: float = math.pi,
        *,
        center: float = 0.0,
        endpoint: bool = True,
        mount: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> "ScanLayout":
        """A lidar: ``n_beams`` evenly spread over ``fov`` about the sensor heading.

        Args:
            n_beams: number of beams (180 or 181 in the CARMEN logs)
            fov: field of view  # [rad]
            center: angle of the middle of the fan off the sensor heading  # [rad]
            endpoint: True: first and last beams at ``center -+ fov/2`` (step fov/(n-1));
                False: step fov/n starting at ``center - fov/2``
            mount: (x, y, angle) of the sensor on the robot  # [unit, unit, rad]
        """
        if int(n_beams) != n_beams or n_beams < 1:
            raise ValueError(f"n_beams must be a positive integer, got {n_beams!r}")
        n = int(n_beams)
        if endpoint and n > 1:
            angles = center - fov / 2 + fov * torch.arange(n, dtype=torch.float64) / (n - 1)
        else:
            angles = center - fov / 2 + fov * torch.arange(n, dtype=torch.float64) / n
        return cls(beam_angles=angles, mounts=torch.tensor(mount, dtype=torch.float64))


def _as_mounts(mounts, n_beams: int) -> torch.Tensor:
    m = torch.as_tensor(mounts, dtype=torch.float64)
    if m.shape == (3,):
        m = m.expand(n_beams, 3).clone()
    if m.shape != (n_beams, 3) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"mounts must be finite, (3,) or (B, 3) = ({n_beams}, 3), got shape {tuple(m.shape)}")
    return m


def compose_poses(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pose composition ``a (+) b``: pose b, given in the frame of pose a, in a's parent frame.

    Args:
        a: (..., 3) poses (x, y, phi)  # [unit, unit, rad]
        b: (..., 3) poses relative to a, broadcast against a
    Returns:
        (..., 3) composed poses (heading not wrapped)
    """
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return torch.stack(torch.broadcast_tensors(x, y, a[..., 2] + b[..., 2]), dim=-1)


def sensor_poses(pose: torch.Tensor, mounts: torch.Tensor) -> torch.Tensor:
    """World pose of every beam's sensor: ``pose (+) mount``.

    Args:
        pose: (..., 3) robot poses (x, y, phi)  # [unit, unit, rad]
        mounts: (B, 3) sensor poses in the robot frame
    Returns:
        (..., B, 3) sensor poses in the world (heading not wrapped)
    """
    return compose_poses(pose[..., None, :], mounts)


def ray_segments(
    sensor_pose: torch.Tensor, beam_angle: torch.Tensor, length: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and end of rays leaving sensors: ``sensor (+) (length along beam_angle)``.

    Args:
        sensor_pose: (..., 3) sensor poses in the world  # [unit, unit, rad]
        beam_angle: (...) beam angles relative to the sensor heading  # [rad]
        length: (...) ray lengths  # [unit]
    Returns:
        start: (..., 2), end: (..., 2) world points  # [unit]
    """
    direction = sensor_pose[..., 2] + beam_angle
    start = sensor_pose[..., :2]
    end = start + length[..., None] * torch.stack([torch.cos(direction), torch.sin(direction)], dim=-1)
    return start, end


def beam_segments(
    pose: torch.Tensor, mounts: torch.Tensor, beam_angles: torch.Tensor, length: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and end points of beams: ``world = pose (+) mount (+) (length along beam angle)``.

    Args:
        pose: (..., 3) robot poses (x, y, phi)  # [unit, unit, rad]
        mounts: (B, 3) sensor poses in the robot frame
        beam_angles: (B,) beam angles relative to the sensor heading  # [rad]
        length: (..., B) beam lengths  # [unit]
    Returns:
        start: (..., B, 2), end: (..., B, 2) world points  # [unit]
    """
    return ray_segments(sensor_poses(pose, mounts), beam_angles, length)
