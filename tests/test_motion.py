"""Tests of the differential-drive model against numerical integration and closed forms."""

import math

import mpmath
import pytest
import torch

from torchmap.poses.motion import (
    diff_drive_step,
    diff_drive_step_delta,
    integrate_steps,
    rollout,
    step_increments,
    wrap_angle,
)

W = 8.2  # paper's wheel base [cm]


def _rk4_eq76(pose, wheel_speed, dt, wheel_base, n_sub):
    """Integrate eq 76 with n_sub RK4 sub-steps (batched; independent of the closed form)."""
    v = 0.5 * (wheel_speed[..., 0] + wheel_speed[..., 1])
    omega = (wheel_speed[..., 1] - wheel_speed[..., 0]) / wheel_base

    def rhs(p):
        return torch.stack(
            torch.broadcast_tensors(v * torch.cos(p[..., 2]), v * torch.sin(p[..., 2]), omega), dim=-1
        )

    h = dt / n_sub
    p = pose.clone()
    for _ in range(n_sub):
        k1 = rhs(p)
        k2 = rhs(p + 0.5 * h * k1)
        k3 = rhs(p + 0.5 * h * k2)
        k4 = rhs(p + h * k3)
        p = p + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


def _random_cases(n):
    pose = torch.cat([torch.rand(n, 2) * 100.0, (torch.rand(n, 1) * 2 - 1) * 4 * math.pi], dim=1)
    speed = (torch.rand(n, 2) * 2 - 1) * 30.0  # [cm/s]
    speed[: n // 4, 1] = speed[: n // 4, 0]  # straight: v_r = v_l
    speed[n // 4 : n // 2, 1] = -speed[n // 4 : n // 2, 0]  # spin in place: v_r = -v_l
    return pose, speed


def test_step_matches_rk4_integration_of_eq76(seed):
    pose, speed = _random_cases(400)
    dt = 0.3  # long step so the arcs are strongly curved (up to ~2 rad)
    got = diff_drive_step(pose, speed, dt, W)
    ref = _rk4_eq76(pose, speed, dt, W, n_sub=400)
    torch.testing.assert_close(got, ref, rtol=0.0, atol=1e-10)


def test_step_equals_eq77_and_eq78_closed_forms(seed):
    pose, speed = _random_cases(200)
    dt = 0.05
    got = diff_drive_step(pose, speed, dt, W)
    vl, vr = speed[:, 0], speed[:, 1]
    x, y, phi = pose.unbind(-1)
    straight = slice(0, 50)
    v = 0.5 * (vl + vr)
    eq77 = torch.stack([x + v * dt * torch.cos(phi), y + v * dt * torch.sin(phi), phi], dim=-1)
    torch.testing.assert_close(got[straight], eq77[straight], rtol=0.0, atol=1e-13)
    turning = slice(50, 200)
    rad = W * (vl + vr) / (2 * (vr - vl))
    phi1 = phi + (vr - vl) / W * dt
    eq78 = torch.stack(
        [x + rad * (torch.sin(phi1) - torch.sin(phi)), y + rad * (-torch.cos(phi1) + torch.cos(phi)), phi1], dim=-1
    )
    torch.testing.assert_close(got[turning], eq78[turning], rtol=0.0, atol=1e-11)


def test_step_is_continuous_and_differentiable_at_straight_motion():
    pose = torch.tensor([10.0, -3.0, 0.7])
    v = 12.0
    gaps = torch.tensor([-1e-3, -1e-6, -1e-9, 0.0, 1e-9, 1e-6, 1e-3])
    speed = torch.stack([v - gaps / 2, v + gaps / 2], dim=-1).requires_grad_(True)
    out = diff_drive_step(pose.expand(len(gaps), 3), speed, 0.05, W)
    # Values: within first order of the straight step as the gap closes.
    straight = out[3].detach()
    for i, g in enumerate(gaps.tolist()):
        torch.testing.assert_close(out[i].detach(), straight, rtol=0.0, atol=abs(g) * 0.05 + 1e-15)
    # First derivatives: finite, and continuous across the gap = 0 point.
    jac = torch.stack(
        [torch.autograd.grad(out[:, c].sum(), speed, retain_graph=True)[0] for c in range(3)], dim=1
    )  # (G, 3, 2)
    assert torch.isfinite(jac).all()
    for i in (2, 4):  # +-1e-9
        torch.testing.assert_close(jac[i], jac[3], rtol=0.0, atol=1e-9)
    # ... and equal to a central finite difference at exactly gap = 0.
    eps = 1e-6
    for j in range(2):
        du = torch.zeros(2)
        du[j] = eps
        base = torch.tensor([v, v])
        fd = (diff_drive_step(pose, base + du, 0.05, W) - diff_drive_step(pose, base - du, 0.05, W)) / (2 * eps)
        torch.testing.assert_close(jac[3, :, j], fd, rtol=0.0, atol=1e-8)


def test_step_broadcasts_over_leading_dims(seed):
    pose = torch.randn(4, 1, 3)
    speed = torch.randn(5, 2) * 10
    dt = torch.rand(4, 5) * 0.1 + 0.01
    out = diff_drive_step(pose, speed, dt, W)
    assert out.shape == (4, 5, 3)
    for a in range(4):
        for b in range(5):
            torch.testing.assert_close(
                out[a, b], diff_drive_step(pose[a, 0], speed[b], float(dt[a, b]), W), rtol=0.0, atol=1e-14
            )


def test_step_float32():
    pose = torch.tensor([1.0, 2.0, 0.3], dtype=torch.float32)
    out = diff_drive_step(pose, torch.tensor([10.0, 11.0], dtype=torch.float32), 0.05, W)
    assert out.dtype == torch.float32
    ref = diff_drive_step(pose.double(), torch.tensor([10.0, 11.0]), 0.05, W)
    torch.testing.assert_close(out.double(), ref, rtol=1e-6, atol=1e-6)


def test_delta_step_keeps_precision_of_tiny_offsets(seed):
    """Offsets of 1e-9 are stepped exactly: compare with 50-digit mpmath arithmetic."""
    center = torch.tensor([45.0, 25.0, -math.pi + 0.2])
    delta = torch.randn(7, 3) * 1e-9
    delta[0] = 0.0
    speed = torch.tensor([11.0, 13.5])
    dt = 0.05
    new_c, new_d = diff_drive_step_delta(center, delta, speed, dt, W)
    torch.testing.assert_close(new_c, diff_drive_step(center, speed, dt, W), rtol=0.0, atol=1e-14)
    mpmath.mp.dps = 50

    def step_mp(p):
        vl, vr = mpmath.mpf(11.0), mpmath.mpf(13.5)
        dphi = (vr - vl) * mpmath.mpf(dt) / mpmath.mpf(W)
        rad = mpmath.mpf(W) * (vl + vr) / (2 * (vr - vl))
        return [
            p[0] + rad * (mpmath.sin(p[2] + dphi) - mpmath.sin(p[2])),
            p[1] + rad * (-mpmath.cos(p[2] + dphi) + mpmath.cos(p[2])),
            p[2] + dphi,
        ]

    c_mp = [mpmath.mpf(float(v)) for v in center]
    fc = step_mp(c_mp)
    for i in range(7):
        fp = step_mp([c_mp[j] + mpmath.mpf(float(delta[i, j])) for j in range(3)])
        ref = torch.tensor([float(fp[j] - fc[j]) for j in range(3)])
        torch.testing.assert_close(new_d[i], ref, rtol=1e-12, atol=1e-24)


def test_wrap_angle_interval_and_equivalence(seed):
    a = (torch.rand(1000) * 2 - 1) * 50.0
    w = wrap_angle(a)
    assert bool(((w > -math.pi) & (w <= math.pi)).all())
    torch.testing.assert_close(torch.cos(w), torch.cos(a), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(torch.sin(w), torch.sin(a), rtol=0.0, atol=1e-12)
    edges = wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi, 0.0]))
    torch.testing.assert_close(edges, torch.tensor([math.pi, math.pi, math.pi, 0.0]), rtol=0.0, atol=1e-12)


def test_rollout_matches_rk4_with_piecewise_constant_controls(seed):
    pose0 = torch.tensor([[45.0, 25.0, -math.pi], [0.0, 0.0, 0.3]])
    controls = (torch.rand(30, 2) * 2 - 1) * 20.0
    dt = torch.rand(30) * 0.1 + 0.02
    traj = rollout(pose0, controls, dt, W)
    assert traj.shape == (2, 31, 3)
    p = pose0
    for k in range(30):
        p = _rk4_eq76(p, controls[k], float(dt[k]), W, n_sub=100)
        torch.testing.assert_close(traj[:, k + 1], p, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(traj[:, 0], pose0, rtol=0.0, atol=0.0)


def test_rollout_adds_process_noise_after_each_step(seed):
    controls = torch.tensor([[10.0, 10.0]] * 3)  # straight along heading 0
    noise = torch.randn(3, 3) * 0.1
    noise[:, 2] = 0.0
    traj = rollout(torch.zeros(3), controls, 0.1, W, process_noise=noise)
    expected_x = torch.cumsum(torch.full((3,), 1.0) + noise[:, 0], 0)
    torch.testing.assert_close(traj[1:, 0], expected_x, rtol=0.0, atol=1e-14)
    torch.testing.assert_close(traj[1:, 1], torch.cumsum(noise[:, 1], 0), rtol=0.0, atol=1e-14)


def _stepwise_rollout(pose0, controls, dt, noise):
    """Per-step reference: one diff_drive_step per step, then the step's noise."""
    poses = [pose0]
    for k in range(controls.shape[-2]):
        poses.append(diff_drive_step(poses[-1], controls[..., k, :], dt[..., k], W) + noise[..., k, :])
    return torch.stack(poses, dim=-2)


def test_integrate_steps_equals_the_step_by_step_rollout_in_value_and_gradient(seed):
    # Three loops of 150 curved steps with per-loop step lengths (the alignment's batch).
    L, K = 3, 150
    controls = torch.rand(L, K, 2) * 12.0 + 4.0
    dt = torch.rand(L, K) * 0.04 + 0.03
    pose0 = (torch.randn(L, 3) + torch.tensor([45.0, 25.0, -math.pi])).requires_grad_(True)
    noise = (torch.randn(L, K, 3) * 1e-3).requires_grad_(True)
    ref = _stepwise_rollout(pose0, controls, dt, noise)
    new = integrate_steps(pose0, *step_increments(controls, dt, W), noise)
    torch.testing.assert_close(new, ref, rtol=0.0, atol=1e-12)
    weights = torch.randn(L, K + 1, 3)
    g_ref = torch.autograd.grad((ref * weights).sum(), (pose0, noise))
    g_new = torch.autograd.grad((new * weights).sum(), (pose0, noise))
    for a, b in zip(g_new, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-10)


def test_integrate_steps_gradient_in_the_controls_matches_the_step_by_step_rollout(seed):
    # Increments that need a gradient take plain autograd through the running sums.
    controls = (torch.rand(2, 40, 2) * 12.0 + 4.0).requires_grad_(True)
    dt = torch.rand(2, 40) * 0.04 + 0.03
    pose0 = torch.randn(2, 3)
    noise = torch.randn(2, 40, 3) * 1e-3
    weights = torch.randn(2, 41, 3)
    (g_ref,) = torch.autograd.grad((_stepwise_rollout(pose0, controls, dt, noise) * weights).sum(), controls)
    (g_new,) = torch.autograd.grad((integrate_steps(pose0, *step_increments(controls, dt, W), noise) * weights).sum(),
                                   controls)
    torch.testing.assert_close(g_new, g_ref, rtol=1e-12, atol=1e-10)


def test_rollout_broadcasts_one_control_sequence_over_start_poses(seed):
    pose0 = torch.randn(4, 3)
    controls = torch.rand(20, 2) * 10.0
    dt = torch.rand(20) * 0.05 + 0.02
    ref = _stepwise_rollout(pose0, controls.expand(4, 20, 2), dt.expand(4, 20), torch.zeros(4, 20, 3))
    torch.testing.assert_close(rollout(pose0, controls, dt, W), ref, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(pose=torch.zeros(2), wheel_speed=torch.zeros(2), dt=0.1, wheel_base=W), "pose"),
        (dict(pose=torch.zeros(3), wheel_speed=torch.zeros(3), dt=0.1, wheel_base=W), "wheel_speed"),
        (dict(pose=torch.zeros(3), wheel_speed=torch.zeros(2), dt=-0.1, wheel_base=W), "dt"),
        (dict(pose=torch.zeros(3), wheel_speed=torch.zeros(2), dt=0.1, wheel_base=0.0), "wheel_base"),
    ],
)
def test_step_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        diff_drive_step(**kwargs)


def test_rollout_bad_input():
    with pytest.raises(ValueError, match="controls"):
        rollout(torch.zeros(3), torch.tensor([[1.0, float("nan")]]), 0.1, W)
    with pytest.raises(ValueError, match="controls"):
        rollout(torch.zeros(3), torch.zeros(4), 0.1, W)
    with pytest.raises(ValueError, match="dt"):
        rollout(torch.zeros(3), torch.zeros(4, 2), torch.ones(3) * 0.1, W)
    with pytest.raises(ValueError, match="process_noise"):
        rollout(torch.zeros(3), torch.zeros(4, 2), 0.1, W, process_noise=torch.zeros(3, 3))
