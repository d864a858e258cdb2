"""Rigid transforms and a bag's tf tree: quaternions (x, y, z, w) and translations, as tf2 does.

Transforms are pairs ``(q (N,4), p (N,3))`` of unit quaternions (x, y, z, w) and translations,
batched, float64 numpy. :class:`TransformTree` holds the edges parent -> child of ``/tf`` and
``/tf_static`` (one parent per frame, leading "/" of frame ids dropped), static or
time-stamped, and looks up the pose of one frame in another through their common ancestor,
interpolating each dynamic edge at the stamp (translation linearly, rotation by slerp) and
refusing to extrapolate beyond a tolerance. :class:`Series` interpolates one edge (or one pose
topic) the same way; :func:`planar_pose` projects 3-D poses onto the map plane. The ROS bag reader
(:mod:`torchmap.readers.rosbag`) builds the tree from a bag's messages.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TransformTree", "Series", "compose", "frame_id", "planar_pose", "usable"]


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[..., :3], q[..., 3:]
    c = np.cross(u, v)
    return v + 2.0 * w * c + 2.0 * np.cross(u, c)


def compose(a: tuple, b: tuple) -> tuple:
    """a o b for transforms (q (N,4), p (N,3)): a maps b's parent frame to a's parent."""
    return _qmul(a[0], b[0]), a[1] + _qrot(a[0], b[1])


def _inverse(a: tuple) -> tuple:
    qc = a[0] * np.array([-1.0, -1.0, -1.0, 1.0])
    return qc, -_qrot(qc, a[1])


def _identity(n: int) -> tuple:
    q = np.zeros((n, 4))
    q[:, 3] = 1.0
    return q, np.zeros((n, 3))


def _normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def usable(rotation, translation) -> bool:
    """A transform with a finite translation and a finite, non-zero quaternion (an unset
    orientation is all zeros in some drivers' messages)."""
    q = np.asarray(rotation, dtype=np.float64)
    v = np.asarray(translation, dtype=np.float64)
    return bool(np.all(np.isfinite(q)) and np.all(np.isfinite(v)) and np.linalg.norm(q) > 1e-6)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions, (N,4) each, weights (N,) in [0, 1]."""
    d = np.sum(q0 * q1, axis=-1)
    q1 = np.where((d < 0)[:, None], -q1, q1)
    d = np.clip(np.abs(d), 0.0, 1.0)
    theta = np.arccos(d)
    s = np.sin(theta)
    small = s < 1e-9
    s_safe = np.where(small, 1.0, s)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / s_safe)
    b = np.where(small, w, np.sin(w * theta) / s_safe)
    q = a[:, None] * q0 + b[:, None] * q1
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where((w == 0)[:, None], q0, q)


class Series:
    """Time-stamped transforms of one edge (or one pose topic), interpolated as tf2 does."""

    def __init__(self, stamps: list[int], q: list, p: list) -> None:
        t = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        t, q, p = t[order], np.asarray(q, dtype=np.float64)[order], np.asarray(p, dtype=np.float64)[order]
        # Several messages with one stamp: the last one received wins.
        last = np.ones(t.shape[0], dtype=bool)
        last[:-1] = t[1:] != t[:-1]
        self.t, self.q, self.p = t[last], _normalize(q[last]), p[last]

    def at(self, t: np.ndarray, tolerance_ns: int = 0) -> tuple[tuple, np.ndarray]:
        """((q, p) at the stamps t (N,) int64 ns, ok (N,)): no extrapolation beyond the tolerance."""
        ts = self.t
        m = ts.shape[0]
        i = np.searchsorted(ts, t, side="right")  # ts[i-1] <= t < ts[i]
        lo, hi = np.clip(i - 1, 0, m - 1), np.clip(i, 0, m - 1)
        ok = (t >= ts[0] - tolerance_ns) & (t <= ts[-1] + tolerance_ns)
        dt = (ts[hi] - ts[lo]).astype(np.float64)
        w = np.where(dt > 0, (t - ts[lo]).astype(np.float64) / np.where(dt > 0, dt, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)  # outside the stamps (within the tolerance): the nearest message
        q = _slerp(self.q[lo], self.q[hi], w)
        p = self.p[lo] + w[:, None] * (self.p[hi] - self.p[lo])
        p = np.where((w == 0)[:, None], self.p[lo], p)
        return (q, p), ok

    @property
    def span(self) -> tuple[float, float]:
        return float(self.t[0]) * 1e-9, float(self.t[-1]) * 1e-9


def frame_id(name: str) -> str:
    return name[1:] if name.startswith("/") else name


class TransformTree:
    """The tf tree of a bag: parent -> child edges, static or time-stamped, looked up as tf2 does.

    Each child frame has one parent (the tf invariant); a frame given two parents is an error.
    """

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.bad = 0  # transforms skipped: a zero or non-finite quaternion, a non-finite translation
        self._static: dict[str, tuple] = {}
        self._samples: dict[str, tuple[list, list, list]] = {}
        self._series: dict[str, Series] = {}

    def add(self, parent: str, child: str, stamp_ns: int, rotation, translation, *, static: bool) -> None:
        """Add one transform of ``child`` in ``parent`` (rotation (x, y, z, w), translation (x, y, z))."""
        parent, child = frame_id(parent), frame_id(child)
        if not usable(rotation, translation):
            self.bad += 1
            return
        if parent == child:
            raise ValueError(f"tf: a transform from frame {child!r} to itself")
        old = self.parent.setdefault(child, parent)
        if old != parent:
            raise ValueError(f"tf: frame {child!r} has two parents, {old!r} and {parent!r}; a tf tree gives "
                             f"each frame one parent")
        if static:
            self._static[child] = (np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64))
        else:
            s = self._samples.setdefault(child, ([], [], []))
            s[0].append(int(stamp_ns))
            s[1].append(rotation)
            s[2].append(translation)
        self._series.pop(child, None)

    @property
    def frames(self) -> set[str]:
        return set(self.parent) | set(self.parent.values())

    def _up(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self.parent:
            nxt = self.parent[path[-1]]
            if nxt in path:
                raise ValueError(f"tf: the frames {path + [nxt]} form a cycle")
            path.append(nxt)
        return path

    def connected(self, target: str, source: str) -> bool:
        """Whether a chain of edges links the two frames (whatever the stamps)."""
        target, source = frame_id(target), frame_id(source)
        return target == source or bool(set(self._up(target)) & set(self._up(source)))

    def _edge(self, child: str, t: np.ndarray, tolerance_ns: int) -> tuple[tuple, np.ndarray]:
        """T_parent_child at t; a dynamic edge wins over a static one of the same frame."""
        if child in self._samples:
            if child not in self._series:
                self._series[child] = Series(*self._samples[child])
            return self._series[child].at(t, tolerance_ns)
        q, p = self._static[child]
        n = t.shape[0]
        return (np.broadcast_to(_normalize(q[None]), (n, 4)).copy(), np.broadcast_to(p, (n, 3)).copy()), \
            np.ones(n, dtype=bool)

    def _to_ancestor(self, path: list[str], t: np.ndarray, tolerance_ns: int) -> tuple[tuple, np.ndarray]:
        T, ok = _identity(t.shape[0]), np.ones(t.shape[0], dtype=bool)
        for child in path[:-1]:
            E, ok_e = self._edge(child, t, tolerance_ns)
            T, ok = compose(E, T), ok & ok_e
        return T, ok

    def lookup(self, target: str, source: str, t_ns, tolerance: float = 0.0) -> tuple[tuple, np.ndarray]:
        """The pose of frame ``source`` in frame ``target`` at each stamp.

        Args:
            target, source: frame ids (a leading "/" is dropped)
            t_ns: (N,) int64 stamps  # [ns]
            tolerance: how far a stamp may lie outside an edge's messages (the nearest message
                is used there)  # [s]
        Returns:
            ((q (N,4) x,y,z,w, p (N,3)), ok (N,) bool: every edge of the chain covers the stamp)
        Raises:
            ValueError: if no chain of edges links the two frames.
        """
        target, source = frame_id(target), frame_id(source)
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if target == source:
            return _identity(t.shape[0]), np.ones(t.shape[0], dtype=bool)
        up_s, up_t = self._up(source), self._up(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise ValueError(f"tf: no chain links frame {target!r} to frame {source!r}; {self.describe()}")
        tol = int(round(tolerance * 1e9))
        A, ok_a = self._to_ancestor(up_s[: up_s.index(common) + 1], t, tol)  # T_common_source
        B, ok_b = self._to_ancestor(up_t[: up_t.index(common) + 1], t, tol)  # T_common_target
        return compose(_inverse(B), A), ok_a & ok_b

    def describe(self) -> str:
        """One line listing the edges, e.g. 'tf edges: map -> odom (dynamic, 120 stamps, 1.000..13.000 s), ...'."""
        if not self.parent:
            return "the bag's tf holds no transform"
        parts = []
        for child in sorted(self.parent, key=lambda c: (self.parent[c], c)):
            if child in self._samples:
                ts = self._samples[child][0]
                kind = f"dynamic, {len(ts)} stamps, {min(ts) / 1e9:.3f}..{max(ts) / 1e9:.3f} s"
            else:
                kind = "static"
            parts.append(f"{self.parent[child]} -> {child} ({kind})")
        return "tf edges: " + ", ".join(parts)


def planar_pose(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, yaw) (N,3) of 3-D poses, mirrored (N,) bool (z axis down), tilt of the plane (N,) [rad]."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    r00, r10 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
    r01, r11 = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)
    r22 = 1 - 2 * (x * x + y * y)
    pose = np.stack([p[:, 0], p[:, 1], np.arctan2(r10, r00)], axis=1)
    mirrored = r00 * r11 - r01 * r10 < 0
    tilt = np.arccos(np.clip(np.abs(r22), 0.0, 1.0))
    return pose, mirrored, tilt
