"""ROS bags in (torchmap.readers.rosbag): bags written here with rosbags itself, read back exactly.

Oracles that do not share the reader's code: poses composed by hand in 2-D (rotations about z
and translations) for trajectories that linear / slerp interpolation reproduces exactly
(constant velocity, constant turn rate); beam end points of an upside-down laser computed with
3-D rotation matrices; and the shipped CARMEN log read by torchmap.readers.carmen, whose evidence
the same log converted to a bag must reproduce.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from torchmap.sensing.beam import BeamModel  # noqa: E402
from torchmap.readers.carmen import read_carmen  # noqa: E402
from torchmap.readers.steps import window_indices  # noqa: E402
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model
from torchmap.cli.fit import main  # noqa: E402
from torchmap.readers.rosbag import RosbagWarning, bag_topics, read_rosbag  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
FHW = ROOT / "data" / "carmen" / "fhw-corrected.log.gz"
ROSBAG_TOML = ROOT / "configs" / "rosbag.toml"
KINDS = ("ros1", "ros2-sqlite3", "ros2-mcap")
SCAN, TF, ODOM = "sensor_msgs/msg/LaserScan", "tf2_msgs/msg/TFMessage", "nav_msgs/msg/Odometry"
POSE, POSE_COV = "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"


# --------------------------------------------------------------------------------------
# Writing bags
# --------------------------------------------------------------------------------------
class Msgs:
    """Message builders for one ROS version (ROS 1 headers carry a seq)."""

    def __init__(self, kind: str) -> None:
        self.ros1 = kind == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if TF not in self.ts.types:  # the noetic store has no tf2_msgs
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
        self.T = self.ts.types

    def header(self, ns: int, frame: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def scan(self, ns, frame, ranges, *, angle_min=-1.5, angle_increment=0.01, range_min=0.1, range_max=30.0):
        r = np.asarray(ranges, dtype=np.float32)
        return self.T[SCAN](header=self.header(ns, frame), angle_min=angle_min,
                            angle_max=angle_min + angle_increment * (len(r) - 1), angle_increment=angle_increment,
                            time_increment=0.0, scan_time=0.1, range_min=range_min, range_max=range_max,
                            ranges=r, intensities=np.zeros(0, dtype=np.float32))

    def _pose(self, x, y, yaw, z=0.0, q=None):
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) if q is None else q
        return (self.T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def transform(self, ns, parent, child, x, y, yaw, z=0.0, q=None):
        p, quat = self._pose(x, y, yaw, z, q)
        tr = self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=p.x, y=p.y, z=p.z), rotation=quat)
        return self.T["geometry_msgs/msg/TransformStamped"](header=self.header(ns, parent), child_frame_id=child,
                                                             transform=tr)

    def tf(self, *transforms):
        return self.T[TF](transforms=list(transforms))

    def pose_msg(self, msgtype, ns, frame, x, y, yaw, child="base_link"):
        p, q = self._pose(x, y, yaw)
        pose = self.T["geometry_msgs/msg/Pose"](position=p, orientation=q)
        if msgtype == POSE:
            return self.T[POSE](header=self.header(ns, frame), pose=pose)
        cov = self.T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        if msgtype == POSE_COV:
            return self.T[POSE_COV](header=self.header(ns, frame), pose=cov)
        v3 = self.T["geometry_msgs/msg/Vector3"]
        twist = self.T["geometry_msgs/msg/TwistWithCovariance"](
            twist=self.T["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36))
        return self.T[ODOM](header=self.header(ns, frame), child_frame_id=child, pose=cov, twist=twist)


def write_bag(path: Path, kind: str, msgs: Msgs, messages: list) -> Path:
    """Write (topic, msgtype, bag time [ns], message) tuples; returns the bag's path."""
    topics = {}
    for topic, msgtype, _, _ in messages:
        topics.setdefault(topic, msgtype)
    if kind == "ros1":
        path = path.with_suffix(".bag")
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "ros2-sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path, version=9, storage_plugin=plugin)
    with writer:
        conns = {t: writer.add_connection(t, m, typestore=msgs.ts) for t, m in topics.items()}
        for topic, msgtype, ns, msg in sorted(messages, key=lambda m: m[2]):
            data = msgs.ts.serialize_ros1(msg, msgtype) if msgs.ros1 else msgs.ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], ns, data)
    return path


def compose2(a, b):
    """2-D pose composition a (+) b, (x, y, yaw) each."""
    x, y, t = a
    return (x + math.cos(t) * b[0] - math.sin(t) * b[1], y + math.sin(t) * b[0] + math.cos(t) * b[1], t + b[2])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


S = 1_000_000_000  # ns per s
T0 = 1_700_000_000 * S  # a realistic epoch stamp: float64 seconds keep ~0.2 us
MAP_ODOM = lambda t: (1.0 + 0.01 * t, -2.0, 0.3)  # noqa: E731  map -> odom drifts along x
ODOM_BASE = lambda t: (0.5 * t, 0.25, -0.4 + 0.2 * t)  # noqa: E731  constant speed, constant turn rate
MOUNT = (0.2, 0.1, 0.05)  # base_link -> laser


def chain_bag(tmp_path, kind, *, n_scans=12, slash=False, tf_from=0.0, tf_to=3.0):
    """/scan at 4 Hz from 0.13 s, /tf: map->odom at 2 Hz, odom->base_link at 10 Hz, /tf_static mount."""
    m = Msgs(kind)
    f = (lambda name: "/" + name) if slash else (lambda name: name)
    msgs = []
    for k in range(int(round((tf_to - tf_from) * 10)) + 1):
        t = tf_from + 0.1 * k
        ns = T0 + int(round(t * S))
        msgs.append(("/tf", TF, ns, m.tf(m.transform(ns, f("odom"), f("base_link"), *ODOM_BASE(t)))))
        if k % 5 == 0:
            msgs.append(("/tf", TF, ns, m.tf(m.transform(ns, f("map"), f("odom"), *MAP_ODOM(t)))))
    msgs.append(("/tf_static", TF, T0, m.tf(m.transform(0, f("base_link"), f("laser"), *MOUNT))))
    scan_t = [0.13 + 0.25 * k for k in range(n_scans)]
    for k, t in enumerate(scan_t):
        ns = T0 + int(round(t * S))
        ranges = 1.0 + 0.125 * k + 0.25 * np.arange(5)
        msgs.append(("/scan", SCAN, ns + 1000, m.scan(ns, f("laser"), ranges)))
    return write_bag(tmp_path / f"chain_{kind}", kind, m, msgs), scan_t


def expected_laser(t):
    return compose2(compose2(MAP_ODOM(t), ODOM_BASE(t)), MOUNT)


# --------------------------------------------------------------------------------------
# LaserScan + tf
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_tf_chain_interpolated_at_scan_stamps(tmp_path, kind):
    path, scan_t = chain_bag(tmp_path, kind, slash=kind == "ros1")
    scans, counts = read_rosbag(path)
    assert counts["scan_messages"] == 12 and counts["scans"] == 12 and counts["no_pose"] == 0
    assert counts["tf_static_messages"] == 1 and counts["tf_messages"] == 31 + 7
    assert scans.meta["ros_version"] == (1 if kind == "ros1" else 2) and scans.meta["frame_ids"] == ["laser"]
    want_t = torch.tensor([(T0 + round(t * S)) / S for t in scan_t], dtype=torch.float64)
    torch.testing.assert_close(scans.t, want_t, rtol=0, atol=1e-9)
    want = torch.tensor([expected_laser(t) for t in scan_t], dtype=torch.float64)
    # Stamps fall between tf messages: lerp of a constant velocity and slerp of a constant turn
    # rate are exact, so only rounding is left.
    torch.testing.assert_close(scans.pose[:, :2], want[:, :2], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.as_tensor(wrap(scans.pose[:, 2] - want[:, 2])), torch.zeros(12, dtype=torch.float64),
                               rtol=0, atol=1e-9)
    # Ranges are the float32 values of the messages; angles angle_min + i * angle_increment in float32 fields.
    want_r = torch.tensor(np.float32(1.0 + 0.125 * np.arange(12)[:, None] + 0.25 * np.arange(5)), dtype=torch.float64)
    assert torch.equal(scans.ranges, want_r)
    want_a = float(np.float32(-1.5)) + np.arange(5) * float(np.float32(0.01))
    assert torch.equal(scans.angles, torch.tensor(want_a, dtype=torch.float64))
    assert scans.meta["range_max"] == [30.0, 30.0] and scans.meta["layouts"][0]["scans"] == 12
    assert scans.meta["mirrored"] is False and scans.meta["max_tilt_deg"] < 1e-6


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_scans_outside_tf_counted_and_skipped(tmp_path, kind):
    # tf only from 1.0 s to 2.0 s: the scans at 0.13..0.88 s and 2.13.. s have no pose.
    path, scan_t = chain_bag(tmp_path, kind, tf_from=1.0, tf_to=2.0)
    scans, counts = read_rosbag(path)
    inside = [t for t in scan_t if 1.0 <= t <= 2.0]
    assert counts["scans"] == len(inside) == scans.n_scans and counts["no_pose"] == 12 - len(inside)
    want = torch.tensor([expected_laser(t) for t in inside], dtype=torch.float64)
    torch.testing.assert_close(scans.pose[:, :2], want[:, :2], rtol=0, atol=1e-9)
    # A tolerance of 0.2 s lets the scans within 0.2 s of the tf messages take the nearest one.
    scans2, counts2 = read_rosbag(path, pose_tolerance=0.2)
    n_near = sum(1 for t in scan_t if 0.8 <= t <= 2.2)
    assert counts2["scans"] == n_near and counts2["no_pose"] == 12 - n_near


def test_min_scan_interval_thins_in_time_order(tmp_path):
    path, scan_t = chain_bag(tmp_path, "ros1")
    scans, counts = read_rosbag(path, min_scan_interval=0.6)  # scans every 0.25 s: every third one
    assert counts["thinned"] == 8 and counts["scans"] == 4
    torch.testing.assert_close(scans.t - T0 / S, torch.tensor(scan_t[::3], dtype=torch.float64), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------
# LaserScan + a pose topic
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_odometry_topic_with_mount_from_tf_static(tmp_path, kind):
    m = Msgs(kind)
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "base_link", "laser", *MOUNT)))]
    for k in range(31):
        t = 0.1 * k
        ns = T0 + int(round(t * S))
        msgs.append(("/odom", ODOM, ns, m.pose_msg(ODOM, ns, "odom", *ODOM_BASE(t))))
    scan_t = [0.13 + 0.25 * k for k in range(12)]
    for t in scan_t:
        ns = T0 + int(round(t * S))
        msgs.append(("/scan", SCAN, ns, m.scan(ns, "laser", [2.0, 3.0, 4.0])))
    path = write_bag(tmp_path / "odom", kind, m, msgs)
    scans, counts = read_rosbag(path, pose_source="/odom", map_frame="odom")
    assert counts["scans"] == 12 and counts["pose_messages"] == 31 and scans.meta["pose_source"] == "/odom"
    want = torch.tensor([compose2(ODOM_BASE(t), MOUNT) for t in scan_t], dtype=torch.float64)
    torch.testing.assert_close(scans.pose[:, :2], want[:, :2], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.as_tensor(wrap(scans.pose[:, 2] - want[:, 2])), torch.zeros(12, dtype=torch.float64),
                               rtol=0, atol=1e-9)
    # The pose topic is in "odom", the default map frame "map" is not linked to it: the error says what to set.
    with pytest.raises(ValueError, match='input.map_frame = "odom"'):
        read_rosbag(path, pose_source="/odom")


@pytest.mark.parametrize("msgtype", [POSE, POSE_COV])
def test_pose_topics_laser_or_base_frame(tmp_path, msgtype):
    m = Msgs("ros2-sqlite3")
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "base_link", "laser", *MOUNT)))]
    for k in range(11):
        ns = T0 + k * S // 10
        msgs.append(("/pose", msgtype, ns, m.pose_msg(msgtype, ns, "map", 0.3 * k, 0.0, 0.1 * k)))
    msgs.append(("/scan", SCAN, T0 + 450_000_000, m.scan(T0 + 450_000_000, "laser", [1.0])))
    path = write_bag(tmp_path / "pose", "ros2-sqlite3", m, msgs)
    # No child frame in these messages: the pose is the laser's ...
    scans, _ = read_rosbag(path, pose_source="pose")  # the leading "/" may be left out
    torch.testing.assert_close(scans.pose[0], torch.tensor([0.3 * 4.5, 0.0, 0.45], dtype=torch.float64),
                               rtol=0, atol=1e-12)
    # ... unless input.base_frame names the frame it is the pose of.
    scans, _ = read_rosbag(path, pose_source="/pose", base_frame="base_link")
    torch.testing.assert_close(scans.pose[0], torch.tensor(compose2((1.35, 0.0, 0.45), MOUNT), dtype=torch.float64),
                               rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match='input.base_frame = "laser"'):
        read_rosbag(path, pose_source="/pose", base_frame="elsewhere")


# --------------------------------------------------------------------------------------
# Readings, layouts, orientation
# --------------------------------------------------------------------------------------
def test_range_limits_per_message_and_non_finite_readings(tmp_path):
    m = Msgs("ros1")
    raw = [[0.05, 0.2, 5.0, 9.9, 10.5, np.inf, -np.inf, np.nan],
           [0.05, 0.2, 5.0, 9.9, 10.5, np.inf, -np.inf, np.nan]]
    limits = [(0.1, 10.0), (0.01, 8.0)]
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "map", "laser", 0.0, 0.0, 0.0)))]
    for k, (r, (lo, hi)) in enumerate(zip(raw, limits)):
        ns = T0 + k * S
        msgs.append(("/scan", SCAN, ns, m.scan(ns, "laser", r, range_min=lo, range_max=hi)))
    scans, counts = read_rosbag(write_bag(tmp_path / "ranges", "ros1", m, msgs))
    f = lambda v: float(np.float32(v))  # noqa: E731
    nan, inf = math.nan, math.inf
    want = torch.tensor([[nan, f(0.2), f(5.0), f(9.9), inf, inf, -inf, nan],
                         [f(0.05), f(0.2), f(5.0), inf, inf, inf, -inf, nan]], dtype=torch.float64)
    torch.testing.assert_close(scans.ranges, want, rtol=0, atol=0, equal_nan=True)
    assert counts["readings_below_range_min"] == 1 and counts["readings_above_range_max"] == 3
    assert counts["readings_nan"] == 2 and counts["readings_pos_inf"] == 2 and counts["readings_neg_inf"] == 2
    assert scans.meta["range_max"] == [8.0, 10.0] and scans.max_reading == f(9.9)
    # Through the beam model: below range_min and NaN invalid, -inf negative, the rest hits or no-returns.
    c = BeamModel(min_range=0.01, max_range=6.0).readings(scans.ranges).counts
    assert (c["nan"], c["negative"], c["hits"], c["no_return"]) == (3, 2, 5, 6)


def test_changing_layout_keeps_the_most_common_and_warns(tmp_path):
    m = Msgs("ros2-mcap")
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "map", "laser", 0.0, 0.0, 0.0)))]
    for k in range(5):
        ns = T0 + k * S
        if k in (1, 3):  # a reconfigured driver: other angle_min, then another beam count
            msg = m.scan(ns, "laser", [1.0] * 4, angle_min=-1.0) if k == 1 else m.scan(ns, "laser", [1.0] * 6)
        else:
            msg = m.scan(ns, "laser", [1.0] * 4)
        msgs.append(("/scan", SCAN, ns, msg))
    msgs.append(("/scan", SCAN, T0 + 9 * S, m.scan(T0 + 9 * S, "laser", [])))  # no beams at all
    with pytest.warns(RosbagWarning, match="changes its scan layout"):
        scans, counts = read_rosbag(write_bag(tmp_path / "layouts", "ros2-mcap", m, msgs))
    assert counts["scans"] == 3 and counts["other_layout"] == 2 and counts["bad_layout"] == 1
    assert scans.n_beams == 4 and [lay["scans"] for lay in scans.meta["layouts"]] == [3, 1, 1]
    torch.testing.assert_close(scans.t - T0 / S, torch.tensor([0.0, 2.0, 4.0], dtype=torch.float64), rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_a_damaged_message_is_skipped_and_counted(tmp_path, kind):
    """One scan whose bytes no longer deserialize (its ranges' length field overwritten): the
    other scans are read, the damaged one is counted as unreadable and named in the warning."""
    from torchmap.sources.lidar import reader_warnings

    m = Msgs(kind)
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "map", "laser", 0.0, 0.0, 0.0)))]
    msgs += [("/scan", SCAN, T0 + k * S, m.scan(T0 + k * S, "laser", [1.0 + k] * 50)) for k in range(6)]
    path = Path(write_bag(tmp_path / "whole", kind, m, msgs))
    f = path if path.is_file() else next(q for q in path.iterdir() if q.suffix == ".mcap")
    data = bytearray(f.read_bytes())
    at = data.find(np.float32(4.0).tobytes() * 50)  # scan k = 3's ranges
    assert at > 0 and data.find(np.float32(4.0).tobytes() * 50, at + 1) < 0
    data[at - 4 : at] = b"\xff\xff\xff\x7f"  # their length field: 2**31 - 1 floats
    f.write_bytes(bytes(data))
    scans, counts = read_rosbag(path)
    assert counts["unreadable"] == 1 and counts["scan_messages"] == 5 and counts["scans"] == 5
    torch.testing.assert_close(scans.ranges[:, 0], torch.tensor([1.0, 2.0, 3.0, 5.0, 6.0], dtype=torch.float64),
                               rtol=0, atol=0)
    (line,) = reader_warnings(str(path), counts)
    assert line == f"{path}: 1 messages unreadable (damaged bytes) skipped"


def test_skipped_scans_and_bad_transforms_are_one_warning_line(tmp_path, capsys):
    from torchmap.sources.lidar import reader_warnings

    m = Msgs("ros1")
    bad = m.transform(T0, "map", "laser", 0.0, 0.0, 0.0, q=(0.0, 0.0, 0.0, 0.0))  # skipped and counted
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "map", "laser", 0.0, 0.0, 0.0))), ("/tf", TF, T0, m.tf(bad))]
    msgs += [("/scan", SCAN, T0 + k * S, m.scan(T0 + k * S, "laser", [1.0] * 4)) for k in range(3)]
    msgs.append(("/scan", SCAN, T0 + 5 * S, m.scan(T0 + 5 * S, "laser", [])))  # no beams
    path = write_bag(tmp_path / "skips", "ros1", m, msgs)
    scans, counts = read_rosbag(path)
    assert counts["scans"] == 3 and counts["bad_layout"] == 1 and counts["bad_transforms"] == 1
    capsys.readouterr()
    lines = reader_warnings(str(path), counts)
    assert lines == [f"{path}: 1 tf transforms or pose messages with a zero or non-finite quaternion or position "
                     "skipped; 1 scan messages skipped (1 LaserScan with no beams or a non-finite angle field)"]
    assert capsys.readouterr().err == f"torchmap.fit: warning: {lines[0]}\n"
    _, clean = read_rosbag(write_bag(tmp_path / "clean", "ros1", m, msgs[:1] + msgs[2:-1]))
    assert reader_warnings(str(path), clean) == [] and capsys.readouterr().err == ""


def test_upside_down_laser_beam_end_points(tmp_path):
    """A laser mounted with roll = pi scans clockwise: end points against 3-D rotation matrices."""
    m = Msgs("ros1")
    # base_link at (2, 1, yaw 0.7) in map; the laser 0.3 m ahead, 0.5 m up, mounted as yaw 0.4 after a
    # half turn about x: q = q_z(0.4) * q_x(pi) = (cos 0.2, sin 0.2, 0, 0) (x, y, z, w).
    qm = (math.cos(0.2), math.sin(0.2), 0.0, 0.0)
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "map", "base_link", 2.0, 1.0, 0.7),
                                         m.transform(0, "base_link", "laser", 0.3, 0.0, 0.0, z=0.5, q=qm)))]
    ranges = [1.0, 2.0, 3.0]
    msgs.append(("/scan", SCAN, T0, m.scan(T0, "laser", ranges, angle_min=-0.5, angle_increment=0.5)))
    scans, counts = read_rosbag(write_bag(tmp_path / "flip", "ros1", m, msgs))
    assert counts["scans"] == 1 and scans.meta["mirrored"] is True

    def rot(axis, a):
        c, s = math.cos(a), math.sin(a)
        if axis == "z":
            return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    R_base = rot("z", 0.7)
    R_laser = R_base @ rot("z", 0.4) @ rot("x", math.pi)
    origin = np.array([2.0, 1.0, 0.0]) + R_base @ np.array([0.3, 0.0, 0.5])
    angles = float(np.float32(-0.5)) + np.arange(3) * float(np.float32(0.5))
    want = np.stack([origin + R_laser @ np.array([r * math.cos(a), r * math.sin(a), 0.0])
                     for r, a in zip(ranges, angles)])[:, :2]
    x, y, yaw = scans.pose[0].tolist()
    got = np.stack([[x + r * math.cos(yaw + a), y + r * math.sin(yaw + a)]
                    for r, a in zip(scans.ranges[0].tolist(), scans.angles.tolist())])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)  # ranges are float32: 1e-7 relative


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------
def test_missing_topics_and_empty_bags_give_clear_errors(tmp_path):
    path, _ = chain_bag(tmp_path, "ros2-sqlite3")
    with pytest.raises(ValueError, match=r"scan topic '/laser' is not in the bag \(LaserScan topics: /scan\); "
                                         r"topics in the bag: /scan \(sensor_msgs/msg/LaserScan, 12 messages\), "
                                         r"/tf \(tf2_msgs/msg/TFMessage, 38 messages\)"):
        read_rosbag(path, scan_topic="/laser")
    with pytest.raises(ValueError, match=r"scan topic '/tf' holds tf2_msgs/msg/TFMessage, not sensor_msgs"):
        read_rosbag(path, scan_topic="/tf")
    with pytest.raises(ValueError, match=r"pose topic '/odom' is not in the bag"):
        read_rosbag(path, pose_source="/odom")
    with pytest.raises(ValueError, match=r"pose topic '/scan' holds sensor_msgs/msg/LaserScan, not one of nav_msgs"):
        read_rosbag(path, pose_source="/scan")
    with pytest.raises(ValueError, match=r"map frame 'world' is not in the bag's tf; frames in tf: base_link, "
                                         r"laser, map, odom; set input.map_frame .*map -> odom \(dynamic, 7 stamps, "
                                         r"1700000000.000..1700000003.000 s\)"):
        read_rosbag(path, map_frame="world")
    assert bag_topics(path)["/scan"] == (SCAN, 12)
    for kind in ("ros1", "ros2-mcap"):
        empty = write_bag(tmp_path / f"empty_{kind}", kind, Msgs(kind), [])
        with pytest.raises(ValueError, match="the bag has no topics"):
            read_rosbag(empty)


def test_scans_without_tf(tmp_path):
    m = Msgs("ros1")
    scans_only = [("/scan", SCAN, T0 + k * S, m.scan(T0 + k * S, "laser", [1.0])) for k in range(3)]
    path = write_bag(tmp_path / "scans_only", "ros1", m, scans_only)
    with pytest.raises(ValueError, match=r'pose source "tf": the bag has neither /tf nor /tf_static'):
        read_rosbag(path)
    # tf that never reaches the scans' frame: an error listing the tf edges.
    other = scans_only + [("/tf", TF, T0, m.tf(m.transform(T0, "map", "odom", 0.0, 0.0, 0.0)))]
    path = write_bag(tmp_path / "unlinked", "ros1", m, other)
    with pytest.raises(ValueError, match=r"no tf chain from the map frame 'map' to the scans' frame 'laser'; "
                                         r"tf edges: map -> odom \(dynamic, 1 stamps"):
        read_rosbag(path)
    # Linked, but the only dynamic message is at another time: every scan counted, none kept.
    late = scans_only + [("/tf", TF, T0 + 10 * S, m.tf(m.transform(T0 + 10 * S, "map", "laser", 0.0, 0.0, 0.0)))]
    scans, counts = read_rosbag(write_bag(tmp_path / "late", "ros1", m, late))
    assert scans.n_scans == 0 and counts["no_pose"] == 3 and counts["scans"] == 0
    assert scans.ranges.shape == (0, 1) and math.isnan(scans.max_reading)


def test_not_a_bag(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        read_rosbag(tmp_path / "missing.bag")
    (tmp_path / "folder").mkdir()
    with pytest.raises(ValueError, match="without metadata.yaml"):
        read_rosbag(tmp_path / "folder")
    (tmp_path / "log.txt").write_text("FLASER 1 1.0\n")
    with pytest.raises(ValueError, match="not a ROS bag"):
        read_rosbag(tmp_path / "log.txt")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match="cannot read ROS bag"):
        read_rosbag(junk)


# --------------------------------------------------------------------------------------
# The shipped CARMEN log as a bag: same scans, same evidence
# --------------------------------------------------------------------------------------
N_FHW = 100


def carmen_to_bag(scans, path: Path, kind: str) -> Path:
    """LaserScan on /scan + the CARMEN laser poses as map -> odom -> base_link -> laser on /tf(_static)."""
    m = Msgs(kind)
    mount = (0.15, -0.05, 0.1)  # base_link -> laser, static
    map_odom = (3.0, -1.0, 0.25)  # map -> odom, constant, published at the first and last scan
    n = scans.n_beams
    a0, inc = float(scans.angles[0]), float(scans.angles[1] - scans.angles[0])
    msgs = [("/tf_static", TF, 0, m.tf(m.transform(0, "base_link", "laser", *mount)))]

    def inv(p):
        c, s = math.cos(p[2]), math.sin(p[2])
        return (-c * p[0] - s * p[1], s * p[0] - c * p[1], -p[2])

    stamps = [int(round(float(t) * 1e9)) for t in scans.t]
    for ns in (stamps[0], stamps[-1]):
        msgs.append(("/tf", TF, ns, m.tf(m.transform(ns, "map", "odom", *map_odom))))
    for i, ns in enumerate(stamps):
        laser = tuple(float(v) for v in scans.pose[i])
        base = compose2(compose2(inv(map_odom), laser), inv(mount))  # odom -> base_link
        msgs.append(("/tf", TF, ns, m.tf(m.transform(ns, "odom", "base_link", *base))))
        msgs.append(("/scan", SCAN, ns, m.scan(ns, "laser", scans.ranges[i].numpy(), angle_min=a0,
                                                angle_increment=inc, range_min=0.0, range_max=81.91)))
    assert n == scans.ranges.shape[1]
    return write_bag(path, kind, m, msgs)


@pytest.fixture(scope="module")
def fhw():
    scans, _ = read_carmen(FHW)
    idx = torch.arange(N_FHW)
    from torchmap.readers.carmen import LaserScans

    return LaserScans(t=scans.t[idx], pose=scans.pose[idx], ranges=scans.ranges[idx], angles=scans.angles,
                      max_reading=scans.max_reading, meta=scans.meta)


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_carmen_log_as_bag_gives_the_same_evidence(tmp_path, fhw, kind):
    bag = carmen_to_bag(fhw, tmp_path / "fhw", kind)
    scans, counts = read_rosbag(bag)
    assert counts["scans"] == N_FHW and counts["no_pose"] == 0
    # The scans themselves: times and poses to rounding (poses travel as float64 through the
    # chain), ranges and angle fields as float32.
    torch.testing.assert_close(scans.t, fhw.t, rtol=0, atol=1e-9)
    torch.testing.assert_close(scans.pose[:, :2], fhw.pose[:, :2], rtol=0, atol=1e-9)
    torch.testing.assert_close(torch.as_tensor(wrap(scans.pose[:, 2] - fhw.pose[:, 2])), torch.zeros(N_FHW, dtype=torch.float64),
                               rtol=0, atol=1e-9)
    assert torch.equal(scans.ranges, fhw.ranges.to(torch.float32).to(torch.float64))
    torch.testing.assert_close(scans.angles, fhw.angles, rtol=0, atol=1e-6)  # measured 1.6e-7 rad

    model = lidar_beam_model()
    windows = window_indices(fhw.t, 120.0)
    windows_bag = window_indices(scans.t, 120.0)
    assert [w.tolist() for w in windows] == [w.tolist() for w in windows_bag] and len(windows) == 4
    grid = grid_for_scans(fhw, resolution=0.25, margin=15.0)
    assert grid_for_scans(scans, resolution=0.25, margin=15.0) == grid
    L_c, st_c = build_window_grids(fhw, windows, grid, model, hit_rule="entry")
    L_b, st_b = build_window_grids(scans, windows, grid, model, hit_rule="entry")
    assert st_b["readings"] == st_c["readings"]
    # float32 fields: ranges move by < 1.6e-6 m, beam directions by < 1.7e-7 rad (< 2.5e-6 m at
    # 15 m). Measured on these 100 scans (18,000 beams, 17,695 hits, 388,732 passes): no count of
    # any cell differs, log-odds equal. On all 488 scans of the log: 6 passes in 6 cells (of
    # 2.3 million passes; log-odds 0.405 apart there), all from the float32 angles; hits equal.
    dh, dp = (st_b["hits"] - st_c["hits"]).abs(), (st_b["passes"] - st_c["passes"]).abs()
    assert float(dh.sum()) <= 2 and float(dp.sum()) <= 4, (float(dh.sum()), float(dp.sum()))
    torch.testing.assert_close(st_b["hits"], st_c["hits"], rtol=0, atol=1.0)
    torch.testing.assert_close(st_b["passes"], st_c["passes"], rtol=0, atol=1.0)
    torch.testing.assert_close(L_b, L_c, rtol=0, atol=1.3)  # one hit is +0.85 log-odds, one pass -0.41


# --------------------------------------------------------------------------------------
# The CLI
# --------------------------------------------------------------------------------------
def ring_bag(tmp_path, kind="ros2-mcap") -> Path:
    """A laser at rest at (0.5, 0.5) in a round room: a ring at 1 m in odd 10 s windows, 2 m in even ones."""
    m = Msgs(kind)
    n = 61
    msgs = [("/tf_static", TF, 0, m.tf(m.transform(0, "base_link", "laser", 0.0, 0.0, 0.0))),
            ("/tf", TF, T0, m.tf(m.transform(T0, "map", "base_link", 0.5, 0.5, 0.0))),
            ("/tf", TF, T0 + 80 * S, m.tf(m.transform(T0 + 80 * S, "map", "base_link", 0.5, 0.5, 0.0)))]
    for k in range(8):
        for j in range(4):
            ns = T0 + (10 * k + 2 * j) * S
            r = [1.0 if k % 2 else 2.0] * n
            msgs.append(("/scan", SCAN, ns, m.scan(ns, "laser", r, angle_min=-math.pi,
                                                    angle_increment=2 * math.pi / n, range_max=5.0)))
    return write_bag(tmp_path / "ring", kind, m, msgs)


def test_cli_fits_a_tiny_bag(tmp_path):
    bag = ring_bag(tmp_path)
    out = tmp_path / "run"
    args = [sys.executable, "-m", "torchmap.fit", "--config", str(ROSBAG_TOML), "--out", str(out), "--quiet",
            "--set", f"input.path={json.dumps(str(bag))}", "--set", "run.figures=false", "--set", "run.threads=1",
            "--set", "input.window=10.0", "--set", "input.min_scan_interval=0.0", "--set", "sensor.max_range=3.0",
            "--set", "grid.margin=2.5", "--set", "grid.resolution=0.25", "--set", "heldout.enabled=false",
            "--set", "fit.map_max_iter=30"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["carmen_counts"]["scans"] == 32 and report["extra"]["scans_per_window"] == [4] * 8
    assert report["extra"]["beams_per_scan"] == 61
    assert (out / "map.npz").is_file()


def test_cli_bad_bag_input_exits_2(tmp_path, capsys):
    bag = ring_bag(tmp_path, "ros1")
    base = ["--config", str(ROSBAG_TOML), "--out", str(tmp_path / "run"), "--quiet"]
    assert main(base + ["--set", f"input.path={json.dumps(str(tmp_path / 'nope.bag'))}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(base + ["--set", f"input.path={json.dumps(str(bag))}", "--set", 'input.scan_topic="/base_scan"']) == 2
    err = capsys.readouterr().err
    assert "scan topic '/base_scan' is not in the bag (LaserScan topics: /scan)" in err and "/tf_static" in err
    assert main(base + ["--set", 'input.path=""']) == 2
    assert "input.path" in capsys.readouterr().err
    assert main(base + ["--set", f"input.path={json.dumps(str(bag))}", "--set", 'input.pose_source=""']) == 2
    assert "input.pose_source" in capsys.readouterr().err


def test_without_rosbags_the_error_says_what_to_install(tmp_path, monkeypatch, capsys):
    bag = ring_bag(tmp_path, "ros1")
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import rosbags.highlevel fails
    with pytest.raises(ImportError, match=r"pip install torchmap\[ros\]"):
        read_rosbag(bag)
    args = ["--config", str(ROSBAG_TOML), "--out", str(tmp_path / "run"), "--quiet",
            "--set", f"input.path={json.dumps(str(bag))}"]
    assert main(args) == 2
    assert "input.source: reading ROS bags needs the rosbags package: pip install torchmap[ros]" in capsys.readouterr().err


@pytest.mark.parametrize("override, key", [('input.map_frame="/"', "input.map_frame"),
                                           ("input.pose_tolerance=-1.0", "input.pose_tolerance"),
                                           ("input.min_scan_interval=-0.5", "input.min_scan_interval"),
                                           ('input.scan_topic=""', "input.scan_topic"),
                                           ('input.unit="cm"', "input.unit")])
def test_config_keys_validated(override, key):
    from torchmap.config import ConfigError, load_config
    from torchmap.sources import validate

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(load_config(ROSBAG_TOML, ['input.path="x.bag"', override]))
    cfg = load_config(ROSBAG_TOML, ['input.path="x.bag"'])
    validate(cfg)
    assert (cfg.input.source, cfg.input.scan_topic, cfg.input.pose_source, cfg.input.map_frame) == \
        ("rosbag", "/scan", "tf", "map")


# --------------------------------------------------------------------------------------
# The laser's range_max, input.window = "auto", the report's lidar input
# --------------------------------------------------------------------------------------
WALL_Y = 2.0  # a wall along y = 2 m; the laser drives along y = 0


def corridor_bag(tmp_path, *, range_max=4.0, n_beams=37, seconds=60) -> Path:
    """A laser driving along x (0 to 9 m in ``seconds``) beside a wall at y = 2 m, every
    no-return reported as the message's range_max (as many drivers do)."""
    from torchmap.sim.lidar import raycast

    m = Msgs("ros1")
    wall = np.array([[(-20.0, WALL_Y), (30.0, WALL_Y)]])
    angles = -math.pi / 2 + np.arange(n_beams) * (math.pi / (n_beams - 1))
    msgs = [("/tf_static", TF, T0, m.tf(m.transform(0, "base_link", "laser", 0.0, 0.0, 0.0)))]
    for k in range(seconds + 1):
        ns = T0 + k * S
        x = 9.0 * k / seconds
        msgs.append(("/tf", TF, ns, m.tf(m.transform(ns, "map", "base_link", x, 0.0, 0.0))))
        d = raycast(wall, np.array([[x, 0.0]]), angles[None])[0]
        r = np.where(d <= range_max, d, range_max)
        msgs.append(("/scan", SCAN, ns, m.scan(ns, "laser", r, angle_min=float(angles[0]),
                                                angle_increment=float(angles[1] - angles[0]), range_max=range_max)))
    return write_bag(tmp_path / "corridor", "ros1", m, msgs)


def load_source(tmp_path, bag, *overrides, name="run"):
    from torchmap.config import load_config
    from torchmap.pipeline.run import start_run
    from torchmap.sources import SOURCES

    cfg = load_config(ROSBAG_TOML, [f"input.path={json.dumps(str(bag))}", f"run.out={json.dumps(str(tmp_path / name))}",
                                    "run.progress=false", *overrides])
    return SOURCES["rosbag"].load(start_run(cfg))


def test_range_max_below_max_range_warns_and_makes_no_returns(tmp_path, capsys):
    bag = corridor_bag(tmp_path)
    run = load_source(tmp_path, bag, "input.window=10.0")  # sensor.max_range = 15 m, the shipped value
    err = capsys.readouterr().err
    assert ("warning: sensor.max_range = 15 m exceeds the laser's range_max of 4 m (the LaserScan range_max); "
            "readings at or beyond 3.99 m") in err
    ev = run.evidence
    xy = ev.grid.centers().reshape(ev.grid.H, ev.grid.W, 2)
    hit_cells = ev.hits.sum(dim=0) > 0
    passed = ev.passes.sum(dim=0) > 0
    # Hits only on the wall: its cells, y within a cell of 2 m. The no-returns at 4 m (every beam
    # at or right of the heading, and the left beams that miss the wall) leave no hit: no phantom arc.
    assert bool(hit_cells.any()) and bool((xy[..., 1][hit_cells] - WALL_Y).abs().max() < 0.25 + 1e-9)
    # Passes only within the laser's reach: 3.99 m of the track (x in [0, 9], y = 0), plus half a cell diagonal.
    x, y = xy[..., 0], xy[..., 1]
    dist = torch.hypot(torch.clamp(x - 9.0, min=0.0) + torch.clamp(-x, min=0.0), y)
    assert float(dist[passed].max()) <= 3.99 + 0.25 * math.sqrt(2) / 2 + 1e-9
    assert float(dist[passed].max()) > 3.5  # and they do reach out there: free space to the right of the track
    li = run.report["lidar_input"]
    n_at_max = li["readings"]["reader"]["readings_at_range_max"]
    assert n_at_max > 0 and li["readings"]["at_laser_range_max"] == li["readings"]["hits_removed"] == n_at_max
    assert li["range_max"]["value"] == 4.0 and li["range_max"]["modelling_range"] == pytest.approx(3.99, abs=1e-12)
    assert li["notes"][0].startswith("**Warning:** sensor.max_range = 15 m exceeds")
    # With the rule off (a range_max above every reading) the no-returns are hits at 4 m: the arc the rule removes.
    off = load_source(tmp_path, bag, "input.window=10.0", "input.laser_range_max=1000.0", name="off")
    assert "exceeds" not in capsys.readouterr().err
    phantom = off.evidence.hits.sum(dim=0) > 0
    assert bool(phantom[(y < -3.0)].any()) and not bool(hit_cells[(y < -3.0)].any())


def test_three_minute_bag_gets_ten_steps_with_auto(tmp_path, capsys):
    from torchmap.sim.lidar import simulate_lidar, write_ros1_bag

    sim = simulate_lidar(duration=180.0, scan_rate=2.0, n_beams=60, seed=4)
    bag = write_ros1_bag(sim, tmp_path / "room.bag")
    run = load_source(tmp_path, bag)  # the shipped config: input.window = "auto"
    assert run.evidence.T >= 10 and run.evidence.meta["step"] == "window of 20 s"
    steps = run.report["lidar_input"]["steps"]
    assert steps["window"] == 20.0 and steps["auto"]["reached"] and steps["non_empty"] >= 10
    T = run.evidence.T
    n_train = min(T - 1, max(1, int(T * 0.5)))  # the pipeline's split at heldout.train_fraction = 0.5
    assert n_train >= 2 and T - n_train >= 1
    assert 'input.window = "auto": steps of 20 s' in capsys.readouterr().err
    # The former fixed default: two steps, too few for a held-out score.
    assert load_source(tmp_path, bag, "input.window=120.0", name="fixed").evidence.T == 2


def test_cli_report_names_the_scans_and_the_steps(tmp_path):
    bag = ring_bag(tmp_path)
    out = tmp_path / "run"
    args = [sys.executable, "-m", "torchmap.fit", "--config", str(ROSBAG_TOML), "--out", str(out), "--quiet",
            "--set", f"input.path={json.dumps(str(bag))}", "--set", "run.figures=false", "--set", "run.threads=1",
            "--set", "input.min_scan_interval=3.0", "--set", "sensor.max_range=3.0", "--set", "grid.margin=2.5",
            "--set", "fit.map_max_iter=5", "--set", "heldout.enabled=false"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    li = json.loads((out / "report.json").read_text())["lidar_input"]
    # 32 scans at 0, 2, 4, 6 s of every 10 s; 3 s apart keeps those at 0 and 4 s. No window makes
    # 10 steps of 72 s: "auto" takes the one with the most, 10 s (8 steps; 5 s also gives 8) and says so.
    assert li["scans"] == {"read": 32, "used": 16, "in_steps": 16, "dropped": {},
                           "thinned": {"input.min_scan_interval": 16}}
    assert li["steps"]["window"] == 10.0 and li["steps"]["n_steps"] == 8 and not li["steps"]["auto"]["reached"]
    assert li["beams"] == {"per_scan": 61, "beam_step": 1, "used_per_scan": 61, "thinned": 0}
    assert li["readings"]["readings"] == 16 * 61 and li["range_max"]["value"] == 5.0 and not li["range_max"]["exceeds"]
    md = (out / "report.md").read_text()
    for line in ("## Lidar input", "Laser range_max 5 m (LaserScan range_max)", "Steps: 8 x window of 10 s",
                 'input.window = "auto": 10 s, no window of', "fewer than wanted", "| scans read | 32 |",
                 "| scans used | 16 |",
                 "| scans thinned: input.min_scan_interval | 16 |", "| beams thinned by input.beam_step | 0 |",
                 "| readings traced (used scans x used beams) | 976 |"):
        assert line in md, line
