"""torchmap.sim.lidar: ray casting against hand geometry, the simulated laser's noise and dropped
readings against their parameters, the truth mask against hand cells, and the bag / log writers
read back by torchmap.readers.rosbag and torchmap.readers.carmen."""

import math

import numpy as np
import pytest
import torch

from torchmap.readers.carmen import read_carmen
from torchmap.model.grid import Grid
from torchmap.sim.lidar import box, ellipse_path, raycast, simulate_lidar, static_room, truth_mask, write_carmen_log


def test_raycast_hand_distances():
    # Inside the box [0, 4] x [0, 3] at (1, 1): right 3, up 2, left 1, down 1, 45 degrees to (3, 3).
    seg = box(0.0, 0.0, 4.0, 3.0)
    dirs = np.array([[0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4]])
    d = raycast(seg, np.array([[1.0, 1.0]]), dirs)
    np.testing.assert_allclose(d, [[3.0, 2.0, 1.0, 1.0, 2.0 * math.sqrt(2.0)]], rtol=0, atol=1e-12)
    # Outside and looking away: nothing ahead.
    assert np.isposinf(raycast(seg, np.array([[5.0, 1.0]]), np.array([[0.0]]))).all()
    # A segment behind another: the nearest one counts, whatever the order of the segments.
    two = np.array([[(2.0, -1.0), (2.0, 1.0)], [(1.0, -1.0), (1.0, 1.0)]])
    np.testing.assert_allclose(raycast(two, np.zeros((1, 2)), np.zeros((1, 1))), [[1.0]], rtol=0, atol=1e-12)


def _point_segment_distance(p, seg):
    a, b = seg[:, 0], seg[:, 1]
    ab = b - a
    u = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
    q = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - q, axis=-1).min(axis=1)


def test_default_path_keeps_clear_of_the_room():
    t = np.linspace(0.0, 60.0, 2001)
    pose = ellipse_path(t)
    assert _point_segment_distance(pose[:, :2], static_room().segments).min() >= 0.5
    # Heading along the path: the finite-difference direction of motion.
    step = np.diff(pose[:, :2], axis=0)
    want = np.arctan2(step[:, 1], step[:, 0])
    got = pose[:-1, 2]
    err = np.abs((got - want + np.pi) % (2 * np.pi) - np.pi)
    assert err.max() < 0.01  # half the angle turned in one step of 0.03 s


def test_simulated_readings_noise_and_dropped_shares():
    run = simulate_lidar(duration=60.0, scan_rate=5.0, n_beams=181, fov=math.pi, range_max=5.0, noise_sd=0.02,
                         no_return=0.03, dropout=0.05, seed=3)
    d = raycast(run.scene.segments, run.laser_pose[:, :2], run.laser_pose[:, 2:3] + run.angles[None])
    within = d < 4.5  # surfaces well inside the range: clipping cannot touch the noise
    r = run.ranges[within]
    n = r.size
    nan_share, inf_share = np.isnan(r).mean(), np.isposinf(r).mean()
    # Binomial shares: within 4 standard errors.
    assert abs(nan_share - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n)
    assert abs(inf_share - 0.03) < 4 * math.sqrt(0.03 * 0.97 / n)
    err = r[np.isfinite(r)] - d[within][np.isfinite(r)]
    assert abs(err.std() - 0.02) < 4 * 0.02 / math.sqrt(2 * err.size) and abs(err.mean()) < 4 * 0.02 / math.sqrt(err.size)
    # Nothing within range: a no-return (or a dropped reading), never a number.
    far = run.ranges[d > 5.0]
    assert far.size > 0 and (np.isposinf(far) | np.isnan(far)).all()
    # Layout: CARMEN's for fov = pi (first and last beam at -90 / +90 degrees).
    np.testing.assert_allclose(run.angles[[0, -1]], [-math.pi / 2, math.pi / 2], rtol=0, atol=1e-12)


def test_truth_mask_hand_cells():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 5))
    # y = 1.5 from x = 0.5 to 3.5: row 1, columns 0..3; x = 4.5 from y = 0.2 to 2.8: column 4, rows 0..2.
    seg = np.array([[(0.5, 1.5), (3.5, 1.5)], [(4.5, 0.2), (4.5, 2.8)]])
    want = np.zeros((4, 5), dtype=bool)
    want[1, 0:4] = True
    want[0:3, 4] = True
    np.testing.assert_array_equal(truth_mask(seg, grid), want)


def test_carmen_log_round_trip(tmp_path):
    run = simulate_lidar(duration=20.0, scan_rate=1.0, n_beams=91, fov=math.pi, range_max=8.0, seed=1)
    scans, counts = read_carmen(write_carmen_log(run, tmp_path / "room.log", no_return_value=8.19))
    assert counts["scans"] == 21 and counts["wrong_count"] == counts["non_numeric"] == counts["non_finite"] == 0
    torch.testing.assert_close(scans.t, torch.as_tensor(run.t), rtol=0, atol=1e-3)
    torch.testing.assert_close(scans.pose[:, :2], torch.as_tensor(run.laser_pose[:, :2]), rtol=0, atol=1e-4)
    want = np.where(np.isposinf(run.ranges), 8.19, np.where(np.isnan(run.ranges), 0.0, run.ranges))
    torch.testing.assert_close(scans.ranges, torch.as_tensor(want), rtol=0, atol=0.005 + 1e-9)
    with pytest.raises(ValueError, match="fov = pi"):
        write_carmen_log(simulate_lidar(duration=1.0, n_beams=10), tmp_path / "bad.log")


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="n_beams"):
        simulate_lidar(n_beams=1)
    with pytest.raises(ValueError, match="range_max"):
        simulate_lidar(range_max=0.0)
    with pytest.raises(ValueError, match="dropout"):
        simulate_lidar(dropout=1.5)
    with pytest.raises(ValueError, match="segments"):
        from torchmap.sim.lidar import Scene

        Scene(np.zeros((0, 2, 2)))


def test_ros1_bag_round_trip(tmp_path):
    pytest.importorskip("rosbags")
    from torchmap.sim.lidar import write_ros1_bag
    from torchmap.readers.rosbag import read_rosbag

    run = simulate_lidar(duration=10.0, scan_rate=2.0, n_beams=60, seed=2)
    scans, counts = read_rosbag(write_ros1_bag(run, tmp_path / "room.bag"))
    assert counts["scans"] == 21 and counts["no_pose"] == 0 and scans.meta["range_max"] == [5.0, 5.0]
    # The laser pose through map -> odom -> base_link -> laser, at the odometry stamps.
    torch.testing.assert_close(scans.pose[:, :2], torch.as_tensor(run.laser_pose[:, :2]), rtol=0, atol=1e-9)
    dyaw = (scans.pose[:, 2].numpy() - run.laser_pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0.0, rtol=0, atol=1e-9)
    # No-returns travel as range_max (5.0), the rest as float32; the reader counts those at range_max.
    want = np.where(np.isposinf(run.ranges), 5.0, run.ranges).astype(np.float32).astype(np.float64)
    torch.testing.assert_close(scans.ranges, torch.as_tensor(want), rtol=0, atol=0, equal_nan=True)
    assert counts["readings_at_range_max"] == int((want >= 5.0 - 0.01).sum()) > 0
    assert counts["readings_nan"] == int(np.isnan(want).sum())
