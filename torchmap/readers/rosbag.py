"""ROS bags: ``sensor_msgs/LaserScan`` messages and their poses, read into :class:`LaserScans`.

Reads ROS 1 bags (a ``.bag`` file) and ROS 2 bags (a folder holding ``metadata.yaml`` and its
``.db3`` / ``.mcap`` files, or one such file) with the pure-Python ``rosbags`` library, no ROS
install (``pip install torchmap[ros]``). The result is the structure that
:func:`torchmap.readers.carmen.read_carmen` returns, so that time windows, grids, fit and outputs are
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
:meth:`torchmap.sensing.beam.BeamModel.readings`: NaN stays NaN (invalid); a finite reading below the
message's ``range_min`` becomes NaN (invalid); ``-inf`` ("too close") stays ``-inf`` (invalid,
counted as negative); ``+inf`` and a finite reading above the message's ``range_max`` become
``+inf``, a no-return (a free ray, no hit). A reading at ``range_max`` itself (within
:func:`torchmap.readers.range_max.range_max_tolerance`; many drivers report a no-return so) is counted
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

from torchmap.readers.carmen import LaserScans
from torchmap.readers.range_max import RANGE_MAX_ATOL, RANGE_MAX_RTOL
from torchmap.readers.steps import timestamp_report
from torchmap.readers.tf import Series, TransformTree, compose, frame_id, planar_pose, usable

__all__ = [
    "read_rosbag",
    "bag_topics",
    "check_topics",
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
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except errors:  # one damaged message: skipped and counted, the rest of the bag is read
                counts["unreadable"] += 1
                continue
            if conn.topic == scan_topic:
                ns, zero = _stamp_ns(msg.header, bag_ns)
                counts["zero_stamp"] += zero
                scans.append((ns, frame_id(msg.header.frame_id), float(msg.angle_min), float(msg.angle_increment),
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
                child = frame_id(getattr(msg, "child_frame_id", ""))
                o, v = (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w), \
                    (pose.position.x, pose.position.y, pose.position.z)
                if usable(o, v):
                    poses.append((ns, frame_id(msg.header.frame_id), child, o, v))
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
        scans: :class:`torchmap.readers.carmen.LaserScans`, sorted by stamp (stable): ``t`` the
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
            ``unreadable`` (scan, tf and pose messages whose bytes do not deserialize, skipped),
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
    if map_frame == "" or frame_id(map_frame) == "":
        raise ValueError(f"map_frame must be a frame id, got {map_frame!r}")
    if not (isinstance(pose_tolerance, (int, float)) and math.isfinite(pose_tolerance) and pose_tolerance >= 0):
        raise ValueError(f"pose_tolerance must be a number of seconds >= 0, got {pose_tolerance!r}")
    if not (isinstance(min_scan_interval, (int, float)) and math.isfinite(min_scan_interval)
            and min_scan_interval >= 0):
        raise ValueError(f"min_scan_interval must be a number of seconds >= 0, got {min_scan_interval!r}")
    map_frame, base_frame = frame_id(map_frame), frame_id(base_frame)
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
              "pose_messages": c["pose_messages"], "bad_transforms": c["bad_transforms"] + tree.bad,
              "unreadable": c["unreadable"]}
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
    planar, mirrored, tilt = planar_pose(q, p) if N else (np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0))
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
    # Readings at the message's range_max (within range_max.range_max_tolerance of it) are counted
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


def _pose_series(pose_msgs: list, topic: str, base_frame: str) -> tuple[Series, str, str]:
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
    series = Series([m[0] for m in pose_msgs], [m[3] for m in pose_msgs], [m[4] for m in pose_msgs])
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
        P, ok = compose(A, P), ok & ok_a
    if body != frame:
        if not tree.connected(body, frame):
            raise ValueError(f"{path}: pose topic {topic!r} gives the pose of frame {body!r} but the scans are in "
                             f"frame {frame!r} and the bag's tf does not link the two; set input.base_frame = "
                             f"\"{frame}\" to take the pose as the laser's; {tree.describe()}")
        M, ok_m = tree.lookup(body, frame, ts, tolerance)
        P, ok = compose(P, M), ok & ok_m
    return P, ok
