"""ROS bags: ``sensor_msgs/LaserScan`` messages and their poses, read into :class:`LaserScans`.

Reads ROS 1 bags (a ``.bag`` file) and ROS 2 bags (a folder holding ``metadata.yaml`` and its
``.db3`` / ``.mcap`` files, or one such file) with the pure-Python ``rosbags`` library, no ROS
install (``pip install torchmap[ros]``). The result is the structure that
:func:`torchmap.carmen.read_carmen` returns, so that time windows, grids, fit and outputs are
those of a CARMEN log (``input.source = "rosbag"``: torchmap.sources.rosbag, torchmap.sources.lidar).

Poses: every scan needs the pose of its frame (``header.frame_id``, the laser) in the map
frame at its stamp (``header.stamp``). Two sources:

* ``pose_source="tf"``: the transform tree of ``/tf`` and ``/tf_static`` (``tf2_msgs/TFMessage``),
  each edge parent -> child as the messages give it, composed along the chain from the map
  frame to the scan's frame (e.g. map -> odom -> base_link -> laser). A dynamic edge is
  interpolated at the scan's stamp (translation linearly, rotation by slerp), as tf2 does; a
  stamp outside an edge's messages (by more than ``pose_tolerance``) gives no pose: the scan is
  counted (``no_pose``) and skipped, as tf2 refuses to extrapolate. Static edges hold at all
  times. Leading slashes of frame ids (ROS 1 ``/base_link``) are dropped, as tf2 does.
* a topic name: ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
  ``geometry_msgs/PoseWithCovarianceStamped``, interpolated at the scan's stamp in the same way.
  The message is the pose of a body frame B in its ``header.frame_id`` F. B is ``base_frame``
  when given, else Odometry's ``child_frame_id``, else (the two pose types, which name no
  child) the scan's own frame. The laser pose is then map -> F (from ``/tf``, identity when F is
  the map frame) composed with the pose and with B -> laser (from ``/tf``, identity when B is the
  scan's frame); a missing link is an error that names the key to set.

The 3-D laser pose is projected onto the map plane: (x, y) of its origin and the heading of
its x axis. A laser mounted upside down (its z axis pointing down) scans clockwise in the map:
its beam angles are negated (``meta["mirrored"]``). The tilt of the scan plane is not
corrected, only reported (``meta["max_tilt_deg"]``).

Readings follow REP 117 and are mapped onto the raw-reading rules of
:meth:`torchmap.beam.BeamModel.readings`: NaN stays NaN (invalid); a finite reading below the
message's ``range_min`` becomes NaN (invalid); ``-inf`` ("too close") stays ``-inf`` (invalid,
counted as negative); ``+inf`` and a finite reading above the message's ``range_max`` become
``+inf``, a no-return (a free ray, no hit). A reading at ``range_max`` itself (within
:func:`torchmap.carmen.range_max_tolerance`; many drivers report a no-return so) is counted
(``readings_at_range_max``) and kept; a run (torchmap.sources.lidar) makes it a no-return from
each scan's ``meta["scan_range_max"]``, traces no-returns only out to the laser's range_max,
and warns when ``sensor.max_range`` exceeds it (``meta["range_max"]``).

Scan layout: the beam angles are ``angle_min + i * angle_increment``, i = 0..n-1, from the
messages' float32 fields. One layout per bag keeps the grid builder batched: the scans of the
most common layout (beam count, angle_min, angle_increment, compared exactly; the first seen on a
tie) are kept and the others counted as ``other_layout`` and skipped, with a
:class:`RosbagWarning` (as :func:`read_carmen` keeps the most common beam count). Each
layout and its scan count is in ``meta["layouts"]``; split such a bag by topic or by time.

Units are metres, seconds and radians (``input.unit = "m"``).
"""

from __future__ import annotations

import math
import os
import struct
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from torchmap.carmen import RANGE_MAX_ATOL, RANGE_MAX_RTOL, LaserScans, timestamp_report

__all__ = [
    "read_rosbag",
    "bag_topics",
    "check_topics",
    "TransformTree",
    "RosbagWarning",
    "SCAN_TYPE",
    "TF_TYPE",
    "TF_TYPES",
    "TF_TOPICS",
    "POSE_TYPES",
    "SKIP_KINDS",
]

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
TF_TYPE = "tf2_msgs/msg/TFMessage"
#: Transform message types: tf2's, and tf's older one (ROS 1 bags before Hydro), same fields.
TF_TYPES = (TF_TYPE, "tf/msg/tfMessage")
#: The transform topics read for ``pose_source="tf"`` (and for the links around a pose topic).
TF_TOPICS = ("/tf", "/tf_static")
#: Pose topic types and how to reach the pose in a message.
POSE_TYPES = {
    "nav_msgs/msg/Odometry": lambda m: m.pose.pose,
    "geometry_msgs/msg/PoseStamped": lambda m: m.pose,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda m: m.pose.pose,
}
#: Kinds of skipped scan messages counted by :func:`read_rosbag`.
SKIP_KINDS = ("bad_layout", "other_layout", "no_pose", "flipped")

_INSTALL_HINT = "reading ROS bags needs the rosbags package: pip install torchmap[ros] (or pip install rosbags)"


class RosbagWarning(UserWarning):
    """Scans of a bag left out for a reason a user should see (a second scan layout, ...)."""


def _rosbags():
    """The rosbags names used here, or an ImportError that says what to install."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as ReaderError1
        from rosbags.rosbag2 import ReaderError as ReaderError2
        from rosbags.typesys import Stores, get_typestore
    except ImportError as err:
        raise ImportError(_INSTALL_HINT) from err
    return AnyReader, (AnyReaderError, ReaderError1, ReaderError2), Stores, get_typestore


# --------------------------------------------------------------------------------------
# Rigid transforms: quaternions (x, y, z, w) and translations, batched, float64 numpy
# --------------------------------------------------------------------------------------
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


def _compose(a: tuple, b: tuple) -> tuple:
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


def _usable(rotation, translation) -> bool:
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


class _Series:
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


def _frame(name: str) -> str:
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
        self._series: dict[str, _Series] = {}

    def add(self, parent: str, child: str, stamp_ns: int, rotation, translation, *, static: bool) -> None:
        """Add one transform of ``child`` in ``parent`` (rotation (x, y, z, w), translation (x, y, z))."""
        parent, child = _frame(parent), _frame(child)
        if not _usable(rotation, translation):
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
        target, source = _frame(target), _frame(source)
        return target == source or bool(set(self._up(target)) & set(self._up(source)))

    def _edge(self, child: str, t: np.ndarray, tolerance_ns: int) -> tuple[tuple, np.ndarray]:
        """T_parent_child at t; a dynamic edge wins over a static one of the same frame."""
        if child in self._samples:
            if child not in self._series:
                self._series[child] = _Series(*self._samples[child])
            return self._series[child].at(t, tolerance_ns)
        q, p = self._static[child]
        n = t.shape[0]
        return (np.broadcast_to(_normalize(q[None]), (n, 4)).copy(), np.broadcast_to(p, (n, 3)).copy()), \
            np.ones(n, dtype=bool)

    def _to_ancestor(self, path: list[str], t: np.ndarray, tolerance_ns: int) -> tuple[tuple, np.ndarray]:
        T, ok = _identity(t.shape[0]), np.ones(t.shape[0], dtype=bool)
        for child in path[:-1]:
            E, ok_e = self._edge(child, t, tolerance_ns)
            T, ok = _compose(E, T), ok & ok_e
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
        target, source = _frame(target), _frame(source)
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
        return _compose(_inverse(B), A), ok_a & ok_b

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


def _planar(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, yaw) (N,3) of 3-D poses, mirrored (N,) bool (z axis down), tilt of the plane (N,) [rad]."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    r00, r10 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
    r01, r11 = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)
    r22 = 1 - 2 * (x * x + y * y)
    pose = np.stack([p[:, 0], p[:, 1], np.arctan2(r10, r00)], axis=1)
    mirrored = r00 * r11 - r01 * r10 < 0
    tilt = np.arccos(np.clip(np.abs(r22), 0.0, 1.0))
    return pose, mirrored, tilt


# --------------------------------------------------------------------------------------
# Opening a bag, topics
# --------------------------------------------------------------------------------------
def _bag_paths(path: str | os.PathLike) -> list[Path]:
    p = Path(path)
    if not p.exists():
        raise ValueError(f"ROS bag {str(path)!r} does not exist")
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise ValueError(f"{str(path)!r} is a folder without metadata.yaml: not a ROS 2 bag (a ROS 1 bag is "
                             f"a .bag file)")
        return [p]
    if p.suffix == ".bag":
        return [p]
    if p.suffix in (".db3", ".mcap"):
        # A file of a ROS 2 bag: read the whole bag (split bags hold several files) when its
        # folder is one, else the file on its own.
        return [p.parent] if (p.parent / "metadata.yaml").is_file() else [p]
    raise ValueError(f"{str(path)!r} is not a ROS bag: expected a .bag file (ROS 1), or a ROS 2 bag folder "
                     f"holding metadata.yaml (or one of its .db3 / .mcap files)")


def _open(path):
    AnyReader, errors, Stores, get_typestore = _rosbags()
    # The default typestore is only used by ROS 2 bags that embed no message definitions
    # (recorded before Iron); the types read here are the same in every ROS 2 release.
    reader = AnyReader(_bag_paths(path), default_typestore=get_typestore(Stores.LATEST))
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - opening reads only the bag: any failure means "not readable"
        raise ValueError(f"cannot read ROS bag {str(path)!r}: {type(err).__name__}: {err}") from None
    # What reading a damaged message can raise (rosbags' own errors, or a decoder's).
    return reader, (*errors, UnicodeDecodeError, EOFError, OSError, struct.error)


def _topic_table(reader) -> dict[str, tuple[str, int]]:
    return {name: (info.msgtype or "(several types)", int(info.msgcount)) for name, info in reader.topics.items()}


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """The topics of a bag: {name: (message type, message count)}, e.g. ``{"/scan": ("sensor_msgs/msg/LaserScan", 488)}``.

    Raises:
        ValueError: if ``path`` is not a readable ROS 1 / ROS 2 bag.
        ImportError: if the rosbags package is not installed (says what to install).
    """
    reader, _ = _open(path)
    try:
        return _topic_table(reader)
    finally:
        reader.close()


def _listing(topics: dict[str, tuple[str, int]]) -> str:
    if not topics:
        return "the bag has no topics"
    return "topics in the bag: " + ", ".join(f"{n} ({t}, {c} messages)" for n, (t, c) in sorted(topics.items()))


def _resolve_topic(topics: dict, name: str) -> str | None:
    if name in topics:
        return name
    if not name.startswith("/") and "/" + name in topics:
        return "/" + name
    return None


def check_topics(topics: dict[str, tuple[str, int]], scan_topic: str, pose_source: str = "tf") -> tuple[str, str | None]:
    """Check that the scan topic and the pose source are in a bag with the right types.

    Args:
        topics: from :func:`bag_topics`
        scan_topic: the ``sensor_msgs/LaserScan`` topic (a missing leading "/" is added)
        pose_source: "tf" (``/tf`` and ``/tf_static``) or a pose topic (:data:`POSE_TYPES`)
    Returns:
        (scan topic, pose topic or None for "tf"), as the bag names them
    Raises:
        ValueError: naming the topic, what was expected and every topic of the bag with its type.
    """
    scan = _resolve_topic(topics, scan_topic)
    lasers = sorted(n for n, (t, _) in topics.items() if t == SCAN_TYPE)
    hint = f" (LaserScan topics: {', '.join(lasers)})" if lasers else ""
    if scan is None:
        raise ValueError(f"scan topic {scan_topic!r} is not in the bag{hint}; {_listing(topics)}")
    if topics[scan][0] != SCAN_TYPE:
        raise ValueError(f"scan topic {scan!r} holds {topics[scan][0]}, not {SCAN_TYPE}{hint}; {_listing(topics)}")
    if pose_source == "tf":
        if not any(_resolve_topic(topics, n) for n in TF_TOPICS):
            raise ValueError(f"pose source \"tf\": the bag has neither /tf nor /tf_static; name a pose topic "
                             f"({', '.join(POSE_TYPES)}) instead; {_listing(topics)}")
        for name in TF_TOPICS:
            if name in topics and topics[name][0] not in TF_TYPES:
                raise ValueError(f"{name} holds {topics[name][0]}, not {TF_TYPE}; {_listing(topics)}")
        return scan, None
    pose = _resolve_topic(topics, pose_source)
    if pose is None:
        raise ValueError(f"pose topic {pose_source!r} is not in the bag (or set the pose source to \"tf\"); "
                         f"{_listing(topics)}")
    if topics[pose][0] not in POSE_TYPES:
        raise ValueError(f"pose topic {pose!r} holds {topics[pose][0]}, not one of {', '.join(POSE_TYPES)}; "
                         f"{_listing(topics)}")
    return scan, pose


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------
def _stamp_ns(header, bag_ns: int) -> tuple[int, bool]:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return (ns, False) if ns != 0 else (int(bag_ns), True)


def _read_messages(reader, errors, path, scan_topic: str, pose_topic: str | None):
    topics = reader.topics
    wanted = [scan_topic] + [n for n in TF_TOPICS if n in topics] + ([pose_topic] if pose_topic else [])
    conns = [c for n in wanted for c in topics[n].connections]
    scans, poses, tree = [], [], TransformTree()
    counts = Counter()
    try:
        for conn, bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == scan_topic:
                ns, zero = _stamp_ns(msg.header, bag_ns)
                counts["zero_stamp"] += zero
                scans.append((ns, _frame(msg.header.frame_id), float(msg.angle_min), float(msg.angle_increment),
                              float(msg.range_min), float(msg.range_max), np.asarray(msg.ranges, dtype=np.float32)))
            elif conn.topic in TF_TOPICS:
                static = conn.topic == "/tf_static"
                counts["tf_static_messages" if static else "tf_messages"] += 1
                for tr in msg.transforms:
                    ns = int(tr.header.stamp.sec) * 1_000_000_000 + int(tr.header.stamp.nanosec)
                    r, v = tr.transform.rotation, tr.transform.translation
                    tree.add(tr.header.frame_id, tr.child_frame_id, ns, (r.x, r.y, r.z, r.w), (v.x, v.y, v.z),
                             static=static)
            else:
                counts["pose_messages"] += 1
                ns, _ = _stamp_ns(msg.header, bag_ns)
                pose = POSE_TYPES[conn.msgtype](msg)
                child = _frame(getattr(msg, "child_frame_id", ""))
                o, v = (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w), \
                    (pose.position.x, pose.position.y, pose.position.z)
                if _usable(o, v):
                    poses.append((ns, _frame(msg.header.frame_id), child, o, v))
                else:
                    counts["bad_transforms"] += 1
    except errors as err:
        raise ValueError(f"cannot read ROS bag {str(path)!r}: {err}") from None
    return scans, poses, tree, counts


def _layout_key(rec) -> tuple[int, float, float]:
    return (int(rec[6].shape[0]), rec[2], rec[3])


def read_rosbag(
    path: str | os.PathLike,
    *,
    scan_topic: str = "/scan",
    pose_source: str = "tf",
    map_frame: str = "map",
    base_frame: str = "",
    pose_tolerance: float = 0.0,
    min_scan_interval: float = 0.0,
) -> tuple[LaserScans, dict]:
    """Read the laser scans of a ROS 1 or ROS 2 bag with their poses in the map frame.

    Args:
        path: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` + ``.db3`` / ``.mcap``)
            or one ``.db3`` / ``.mcap`` file
        scan_topic: the ``sensor_msgs/LaserScan`` topic
        pose_source: "tf" (the chain map -> ... -> scan frame of ``/tf`` + ``/tf_static``) or a
            pose topic of a type in :data:`POSE_TYPES` (see the module doc for the frames)
        map_frame: the frame the poses are given in (the map's frame)
        base_frame: a pose topic's body frame; "" = Odometry's ``child_frame_id``, or the
            scan's frame for PoseStamped / PoseWithCovarianceStamped
        pose_tolerance: how far a scan stamp may lie outside the tf / pose messages and still
            take the nearest one  # [s], >= 0 (0 = tf2's rule: no extrapolation)
        min_scan_interval: keep a scan only if it comes at least this long after the last
            kept one (a 10-40 Hz laser gives far more nearly identical scans per window than
            the beam model's mild per-beam evidence is meant for)  # [s], >= 0 (0 = every scan)
    Returns:
        scans: :class:`torchmap.carmen.LaserScans`, sorted by stamp (stable): ``t`` the
            ``header.stamp`` [s] (the bag's receive time where a stamp is 0), ``pose`` the laser
            poses (x, y, yaw) in the map frame, ``ranges`` mapped as in the module doc,
            ``angles`` of the kept layout, ``max_reading`` the largest finite reading (nan if
            none), ``meta``: ``path``, ``time_field`` ("header.stamp"), ``n_beams``,
            ``timestamps`` (:func:`timestamp_report`), ``order`` ("time"), ``ros_version``,
            ``scan_topic``, ``pose_source``, ``map_frame``, ``frame_ids``, ``layouts``
            (list of {n_beams, angle_min, angle_increment, scans}), ``range_min`` /
            ``range_max`` ([lowest, highest] over the kept scans), ``scan_range_max`` ((N,)
            float64 tensor, each kept scan's range_max [m]), ``mirrored``, ``max_tilt_deg``
        counts: dict of int: ``scan_messages`` (on the topic), ``scans`` (kept), one entry per
            skipped kind in :data:`SKIP_KINDS` (``bad_layout``: no beams or a non-finite angle
            field; ``other_layout``; ``no_pose``: a stamp outside the tf / pose messages;
            ``flipped``: the laser turned over relative to the most common orientation),
            ``thinned`` (left out by ``min_scan_interval``),
            ``zero_stamp`` (kept scans and others stamped 0), ``tf_messages``,
            ``tf_static_messages``, ``pose_messages``, ``bad_transforms`` (tf transforms and pose
            messages with a zero or non-finite quaternion or a non-finite position, skipped),
            and reading counts over the kept scans:
            ``readings_nan``, ``readings_pos_inf``, ``readings_neg_inf``,
            ``readings_below_range_min``, ``readings_above_range_max``, ``readings_at_range_max``
            (finite, at most range_max and within its tolerance: kept, see the module doc)
    Raises:
        ValueError: not a readable bag; the scan topic or pose source missing or of the wrong
            type (the message lists the bag's topics and types); the map frame not in the tf
            tree or not linked to a scan's frame (the message lists the tf edges); a bad
            argument.
        ImportError: the rosbags package is not installed.
    """
    if pose_source == "":
        raise ValueError('pose_source must be "tf" or a pose topic name, got ""')
    if map_frame == "" or _frame(map_frame) == "":
        raise ValueError(f"map_frame must be a frame id, got {map_frame!r}")
    if not (isinstance(pose_tolerance, (int, float)) and math.isfinite(pose_tolerance) and pose_tolerance >= 0):
        raise ValueError(f"pose_tolerance must be a number of seconds >= 0, got {pose_tolerance!r}")
    if not (isinstance(min_scan_interval, (int, float)) and math.isfinite(min_scan_interval)
            and min_scan_interval >= 0):
        raise ValueError(f"min_scan_interval must be a number of seconds >= 0, got {min_scan_interval!r}")
    map_frame, base_frame = _frame(map_frame), _frame(base_frame)
    reader, errors = _open(path)
    try:
        scan_topic, pose_topic = check_topics(_topic_table(reader), scan_topic, pose_source)
        ros_version = 2 if reader.is2 else 1
        records, pose_msgs, tree, c = _read_messages(reader, errors, path, scan_topic, pose_topic)
    finally:
        reader.close()

    counts = {"scan_messages": len(records), "scans": 0, **{k: 0 for k in SKIP_KINDS}, "thinned": 0,
              "zero_stamp": c["zero_stamp"],
              "tf_messages": c["tf_messages"], "tf_static_messages": c["tf_static_messages"],
              "pose_messages": c["pose_messages"], "bad_transforms": c["bad_transforms"] + tree.bad}
    good = [r for r in records if r[6].shape[0] >= 1 and math.isfinite(r[2]) and math.isfinite(r[3])]
    counts["bad_layout"] = len(records) - len(good)
    by_layout = Counter(_layout_key(r) for r in good)  # insertion order: the first seen wins a tie
    layouts = [{"n_beams": k[0], "angle_min": k[1], "angle_increment": k[2], "scans": n} for k, n in by_layout.items()]
    if good:
        keep = by_layout.most_common(1)[0][0]
        records = [r for r in good if _layout_key(r) == keep]
        counts["other_layout"] = len(good) - len(records)
        n_beams = keep[0]
        angles = keep[1] + np.arange(n_beams, dtype=np.float64) * keep[2]
    else:
        records, n_beams, angles = [], 0, np.zeros(0)
    if counts["other_layout"]:
        warnings.warn(f"{path}: {scan_topic} changes its scan layout; kept the {len(records)} scans of the most "
                      f"common one and skipped {counts['other_layout']} (layouts: {layouts})", RosbagWarning,
                      stacklevel=2)
    records.sort(key=lambda r: r[0])  # stable: equal stamps keep the bag's order
    t_ns = np.array([r[0] for r in records], dtype=np.int64)
    frames = np.array([r[1] for r in records], dtype=object)

    # Poses of every scan's frame in the map frame.
    N = len(records)
    q, p, ok = np.zeros((N, 4)), np.zeros((N, 3)), np.zeros(N, dtype=bool)
    if N:
        if pose_topic is None:
            _check_map_frame(tree, map_frame)
        else:
            series, pose_frame, body = _pose_series(pose_msgs, pose_topic, base_frame)
        for frame in sorted(set(frames.tolist())):
            sel = frames == frame
            ts = t_ns[sel]
            if pose_topic is None:
                if not tree.connected(map_frame, frame):
                    raise ValueError(f"{path}: no tf chain from the map frame {map_frame!r} to the scans' frame "
                                     f"{frame!r}; {tree.describe()}")
                T, ok_f = tree.lookup(map_frame, frame, ts, pose_tolerance)
            else:
                T, ok_f = _pose_from_topic(tree, series, pose_frame, body or frame, frame, map_frame, pose_topic,
                                           ts, pose_tolerance, path)
            q[sel], p[sel], ok[sel] = T[0], T[1], ok_f
    counts["no_pose"] = int((~ok).sum())
    planar, mirrored, tilt = _planar(q, p) if N else (np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0))
    flip = bool(mirrored[ok].sum() * 2 > ok.sum())  # the most common orientation of the posed scans
    flipped = ok & (mirrored != flip)
    counts["flipped"] = int(flipped.sum())
    if counts["flipped"]:
        warnings.warn(f"{path}: {counts['flipped']} scans have their laser turned over relative to the others; "
                      f"skipped", RosbagWarning, stacklevel=2)
    idx = np.flatnonzero(ok & ~flipped)
    if min_scan_interval > 0 and idx.size:
        gap, kept, last = int(round(min_scan_interval * 1e9)), [], None
        for i in idx.tolist():  # greedy in time order: a loop over scans, not beams
            if last is None or t_ns[i] - last >= gap:
                kept.append(i)
                last = t_ns[i]
        counts["thinned"] = int(idx.size) - len(kept)
        idx = np.asarray(kept, dtype=np.int64)
    counts["scans"] = int(idx.size)

    raw = np.stack([records[i][6] for i in idx]).astype(np.float64) if idx.size else np.zeros((0, n_beams))
    rmin = np.array([records[i][4] for i in idx], dtype=np.float64)[:, None]
    rmax = np.array([records[i][5] for i in idx], dtype=np.float64)[:, None]
    finite = np.isfinite(raw)
    below = finite & (raw < rmin)
    above = finite & (raw > rmax)
    # Readings at the message's range_max (within carmen.range_max_tolerance of it) are counted
    # and kept: torchmap.sources.lidar makes them no-returns with meta["scan_range_max"].
    tol = np.maximum(RANGE_MAX_ATOL, RANGE_MAX_RTOL * rmax)
    at_max = finite & ~above & (raw >= rmax - tol)
    counts.update(readings_nan=int(np.isnan(raw).sum()), readings_pos_inf=int(np.isposinf(raw).sum()),
                  readings_neg_inf=int(np.isneginf(raw).sum()), readings_below_range_min=int(below.sum()),
                  readings_above_range_max=int(above.sum()), readings_at_range_max=int(at_max.sum()))
    ranges = np.where(below, np.nan, np.where(above, np.inf, raw))
    pose = planar[idx]
    if flip:
        angles = -angles
    finite_r = ranges[np.isfinite(ranges)]
    # int / int is correctly rounded (an epoch stamp in ns is beyond float64's 2^53).
    t = torch.tensor([int(n) / 1_000_000_000 for n in t_ns[idx]], dtype=torch.float64)
    report = timestamp_report(t)
    scans = LaserScans(
        t=t,
        pose=torch.as_tensor(pose, dtype=torch.float64).reshape(-1, 3),
        ranges=torch.as_tensor(ranges, dtype=torch.float64).reshape(-1, n_beams),
        angles=torch.as_tensor(angles, dtype=torch.float64),
        max_reading=float(finite_r.max()) if finite_r.size else float("nan"),
        meta={"path": str(path), "time_field": "header.stamp", "n_beams": n_beams, "timestamps": report,
              "order": "time", "ros_version": ros_version, "scan_topic": scan_topic,
              "pose_source": pose_topic or "tf", "map_frame": map_frame,
              "frame_ids": sorted(set(frames[idx].tolist())), "layouts": layouts,
              "range_min": [float(rmin.min()), float(rmin.max())] if idx.size else None,
              "range_max": [float(rmax.min()), float(rmax.max())] if idx.size else None,
              "scan_range_max": torch.as_tensor(rmax.reshape(-1), dtype=torch.float64),
              "mirrored": flip, "max_tilt_deg": float(np.degrees(tilt[idx].max())) if idx.size else None},
    )
    return scans, counts


def _check_map_frame(tree: TransformTree, map_frame: str) -> None:
    if map_frame not in tree.frames:
        frames = ", ".join(sorted(tree.frames)) or "none"
        raise ValueError(f"the map frame {map_frame!r} is not in the bag's tf; frames in tf: {frames}; "
                         f"set input.map_frame to one of them; {tree.describe()}")


def _pose_series(pose_msgs: list, topic: str, base_frame: str) -> tuple[_Series, str, str]:
    """The pose topic as one series; (series, its frame F, its body frame B or "" for the scan's frame)."""
    if not pose_msgs:
        raise ValueError(f"pose topic {topic!r} holds no usable pose message")
    parents = sorted({m[1] for m in pose_msgs})
    if len(parents) > 1:
        raise ValueError(f"pose topic {topic!r} gives poses in several frames {parents}; one frame is needed")
    children = sorted({m[2] for m in pose_msgs})
    if base_frame:
        body = base_frame
    elif len(children) > 1:
        raise ValueError(f"pose topic {topic!r} names several child frames {children}; set input.base_frame")
    else:
        body = children[0]
    series = _Series([m[0] for m in pose_msgs], [m[3] for m in pose_msgs], [m[4] for m in pose_msgs])
    return series, parents[0], body


def _pose_from_topic(tree, series, pose_frame, body, frame, map_frame, topic, ts, tolerance, path):
    """map -> F (tf) o pose (topic) o B -> scan frame (tf) at the stamps ts."""
    P, ok = series.at(ts, int(round(tolerance * 1e9)))
    if pose_frame != map_frame:
        if not tree.connected(map_frame, pose_frame):
            raise ValueError(f"{path}: pose topic {topic!r} gives poses in frame {pose_frame!r}, not in the map frame "
                             f"{map_frame!r}, and the bag's tf does not link the two; set input.map_frame = "
                             f"\"{pose_frame}\" to map in that frame; {tree.describe()}")
        A, ok_a = tree.lookup(map_frame, pose_frame, ts, tolerance)
        P, ok = _compose(A, P), ok & ok_a
    if body != frame:
        if not tree.connected(body, frame):
            raise ValueError(f"{path}: pose topic {topic!r} gives the pose of frame {body!r} but the scans are in "
                             f"frame {frame!r} and the bag's tf does not link the two; set input.base_frame = "
                             f"\"{frame}\" to take the pose as the laser's; {tree.describe()}")
        M, ok_m = tree.lookup(body, frame, ts, tolerance)
        P, ok = _compose(P, M), ok & ok_m
    return P, ok
