"""Tests of the line-follower model at the mark: recovery on simulated windows, the mark check."""

import math

import numpy as np
import pytest
import torch

from torchmap.poses.follower import (
    _design,
    _initial_gains,
    fit_follower,
    follower_windows,
    mark_check,
    mark_nees,
    mark_population,
    quantisation_variance,
    track_step_noise,
    window_steps,
)

W = 8.2  # wheel base [cm] (paper)
R = (1e-5, 1e-5, 5e-5)  # motion noise per step [cm^2, cm^2, rad^2] (paper)


def _windows(rng, n_det, steps, *, gains, start_mean, start_cov, heading, speed=12.0, dt=0.05, vscale=10):
    """Commands of a linear line follower driving towards a detection, in the world frame.

    Independent of the code under test: every detection starts ``steps`` steps before it
    with (cross-track, heading) errors drawn from N(start_mean, start_cov) about a line
    through the origin at ``heading``; each step the follower commands
    ``omega = -(g_e e + g_psi psi)`` from its true pose, the wheel speeds are rounded to
    ``1 / vscale`` (the wire), the robot moves on the exact arc of those speeds and the
    world-frame noise N(0, diag R) is added. Returns the commands (L, n, 2), the durations
    (L, n) and the true (e, psi) at each detection (L, 2).
    """
    t = np.array([math.cos(heading), math.sin(heading)])
    nrm = np.array([-math.sin(heading), math.cos(heading)])
    x0 = rng.multivariate_normal(start_mean, start_cov, size=n_det)  # (L, 2)
    xy = x0[:, :1] * nrm - steps * speed * dt * t  # (L, 2)
    phi = heading + x0[:, 1]
    u = np.zeros((n_det, steps, 2))
    for k in range(steps):
        e = (xy - 0.0) @ nrm
        psi = phi - heading
        omega = -(gains[0] * e + gains[1] * psi)
        vl = np.round((speed - 0.5 * omega * W) * vscale) / vscale
        vr = np.round((speed + 0.5 * omega * W) * vscale) / vscale
        u[:, k, 0], u[:, k, 1] = vl, vr
        dphi = (vr - vl) * dt / W
        half = 0.5 * dphi
        sinc = np.where(half == 0.0, 1.0, np.sin(half) / np.where(half == 0.0, 1.0, half))
        chord = 0.5 * (vl + vr) * dt * sinc
        xy = xy + chord[:, None] * np.stack([np.cos(phi + half), np.sin(phi + half)], axis=1)
        phi = phi + dphi
        xy = xy + rng.normal(0.0, math.sqrt(R[0]), size=(n_det, 2))
        phi = phi + rng.normal(0.0, math.sqrt(R[2]), size=n_det)
    truth = np.column_stack([xy @ nrm, phi - heading])
    return torch.tensor(u), torch.full((n_det, steps), dt), torch.tensor(truth)


def _fit(u, dt, heading):
    return fit_follower(u, dt, wheel_base=W, step_noise=track_step_noise(torch.diag(torch.tensor(R)), heading),
                        command_var_floor=quantisation_variance(10, W))


# A follower still turning out of a corner: at the window start 0.6 cm left of the line and
# 0.15 rad off it; the pure pursuit of the simulator (look-ahead 5 cm at 12 cm/s) has these gains.
TRANSIENT = dict(gains=(0.96, 4.8), start_mean=(0.6, 0.15), start_cov=np.diag([0.05**2, 0.02**2]), heading=1.2)


@pytest.fixture(scope="module")
def transient_fit():
    rng = np.random.default_rng(20240613)
    u, dt, truth = _windows(rng, 150, 12, **TRANSIENT)
    return _fit(u, dt, TRANSIENT["heading"]), truth


def _at_offset(t: torch.Tensor, k: int) -> torch.Tensor:
    """A copy of ``t`` whose data starts ``k`` elements into a fresh buffer (another alignment)."""
    buf = torch.zeros(t.numel() + k, dtype=t.dtype)
    buf[k:] = t.reshape(-1)
    return buf[k:].view(t.shape)


def test_initial_gains_are_the_least_squares_fit_and_the_same_bits_at_any_memory_layout():
    rng = np.random.default_rng(5)
    u, dt, _ = _windows(rng, 100, 13, **TRANSIENT)  # the paper run's 100 windows of 13 steps
    omega, _, _ = _design(u, dt, W)
    v = u.mean(-1)
    gains = _initial_gains(omega, v, dt)
    # oracle: numpy's least squares on the regression of the docstring, built here
    om, vv, d = omega.numpy(), v.numpy(), dt.numpy()
    turn = om * d
    psi = np.cumsum(turn, axis=1) - turn
    cols = [(vv * d * (psi + 0.5 * turn))[:, :-1], turn[:, :-1]]
    dy = om[:, 1:] - om[:, :-1]
    X = np.stack([(c - c.mean(1, keepdims=True)).ravel() for c in cols], axis=1)
    want = np.linalg.lstsq(X, -(dy - dy.mean(1, keepdims=True)).ravel(), rcond=None)[0]
    assert (want > 0).all()
    torch.testing.assert_close(gains, torch.from_numpy(want), rtol=1e-9, atol=0.0)
    # the same bits whatever the inputs' alignment and the heap around them (a process's
    # memory layout is not reproducible; LAPACK's least squares rounded by it)
    kept = []
    for k in range(16):
        kept.append(torch.empty(8 * k + 1, dtype=torch.uint8))
        again = _initial_gains(_at_offset(omega, k % 8), _at_offset(v, (k + 3) % 8), _at_offset(dt, (k + 5) % 8))
        assert torch.equal(again, gains), k
    # a degenerate regression (a constant turn rate: the turn regressor is 0 after centring):
    # the fallback, not a huge or signless solution
    flat = _initial_gains(torch.full((4, 6), 0.3, dtype=torch.float64), torch.full((4, 6), 12.0, dtype=torch.float64),
                          torch.full((4, 6), 0.05, dtype=torch.float64))
    assert flat.tolist() == [1.0, 5.0]


@pytest.mark.parametrize("sim_seed", [20240613, 11, 12])
def test_recovers_the_offset_and_spread_at_the_detection_within_its_error(sim_seed, transient_fit):
    if sim_seed == 20240613:
        fit, truth = transient_fit
    else:
        u, dt, truth = _windows(np.random.default_rng(sim_seed), 100, 12, **TRANSIENT)
        fit = _fit(u, dt, TRANSIENT["heading"])
    L = truth.shape[0]
    pop = mark_population(fit.state_mean, fit.state_cov, fit.offset_cov)
    true_mean = truth.mean(0)
    # The offset: within 4 of its own standard errors (the fit's, common to every detection,
    # and the detections' posterior errors averaged over L).
    se = (fit.offset_cov.diagonal() + fit.state_cov.diagonal(dim1=-2, dim2=-1).mean(0) / L).sqrt()
    err = torch.tensor(pop["mean"]) - true_mean
    print("offset", pop["mean"], "truth", true_mean.tolist(), "se", se.tolist())
    assert bool(torch.all(err.abs() < 4 * se)), (err, se)
    assert float(true_mean[0]) > 3 * float(se[0]) and -float(true_mean[1]) > 3 * float(se[1])  # a real offset
    # The spread about the offset: the population variance (offset variance removed) against
    # the detections' sample variance. Its error: a variance from L draws (relative standard
    # error sqrt(2 / L)), and the fitted gains' relative error r, which scales every
    # estimate's deviation by r and so the variance by 2 r; r is what the offset's relative
    # standard error measures. Within 4 of those.
    true_var = truth.var(0, unbiased=False)
    est_var = torch.tensor(pop["cov"]).diagonal() - fit.offset_cov.diagonal()
    rel = fit.offset_cov.diagonal().sqrt() / true_mean.abs()
    tol = 4 * (math.sqrt(2.0 / L) + 2 * rel) * true_var
    print("variance", est_var.tolist(), "truth", true_var.tolist(), "tol", tol.tolist())
    assert bool(torch.all((est_var - true_var).abs() < tol)), (est_var, true_var, tol)
    assert pop["identified"] == [True, True]
    # and the gains are the follower's, to within 15 %
    torch.testing.assert_close(fit.gains, torch.tensor(TRANSIENT["gains"]), rtol=0.15, atol=0.0)


def test_mark_check_flags_an_overconfident_mark_and_passes_a_correct_one(transient_fit):
    fit, truth = transient_fit
    mean, cov = truth.mean(0), torch.cov(truth.T, correction=0)
    honest = mark_check(fit.state_mean, fit.state_cov, mean, cov)
    print("honest", honest)
    assert honest["healthy"]
    assert abs(honest["mean_nees"] - 2.0) < 4 * honest["mean_nees_se"] + 0.1
    # The mark model of a settled follower: no offset (the follower's repeated 0.3 cm / 0.05 rad
    # at the mark unknown to it) ...
    no_offset = mark_check(fit.state_mean, fit.state_cov, torch.zeros(2), cov)
    # ... or the right offset with spreads three times too small.
    tight = mark_check(fit.state_mean, fit.state_cov, mean, cov / 9.0)
    print("no offset", no_offset, "\ntight", tight)
    for bad in (no_offset, tight):
        assert not bad["healthy"]
        assert bad["mean_nees"] > 2.0 + 10 * bad["mean_nees_se"]
    assert tight["ratio"] == pytest.approx([3.0, 3.0], rel=0.2)


def test_mark_nees_hand_case():
    xhat = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    p = torch.stack([torch.diag(torch.tensor([1.0, 0.0])), torch.zeros(2, 2)])
    q = torch.diag(torch.tensor([2.0, 4.0]))
    # (1/2 + 0) + trace(diag(1/2, 0)) = 1; (0 + 4/4) + 0 = 1
    torch.testing.assert_close(mark_nees(xhat, p, torch.zeros(2), q), torch.tensor([1.0, 1.0]), rtol=0.0, atol=1e-14)
    with pytest.raises(ValueError, match="positive definite"):
        mark_nees(xhat, p, torch.zeros(2), torch.zeros(2, 2))


def test_a_component_the_commands_do_not_see_is_not_identified():
    """A follower that steers on its heading alone: the commands say nothing of its
    cross-track error, so that component must not be taken from them."""
    rng = np.random.default_rng(7)
    cfg = dict(TRANSIENT, gains=(0.0, 4.8))
    u, dt, truth = _windows(rng, 80, 12, **cfg)
    fit = _fit(u, dt, cfg["heading"])
    pop = mark_population(fit.state_mean, fit.state_cov, fit.offset_cov)
    print(pop)
    assert not pop["identified"][0]
    assert pop["offset_sd"][0] > 10 * abs(float(truth[:, 0].mean()))  # the fit knows it does not know


def test_track_frame_noise_and_windows():
    r = torch.diag(torch.tensor([1e-5, 4e-5, 5e-5]))
    # Heading 0: across the track is y; heading pi/2: across is -x.
    torch.testing.assert_close(track_step_noise(r, 0.0), torch.diag(torch.tensor([4e-5, 5e-5])), rtol=0, atol=1e-20)
    torch.testing.assert_close(track_step_noise(r, math.pi / 2), torch.diag(torch.tensor([1e-5, 5e-5])), rtol=0,
                               atol=1e-20)
    assert quantisation_variance(10, 8.2) == pytest.approx(2 * 0.01 / 12 / 8.2**2, rel=1e-14)
    assert quantisation_variance(None, 8.2) == 0.0
    controls = [np.full((20, 2), 12.0), np.full((30, 2), 12.0)]
    dts = [np.full(20, 0.05), np.full(30, 0.05)]
    assert window_steps(controls, dts, 6.0) == 10  # 6 cm at 0.6 cm per step
    assert window_steps(controls, dts, 60.0) == 20  # at most the shortest loop
    u, d = follower_windows(controls, dts, 10)
    assert u.shape == (2, 10, 2) and d.shape == (2, 10)
    with pytest.raises(ValueError, match="steps"):
        follower_windows(controls, dts, 21)
    with pytest.raises(ValueError, match="at least 2 detections"):
        fit_follower(u[:1], d[:1], wheel_base=W, step_noise=torch.eye(2))
    with pytest.raises(ValueError, match="step_noise"):
        fit_follower(u, d, wheel_base=W, step_noise=torch.zeros(2, 2))
