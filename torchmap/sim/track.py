"""The closed line the robot follows, and the mark across it.

The track is a closed polygon of waypoints whose corners are rounded by circular arcs of one
radius (fillets tangent to both edges), driven in the waypoints' order, which must be
clockwise as in the paper. It is stored as a dense polyline resampled at a uniform arc-length
spacing and rotated so that point 0 is the mark: point k is at arc length ``k * spacing``
from the mark, in the driving direction.

The mark is a short line on the floor across the track at the mark point, perpendicular to
the track there; the paper's mark is at (45, 25) where the robot drives towards -x (heading
-pi). The track must be straight for a while before the mark (the paper: "the part of the
track in front of the mark is straight"): the line follower arrives aligned after a long
straight, and on a short one its commands there tell how far it still is from the line
(torchmap.poses.follower).
"""

from __future__ import annotations

import math

import numpy as np

from torchmap.sim.geometry import point_segment_distance

__all__ = ["Track"]


class Track:
    """A clockwise closed track with rounded corners and a mark.

    Args:
        waypoints: (P, 2) corners of the closed polygon, in driving order (clockwise), P >= 3
            # [unit]
        corner_radius: radius of the arcs that round every corner (0: sharp corners)  # [unit]
        mark: (x, y) of the mark; must lie on a straight part of the track  # [unit]
        mark_half_width: half the length of the mark line across the track  # [unit]
        min_straight_before_mark: required straight length before the mark: the line
            follower's commands over its last ``pose.follower_window`` are fitted to find its
            state at the mark (torchmap.poses.follower), which a corner would spoil  # [unit]
        spacing: target arc-length spacing of the dense polyline  # [unit]

    Attributes:
        points: (M, 2) dense polyline, point 0 at the mark  # [unit]
        heading: (M,) tangent direction at each point  # [rad]
        length: total length  # [unit]
        spacing: actual uniform spacing, ``length / M``  # [unit]
        mark_heading: driving direction at the mark, in [-pi, pi)  # [rad]
        mark_tangent: (2,) unit driving direction at the mark
        straight_before_mark: length of straight track that leads to the mark  # [unit]
    """

    def __init__(
        self,
        waypoints,
        corner_radius: float,
        mark,
        *,
        mark_half_width: float = 3.0,
        min_straight_before_mark: float = 10.0,
        spacing: float = 0.2,
    ) -> None:
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 3 or not np.all(np.isfinite(wp)):
            raise ValueError(f"track.waypoints must be a list of at least 3 finite [x, y] pairs, got shape {wp.shape}")
        r = float(corner_radius)
        if not (math.isfinite(r) and r >= 0.0):
            raise ValueError(f"track.corner_radius must be a number >= 0, got {corner_radius!r}")
        mark_xy = np.asarray(mark, dtype=np.float64)
        if mark_xy.shape != (2,) or not np.all(np.isfinite(mark_xy)):
            raise ValueError(f"track.mark must be [x, y], got {mark!r}")
        for name, val in (("mark_half_width", mark_half_width), ("spacing", spacing)):
            if not (math.isfinite(float(val)) and float(val) > 0.0):
                raise ValueError(f"track.{name} must be a positive number, got {val!r}")
        # Shoelace area: negative for a clockwise polygon (y up).
        area = 0.5 * np.sum(wp[:, 0] * np.roll(wp[:, 1], -1) - np.roll(wp[:, 0], -1) * wp[:, 1])
        if not area < 0.0:
            raise ValueError("track.waypoints must run clockwise (as the paper's robot drives); reverse them")

        self.waypoints = wp
        self.corner_radius = r
        self.mark = mark_xy
        self.mark_half_width = float(mark_half_width)

        straights, dense = self._fillet(wp, r)  # list of (start, end); (K, 2) closed, unevenly spaced
        # Which straight holds the mark, and is there enough of it before the mark?
        seg_a = np.array([s for s, _ in straights])
        seg_b = np.array([e for _, e in straights])
        dist = point_segment_distance(mark_xy[None], seg_a, seg_b)[0]  # (n_straights,)
        i = int(np.argmin(dist))
        if dist[i] > 1e-6 * max(1.0, float(np.abs(wp).max())):
            raise ValueError(f"track.mark {mark_xy.tolist()} is not on a straight part of the track")
        before = float(np.linalg.norm(mark_xy - seg_a[i]))
        self.straight_before_mark = before
        if before < min_straight_before_mark:
            raise ValueError(
                f"track.mark needs {min_straight_before_mark} of straight track before it, has {before:.3g}"
            )
        tangent = (seg_b[i] - seg_a[i]) / np.linalg.norm(seg_b[i] - seg_a[i])
        heading = math.atan2(tangent[1], tangent[0])
        self.mark_heading = -math.pi if heading >= math.pi else heading  # the paper writes -pi
        self.mark_tangent = tangent

        # Uniform resampling by arc length, starting at the mark.
        closed = np.vstack([dense, dense[:1]])
        seg_len = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(s[-1])
        d_mark = point_segment_distance(mark_xy[None], closed[:-1], closed[1:])[0]
        j = int(np.argmin(d_mark))
        s_mark = s[j] + float(np.linalg.norm(mark_xy - closed[j]))
        n = max(8, int(round(self.length / spacing)))
        self.spacing = self.length / n
        s_new = (s_mark + self.spacing * np.arange(n)) % self.length
        self.points = np.stack([np.interp(s_new, s, closed[:, 0]), np.interp(s_new, s, closed[:, 1])], axis=1)
        self.points[0] = mark_xy  # exact, not interpolated
        step = np.roll(self.points, -1, axis=0) - np.roll(self.points, 1, axis=0)
        self.heading = np.arctan2(step[:, 1], step[:, 0])

    @staticmethod
    def _fillet(wp: np.ndarray, r: float) -> tuple[list, np.ndarray]:
        """Round every corner; return the straight pieces and a dense closed polyline."""
        n = wp.shape[0]
        prev_pt, next_pt = np.roll(wp, 1, axis=0), np.roll(wp, -1, axis=0)
        u_in = wp - prev_pt
        u_out = next_pt - wp
        len_in = np.linalg.norm(u_in, axis=1)
        len_out = np.linalg.norm(u_out, axis=1)
        if np.any(len_in == 0):
            raise ValueError("track.waypoints has two equal consecutive points")
        u_in, u_out = u_in / len_in[:, None], u_out / len_out[:, None]
        turn = np.arctan2(u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0], np.sum(u_in * u_out, axis=1))
        if np.any(np.abs(turn) > math.pi - 1e-6):
            raise ValueError("track.waypoints turns back on itself")
        tan_len = r * np.tan(np.abs(turn) / 2.0)  # (P,) distance from corner to arc ends
        arc_start = wp - u_in * tan_len[:, None]
        arc_end = wp + u_out * tan_len[:, None]
        pieces, straights = [], []
        for i in range(n):  # loop over the few corners of the polygon, not over cells or beams
            k = (i + 1) % n
            if tan_len[i] + tan_len[k] > len_out[i] + 1e-9:
                raise ValueError(
                    f"track.corner_radius {r} is too large for the edge from waypoint {i} to {k}"
                )
            if r > 0 and abs(turn[i]) > 0:
                left = np.array([-u_in[i, 1], u_in[i, 0]])
                center = arc_start[i] + np.sign(turn[i]) * r * left
                a0 = math.atan2(*(arc_start[i] - center)[::-1])
                m = max(2, int(math.ceil(abs(turn[i]) * r / 0.05)))  # chord of about 0.05 units
                ang = a0 + turn[i] * np.linspace(0.0, 1.0, m)
                pieces.append(center + r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
            else:
                pieces.append(wp[i : i + 1])
            straights.append((arc_end[i], arc_start[k]))
        dense = np.vstack(pieces)
        keep = np.ones(dense.shape[0], dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(dense, axis=0), axis=1) > 1e-12
        return straights, dense[keep]

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def distance(self, xy, chunk: int = 4096) -> np.ndarray:
        """Distance from points to the track line.

        Args:
            xy: (..., 2) points  # [unit]
            chunk: points per vectorised block (bounds memory)

        Returns:
            (...) distances  # [unit]
        """
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        a, b = self.points, np.roll(self.points, -1, axis=0)
        out = np.concatenate(
            [point_segment_distance(flat[i : i + chunk], a, b).min(axis=1) for i in range(0, len(flat), chunk)]
            or [np.zeros(0)]
        )
        return out.reshape(xy.shape[:-1])

    def mark_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position relative to the mark line.

        Args:
            xy: (..., 2) points  # [unit]

        Returns:
            along: (...) signed distance past the mark line in the driving direction  # [unit]
            across: (...) signed distance from the track along the mark line  # [unit]
        """
        d = np.asarray(xy, dtype=np.float64) - self.mark
        t = self.mark_tangent
        return d @ t, d @ np.array([-t[1], t[0]])

    def to_dict(self) -> dict:
        return {
            "waypoints": self.waypoints.tolist(),
            "corner_radius": self.corner_radius,
            "mark": self.mark.tolist(),
            "mark_half_width": self.mark_half_width,
        }
