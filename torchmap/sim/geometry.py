"""Plane geometry for the simulator, vectorised in numpy (float64).

Rays are ``origin + t * direction`` with ``t >= 0``; ``direction`` need not be a unit vector,
but when it is, ``t`` is the distance along the ray. Every function broadcasts all rays
against all segments or circles at once: an (R,) batch of rays against S segments is one
(R, S) array operation, with no Python loop over either.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ray_segment_hits",
    "ray_circle_hits",
    "points_in_polygons",
    "points_in_circles",
    "point_segment_distance",
]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the 2-D cross product, broadcast over leading dimensions."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ray_segment_hits(
    origins: np.ndarray, directions: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray
) -> np.ndarray:
    """Ray parameter of the first crossing of every ray with every segment.

    Solves ``o + t d = a + u (b - a)`` for ``t >= 0`` and ``0 <= u <= 1``. A ray parallel to a
    segment does not hit it (a collinear overlap has no single crossing point; the polygon's
    neighbouring edges catch such a ray).

    Args:
        origins: (R, 2) ray origins  # [unit]
        directions: (R, 2) ray directions (unit vectors for t in distance units)
        seg_a: (S, 2) segment start points  # [unit]
        seg_b: (S, 2) segment end points  # [unit]

    Returns:
        (R, S) float64 ray parameter t of the crossing, ``inf`` where there is none.
    """
    o = origins[:, None, :]  # (R, 1, 2)
    d = directions[:, None, :]  # (R, 1, 2)
    e = (seg_b - seg_a)[None, :, :]  # (1, S, 2)
    w = seg_a[None, :, :] - o  # (R, S, 2)
    den = _cross(d, e)  # (R, S)
    parallel = den == 0.0
    safe = np.where(parallel, 1.0, den)
    t = _cross(w, e) / safe
    u = _cross(w, d) / safe
    hit = ~parallel & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    return np.where(hit, t, np.inf)


def ray_circle_hits(
    origins: np.ndarray, directions: np.ndarray, centers: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """Ray parameter of the first crossing of every ray with every circle's boundary.

    The entry point when the origin is outside, the exit point when it is inside (a sensor
    inside an object sees that object's boundary, as it does for polygons).

    Args:
        origins: (R, 2) ray origins  # [unit]
        directions: (R, 2) unit ray directions
        centers: (C, 2) circle centres  # [unit]
        radii: (C,) circle radii  # [unit]

    Returns:
        (R, C) float64 distance to the crossing, ``inf`` where there is none.
    """
    f = origins[:, None, :] - centers[None, :, :]  # (R, C, 2)
    d = directions[:, None, :]  # (R, 1, 2)
    b = np.sum(f * d, axis=-1)  # (R, C)
    c = np.sum(f * f, axis=-1) - radii[None, :] ** 2  # (R, C)
    disc = b * b - c
    real = disc >= 0.0
    root = np.sqrt(np.where(real, disc, 0.0))
    t_in, t_out = -b - root, -b + root
    t = np.where(t_in >= 0.0, t_in, np.where(t_out >= 0.0, t_out, np.inf))
    return np.where(real, t, np.inf)


def points_in_polygons(
    points: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray, seg_polygon: np.ndarray, n_polygons: int
) -> np.ndarray:
    """Which points lie inside which polygons (even-odd crossing rule).

    All polygons' edges are given together, each tagged with its polygon's index; a
    horizontal ray to +x from every point is tested against every edge at once and the
    crossings are counted per polygon.

    Args:
        points: (M, 2) query points  # [unit]
        seg_a: (S, 2) edge start points
        seg_b: (S, 2) edge end points
        seg_polygon: (S,) int index in ``[0, n_polygons)`` of each edge's polygon
        n_polygons: number of polygons P

    Returns:
        (M, P) bool, True where point m is inside polygon p.
    """
    px, py = points[:, 0:1], points[:, 1:2]  # (M, 1)
    ax, ay, bx, by = seg_a[:, 0], seg_a[:, 1], seg_b[:, 0], seg_b[:, 1]  # (S,)
    straddle = (ay > py) != (by > py)  # (M, S); excludes horizontal edges
    dy = np.where(by == ay, 1.0, by - ay)
    x_cross = ax + (py - ay) * (bx - ax) / dy
    crossing = straddle & (px < x_cross)  # (M, S)
    onehot = np.zeros((seg_a.shape[0], n_polygons), dtype=np.int64)
    onehot[np.arange(seg_a.shape[0]), seg_polygon] = 1
    counts = crossing.astype(np.int64) @ onehot  # (M, P)
    return (counts % 2) == 1


def points_in_circles(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(M, C) bool: point m is inside or on circle c."""
    d2 = np.sum((points[:, None, :] - centers[None, :, :]) ** 2, axis=-1)
    return d2 <= radii[None, :] ** 2


def point_segment_distance(points: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray) -> np.ndarray:
    """Euclidean distance from every point to every segment.

    Args:
        points: (M, 2)
        seg_a, seg_b: (S, 2) segment end points

    Returns:
        (M, S) float64 distances  # [unit]
    """
    e = seg_b - seg_a  # (S, 2)
    len2 = np.sum(e * e, axis=-1)  # (S,)
    w = points[:, None, :] - seg_a[None, :, :]  # (M, S, 2)
    u = np.sum(w * e[None], axis=-1) / np.where(len2 > 0, len2, 1.0)
    u = np.clip(u, 0.0, 1.0)
    closest = seg_a[None] + u[..., None] * e[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)
