"""Tests of the loop-closure smoother against exact Gaussian conditioning and Monte Carlo."""

import math

import numpy as np
import pytest
import torch

from torchmap.poses.motion import rollout, wrap_angle
from torchmap.poses.smoother import predict_loop, smooth_loop, smooth_loop_full

W = 8.2  # wheel base [cm]
OFFSET = torch.tensor([-4.75, 0.0, 0.0])
PAPER_R = torch.diag(torch.tensor([1e-5, 1e-5, 5e-5]))
PAPER_Q = 8e-6 * torch.eye(3)


def _joint_gaussian_posterior(m0, P0, increments, R, Q, z_end):
    """Exact p(positions_k | Z_end) for the linear model x_{k+1} = x_k + c_k + w_k.

    Builds the dense joint covariance of all positions and the end observation and
    conditions it directly (numpy), independent of any recursion in the code under test.
    """
    K = increments.shape[0]
    means = m0[None, :] + np.concatenate([np.zeros((1, 2)), np.cumsum(increments, axis=0)])  # (K+1, 2)
    idx = np.arange(K + 1)
    # Cov(x_i, x_j) = P0 + min(i, j) R (blocks), Cov(x_i, z) = P0 + i R, Var(z) = P0 + K R + Q.
    steps = np.minimum(idx[:, None], idx[None, :])
    cxx = P0[None, None] + steps[:, :, None, None] * R[None, None]  # (K+1, K+1, 2, 2)
    cxz = cxx[:, K]  # (K+1, 2, 2)
    czz = cxx[K, K] + Q
    gain = cxz @ np.linalg.inv(czz)
    post_mean = means + (gain @ (z_end - means[K]))
    post_cov = cxx[idx, idx] - gain @ czz @ gain.transpose(0, 2, 1)
    return post_mean, post_cov


@pytest.mark.parametrize("heading, end_heading", [(-math.pi, -math.pi), (-math.pi, math.pi), (0.0, 0.0)])
@pytest.mark.parametrize("alpha", [1e-5, 0.5])
def test_linear_model_equals_exact_gaussian_conditioning(seed, heading, end_heading, alpha):
    K = 40
    dt = 0.05
    v = torch.rand(K) * 7 + 8  # [cm/s] straight: v_left = v_right
    controls = torch.stack([v, v], dim=-1)
    R = torch.diag(torch.tensor([3e-3, 1e-3, 0.0]))  # no heading noise: motion stays linear
    Q = torch.diag(torch.tensor([2e-2, 5e-2, 0.0]))
    z_start = torch.tensor([45.0, 25.0, heading])
    z_end = torch.tensor([45.0 - float(v.sum()) * dt * math.cos(heading) + 0.3, 25.2, end_heading])
    mean, cov = smooth_loop(
        controls, dt, z_start, z_end, motion_noise=R, mark_noise=Q, wheel_base=W, mark_offset=OFFSET, alpha=alpha
    )
    # Oracle: positions only (heading is deterministic), in numpy.
    dirs = np.array([math.cos(heading), math.sin(heading)])
    incr = (v.numpy() * dt)[:, None] * dirs[None, :]
    m0 = (z_start - OFFSET).numpy()[:2]
    ref_mean, ref_cov = _joint_gaussian_posterior(
        m0, Q.numpy()[:2, :2], incr, R.numpy()[:2, :2], Q.numpy()[:2, :2], (z_end - OFFSET).numpy()[:2]
    )
    torch.testing.assert_close(mean[:, :2], torch.from_numpy(ref_mean), rtol=0.0, atol=1e-8)
    torch.testing.assert_close(cov[:, :2, :2], torch.from_numpy(ref_cov), rtol=0.0, atol=1e-8)
    torch.testing.assert_close(mean[:, 2], torch.full((K + 1,), heading), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(cov[:, 2, :], torch.zeros(K + 1, 3), rtol=0.0, atol=1e-12)


def _circle_controls(K, dt, speed, turns=-1.0):
    """Constant wheel speeds that turn the robot by turns * 2 pi over K steps (clockwise < 0)."""
    dv = turns * 2 * math.pi * W / (K * dt)  # v_r - v_l
    return torch.tensor([[speed - dv / 2, speed + dv / 2]]).expand(K, 2).clone()


def _importance_sampling_posterior(controls, dt, z_start, z_end, R, Q, n, generator):
    """Weighted trajectories of the motion model; weights = end-mark likelihood N(z_end; P_K + offset, Q)."""
    K = controls.shape[0]
    L_R = torch.linalg.cholesky(R)
    L_Q = torch.linalg.cholesky(Q)
    p0 = (z_start - OFFSET) + torch.randn(n, 3, generator=generator) @ L_Q.T
    noise = torch.randn(n, K, 3, generator=generator) @ L_R.T
    traj = rollout(p0, controls, dt, W, process_noise=noise)  # (n, K+1, 3)
    res = z_end - (traj[:, -1] + OFFSET)
    res[:, 2] = wrap_angle(res[:, 2])
    white = torch.linalg.solve_triangular(L_Q, res.T, upper=False).T
    logw = -0.5 * (white**2).sum(-1)
    w = torch.softmax(logw, dim=0)
    ess = 1.0 / (w**2).sum()
    return traj, w, float(ess)


def test_curved_loop_matches_importance_sampling(seed):
    K, dt, speed = 100, 0.05, 12.0
    controls = _circle_controls(K, dt, speed)
    R = torch.diag(torch.tensor([2e-3, 2e-3, 1e-6]))  # small heading noise: near-Gaussian posterior
    Q = torch.diag(torch.tensor([0.2, 0.2, 2e-4]))
    z_start = torch.tensor([45.0, 25.0, -math.pi])
    z_end = torch.tensor([45.3, 24.8, -math.pi + 0.01])
    res = smooth_loop_full(controls, dt, z_start, z_end, motion_noise=R, mark_noise=Q, wheel_base=W, mark_offset=OFFSET)
    gen = torch.Generator().manual_seed(seed)
    traj, w, ess = _importance_sampling_posterior(controls, dt, z_start, z_end, R, Q, 20000, gen)
    print(f"ESS = {ess:.0f} of 20000")
    assert ess > 5000  # the weights are benign, so the tolerances below hold
    for k in (10, 50, 90, K):
        x = traj[:, k]
        mc_mean = (w[:, None] * x).sum(0)
        dev = x - mc_mean
        mc_cov = torch.einsum("n,ni,nj->ij", w, dev, dev)
        sd = mc_cov.diagonal().sqrt()
        # Mean: 5 Monte Carlo standard errors sd / sqrt(ESS).
        torch.testing.assert_close(res.mean[k], mc_mean, rtol=0.0, atol=float(5 * sd.max() / math.sqrt(ess)))
        assert bool(((res.mean[k] - mc_mean).abs() <= 5 * sd / math.sqrt(ess)).all())
        # Covariance: relative standard error of a (co)variance ~ sqrt(2 / ESS); allow 5 of them.
        scale = torch.outer(sd, sd)
        rel = (res.cov[k] - mc_cov) / scale
        assert float(rel.abs().max()) < 5 * math.sqrt(2 / ess), f"k={k}: {rel}"


def test_paper_noise_loop_is_consistent_and_fast_enough_to_batch(seed):
    """Paper's R, Q, alpha on a 300-step loop: finite, PSD, pinned at both marks."""
    controls = _circle_controls(300, 0.05, 12.0)
    z = torch.tensor([45.0, 25.0, -math.pi])
    res = smooth_loop_full(controls, 0.05, z, z, motion_noise=PAPER_R, mark_noise=PAPER_Q, wheel_base=W, mark_offset=OFFSET)
    assert torch.isfinite(res.mean).all() and torch.isfinite(res.cov).all()
    assert bool((torch.linalg.eigvalsh(res.cov) > 0).all())
    # Smoothed variance never exceeds the forward one.
    assert bool((torch.linalg.eigvalsh(res.prior_cov - res.cov) > -1e-12).all())
    # Both ends are near the mark, the middle is uncertain.
    torch.testing.assert_close(res.mean[0], z - OFFSET, rtol=0.0, atol=1e-2)
    torch.testing.assert_close(res.mean[-1, :2], (z - OFFSET)[:2], rtol=0.0, atol=1e-2)
    end_heading = res.mean[-1, 2]  # continuous: one clockwise turn from -pi
    torch.testing.assert_close(end_heading, torch.tensor(-3 * math.pi), rtol=0.0, atol=1e-2)
    assert float(res.cov[150].diagonal()[:2].max()) > 100 * float(res.cov[0].diagonal()[:2].max())


def test_alpha_1e5_agrees_with_moderate_alpha(seed):
    """With points carried as offsets, alpha = 1e-5 is as accurate as alpha = 1e-3."""
    controls = _circle_controls(200, 0.05, 12.0)
    z = torch.tensor([45.0, 25.0, -math.pi])
    kw = dict(motion_noise=PAPER_R, mark_noise=PAPER_Q, wheel_base=W, mark_offset=OFFSET)
    m5, c5 = smooth_loop(controls, 0.05, z, z, alpha=1e-5, **kw)
    m3, c3 = smooth_loop(controls, 0.05, z, z, alpha=1e-3, **kw)
    # They differ only by O(alpha^2) terms of the scaled transform.
    torch.testing.assert_close(m5, m3, rtol=0.0, atol=1e-7)
    torch.testing.assert_close(c5, c3, rtol=0.0, atol=1e-6 * float(c3.abs().max()))


def test_forward_only_and_corrected_points(seed):
    controls = _circle_controls(60, 0.05, 12.0)
    z = torch.tensor([45.0, 25.0, -math.pi])
    kw = dict(motion_noise=torch.diag(torch.tensor([1e-3, 1e-3, 1e-5])), mark_noise=0.05 * torch.eye(3), wheel_base=W, mark_offset=OFFSET)
    res = smooth_loop_full(controls, 0.05, z, z + torch.tensor([0.2, 0.1, 0.0]), alpha=0.5, **kw)
    pm, pc = predict_loop(controls, 0.05, z, alpha=0.5, **kw)
    torch.testing.assert_close(pm, res.prior_mean, rtol=0.0, atol=0.0)
    torch.testing.assert_close(pc, res.prior_cov, rtol=0.0, atol=0.0)
    assert res.corrected_points.shape == (61, 7, 3)
    # Eq 92's points average (with Wm) to eq 95's mean.
    torch.testing.assert_close(
        torch.einsum("p,kpn->kn", res.Wm, res.corrected_points), res.mean, rtol=0.0, atol=1e-10
    )
    # Forward prediction of a noise-free model: zero noise gives the plain rollout.
    zero = torch.zeros(3, 3)
    pm0, pc0 = predict_loop(controls, 0.05, z, motion_noise=zero, mark_noise=zero, wheel_base=W, mark_offset=OFFSET)
    torch.testing.assert_close(pm0, rollout(z - OFFSET, controls, 0.05, W), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(pc0, torch.zeros(61, 3, 3), rtol=0.0, atol=0.0)


def test_body_frame_offset_matches_world_frame_at_heading_minus_pi(seed):
    """At heading -pi a body offset (4.75, 0, 0) is the world offset (-4.75, 0, 0) to first order."""
    controls = _circle_controls(80, 0.05, 12.0)
    z = torch.tensor([45.0, 25.0, -math.pi])
    kw = dict(motion_noise=torch.diag(torch.tensor([1e-3, 1e-3, 0.0])), mark_noise=torch.diag(torch.tensor([1e-2, 1e-2, 0.0])), wheel_base=W)
    mw, cw = smooth_loop(controls, 0.05, z, z, mark_offset=OFFSET, **kw)
    mb, cb = smooth_loop(controls, 0.05, z, z, mark_offset=-OFFSET, offset_frame="body", **kw)
    # No heading noise anywhere: the heading is exactly known, so the two agree exactly.
    torch.testing.assert_close(mb, mw, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(cb, cw, rtol=0.0, atol=1e-9)
    # With heading noise the body frame couples heading into the lateral position.
    kw["motion_noise"] = torch.diag(torch.tensor([1e-3, 1e-3, 1e-4]))
    kw["mark_noise"] = 1e-2 * torch.eye(3)
    full = smooth_loop_full(controls, 0.05, z, z, mark_offset=-OFFSET, offset_frame="body", **kw)
    world = smooth_loop_full(controls, 0.05, z, z, mark_offset=OFFSET, **kw)
    extra = full.predicted_mark_cov - world.predicted_mark_cov
    # Lateral (y at heading -pi) variance grows by ~ 4.75^2 var(phi_K).
    torch.testing.assert_close(extra[1, 1], 4.75**2 * world.prior_cov[-1, 2, 2], rtol=1e-2, atol=0.0)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(controls=torch.zeros(0, 2)), "at least one step"),
        (dict(controls=torch.tensor([[1.0, float("nan")]])), "controls must be finite"),
        (dict(controls=torch.zeros(5, 3)), "controls"),
        (dict(motion_noise=-torch.eye(3)), "motion_noise"),
        (dict(mark_noise=torch.tensor([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])), "mark_noise"),
        (dict(mark_noise=torch.eye(2)), "mark_noise"),
        (dict(z_end=torch.tensor([1.0, float("inf"), 0.0])), "z_end"),
        (dict(z_start=torch.zeros(2)), "z_start"),
        (dict(dt=0.0), "dt"),
        (dict(wheel_base=-1.0), "wheel_base"),
        (dict(mark_offset=torch.zeros(2)), "mark_offset"),
        (dict(offset_frame="robot"), "offset_frame"),
    ],
)
def test_bad_input(change, match):
    args = dict(
        controls=torch.ones(5, 2),
        dt=0.05,
        z_start=torch.zeros(3),
        z_end=torch.zeros(3),
        motion_noise=PAPER_R,
        mark_noise=PAPER_Q,
        wheel_base=W,
        mark_offset=OFFSET,
    )
    args.update(change)
    with pytest.raises(ValueError, match=match):
        smooth_loop(
            args.pop("controls"), args.pop("dt"), args.pop("z_start"), args.pop("z_end"), **args
        )


def test_start_noise_default_is_mark_noise_and_enters_only_the_prior(seed):
    """start_noise=None is bit-identical to passing mark_noise; a given start_noise is the prior's covariance."""
    controls = _circle_controls(50, 0.05, 12.0)
    z = torch.tensor([45.0, 25.0, -math.pi])
    kw = dict(motion_noise=PAPER_R, mark_noise=PAPER_Q, wheel_base=W, mark_offset=OFFSET)
    a = smooth_loop_full(controls, 0.05, z, z, **kw)
    b = smooth_loop_full(controls, 0.05, z, z, start_noise=PAPER_Q, **kw)
    for name in ("mean", "cov", "prior_mean", "prior_cov", "gain", "predicted_mark", "predicted_mark_cov"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0.0, atol=0.0)
    s0 = torch.diag(torch.tensor([0.03, 1e-3, 1e-4]))
    pm, pc = predict_loop(controls, 0.05, z, start_noise=s0, **kw)
    torch.testing.assert_close(pc[0], s0, rtol=0.0, atol=0.0)
    full = smooth_loop_full(controls, 0.05, z, z, start_noise=s0, **kw)
    torch.testing.assert_close(full.prior_cov, pc, rtol=0.0, atol=0.0)
    # The end observation's noise is still mark_noise: P_z = propagated spread + Q.
    spread = full.predicted_mark_cov - PAPER_Q
    assert bool((torch.linalg.eigvalsh(spread) > 0).all())


def test_start_noise_on_a_linear_model_equals_exact_gaussian_conditioning(seed):
    """Different start and end noise (two detections at two speeds) against dense conditioning."""
    K, dt, heading = 30, 0.05, -math.pi
    v = torch.rand(K) * 7 + 8
    controls = torch.stack([v, v], dim=-1)
    R = torch.diag(torch.tensor([3e-3, 1e-3, 0.0]))
    Q0 = torch.diag(torch.tensor([0.03, 0.001, 0.0]))  # start detection
    Q1 = torch.diag(torch.tensor([0.01, 0.002, 0.0]))  # end detection
    z_start = torch.tensor([44.7, 25.0, heading])
    z_end = torch.tensor([44.7 - float(v.sum()) * dt * math.cos(heading) + 0.2, 25.1, heading])
    mean, cov = smooth_loop(controls, dt, z_start, z_end, motion_noise=R, mark_noise=Q1, start_noise=Q0,
                            wheel_base=W, mark_offset=OFFSET)
    dirs = np.array([math.cos(heading), math.sin(heading)])
    incr = (v.numpy() * dt)[:, None] * dirs[None, :]
    ref_mean, ref_cov = _joint_gaussian_posterior(
        (z_start - OFFSET).numpy()[:2], Q0.numpy()[:2, :2], incr, R.numpy()[:2, :2], Q1.numpy()[:2, :2],
        (z_end - OFFSET).numpy()[:2],
    )
    torch.testing.assert_close(mean[:, :2], torch.from_numpy(ref_mean), rtol=0.0, atol=1e-8)
    torch.testing.assert_close(cov[:, :2, :2], torch.from_numpy(ref_cov), rtol=0.0, atol=1e-8)


def test_bad_start_noise():
    with pytest.raises(ValueError, match="start_noise"):
        smooth_loop(torch.ones(5, 2), 0.05, torch.zeros(3), torch.zeros(3), motion_noise=PAPER_R, mark_noise=PAPER_Q,
                    start_noise=-torch.eye(3), wheel_base=W, mark_offset=OFFSET)


@pytest.mark.parametrize("heading", [0.7, -2.2])
def test_body_frame_offset_is_the_world_offset_rotated_by_the_mark_heading(seed, heading):
    """Without heading noise the heading is known exactly, so a body-frame offset o equals the
    world-frame offset R(heading) o, at any heading (at -pi the rotation is its own inverse)."""
    controls = _circle_controls(80, 0.05, 12.0)  # one full turn: the loop ends at the start heading
    z = torch.tensor([45.0, 25.0, heading])
    body = torch.tensor([4.75, 1.5, 0.0])
    c, s = math.cos(heading), math.sin(heading)
    world = torch.tensor([c * 4.75 - s * 1.5, s * 4.75 + c * 1.5, 0.0])
    kw = dict(motion_noise=torch.diag(torch.tensor([1e-3, 1e-3, 0.0])),
              mark_noise=torch.diag(torch.tensor([1e-2, 1e-2, 0.0])), wheel_base=W)
    mw, cw = smooth_loop(controls, 0.05, z, z + torch.tensor([0.2, -0.1, 0.0]), mark_offset=world, **kw)
    mb, cb = smooth_loop(controls, 0.05, z, z + torch.tensor([0.2, -0.1, 0.0]), mark_offset=body,
                         offset_frame="body", **kw)
    torch.testing.assert_close(mb, mw, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(cb, cw, rtol=0.0, atol=1e-9)


def test_time_varying_controls_match_importance_sampling(seed):
    """A wiggly loop (every step's wheel speeds differ from the last) with heading noise: the
    smoother against the importance-sampling posterior, as for the constant-turn loop above, so
    that a control applied at the wrong step shows."""
    K, dt = 100, 0.05
    k = torch.arange(K, dtype=torch.float64)
    turn = torch.where(k % 2 == 0, 14.0, -14.0) + 2 * math.pi * W / (K * dt) * -1.0  # zig-zag on a clockwise turn
    speed = 12.0 + 4.0 * torch.sin(k / 7.0)
    controls = torch.stack([speed - turn / 2, speed + turn / 2], dim=-1)
    R = torch.diag(torch.tensor([2e-3, 2e-3, 2e-5]))
    Q = torch.diag(torch.tensor([0.2, 0.2, 2e-4]))
    z_start = torch.tensor([45.0, 25.0, -math.pi])
    end = rollout(z_start - OFFSET, controls, dt, W)[-1] + OFFSET
    z_end = end + torch.tensor([0.4, -0.3, 0.01])
    res = smooth_loop_full(controls, dt, z_start, z_end, motion_noise=R, mark_noise=Q, wheel_base=W, mark_offset=OFFSET)
    gen = torch.Generator().manual_seed(seed)
    traj, w, ess = _importance_sampling_posterior(controls, dt, z_start, z_end, R, Q, 20000, gen)
    assert ess > 2000, ess  # (3343 with this seed)
    for kk in (25, 50, 75):
        x = traj[:, kk]
        mc_mean = (w[:, None] * x).sum(0)
        dev = x - mc_mean
        mc_cov = torch.einsum("n,ni,nj->ij", w, dev, dev)
        sd = mc_cov.diagonal().sqrt()
        assert bool(((res.mean[kk] - mc_mean).abs() <= 5 * sd / math.sqrt(ess)).all()), (kk, res.mean[kk], mc_mean)
        rel = (res.cov[kk] - mc_cov) / torch.outer(sd, sd)
        assert float(rel.abs().max()) < 5 * math.sqrt(2 / ess), f"k={kk}: {rel}"


def _per_loop_reference(controls, dt, z_start, z_end, R, Q, Q0, frame, alpha=1e-5):
    """One loop at a time, a step at a time: eqs 82-96 as first written (forward pass, then
    each row's points stepped to the end by diff_drive_step_delta, one control after another)."""
    from torchmap.poses.motion import diff_drive_step_delta
    from torchmap.poses.sigma import MerweSigmaPoints, weighted_moments
    from torchmap.poses.smoother import _observe, _prior_mean

    R, Q, Q0 = (torch.as_tensor(m, dtype=torch.float64) for m in (R, Q, Q0))  # module constants may be float32
    sp = MerweSigmaPoints(3, alpha, 2.0, 0.0)
    K = controls.shape[0]
    mean, cov = _prior_mean(z_start, OFFSET, frame), Q0
    means, covs = [mean], [cov]
    for k in range(K):
        center, delta = diff_drive_step_delta(mean, sp.offsets(cov), controls[k], dt[k], W)
        m, c = weighted_moments(delta, sp.Wm, sp.Wc)
        mean, cov = center + m, c + R
        means.append(mean)
        covs.append(cov)
    prior_mean, prior_cov = torch.stack(means), torch.stack(covs)
    start = sp.offsets(prior_cov)  # (K+1, 7, 3)
    centers, deltas = [], []
    for k in range(K + 1):
        c, d = prior_mean[k], start[k]
        for j in range(k, K):
            c, d = diff_drive_step_delta(c, d, controls[j], dt[j], W)
        centers.append(c)
        deltas.append(d)
    zc, zd = _observe(torch.stack(centers), torch.stack(deltas), OFFSET, frame)
    zm, zs = weighted_moments(zd, sp.Wm, sp.Wc)
    pz = zs[K] + Q
    zbar = zc[K] + zm[K]
    dev_s = start - (start * sp.Wm[:, None]).sum(1, keepdim=True)
    dev_z = zd - zm.unsqueeze(1)
    pkz = torch.einsum("p,kpi,kpj->kij", sp.Wc, dev_s, dev_z)  # alpha = 1e-5 loses digits here: see the tolerances
    gain = pkz @ torch.linalg.inv(pz)
    nu = z_end - zbar
    nu[2] = wrap_angle(nu[2])
    return prior_mean, prior_cov, prior_mean + gain @ nu, prior_cov - gain @ pz @ gain.transpose(-1, -2), gain, zbar, pz


@pytest.mark.parametrize("frame", ["world", "body"])
def test_batched_loops_equal_one_loop_at_a_time(seed, frame):
    """smooth_loops over loops of different lengths, controls, steps and noises = each loop alone."""
    from torchmap.poses.smoother import smooth_loops

    lengths = (40, 57, 33)
    controls = [torch.rand(k, 2) * 8.0 + 6.0 for k in lengths]
    dts = [torch.rand(k) * 0.03 + 0.04 for k in lengths]
    z_start = torch.tensor([45.0, 25.0, -math.pi]) + 1e-2 * torch.randn(3, 3)
    z_end = z_start + 0.05 * torch.randn(3, 3)
    Q = torch.diag_embed(torch.rand(3, 3) * 1e-4 + 1e-5)
    Q0 = torch.diag_embed(torch.rand(3, 3) * 1e-4 + 1e-5)
    R = torch.diag(torch.tensor([1e-4, 1e-4, 5e-4]))
    alpha = 0.5  # the reference's plain cross moment keeps full precision at a moderate alpha
    out = smooth_loops(controls, dts, z_start, z_end, motion_noise=R, mark_noise=Q, start_noise=Q0, wheel_base=W,
                       mark_offset=OFFSET, alpha=alpha, offset_frame=frame)
    for t, res in enumerate(out):
        pm, pc, mean, cov, gain, zbar, pz = _per_loop_reference(controls[t], dts[t], z_start[t], z_end[t], R, Q[t],
                                                                Q0[t], frame, alpha)
        assert res.mean.shape == (lengths[t] + 1, 3) and res.corrected_points.shape == (lengths[t] + 1, 7, 3)
        torch.testing.assert_close(res.prior_mean, pm, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(res.prior_cov, pc, rtol=0.0, atol=1e-15)
        torch.testing.assert_close(res.predicted_mark, zbar, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(res.predicted_mark_cov, pz, rtol=0.0, atol=1e-15)
        # The reference's plain cross moment and explicit inverse round differently.
        torch.testing.assert_close(res.gain, gain, rtol=0.0, atol=1e-10)
        torch.testing.assert_close(res.mean, mean, rtol=0.0, atol=1e-10)
        torch.testing.assert_close(res.cov, cov, rtol=0.0, atol=1e-12)


def test_batched_loops_at_the_papers_alpha_equal_one_loop_at_a_time(seed):
    """alpha = 1e-5: smooth_loops on three loops = smooth_loop_full on each, to round-off."""
    from torchmap.poses.smoother import smooth_loops

    lengths = (70, 90, 50)
    controls = [_circle_controls(k, 0.05, 12.0) + 0.5 * torch.rand(k, 2) for k in lengths]
    z = torch.tensor([45.0, 25.0, -math.pi])
    ends = [z + 0.01 * torch.randn(3) for _ in lengths]
    kw = dict(motion_noise=PAPER_R, mark_noise=PAPER_Q, wheel_base=W, mark_offset=OFFSET)
    out = smooth_loops(controls, 0.05, [z] * 3, ends, **kw)
    for t, res in enumerate(out):
        pm, pc, mean, cov, gain, zbar, pz = _per_loop_reference(controls[t], torch.full((lengths[t],), 0.05), z,
                                                                ends[t], PAPER_R, PAPER_Q, PAPER_Q, "world")
        torch.testing.assert_close(res.prior_mean, pm, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(res.prior_cov, pc, rtol=0.0, atol=1e-18)
        torch.testing.assert_close(res.predicted_mark, zbar, rtol=0.0, atol=1e-12)
        # The cross moment of points 1.7e-5 standard deviations from their mean keeps about
        # 7 of its 16 digits in the plain weighted sum of the reference.
        torch.testing.assert_close(res.gain, gain, rtol=0.0, atol=1e-6)
        torch.testing.assert_close(res.mean, mean, rtol=0.0, atol=1e-6)
        torch.testing.assert_close(res.cov, cov, rtol=0.0, atol=1e-11)
