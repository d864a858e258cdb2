"""A simulated 2-D lidar driving through a static scene, written as a ROS 1 bag or a CARMEN log.

The scene is a set of wall segments (a room, boxes); nothing moves, so every cell of a correct
dynamic map is free, occupied or unobserved. The robot (``base_link``) drives a closed
ellipse at constant angular rate; the laser sits on it at ``mount`` and casts ``n_beams``
rays evenly over ``fov`` (first and last beam at -fov/2 and +fov/2). A ray reads the distance
to the nearest segment plus Gaussian noise (``noise_sd``), clipped to [range_min, range_max];
a ray with no segment within range_max is a no-return; a share ``no_return`` of the rays that
do hit is a no-return as well (a dark or glancing surface), and a share ``dropout`` is an
invalid reading (NaN). No-returns are +inf in :class:`LidarRun`; the writers put the value a
driver would (``range_max`` by default, the case that needs the laser's range_max to be read).

Units: metres, seconds, radians. The poses are the simulator's truth (no odometry drift).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchmap.io import atomic_savez
from torchmap.model.grid import Grid
from torchmap.sensing.beam import traverse

__all__ = ["Scene", "box", "static_room", "ellipse_path", "raycast", "LidarRun", "simulate_lidar", "truth_mask",
           "write_ros1_bag", "write_carmen_log", "write_truth"]


@dataclass(frozen=True)
class Scene:
    """Static wall segments.

    Attributes:
        segments: (S, 2, 2) float64 segment end points ((x0, y0), (x1, y1))  # [m]
        name: a label
    """

    segments: np.ndarray
    name: str = "scene"

    def __post_init__(self) -> None:
        seg = np.asarray(self.segments, dtype=np.float64)
        if seg.ndim != 3 or seg.shape[1:] != (2, 2) or seg.shape[0] == 0 or not np.isfinite(seg).all():
            raise ValueError(f"segments must be a finite non-empty (S, 2, 2) array, got shape {seg.shape}")
        object.__setattr__(self, "segments", seg)


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """The four sides of the axis-aligned box [x0, x1] x [y0, y1] as (4, 2, 2) segments [m]."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    return np.array([[c[k], c[(k + 1) % 4]] for k in range(4)], dtype=np.float64)


def static_room() -> Scene:
    """A 12 m x 8 m room with two wall stubs and five boxes, around the default ellipse path.

    The path (:func:`ellipse_path` defaults: centre (6, 4), semi-axes 4 m x 2.5 m) keeps at
    least 0.5 m from every segment; from most of it the far walls are beyond a 5 m laser.
    """
    walls = box(0.0, 0.0, 12.0, 8.0)
    stubs = np.array([[(6.0, 8.0), (6.0, 7.0)], [(12.0, 4.0), (11.0, 4.0)]], dtype=np.float64)
    boxes = [box(5.2, 3.5, 6.0, 4.3), box(7.2, 3.8, 7.8, 4.4), box(0.5, 0.5, 1.3, 1.1),
             box(10.6, 6.6, 11.4, 7.4), box(2.5, 6.8, 3.5, 7.5)]
    return Scene(np.concatenate([walls, stubs, *boxes]), name="static_room")


def ellipse_path(t: np.ndarray, *, centre=(6.0, 4.0), axes=(4.0, 2.5), period: float = 60.0) -> np.ndarray:
    """Poses on an ellipse driven counter-clockwise at constant angular rate, heading along it.

    Args:
        t: (N,) times  # [s]
        centre: ellipse centre (x, y)  # [m]
        axes: semi-axes (along x, along y)  # [m]
        period: time of one loop  # [s], > 0
    Returns:
        (N, 3) float64 poses (x, y, heading)  # [m, m, rad]; pose 0 at (centre_x + axes_x, centre_y)
    """
    if not (period > 0 and math.isfinite(period)):
        raise ValueError(f"period must be a positive number of seconds, got {period!r}")
    u = 2.0 * math.pi * np.asarray(t, dtype=np.float64) / period
    x = centre[0] + axes[0] * np.cos(u)
    y = centre[1] + axes[1] * np.sin(u)
    heading = np.arctan2(axes[1] * np.cos(u), -axes[0] * np.sin(u))
    return np.stack([x, y, heading], axis=1)


def raycast(segments: np.ndarray, origins: np.ndarray, directions: np.ndarray, *, chunk: int = 64) -> np.ndarray:
    """Distance from each origin along each direction to the nearest segment.

    Args:
        segments: (S, 2, 2) segment end points  # [m]
        origins: (N, 2) ray origins  # [m]
        directions: (N, B) ray directions in the world  # [rad]
        chunk: origins processed at once (memory: chunk * B * S float64 per array)
    Returns:
        (N, B) float64 distances  # [m]; +inf where no segment lies ahead
    """
    seg = np.asarray(segments, dtype=np.float64)
    o = np.asarray(origins, dtype=np.float64)
    a = np.asarray(directions, dtype=np.float64)
    p, e = seg[:, 0], seg[:, 1] - seg[:, 0]  # (S, 2)
    out = np.empty(a.shape, dtype=np.float64)
    for i0 in range(0, o.shape[0], chunk):  # a loop over chunks of scans, not beams
        oo, aa = o[i0:i0 + chunk], a[i0:i0 + chunk]
        dx, dy = np.cos(aa)[..., None], np.sin(aa)[..., None]  # (n, B, 1)
        wx = p[:, 0][None, None] - oo[:, 0][:, None, None]  # (n, 1, S): p - o
        wy = p[:, 1][None, None] - oo[:, 1][:, None, None]
        denom = dx * e[:, 1] - dy * e[:, 0]  # d x e, (n, B, S)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (wx * e[:, 1] - wy * e[:, 0]) / denom  # ((p - o) x e) / (d x e)
            s = (wx * dy - wy * dx) / denom  # ((p - o) x d) / (d x e)
        ok = (np.abs(denom) > 1e-12) & (r > 1e-9) & (s >= 0.0) & (s <= 1.0)
        out[i0:i0 + chunk] = np.where(ok, r, np.inf).min(axis=2)
    return out


@dataclass(frozen=True)
class LidarRun:
    """A simulated drive: scans, true poses, the laser's layout.

    Attributes:
        t: (N,) scan times from 0  # [s]
        base_pose: (N, 3) true ``base_link`` poses (x, y, heading)  # [m, m, rad]
        laser_pose: (N, 3) true laser poses  # [m, m, rad]
        ranges: (N, B) float64 readings  # [m]; +inf no-return, NaN invalid
        angle_min: first beam angle  # [rad]
        angle_increment: angle between beams  # [rad]
        range_min, range_max: the laser's limits  # [m]
        mount: (3,) laser pose on ``base_link``  # [m, m, rad]
        scene: the Scene
        odom_t: (M,) times of the pose messages  # [s]
        odom_pose: (M, 3) true ``base_link`` poses at ``odom_t``
        meta: simulation parameters
    """

    t: np.ndarray
    base_pose: np.ndarray
    laser_pose: np.ndarray
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    mount: np.ndarray
    scene: Scene
    odom_t: np.ndarray
    odom_pose: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def angles(self) -> np.ndarray:
        """(B,) beam angles relative to the laser heading [rad]."""
        return self.angle_min + np.arange(self.ranges.shape[1]) * self.angle_increment


def _compose(pose: np.ndarray, mount) -> np.ndarray:
    x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
    mx, my, mth = mount
    return np.stack([x + np.cos(th) * mx - np.sin(th) * my, y + np.sin(th) * mx + np.cos(th) * my, th + mth], axis=1)


def simulate_lidar(
    scene: Scene | None = None,
    *,
    duration: float = 180.0,
    scan_rate: float = 10.0,
    odom_rate: float = 20.0,
    n_beams: int = 240,
    fov: float = math.radians(240.0),
    range_min: float = 0.06,
    range_max: float = 5.0,
    noise_sd: float = 0.02,
    no_return: float = 0.02,
    dropout: float = 0.02,
    mount=(0.15, 0.0, 0.0),
    path_kwargs: dict | None = None,
    seed: int = 0,
) -> LidarRun:
    """Drive the laser through a static scene (default :func:`static_room`) for ``duration`` seconds.

    Args:
        scene: the scene; None = :func:`static_room`
        duration: length of the drive  # [s]
        scan_rate: scans per second  # [Hz]
        odom_rate: pose messages per second  # [Hz]
        n_beams: beams per scan, >= 2
        fov: field of view  # [rad], in (0, 2 pi]
        range_min, range_max: the laser's limits  # [m]
        noise_sd: range noise standard deviation  # [m]
        no_return: share of the rays that hit a surface but read as no-return
        dropout: share of the rays that read NaN (invalid)
        mount: laser pose on base_link (x, y, yaw)  # [m, m, rad]
        path_kwargs: keyword arguments of :func:`ellipse_path`
        seed: seed of the noise and the dropped readings
    Returns:
        LidarRun
    """
    if int(n_beams) != n_beams or n_beams < 2:
        raise ValueError(f"n_beams must be an integer >= 2, got {n_beams!r}")
    if not (0 < fov <= 2 * math.pi):
        raise ValueError(f"fov must be an angle in (0, 2 pi], got {fov!r}")
    if not (0 <= range_min < range_max < math.inf):
        raise ValueError(f"range_min and range_max must satisfy 0 <= range_min < range_max < inf, got "
                         f"{range_min!r}, {range_max!r}")
    for name, v in (("duration", duration), ("scan_rate", scan_rate), ("odom_rate", odom_rate)):
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    for name, v in (("noise_sd", noise_sd), ("no_return", no_return), ("dropout", dropout)):
        if not (v >= 0 and math.isfinite(v)) or (name != "noise_sd" and v >= 1):
            raise ValueError(f"{name} must be >= 0{' and < 1' if name != 'noise_sd' else ''}, got {v!r}")
    scene = static_room() if scene is None else scene
    path_kwargs = dict(path_kwargs or {})
    rng = np.random.default_rng(seed)
    t = np.arange(int(math.floor(duration * scan_rate)) + 1) / scan_rate
    odom_t = np.arange(int(math.floor(duration * odom_rate)) + 1) / odom_rate
    base = ellipse_path(t, **path_kwargs)
    laser = _compose(base, mount)
    full = fov >= 2 * math.pi - 1e-12
    inc = fov / n_beams if full else fov / (n_beams - 1)  # a full circle does not repeat its first beam
    a0 = -math.pi if full else -fov / 2
    angles = a0 + np.arange(n_beams) * inc
    d = raycast(scene.segments, laser[:, :2], laser[:, 2:3] + angles[None, :])
    reading = np.clip(d + rng.normal(0.0, noise_sd, d.shape), range_min, range_max)
    reading = np.where(d > range_max, np.inf, reading)
    u = rng.random(d.shape)
    reading = np.where(np.isfinite(reading) & (u < no_return), np.inf, reading)
    reading = np.where((u >= no_return) & (u < no_return + dropout), np.nan, reading)
    meta = {"duration": duration, "scan_rate": scan_rate, "odom_rate": odom_rate, "n_beams": int(n_beams),
            "fov": fov, "noise_sd": noise_sd, "no_return": no_return, "dropout": dropout, "seed": seed,
            "path": {"centre": list(path_kwargs.get("centre", (6.0, 4.0))),
                     "axes": list(path_kwargs.get("axes", (4.0, 2.5))), "period": path_kwargs.get("period", 60.0)}}
    return LidarRun(t=t, base_pose=base, laser_pose=laser, ranges=reading, angle_min=a0, angle_increment=inc,
                    range_min=range_min, range_max=range_max, mount=np.asarray(mount, dtype=np.float64),
                    scene=scene, odom_t=odom_t, odom_pose=ellipse_path(odom_t, **path_kwargs), meta=meta)


def truth_mask(segments: np.ndarray, grid: Grid) -> np.ndarray:
    """The cells any segment passes through (the scene's wall and obstacle cells).

    Args:
        segments: (S, 2, 2) segment end points  # [m]
        grid: the grid
    Returns:
        (H, W) bool
    """
    seg = torch.as_tensor(np.asarray(segments, dtype=np.float64))
    cells, _ = traverse(grid, seg[:, 0], seg[:, 1])
    mask = torch.zeros(grid.n_cells, dtype=torch.bool)
    mask[cells[cells >= 0]] = True
    return mask.reshape(grid.shape).numpy()


def write_truth(run: LidarRun, path: str | os.PathLike, *, resolution: float = 0.25, margin: float = 0.5) -> Path:
    """The scene's truth beside a recording: segments, a wall mask, the true poses (``.npz``).

    Arrays: ``segments`` (S, 2, 2) [m]; ``mask`` (H, W) bool of :func:`truth_mask` on the grid
    ``grid`` (JSON of Grid.to_dict) covering the segments plus ``margin`` at ``resolution``;
    ``t`` (N,), ``base_pose``, ``laser_pose`` (N, 3); ``range_max`` [m]. Recompute the mask on
    another grid with ``truth_mask(segments, grid)``.

    Returns:
        the path written
    """
    seg = run.scene.segments
    lo, hi = seg.reshape(-1, 2).min(axis=0) - margin, seg.reshape(-1, 2).max(axis=0) + margin
    grid = Grid.covering(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), resolution)
    path = Path(path)
    atomic_savez(path, segments=seg, mask=truth_mask(seg, grid), grid=np.array(json.dumps(grid.to_dict())),
                 t=run.t, base_pose=run.base_pose, laser_pose=run.laser_pose, range_max=np.array(run.range_max))
    return path


_SCAN, _TF, _ODOM = "sensor_msgs/msg/LaserScan", "tf2_msgs/msg/TFMessage", "nav_msgs/msg/Odometry"


def write_ros1_bag(run: LidarRun, path: str | os.PathLike, *, no_return_value: float | None = None,
                   range_max_field: float | None = None, t0_ns: int = 1_700_000_000 * 10**9) -> Path:
    """A ROS 1 bag of the drive: ``/scan`` (LaserScan, frame ``laser``), ``/odom`` (Odometry,
    ``odom`` -> ``base_link``), ``/tf`` (odom -> base_link at every odometry stamp) and
    ``/tf_static`` (map -> odom identity, base_link -> laser the mount).

    Args:
        run: the drive
        path: the ``.bag`` file to write (must not exist)
        no_return_value: what a no-return reads; None = the laser's range_max (as many drivers do)
        range_max_field: the LaserScan ``range_max`` written; None = ``run.range_max``
        t0_ns: the stamp of t = 0  # [ns]
    Returns:
        the path written
    Raises:
        ImportError: without the rosbags package (``pip install torchmap[ros]``).
    """
    try:
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as err:
        raise ImportError("writing ROS bags needs the rosbags package: pip install torchmap[ros]") from err
    ts = get_typestore(Stores.ROS1_NOETIC)
    if _TF not in ts.types:  # the noetic store has no tf2_msgs
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _TF))
    T = ts.types
    no_ret = run.range_max if no_return_value is None else float(no_return_value)
    rmax = run.range_max if range_max_field is None else float(range_max_field)

    def header(ns: int, frame: str):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)

    def quat(yaw: float):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def transform(ns, parent, child, x, y, yaw):
        tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0),
                                             rotation=quat(yaw))
        return T["geometry_msgs/msg/TransformStamped"](header=header(ns, parent), child_frame_id=child, transform=tr)

    v3 = T["geometry_msgs/msg/Vector3"]
    zero_twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    messages = [("/tf_static", _TF, t0_ns, T[_TF](transforms=[transform(t0_ns, "map", "odom", 0.0, 0.0, 0.0),
                                                              transform(t0_ns, "base_link", "laser", *run.mount)]))]
    for tk, (x, y, yaw) in zip(run.odom_t, run.odom_pose):
        ns = t0_ns + int(round(tk * 1e9))
        messages.append(("/tf", _TF, ns, T[_TF](transforms=[transform(ns, "odom", "base_link", x, y, yaw)])))
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=quat(yaw)),
            covariance=np.zeros(36))
        messages.append(("/odom", _ODOM, ns, T[_ODOM](header=header(ns, "odom"), child_frame_id="base_link", pose=pose,
                                                      twist=zero_twist)))
    ranges = np.where(np.isposinf(run.ranges), no_ret, run.ranges).astype(np.float32)
    n = ranges.shape[1]
    for tk, r in zip(run.t, ranges):
        ns = t0_ns + int(round(tk * 1e9))
        msg = T[_SCAN](header=header(ns, "laser"), angle_min=run.angle_min,
                       angle_max=run.angle_min + run.angle_increment * (n - 1), angle_increment=run.angle_increment,
                       time_increment=0.0, scan_time=0.0, range_min=run.range_min, range_max=rmax, ranges=r,
                       intensities=np.zeros(0, dtype=np.float32))
        messages.append(("/scan", _SCAN, ns, msg))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as writer:
        conns = {}
        for topic, msgtype in (("/tf_static", _TF), ("/tf", _TF), ("/odom", _ODOM), ("/scan", _SCAN)):
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, msgtype, ns, msg in sorted(messages, key=lambda m: m[2]):
            writer.write(conns[topic], ns, ts.serialize_ros1(msg, msgtype))
    return path


def write_carmen_log(run: LidarRun, path: str | os.PathLike, *, no_return_value: float | None = None,
                     t0: float = 0.0) -> Path:
    """The drive as a CARMEN log: one ``FLASER`` line per scan with the laser's true pose.

    CARMEN's FLASER beams are spread evenly over 180 degrees, first and last at -90 / +90:
    ``run`` must have that layout (``fov = pi``). Readings are printed at 1 cm like the Radish
    logs; a no-return reads ``no_return_value`` (None = the laser's range_max), an invalid
    reading 0.00 (a FLASER field cannot be NaN: the reader would drop the line).

    Args:
        run: the drive (fov pi)
        path: the log file to write
        no_return_value: what a no-return reads [m]
        t0: the time stamp of t = 0  # [s]
    Returns:
        the path written
    Raises:
        ValueError: a layout other than CARMEN's.
    """
    n = run.ranges.shape[1]
    if abs(run.angle_min + math.pi / 2) > 1e-9 or abs(run.angle_increment * (n - 1) - math.pi) > 1e-9:
        raise ValueError("a CARMEN log needs beams from -pi/2 to +pi/2 inclusive: simulate with fov = pi")
    no_ret = run.range_max if no_return_value is None else float(no_return_value)
    ranges = np.where(np.isposinf(run.ranges), no_ret, np.where(np.isnan(run.ranges), 0.0, run.ranges))
    lines = ["# simulated static scene (torchmap.sim.lidar)"]
    for tk, r, (x, y, th) in zip(run.t, ranges, run.laser_pose):
        stamp = f"{t0 + tk:.3f}"
        lines.append(f"FLASER {n} " + " ".join(f"{v:.2f}" for v in r)
                     + f" {x:.4f} {y:.4f} {th:.5f} {x:.4f} {y:.4f} {th:.5f} {stamp} sim {stamp}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
