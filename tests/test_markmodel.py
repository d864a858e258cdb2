"""Tests of the mark detection model against a Monte Carlo of the crossing process."""

import math

import numpy as np
import pytest
import torch

from torchmap.config import PoseConfig
from torchmap.poses.markmodel import (
    detection_lag_moments,
    detection_speed,
    loop_mark_observations,
    mark_observation,
    placed_observation,
)

HEAD = 4.75  # reflectance sensors ahead of the wheel axis [cm] (paper)


def _crossing_monte_carlo(mark, speed, dt, cross_sd, heading_sd, n, rng):
    """Observed mark poses ``P + offset`` of n detections, by stepping the robot over the line.

    Independent of the code under test: the robot drives at ``speed`` along ``mark[2]`` from
    a random distance behind the line (a random phase of the sample clock), is sampled every
    ``dt``, and the first sample at or past the line is the detection. Cross-track and
    heading errors are drawn from the line follower's Gaussians.
    """
    phi = mark[2]
    e = np.array([math.cos(phi), math.sin(phi)])  # heading
    nrm = np.array([-math.sin(phi), math.cos(phi)])  # left of the heading
    step = abs(speed) * dt
    start = -(3.7 + rng.uniform(0.0, step, n))  # along the direction of motion, behind the line
    k = np.ceil(-start / step)  # samples until at or past the line
    past = start + k * step  # (n,) distance past the line along the motion, in [0, step)
    along = math.copysign(1.0, speed) * past  # along the heading
    cross = rng.normal(0.0, cross_sd, n)
    head = rng.normal(0.0, heading_sd, n)
    xy = mark[:2] + along[:, None] * e + cross[:, None] * nrm  # observed point = centre + offset
    return np.column_stack([xy, phi + head]), past


@pytest.mark.parametrize("speed, dt, phi", [(12.0, 0.05, -math.pi), (20.0, 0.02, 0.6), (-5.0, 0.1, 2.0)])
def test_detection_model_matches_monte_carlo_of_the_crossing(speed, dt, phi):
    rng = np.random.default_rng(20240611)
    mark = np.array([45.0, 25.0, phi])
    cross_sd, heading_sd = 0.034, 0.0113
    n = 200_000
    obs, past = _crossing_monte_carlo(mark, speed, dt, cross_sd, heading_sd, n, rng)
    # The simulated lag really is uniform on [0, |v| dt): its first two moments.
    assert abs(past.mean() - abs(speed) * dt / 2) < 5 * abs(speed) * dt / math.sqrt(12 * n)
    z, Q = mark_observation(torch.tensor(mark), speed, dt, cross_sd=cross_sd, heading_sd=heading_sd)
    mc_mean = obs.mean(0)
    dev = obs - mc_mean
    mc_cov = dev.T @ dev / (n - 1)
    sd = np.sqrt(np.diag(mc_cov))
    # Means within 5 Monte Carlo standard errors sd / sqrt(n).
    np.testing.assert_array_less(np.abs(z.numpy() - mc_mean), 5 * sd / math.sqrt(n) + 1e-12)
    # Covariance entries within 5 standard errors of each product's sample mean.
    prod = dev[:, :, None] * dev[:, None, :]  # (n, 3, 3)
    se = prod.std(0) / math.sqrt(n)
    np.testing.assert_array_less(np.abs(Q.numpy() - mc_cov), 5 * se + 1e-12)


def test_follower_state_offset_and_covariance_match_monte_carlo():
    """A follower off the line by a repeated amount, its cross-track and heading errors
    correlated: ``state_mean`` and ``state_cov`` give the observation's mean and covariance
    of a Monte Carlo of the crossing (lag uniform on [0, v dt) along the heading, the state
    drawn across the track and in heading)."""
    rng = np.random.default_rng(20240612)
    phi, speed, dt, n = 1.2, 12.0, 0.05, 200_000
    mark = np.array([21.6, 36.2, phi])
    sm = np.array([0.18, -0.045])  # [cm, rad]
    sc = np.array([[0.035**2, 0.6 * 0.035 * 0.012], [0.6 * 0.035 * 0.012, 0.012**2]])
    e = np.array([math.cos(phi), math.sin(phi)])
    nrm = np.array([-math.sin(phi), math.cos(phi)])
    along = rng.uniform(0.0, speed * dt, n)
    state = rng.multivariate_normal(sm, sc, size=n)
    obs = np.column_stack([mark[:2] + along[:, None] * e + state[:, :1] * nrm, phi + state[:, 1]])
    z, Q = mark_observation(torch.tensor(mark), speed, dt, state_mean=torch.tensor(sm), state_cov=torch.tensor(sc))
    mc_mean = obs.mean(0)
    dev = obs - mc_mean
    mc_cov = dev.T @ dev / (n - 1)
    np.testing.assert_array_less(np.abs(z.numpy() - mc_mean), 5 * np.sqrt(np.diag(mc_cov) / n) + 1e-12)
    se = (dev[:, :, None] * dev[:, None, :]).std(0) / math.sqrt(n)
    np.testing.assert_array_less(np.abs(Q.numpy() - mc_cov), 5 * se + 1e-12)
    # the same as the two spreads when the state is (0, diag)
    z0, q0 = mark_observation(torch.tensor(mark), speed, dt, state_mean=torch.zeros(2),
                              state_cov=torch.diag(torch.tensor([0.03**2, 0.01**2])))
    z1, q1 = mark_observation(torch.tensor(mark), speed, dt, cross_sd=0.03, heading_sd=0.01)
    torch.testing.assert_close(z0, z1, rtol=0.0, atol=1e-15)
    torch.testing.assert_close(q0, q1, rtol=0.0, atol=1e-18)
    with pytest.raises(ValueError, match="cross_sd and heading_sd, or state_cov"):
        mark_observation(torch.tensor(mark), speed, dt)
    with pytest.raises(ValueError, match="state_cov"):
        mark_observation(torch.tensor(mark), speed, dt, state_cov=-torch.eye(2))


def test_lag_moments_and_frame():
    mean, var = detection_lag_moments(12.0, 0.05)
    assert mean == pytest.approx(0.3, abs=1e-15)
    assert var == pytest.approx(0.6**2 / 12, rel=1e-14)
    z, Q = mark_observation(torch.tensor([45.0, 25.0, -math.pi]), 12.0, 0.05, cross_sd=0.03, heading_sd=0.01)
    # At heading -pi the lag points along -x, the cross-track along y.
    torch.testing.assert_close(z, torch.tensor([44.7, 25.0, -math.pi]), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(Q, torch.diag(torch.tensor([0.03, 0.03**2, 0.01**2])), rtol=0.0, atol=1e-15)
    # Rotating the mark rotates Q's position block: eigenvalues unchanged, axis along the heading.
    _, Q2 = mark_observation(torch.tensor([0.0, 0.0, 0.5]), 12.0, 0.05, cross_sd=0.03, heading_sd=0.01)
    e = torch.tensor([math.cos(0.5), math.sin(0.5)])
    assert float(e @ Q2[:2, :2] @ e) == pytest.approx(0.03, rel=1e-12)
    assert float(Q2[2, 2]) == pytest.approx(1e-4, rel=1e-12)


def test_placed_and_fixed_observations():
    mark = torch.tensor([45.0, 25.0, -math.pi])
    z, Q = placed_observation(mark, cross_sd=0.03, heading_sd=0.01)
    torch.testing.assert_close(z, mark, rtol=0.0, atol=0.0)
    torch.testing.assert_close(Q, torch.diag(torch.tensor([9e-4, 9e-4, 1e-4])), rtol=0.0, atol=1e-18)
    u = torch.tensor([[11.0, 13.0], [12.0, 12.0], [10.0, 10.0]])
    paper_q = 8e-6 * torch.eye(3)
    fixed = loop_mark_observations(mark, u, torch.full((3,), 0.05), model="fixed", mark_noise=paper_q,
                                   cross_sd=0.03, heading_sd=0.01)
    for t in (fixed.z_start, fixed.z_end):
        torch.testing.assert_close(t, mark, rtol=0.0, atol=0.0)
    for t in (fixed.start_noise, fixed.end_noise):
        torch.testing.assert_close(t, paper_q, rtol=0.0, atol=0.0)
    det = loop_mark_observations(mark, u, torch.full((3,), 0.05), model="detection", mark_noise=paper_q,
                                 cross_sd=0.03, heading_sd=0.01)
    # Start: speed of row 0 (12), end: row K-1 (10).
    torch.testing.assert_close(det.z_start[0], torch.tensor(45.0 - 0.3), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(det.z_end[0], torch.tensor(45.0 - 0.25), rtol=0.0, atol=1e-12)
    placed = loop_mark_observations(mark, u, torch.full((3,), 0.05), model="detection", mark_noise=paper_q,
                                    cross_sd=0.03, heading_sd=0.01, placed_start=True)
    torch.testing.assert_close(placed.z_start, mark, rtol=0.0, atol=0.0)
    torch.testing.assert_close(placed.z_end, det.z_end, rtol=0.0, atol=0.0)


def test_detection_speed_uses_the_sensor_period_not_a_transmission_gap():
    u = np.array([[10.0, 14.0], [12.0, 12.0], [12.0, 12.0], [8.0, 10.0]])
    dt = np.array([0.05, 0.05, 0.05, 0.10])  # the sample before the end mark was lost
    assert detection_speed(u, dt, end=True) == (9.0, 0.05)
    assert detection_speed(u, dt, end=False) == (12.0, 0.05)
    assert detection_speed(u[:1], 0.04, end=True) == (12.0, 0.04)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: detection_lag_moments(float("nan"), 0.05), "speed"),
        (lambda: detection_lag_moments(12.0, 0.0), "dt"),
        (lambda: mark_observation(torch.zeros(2), 12.0, 0.05, cross_sd=0.1, heading_sd=0.1), "mark"),
        (lambda: mark_observation(torch.zeros(3), 12.0, 0.05, cross_sd=-0.1, heading_sd=0.1), "cross_sd"),
        (lambda: loop_mark_observations(torch.zeros(3), torch.ones(2, 2), torch.ones(2), model="exact",
                                        mark_noise=torch.eye(3), cross_sd=0.1, heading_sd=0.1), "mark model"),
        (lambda: detection_speed(np.ones((2, 3)), np.ones(2), end=True), "controls"),
    ],
)
def test_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_simulator_detections_agree_with_the_configured_model():
    """The simulator's own mark detections: lag and spread as the default PoseConfig states."""
    import torchmap.sim as sim

    world = sim.World.from_toml(sim.PAPER_WORLD)
    run = sim.simulate(world, loops=40, seed=11)
    p = PoseConfig()
    mx, my = (float(v) for v in world.track.mark)
    phi = float(world.track.mark_heading)
    k = run.truth.mark_index[1:]  # sample 0 is the placed start, not a detection
    pose = run.truth.poses[k]
    e = np.array([math.cos(phi), math.sin(phi)])
    nrm = np.array([-math.sin(phi), math.cos(phi)])
    # The observed point with the world-frame offset rotated to this heading: P + 4.75 e.
    d = pose[:, :2] + HEAD * e - np.array([mx, my])
    along, across = d @ e, d @ nrm
    head = np.remainder(pose[:, 2] - phi + math.pi, 2 * math.pi) - math.pi
    u = run.samples.wheel_speed[k - 1]
    z, Q = mark_observation(torch.tensor([mx, my, phi]), float(u[:, 0].mean() + u[:, 1].mean()) / 2, 0.05,
                            cross_sd=p.mark_cross_sd, heading_sd=p.mark_heading_sd)
    n = k.size
    lag_sd = math.sqrt(float(e @ Q[:2, :2].numpy() @ e))
    # Along: mean within 4 standard errors of the model's, spread within chi-square bounds.
    assert abs(along.mean() - float((z[:2].numpy() - [mx, my]) @ e)) < 4 * lag_sd / math.sqrt(n)
    # RMS about the nominal (what Q must cover) within [0.7, 1.4] of the configured sd: the
    # 99.9 % range of a chi-square(40) / 40 spread is [0.63, 1.45] in sd.
    for rms, sd in ((along.std(), lag_sd), (np.sqrt((across**2).mean()), p.mark_cross_sd),
                    (np.sqrt((head**2).mean()), p.mark_heading_sd)):
        assert 0.63 < rms / sd < 1.45, (rms, sd)
