"""What a line follower's commands say about its pose at the mark (ours; beyond the paper).

The mark model (:mod:`torchmap.poses.markmodel`) needs the spread of the robot's pose across the
track and in heading when it detects the mark. Neither the loop closure nor the map can
measure it: a loop's dead reckoning spreads its predicted end by about 2 cm, a hundred
times the follower's settled 0.03 cm, and an offset that the follower repeats at every
detection moves every loop, and the map built from them, by the same rigid motion. The
commands can. A line follower steers back towards its line, so on the straight before the
mark its commanded turn rate is a feedback of its cross-track and heading errors.

Model, in the frame of the track line through the mark (``e`` across it, positive to the
left of the driving direction, of the wheel-axis centre [unit]; ``psi`` the heading error
[rad]), for the last ``n`` steps before each detection (poses 0..n, pose n the detection):

    omega_k = (v_right,k - v_left,k) / W = -g_e e_k - g_psi psi_k + eps_k,   eps_k ~ N(0, s^2)
    psi_{k+1} = psi_k + omega_k dt_k + w_psi,k
    e_{k+1}   = e_k + v_k dt_k (psi_k + omega_k dt_k / 2) + w_e,k                (linearised)
    x_0 = (e_0, psi_0) ~ N(mu_0, S_0)                       (the loops' states at the window start)

with ``v_k`` the commanded forward speed, ``(w_e, w_psi) ~ N(0, R_track)`` the motion noise of
eq 79 in the track frame and ``s^2`` at least the wire's quantisation of the commands. Any
smooth line follower is of this form near its line (a pure pursuit of look-ahead L has
``g_e = 2 v / L^2``, ``g_psi = 2 v / L``; a PD controller on the line position under the
sensor head has the same structure). The model is linear and Gaussian in
``z = (x_0, w_0..w_{n-1})``, so the marginal likelihood of the commands of all loops is exact
and :func:`fit_follower` maximises it over ``(g_e, g_psi, s, mu_0, S_0)`` (LBFGS, autograd;
the loops are one batch). Per detection it returns the posterior ``N(state_mean, state_cov)``
of ``(e, psi)`` at pose n.

The parameters' uncertainty (Laplace, :attr:`FollowerFit.theta_cov`) moves every
detection's estimate alike; carried to the detections' mean it is the uncertainty of the
follower's repeated offset (:attr:`FollowerFit.offset_cov`), which :func:`mark_population`
adds to the spread it gives the mark model. :func:`mark_check` is the mark model's NEES at the
detections with this posterior in place of the truth.

What it needs: the ``n`` steps lie on the straight before the mark (the world's
``min_straight_before_mark``, or a real track's), the robot follows the line by feedback,
and the motion noise ``R`` is right (the loop-closure NIS checks it). Where the commands do not
determine the state (a follower that has settled so well that its cross-track error hardly
excites the commands, and few loops), the offset's uncertainty says so, and
:func:`mark_population` marks the component as not identified.

How well, measured on the simulator (pure pursuit, 12 cm/s, 20 Hz, window 8 cm = 13 steps):
on ``worlds/corner.toml`` (100 loops) the offset at the mark reads 0.168 +- 0.023 cm and
-0.042 +- 0.004 rad against the detections' true mean of 0.183 cm and -0.045 rad; on 8 runs
of 30 loops of the paper world (settled, true offset within 0.014 cm) the cross-track
offset's errors were 1.6 of its standard errors in RMS (heading: 1.0), and one run left the
cross-track gain open (offset 1.5 +- 1.4 cm: not identified). On 18 runs of 30 loops of
the paper, corner, slant, ell and hall worlds the scatter about the offset was 0.76-1.63
times the truth's across the track and 0.80-1.27 times in heading.

Units: the run's length unit (cm for the paper), seconds, radians; turn rates in rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from torchmap.inference.lbfgs import LBFGS

__all__ = [
    "FollowerFit",
    "fit_follower",
    "follower_windows",
    "mark_check",
    "mark_nees",
    "mark_population",
    "quantisation_variance",
    "track_step_noise",
    "window_steps",
]

_JITTER = 1e-10  # [unit^2, rad^2] added to S_0: keeps it positive definite when the loops agree exactly


@dataclass(frozen=True)
class FollowerFit:
    """The line follower fitted to the commands before the mark (module docstring).

    Attributes:
        gains: (2,) ``(g_e, g_psi)``  # [rad/s per unit, 1/s]
        command_sd: ``s``, the turn-rate noise about the feedback  # [rad/s]
        start_mean: (2,) ``mu_0``, mean state at the window start  # [unit, rad]
        start_cov: (2, 2) ``S_0``
        state_mean: (L, 2) posterior mean of ``(e, psi)`` at each detection  # [unit, rad]
        state_cov: (L, 2, 2) its covariance
        offset_cov: (2, 2) covariance of the mean of ``state_mean`` over the detections from
            the uncertainty of the fitted parameters (Laplace: the inverse Hessian of the
            negative log likelihood, through the Jacobian of that mean). An error of the fit
            moves every detection's estimate alike, so this is the uncertainty of the
            follower's repeated offset at the mark.
        loglik: log marginal likelihood of all commands at the optimum
        steps: ``n``, steps per window
        iterations: LBFGS iterations
        theta: (8,) the fitted parameters (gains, log excess command variance, mu_0, the
            Cholesky factor of S_0 with log diagonal)
        theta_cov: (8, 8) their Laplace covariance
    """

    gains: torch.Tensor
    command_sd: float
    start_mean: torch.Tensor
    start_cov: torch.Tensor
    state_mean: torch.Tensor
    state_cov: torch.Tensor
    offset_cov: torch.Tensor
    loglik: float
    steps: int
    iterations: int
    theta: torch.Tensor
    theta_cov: torch.Tensor
    posterior_at: Callable = field(repr=False, compare=False, default=None)  # theta -> (mean, cov) at the detections

    def laplace_sd(self, statistic: Callable) -> float:
        """Standard deviation of a statistic of the detections' posteriors from the fit's uncertainty.

        Args:
            statistic: ``(state_mean (L, 2), state_cov (L, 2, 2)) -> ()`` tensor, differentiable

        Returns:
            ``sqrt(grad^T theta_cov grad)``, the gradient taken at the fitted parameters.
        """
        th = self.theta.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(statistic(*self.posterior_at(th)), th)
        return math.sqrt(max(float(grad @ self.theta_cov @ grad), 0.0))

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-detection arrays)."""
        return {"gains": self.gains.tolist(), "command_sd": self.command_sd, "start_mean": self.start_mean.tolist(),
                "start_sd": self.start_cov.diagonal().sqrt().tolist(),
                "offset_sd": self.offset_cov.diagonal().clamp_min(0).sqrt().tolist(), "loglik": self.loglik,
                "steps": self.steps, "detections": int(self.state_mean.shape[0]), "iterations": self.iterations}


def track_step_noise(motion_noise, heading: float) -> torch.Tensor:
    """The motion noise of one step in the track frame: (2, 2) covariance of ``(w_e, w_psi)``.

    Args:
        motion_noise: (3, 3) R in the world frame ``(x, y, phi)`` (eq 79)
        heading: the track's direction at the mark  # [rad]

    Returns:
        (2, 2) float64: ``n^T R_xy n``, ``n^T R_xphi`` and ``R_phiphi``, ``n`` the track's left normal.
    """
    r = torch.as_tensor(motion_noise, dtype=torch.float64)
    if r.shape != (3, 3):
        raise ValueError(f"motion_noise must have shape (3, 3), got {tuple(r.shape)}")
    nrm = torch.tensor([-math.sin(heading), math.cos(heading)], dtype=torch.float64)
    cross = nrm @ r[:2, :2] @ nrm
    cov = nrm @ r[:2, 2]
    return torch.stack([torch.stack([cross, cov]), torch.stack([cov, r[2, 2]])])


def quantisation_variance(vscale: float | None, wheel_base: float) -> float:
    """Variance of the commanded turn rate from rounding both wheel speeds to ``1 / vscale``.

    Args:
        vscale: wire integers per unit/s (10: whole mm/s for a cm run); None = unknown (0)
        wheel_base: W  # [unit]

    Returns:
        ``2 (1 / vscale)^2 / 12 / W^2``  # [(rad/s)^2]
    """
    if vscale is None:
        return 0.0
    q = 1.0 / float(vscale)
    return 2.0 * q * q / 12.0 / float(wheel_base) ** 2


def window_steps(controls: list, dt: list, length: float) -> int:
    """Steps covering ``length`` of track at the loops' median forward speed and step.

    Args:
        controls: per loop (K, 2) commanded ``(v_left, v_right)``  # [unit/s]
        dt: per loop (K,) step durations  # [s]
        length: distance before the mark  # [unit]

    Returns:
        ``n >= 3``, at most the shortest loop's K.
    """
    if not controls:
        raise ValueError("window_steps needs at least one loop")
    speed = np.median(np.concatenate([np.abs(np.asarray(u, dtype=np.float64)).mean(axis=1) for u in controls]))
    step = float(np.median(np.concatenate([np.asarray(d, dtype=np.float64).reshape(-1) for d in dt])))
    if not (speed > 0 and step > 0):
        raise ValueError("the loops do not move: no window before the mark")
    n = max(3, int(round(float(length) / (speed * step))))
    return min(n, min(int(np.asarray(u).shape[0]) for u in controls))


def follower_windows(controls: list, dt: list, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The last ``steps`` commands and step durations before each loop's end detection.

    Args:
        controls: per loop (K, 2)  # [unit/s]
        dt: per loop (K,)  # [s]
        steps: n <= every K

    Returns:
        ``(u (L, n, 2), dt (L, n))`` float64.
    """
    n = int(steps)
    if n < 1 or any(np.asarray(u).shape[0] < n for u in controls):
        raise ValueError(f"steps must be between 1 and every loop's K, got {steps!r}")
    u = torch.stack([torch.as_tensor(np.asarray(c, dtype=np.float64)[-n:]) for c in controls])
    d = torch.stack([torch.as_tensor(np.asarray(t, dtype=np.float64).reshape(-1)[-n:]) for t in dt])
    return u, d


def _design(u: torch.Tensor, dt: torch.Tensor, wheel_base: float):
    """Turn rates and the linear maps from ``z = (x_0, w_0..w_{n-1})`` to the states.

    Returns:
        ``omega (L, n)``, ``T (L, n+1, 2, m)`` and ``c (L, n+1, 2)`` with ``x_k = T_k z + c_k``
        (``m = 2 + 2n``; ``c`` the part driven by the known commands).
    """
    L, n, _ = u.shape
    v = u.mean(-1)
    omega = (u[..., 1] - u[..., 0]) / wheel_base
    m = 2 + 2 * n
    f64 = torch.float64
    T = torch.zeros(L, 2, m, dtype=f64)
    T[:, 0, 0] = 1.0
    T[:, 1, 1] = 1.0
    c = torch.zeros(L, 2, dtype=f64)
    Ts, cs = [T], [c]
    for k in range(n):  # a loop over the window's steps; the loops are batched
        d = v[:, k] * dt[:, k]
        T = T.clone()
        T[:, 0] = T[:, 0] + d[:, None] * T[:, 1]
        T[:, 0, 2 + 2 * k] += 1.0
        T[:, 1, 3 + 2 * k] += 1.0
        turn = omega[:, k] * dt[:, k]
        c = torch.stack([c[:, 0] + d * (c[:, 1] + 0.5 * turn), c[:, 1] + turn], dim=-1)
        Ts.append(T)
        cs.append(c)
    return omega, torch.stack(Ts, 1), torch.stack(cs, 1)


def _posterior(g, s2, mu0, prec0, noise_prec, omega, T, c):
    """Posterior of z given the commands, and the log marginal likelihood per loop.

    Args:
        g: (2,) gains; s2: command variance; mu0: (2,) prior mean of x_0; prec0: (2, 2) its
        precision; noise_prec: (2, 2) R_track^-1; omega, T, c: from :func:`_design`.

    Returns:
        ``(loglik (L,), mean at the detection (L, 2), cov there (L, 2, 2))``.
    """
    L, n1, _, m = T.shape
    n = n1 - 1
    y = omega + torch.einsum("i,lki->lk", g, c[:, :n])  # omega_k + g^T c_k = -g^T T_k z + eps_k
    J = -torch.einsum("i,lkim->lkm", g, T[:, :n])  # (L, n, m)
    lam0 = torch.block_diag(prec0, *([noise_prec] * n))  # (m, m)
    m0 = torch.cat([torch.as_tensor(mu0, dtype=torch.float64), torch.zeros(2 * n, dtype=torch.float64)])
    lam = lam0 + J.transpose(1, 2) @ J / s2
    chol = torch.linalg.cholesky(lam)
    rhs = (lam0 @ m0)[None, :, None] + J.transpose(1, 2) @ y[..., None] / s2
    mu = torch.cholesky_solve(rhs, chol)[..., 0]  # (L, m)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    quad = (y * y).sum(-1) / s2 + m0 @ lam0 @ m0 - (mu * (lam @ mu[..., None])[..., 0]).sum(-1)
    loglik = -0.5 * (quad + logdet - torch.logdet(lam0) + n * torch.log(s2) + n * math.log(2.0 * math.pi))
    Tn = T[:, -1]  # (L, 2, m)
    mean = (Tn @ mu[..., None])[..., 0] + c[:, -1]
    cov = Tn @ torch.cholesky_inverse(chol) @ Tn.transpose(1, 2)
    return loglik, mean, 0.5 * (cov + cov.transpose(1, 2))


def _initial_gains(omega, v, dt) -> torch.Tensor:
    """Gains from the differenced feedback, a regression with one intercept per loop.

    ``omega_{k+1} - omega_k = -g_e v dt (psi_0 + Psi_k + omega_k dt / 2) - g_psi omega_k dt``
    with ``Psi_k`` the commanded heading change since the window start; ``psi_0`` is absorbed
    by the loop's intercept. A starting point for the likelihood, not an estimate.
    """
    turn = omega * dt
    psi = torch.cumsum(turn, dim=1) - turn  # heading change before step k
    x1 = (v * dt * (psi + 0.5 * turn))[:, :-1]
    x2 = turn[:, :-1]
    dy = omega[:, 1:] - omega[:, :-1]
    x1, x2, dy = (a - a.mean(1, keepdim=True) for a in (x1, x2, dy))
    # Two regressors: the normal equations solved in closed form, from sums that round the same
    # way in every process (LAPACK's pivoted-QR least squares, torch.linalg.lstsq on the CPU,
    # rounds by the memory layout of its work buffers). Collinear regressors (a determinant
    # below 1e-12 of its scale) give the fallback.
    a11, a12, a22 = (x1 * x1).sum(), (x1 * x2).sum(), (x2 * x2).sum()
    b1, b2 = -(x1 * dy).sum(), -(x2 * dy).sum()
    det = a11 * a22 - a12 * a12
    sol = torch.stack([a22 * b1 - a12 * b2, a11 * b2 - a12 * b1]) / det
    fallback = torch.tensor([1.0, 5.0], dtype=torch.float64)  # a look-ahead of about 5 units at 12 units/s
    return torch.where(torch.isfinite(sol) & (sol > 0) & (det > 1e-12 * a11 * a22), sol, fallback)


def fit_follower(
    controls,
    dt,
    *,
    wheel_base: float,
    step_noise,
    command_var_floor: float = 0.0,
    max_iter: int = 200,
) -> FollowerFit:
    """Fit the line follower (module docstring) to the commands before every detection.

    Args:
        controls: (L, n, 2) commanded ``(v_left, v_right)`` of the n steps before each of L
            detections (:func:`follower_windows`)  # [unit/s]
        dt: (L, n) their durations  # [s]
        wheel_base: W  # [unit]
        step_noise: (2, 2) motion noise per step in the track frame (:func:`track_step_noise`)
        command_var_floor: smallest ``s^2``, the commands' quantisation
            (:func:`quantisation_variance`)  # [(rad/s)^2]
        max_iter: LBFGS iterations

    Returns:
        :class:`FollowerFit`.

    Raises:
        ValueError: shapes, fewer than 2 detections or 3 steps, a step noise that is not
            positive definite, a fit that does not reach finite values.
        torch.linalg.LinAlgError: a likelihood that cannot be evaluated (degenerate commands).
    """
    f64 = torch.float64
    u = torch.as_tensor(controls, dtype=f64)
    d = torch.as_tensor(dt, dtype=f64)
    if u.ndim != 3 or u.shape[2] != 2 or d.shape != u.shape[:2]:
        raise ValueError(f"controls must be (L, n, 2) and dt (L, n), got {tuple(u.shape)} and {tuple(d.shape)}")
    if u.shape[0] < 2 or u.shape[1] < 3:
        raise ValueError(f"fit_follower needs at least 2 detections of 3 steps, got {tuple(u.shape[:2])}")
    if not (bool(torch.all(torch.isfinite(u))) and bool(torch.all(torch.isfinite(d) & (d > 0)))):
        raise ValueError("controls must be finite and dt positive")
    wb = float(wheel_base)
    if not (math.isfinite(wb) and wb > 0):
        raise ValueError(f"wheel_base must be positive, got {wheel_base!r}")
    rw = torch.as_tensor(step_noise, dtype=f64)
    if rw.shape != (2, 2) or not bool(torch.all(torch.linalg.eigvalsh(0.5 * (rw + rw.T)) > 0)):
        raise ValueError("step_noise must be a positive definite (2, 2) covariance")
    floor = float(command_var_floor)
    if not (math.isfinite(floor) and floor >= 0):
        raise ValueError(f"command_var_floor must be >= 0, got {command_var_floor!r}")
    noise_prec = torch.linalg.inv(0.5 * (rw + rw.T))
    omega, T, c = _design(u, d, wb)
    g0 = _initial_gains(omega, u.mean(-1), d)
    # Scale of the turn-rate noise: 10 % of the commands' spread to start from.
    s0 = max(float(omega.var()) * 0.01, 1e-12)
    theta = torch.tensor([float(g0[0]), float(g0[1]), math.log(s0), 0.0, 0.0, math.log(0.1), math.log(0.03), 0.0],
                         dtype=f64, requires_grad=True)
    eye = torch.eye(2, dtype=f64)

    def unpack(th):
        chol = torch.stack([torch.stack([torch.exp(th[5]), th.new_zeros(())]), torch.stack([th[7], torch.exp(th[6])])])
        s_0 = chol @ chol.T + _JITTER * eye
        return th[:2], floor + torch.exp(th[2]), th[3:5], s_0

    def nll(th):
        g, s2, mu0, s_0 = unpack(th)
        return -_posterior(g, s2, mu0, torch.linalg.inv(s_0), noise_prec, omega, T, c)[0].sum()

    opt = LBFGS(theta, lr=1.0, max_iter=int(max_iter), history_size=20, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-13)

    def closure():
        opt.zero_grad()
        val = nll(theta)
        val.backward()
        return val

    opt.step(closure)
    th = theta.detach().clone()

    def mean_state(t):
        g, s2, mu0, s_0 = unpack(t)
        return _posterior(g, s2, mu0, torch.linalg.inv(s_0), noise_prec, omega, T, c)[1].mean(0)

    # Laplace: the parameters' covariance is the inverse Hessian of -loglik; directions the
    # commands do not determine (an eigenvalue at or below 1e-9 of the largest) are inverted at
    # that floor, so that whatever depends on them reads as undetermined. (The sandwich
    # H^-1 B H^-1 with the loops' own scores was no better calibrated: on 8 runs of 30 loops of
    # the paper world the offset's errors in its standard errors had RMS 2.1 / 1.8 against
    # 1.6 / 1.0 with H^-1.)
    hess = torch.autograd.functional.hessian(nll, th)
    evals, evecs = torch.linalg.eigh(0.5 * (hess + hess.T))
    lam = evals.clamp_min(1e-9 * float(evals.abs().max()))
    theta_cov = evecs @ torch.diag(1.0 / lam) @ evecs.T
    jac = torch.autograd.functional.jacobian(mean_state, th)  # (2, 8)
    offset_cov = jac @ theta_cov @ jac.T

    def posterior_at(t):
        g, s2, mu0, s_0 = unpack(t)
        return _posterior(g, s2, mu0, torch.linalg.inv(s_0), noise_prec, omega, T, c)[1:]
    with torch.no_grad():
        g, s2, mu0, s_0 = unpack(th)
        ll, mean, cov = _posterior(g, s2, mu0, torch.linalg.inv(s_0), noise_prec, omega, T, c)
    if not all(bool(torch.all(torch.isfinite(t))) for t in (th, ll, mean, cov, offset_cov)):
        raise ValueError("the follower fit did not reach finite values (too few or too similar detections)")
    return FollowerFit(gains=g.clone(), command_sd=math.sqrt(float(s2)), start_mean=mu0.clone(), start_cov=s_0.clone(),
                       state_mean=mean, state_cov=cov, offset_cov=0.5 * (offset_cov + offset_cov.T),
                       loglik=float(ll.sum()), steps=int(u.shape[1]),
                       iterations=int(opt.state[theta]["n_iter"]) if theta in opt.state else 0,
                       theta=th, theta_cov=0.5 * (theta_cov + theta_cov.T), posterior_at=posterior_at)


def mark_population(state_mean, state_cov, offset_cov=None, *, max_offset_ratio: float = 2.0,
                    significance: float = 3.0) -> dict:
    """The states at the detections over loops: their mean offset and spread (JSON-ready).

    By the law of total variance the spread of the true states about their mean is
    ``cov(state_mean) + mean(state_cov)`` (the scatter); the mean's own uncertainty
    ``offset_cov`` (the fit's, common to every detection) is added to it, so that
    ``N(mean, cov)`` covers the state at a detection with the fitted offset's error included.

    A component is identified by the commands when its offset is known to within
    ``max_offset_ratio`` times the scatter (then the spread the mark model uses is at most
    ``sqrt(1 + max_offset_ratio^2)`` times the scatter), or when the offset is significant
    (at least ``significance`` of its standard deviations from 0: the follower arrives off
    the line by a repeated amount, however well known). Otherwise the fit has not determined
    it (a settled follower whose cross-track error hardly moves its commands leaves the
    cross-track gain, and with it the offset, open: one of 8 runs of 30 loops of the paper
    world read 1.5 +- 1.4 cm), and the estimate would take the mark's anchoring away.

    Args:
        state_mean: (L, 2) posterior means of ``(e, psi)`` at the detections  # [unit, rad]
        state_cov: (L, 2, 2) their covariances
        offset_cov: optional (2, 2) covariance of the mean (:attr:`FollowerFit.offset_cov`)
        max_offset_ratio, significance: see above

    Returns:
        dict of floats and lists: ``mean`` (2,), ``cov`` (2, 2) (scatter + offset variance),
        ``rms`` (2,) about the nominal, ``correlation`` of e and psi in ``cov``,
        ``scatter_sd`` (2,), ``posterior_sd`` (2,) (root mean posterior variance),
        ``offset_sd`` (2,) and ``identified`` (2,) bool.
    """
    m = torch.as_tensor(state_mean, dtype=torch.float64)
    p = torch.as_tensor(state_cov, dtype=torch.float64)
    if m.ndim != 2 or m.shape[1] != 2 or p.shape != (m.shape[0], 2, 2) or m.shape[0] < 1:
        raise ValueError(f"state_mean (L, 2) and state_cov (L, 2, 2) expected, got {tuple(m.shape)}, {tuple(p.shape)}")
    f64 = torch.float64
    oc = torch.zeros(2, 2, dtype=f64) if offset_cov is None else torch.as_tensor(offset_cov, dtype=f64)
    if oc.shape != (2, 2):
        raise ValueError(f"offset_cov must be (2, 2), got {tuple(oc.shape)}")
    mean = m.mean(0)
    dev = m - mean
    scatter = dev.T @ dev / m.shape[0] + p.mean(0)
    cov = scatter + oc
    second = cov + torch.outer(mean, mean)
    post = p.diagonal(dim1=-2, dim2=-1).mean(0)
    off_var = oc.diagonal().clamp_min(0)
    sc = scatter.diagonal()
    known = off_var <= max_offset_ratio**2 * sc
    significant = mean.abs() >= significance * off_var.sqrt()
    var = cov.diagonal()
    corr = float(cov[0, 1] / torch.sqrt(var[0] * var[1])) if bool(torch.all(var > 0)) else 0.0
    return {"mean": mean.tolist(), "cov": cov.tolist(), "rms": second.diagonal().sqrt().tolist(), "correlation": corr,
            "scatter_sd": sc.sqrt().tolist(), "posterior_sd": post.sqrt().tolist(),
            "offset_sd": off_var.sqrt().tolist(),
            "identified": [bool(known[i] or significant[i]) for i in range(2)]}


def mark_nees(state_mean, state_cov, mark_mean, mark_cov) -> torch.Tensor:
    """The mark model's NEES at each detection with the truth replaced by the commands' posterior.

    For a mark model ``x ~ N(o, Q)`` of the k-vector ``x`` (``(e, psi)``, or one of them) at
    a detection, the NEES ``(x - o)^T Q^-1 (x - o)`` has mean k when the model is right. ``x``
    is not known, but its posterior ``N(xhat, P)`` given the commands (:func:`fit_follower`)
    is, and the posterior expectation of the NEES is

        d = (xhat - o)^T Q^-1 (xhat - o) + trace(Q^-1 P),

    whose mean over detections estimates the NEES's mean (law of total expectation): about k
    for an honest mark model, larger for an overconfident one (spreads too small, an offset
    the model does not know), smaller for a cautious one. Needs no truth.

    Args:
        state_mean: (L, k) posterior means ``xhat``  # [unit, rad]
        state_cov: (L, k, k) posterior covariances ``P``
        mark_mean: (k,) or (L, k) the model's mean ``o`` (0 for the nominal mark)
        mark_cov: (k, k) or (L, k, k) the model's covariance ``Q`` (e.g. ``diag(cross_sd^2, heading_sd^2)``)

    Returns:
        (L,) float64 values ``d``.

    Raises:
        ValueError: shapes, or a ``Q`` that is not positive definite.
    """
    m = torch.as_tensor(state_mean, dtype=torch.float64)
    p = torch.as_tensor(state_cov, dtype=torch.float64)
    if m.ndim != 2 or p.shape != (m.shape[0], m.shape[1], m.shape[1]):
        raise ValueError(f"state_mean (L, k) and state_cov (L, k, k) expected, got {tuple(m.shape)}, {tuple(p.shape)}")
    n, k = m.shape
    try:
        mu = torch.as_tensor(mark_mean, dtype=torch.float64).expand(n, k)
        q = torch.as_tensor(mark_cov, dtype=torch.float64).expand(n, k, k)
    except RuntimeError:
        raise ValueError(f"mark_mean ({k},) or (L, {k}) and mark_cov ({k}, {k}) or (L, {k}, {k}) expected") from None
    q = 0.5 * (q + q.transpose(1, 2))
    chol, info = torch.linalg.cholesky_ex(q)
    if bool(torch.any(info != 0)):
        raise ValueError("mark_cov must be positive definite")
    r = (m - mu).unsqueeze(-1)
    quad = (r * torch.cholesky_solve(r, chol)).sum((-2, -1))
    return quad + torch.cholesky_solve(p, chol).diagonal(dim1=-2, dim2=-1).sum(-1)


def mark_check(state_mean, state_cov, mark_mean, mark_cov, *, components=None, fit: FollowerFit | None = None,
               transform=None) -> dict:
    """:func:`mark_nees` over the detections, with what healthy looks like (JSON-ready).

    Args:
        state_mean: (L, 2) posterior means of ``(e, psi)`` at the detections  # [unit, rad]
        state_cov: (L, 2, 2) their covariances
        mark_mean: (2,) or (L, 2) the mark model's mean of ``(e, psi)``
        mark_cov: (2, 2) or (L, 2, 2) its covariance
        components: (2,) bool, the components to check (those the commands identify,
            :func:`mark_population`); None = both. A component the commands do not
            determine cannot be checked by them.
        fit: the :class:`FollowerFit` the posteriors came from; its parameters' uncertainty
            (:meth:`FollowerFit.laplace_sd`) is then part of the standard error, so that a
            fit from few loops does not call an honest mark model overconfident
        transform: optional (2, 2) linear map applied to the fit's states to give
            ``state_mean`` / ``state_cov`` (the observed point's cross-track error in the body
            frame); None = identity

    Returns:
        dict: ``components`` checked, ``detections``, ``mean_nees`` (k, the number of
        components, when the mark model is honest), ``expected_mean_nees`` (k),
        ``mean_nees_se`` (standard error of the mean: over the detections and, with ``fit``,
        from the fit, ``mean_nees_se_fit``), ``mean_nees_low`` (``mean_nees exp(-3 se /
        mean_nees)``: the NEES is a ratio of spreads, and the fit's error scales it, so the
        bound is taken on the log scale), ``ratio`` (2,) ``sqrt(mean((xhat_i - o_i)^2 +
        P_ii) / Q_ii)``, the commands' spread over the model's per component (1 when
        honest), and ``healthy``: ``mean_nees_low <= k`` (otherwise the mark model is
        overconfident); with no component to check only ``components``, ``ratio`` and
        ``healthy = None``.
    """
    m = torch.as_tensor(state_mean, dtype=torch.float64)
    p = torch.as_tensor(state_cov, dtype=torch.float64)
    if m.ndim != 2 or m.shape[1] != 2 or p.shape != (m.shape[0], 2, 2):
        raise ValueError(f"state_mean (L, 2) and state_cov (L, 2, 2) expected, got {tuple(m.shape)}, {tuple(p.shape)}")
    n = m.shape[0]
    mu = torch.as_tensor(mark_mean, dtype=torch.float64).expand(n, 2)
    q = torch.as_tensor(mark_cov, dtype=torch.float64).expand(n, 2, 2)
    sel = torch.ones(2, dtype=torch.bool) if components is None else torch.as_tensor(components, dtype=torch.bool)
    idx = torch.nonzero(sel).reshape(-1)
    second = ((m - mu) ** 2 + p.diagonal(dim1=-2, dim2=-1)).mean(0)
    ratio = (second / q.diagonal(dim1=-2, dim2=-1).mean(0)).sqrt()
    out = {"components": sel.tolist(), "ratio": ratio.tolist()}
    k = int(idx.numel())
    if k == 0:
        return dict(out, healthy=None)

    def pick(sm, sc):
        return sm[:, idx], sc[:, idx][:, :, idx]

    qk, muk = q[:, idx][:, :, idx], mu[:, idx]
    d = mark_nees(*pick(m, p), muk, qk)
    se = float(d.std() / math.sqrt(n)) if n > 1 else float("inf")
    mean = float(d.mean())
    out.update(detections=int(n), mean_nees=mean, expected_mean_nees=float(k))
    if fit is not None:
        a = torch.eye(2, dtype=torch.float64) if transform is None else torch.as_tensor(transform, dtype=torch.float64)
        se_fit = fit.laplace_sd(lambda sm, sc: mark_nees(*pick(sm @ a.T, a @ sc @ a.T), muk, qk).mean())
        out["mean_nees_se_fit"] = se_fit
        se = math.sqrt(se * se + se_fit * se_fit)
    low = mean * math.exp(-3.0 * se / mean) if mean > 0 else 0.0
    out.update(mean_nees_se=se, mean_nees_low=low, healthy=bool(low <= k))
    return out
