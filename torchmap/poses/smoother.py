"""Loop-closure pose smoother with scaled sigma points (paper Section 6.3.3, eqs 80-96).

One loop starts and ends on the mark. The mark observations are (eq 80)

    Z = P + mark_offset + V,    V ~ N(0, Q = mark_noise),

and the robot moves by the differential-drive model with additive noise (eq 79)

    P_{k+1} = F(P_k, u_k) + W_k,    W_k ~ N(0, R = motion_noise).

The smoother returns ``p(P_k | Z_0, Z_zeta)`` for every pose k = 0..K of the loop as a
Gaussian, in two passes:

Forward (eqs 82-87). ``P_0 ~ N(z_start - mark_offset, Q)`` (or ``Q_0 = start_noise`` where
the start observation has its own noise); each step propagates the 2n + 1
scaled sigma points of ``N(mean_k, P_k^-)`` through F and adds R to the predicted covariance.
Adding R is the additive-noise form of the unscented Kalman filter: the noise enters
linearly, so its exact contribution to the predicted mean is zero and to the covariance is
R; augmenting the points (eq 85) would give the same moments for additive noise but needs
an augmented set. (Eq 85 as printed adds the noise columns to the *same* 2n points, which
produces cross terms and, with eq 87's mixed product, does not add R; we do not copy it.)

Backward (eqs 88-96). For every k at once, the sigma points of ``N(mean_k, P_k^-)`` are
driven noise-free through controls k..K-1 to the loop end ((K+1) x 7 points, a loop over
time only: at step j every row k <= j of every loop moves), mapped to predicted
observations ``z^i = P_zeta^i + mark_offset`` (eq 89), and

    P_z   = P_zeta^- + Q                                           (eq 91)
    P_kz  = sum_i Wc_i (P_k^i - mean_k)(z^i - zbar_k)^T              (eq 94)
    K_k   = P_kz P_z^{-1}                                          (eq 93)
    mean_k^+ = mean_k + K_k wrap(Z_zeta - zbar_zeta)                 (eq 95)
    P_k^+    = P_k^- - K_k P_z K_k^T                               (eq 96)

``zbar_zeta`` is the forward prediction of the end observation (eq 90); it is the same
for every k, as in exact joint-Gaussian conditioning (the innovation does not depend on k).
Heading residuals are wrapped to ``(-pi, pi]``.

Numerics. alpha = 1e-5 puts the sigma points 1.7e-5 standard deviations from their mean.
All points are therefore carried as offsets from their central point
(:func:`torchmap.poses.motion.diff_drive_step_delta`), and moments are taken with
:func:`torchmap.poses.sigma.weighted_moments`, so the paper's alpha is as accurate as alpha = 1.

The mark offset. The paper writes a constant world-frame offset ``[-4.75, 0, 0]`` (the
reflectance sensors are 4.75 cm ahead of the wheel axis and the heading at the mark is
``-pi``). That is the default (``offset_frame="world"``). With ``offset_frame="body"`` the
offset is given in the robot frame (the paper's sensor: ``(4.75, 0, 0)``) and rotated by each
sigma point's heading, ``z = (x, y) + Rot(phi) (o_x, o_y), phi + o_phi``: the predicted
mark position then depends on the heading, so the end mark also informs the heading through
the lateral position (a heading error e moves the head sideways by about 4.75 e) and P_z gains
about ``4.75^2 var(phi)`` in the lateral direction.

Batches. :func:`smooth_loops` smooths many loops at once, padded to the longest (the forward
pass loops over time only; loops and sigma points are batched); :func:`smooth_loop_full` is
the one-loop case.

Heading convention. Headings are continuous along the loop (a clockwise loop starting at
``-pi`` ends near ``-3 pi``); ``mean[..., 2]`` is not wrapped.

Units: the run's unit for positions and wheel_base (cm in the paper), seconds, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchmap.poses.motion import diff_drive_step_delta, wrap_angle
from torchmap.poses.sigma import PSD_TOL, MerweSigmaPoints, check_covariance, weighted_moments

__all__ = ["OFFSET_FRAMES", "SmoothedLoop", "predict_loop", "smooth_loop", "smooth_loop_full", "smooth_loops"]

OFFSET_FRAMES = ("world", "body")


@dataclass(frozen=True)
class SmoothedLoop:
    """Everything the smoother computes for one loop of K steps (poses 0..K).

    Attributes:
        mean: (K+1, 3) smoothed pose means, eq 95  # [unit, unit, rad]
        cov: (K+1, 3, 3) smoothed pose covariances, eq 96
        prior_mean: (K+1, 3) forward predictions ``mean_k^-`` (eq 86; Figure 10)
        prior_cov: (K+1, 3, 3) forward covariances ``P_k^-`` (eq 87 with R added)
        corrected_points: (K+1, 2n+1, 3) corrected sigma points ``P_k^{i+}`` of eq 92, for
            eq 97. Their innovation is referred to the same predicted mark as eq 95, so
            ``sum_i Wm_i P_k^{i+} == mean_k^+`` algebraically (in float64, a weighted sum
            of absolute points with alpha = 1e-5 and ``Wm_0 ~ -1e10`` loses about ten digits;
            sum offsets from point 0 instead). Their weighted covariance is
            ``P_k^+ - K_k (P_z - P_zz,k) K_k^T``, smaller than eq 96 (``P_zz,k`` being the spread
            of the noise-free propagated points): to mix beams over pose uncertainty draw
            fresh points from ``(mean, cov)`` instead.
        gain: (K+1, 3, 3) Kalman gains, eq 93
        predicted_mark: (3,) forward prediction of the end observation, eq 90
        predicted_mark_cov: (3, 3) ``P_z``, eq 91
        Wm: (2n+1,) mean weights of the point set
        Wc: (2n+1,) covariance weights of the point set
    """

    mean: torch.Tensor
    cov: torch.Tensor
    prior_mean: torch.Tensor
    prior_cov: torch.Tensor
    corrected_points: torch.Tensor
    gain: torch.Tensor
    predicted_mark: torch.Tensor
    predicted_mark_cov: torch.Tensor
    Wm: torch.Tensor  # noqa: N815 - eq 84's names
    Wc: torch.Tensor  # noqa: N815


# --- input checks ---------------------------------------------------------------------
def _vector3(value, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) = (x, y, phi), got {tuple(t.shape)}")
    if not bool(torch.all(torch.isfinite(t))):
        raise ValueError(f"{name} must be finite")
    return t


def _noise(value, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {tuple(t.shape)}")
    return check_covariance(t, name)


def _controls_and_dt(controls, dt) -> tuple[torch.Tensor, torch.Tensor]:
    u = torch.as_tensor(controls, dtype=torch.float64)
    if u.ndim != 2 or u.shape[1] != 2:
        raise ValueError(f"controls must have shape (K, 2) = (v_left, v_right), got {tuple(u.shape)}")
    if u.shape[0] == 0:
        raise ValueError("controls must hold at least one step (K >= 1); a loop with no steps cannot be smoothed")
    if not bool(torch.all(torch.isfinite(u))):
        raise ValueError("controls must be finite")
    dt_t = torch.as_tensor(dt, dtype=torch.float64)
    if dt_t.ndim == 0:
        dt_t = dt_t.expand(u.shape[0])
    if dt_t.shape != (u.shape[0],):
        raise ValueError(f"dt must be a float or a ({u.shape[0]},) tensor of seconds, got shape {tuple(dt_t.shape)}")
    if not bool(torch.all(torch.isfinite(dt_t) & (dt_t > 0))):
        raise ValueError("dt must be positive and finite (seconds)")
    return u, dt_t


def _wheel_base(wheel_base) -> float:
    wb = float(wheel_base)
    if not (math.isfinite(wb) and wb > 0.0):
        raise ValueError(f"wheel_base must be a positive finite number, got {wheel_base!r}")
    return wb


# --- the observation function (eq 80/89) ----------------------------------------------
def _rotate(o_xy: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(phi), torch.sin(phi)
    return torch.stack([o_xy[0] * c - o_xy[1] * s, o_xy[0] * s + o_xy[1] * c], dim=-1)


def _observe(center: torch.Tensor, delta: torch.Tensor, offset: torch.Tensor, frame: str):
    """Map poses (centre + offsets) to predicted mark observations (centre + offsets).

    Args:
        center: (..., 3); delta: (..., P, 3).

    Returns:
        ``(z_center (..., 3), z_delta (..., P, 3))``.
    """
    if frame == "world":
        return center + offset, delta
    # Body frame: z = P + (Rot(phi) o_xy, o_phi). The offset difference between a point and
    # its centre uses differences of sines, as in diff_drive_step_delta, to keep precision.
    phi = center[..., 2]
    z_center = center + torch.cat([_rotate(offset[:2], phi), offset[2:].expand_as(phi[..., None])], dim=-1)
    e = delta[..., 2]
    mid = phi.unsqueeze(-1) + 0.5 * e
    two_sin = 2.0 * torch.sin(0.5 * e)
    d_cos = -torch.sin(mid) * two_sin  # cos(phi + e) - cos(phi)
    d_sin = torch.cos(mid) * two_sin  # sin(phi + e) - sin(phi)
    dx = offset[0] * d_cos - offset[1] * d_sin
    dy = offset[0] * d_sin + offset[1] * d_cos
    z_delta = delta + torch.stack([dx, dy, torch.zeros_like(dx)], dim=-1)
    return z_center, z_delta


def _prior_mean(z_start: torch.Tensor, offset: torch.Tensor, frame: str) -> torch.Tensor:
    if frame == "world":
        return z_start - offset
    phi = z_start[..., 2] - offset[2]
    xy = z_start[..., :2] - _rotate(offset[:2], phi)
    return torch.cat([xy, phi.unsqueeze(-1)], dim=-1)


# --- the two passes, batched over loops ----------------------------------------------
def _forward(u, dt, n_steps, mean0, cov0, R, wheel_base, sp: MerweSigmaPoints):  # noqa: N803
    """Forward pass of L loops padded to Kmax steps.

    Args:
        u: (L, Kmax, 2); dt: (L, Kmax) (padded steps: any positive dt)
        n_steps: (L,) each loop's K; poses past it repeat pose K
        mean0: (L, 3); cov0: (L, 3, 3)
    Returns:
        (means (L, Kmax+1, 3), covs (L, Kmax+1, 3, 3))
    """
    means, covs = [mean0], [cov0]
    mean, cov = mean0, cov0
    for k in range(u.shape[1]):  # loop over time (each step needs the last covariance); loops and points batched
        delta = sp.offsets(cov, check=False)  # (L, 7, 3)
        center, delta = diff_drive_step_delta(mean, delta, u[:, k], dt[:, k], wheel_base)
        m, c = weighted_moments(delta, sp.Wm, sp.Wc)
        live = (n_steps > k)[:, None]  # (L, 1) the loop has a step k
        mean = torch.where(live, center + m, mean)
        cov = torch.where(live[..., None], c + R, cov)
        means.append(mean)
        covs.append(cov)
    return torch.stack(means, dim=1), torch.stack(covs, dim=1)


def _drive_to_end(center, delta, u, dt, n_steps, wheel_base):
    """Drive every row's points noise-free through the rest of its loop's controls.

    At step j the rows k <= j of every loop longer than j take control j
    (:func:`torchmap.poses.motion.diff_drive_step_delta`), all loops at once: with the loops
    sorted by length those still driving are a prefix of the batch. Each point takes the same
    arithmetic as in a loop-by-loop pass, so the result is that pass's to the last bit.

    Args:
        center: (L, Kmax+1, 3) row k's centre (pose k's prior mean)
        delta: (L, Kmax+1, P, 3) offsets of its points
        u: (L, Kmax, 2); dt: (L, Kmax); n_steps: (L,) each loop's K
    Returns:
        ``(center_end (L, Kmax+1, 3), delta_end (L, Kmax+1, P, 3))`` at each loop's end
    """
    order = torch.argsort(n_steps, descending=True, stable=True)  # the loops still driving at step j are a prefix
    c = center[order].clone()
    d = delta[order].clone()
    u_s, dt_s, k_s = u[order], dt[order], n_steps[order]
    for j in range(u.shape[1]):
        a = int((k_s > j).sum())
        cm, dm = diff_drive_step_delta(c[:a, : j + 1], d[:a, : j + 1], u_s[:a, j, None], dt_s[:a, j, None], wheel_base)
        c[:a, : j + 1] = cm
        d[:a, : j + 1] = dm
    back = torch.argsort(order)
    return c[back], d[back]


def _cross_moment(d, e, Wm, Wc):  # noqa: N803
    """sum_i Wc_i (d_i - md)(e_i - me)^T for offsets with d_0 = e_0 = 0 (no -1e10 weight used)."""
    wm, wc = Wm[1:], Wc[1:]
    d, e = d[..., 1:, :], e[..., 1:, :]
    md = torch.einsum("p,...pn->...n", wm, d)
    me = torch.einsum("p,...pn->...n", wm, e)
    cd = torch.einsum("p,...pn->...n", wc, d)
    ce = torch.einsum("p,...pn->...n", wc, e)
    out = torch.einsum("p,...pi,...pj->...ij", wc, d, e)
    out = out - md.unsqueeze(-1) * ce.unsqueeze(-2) - cd.unsqueeze(-1) * me.unsqueeze(-2)
    return out + Wc.sum() * md.unsqueeze(-1) * me.unsqueeze(-2)


def _solve_gain(P_kz: torch.Tensor, P_z: torch.Tensor) -> torch.Tensor:  # noqa: N803
    """K = P_kz P_z^{-1} for P_kz (L, N, 3, 3) and one P_z (L, 3, 3) per loop."""
    chol, info = torch.linalg.cholesky_ex(P_z)
    gain = torch.cholesky_solve(P_kz.transpose(-1, -2), chol.unsqueeze(1)).transpose(-1, -2)
    bad = info != 0
    if not bool(bad.any()):
        return gain
    # P_z singular: the end observation is exact in some direction (zero noise there, e.g.
    # a heading held fixed). Conditioning then uses the pseudo-inverse.
    eig = torch.linalg.eigvalsh(P_z[bad])
    if bool((eig[:, -1] <= 0).any()):
        raise ValueError("mark_noise plus the predicted end covariance is zero: nothing to condition on")
    pinv = torch.linalg.pinv(P_z[bad], hermitian=True, rtol=PSD_TOL)  # (n_bad, 3, 3)
    gain = gain.clone()
    gain[bad] = P_kz[bad] @ pinv.unsqueeze(1)
    return gain


def _noises(value, name: str, L: int) -> torch.Tensor:  # noqa: N803
    """(L, 3, 3) from one (3, 3) covariance or one per loop, checked symmetric PSD."""
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.shape == (3, 3):
        t = t.expand(L, 3, 3)
    if t.shape != (L, 3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or ({L}, 3, 3), got {tuple(t.shape)}")
    return check_covariance(t, name)


def _setup(controls, dt, z_start, motion_noise, mark_noise, wheel_base, mark_offset, alpha, beta, kappa, offset_frame,
           start_noise=None):
    """Checked, padded inputs of L loops: (u (L, Kmax, 2), dt (L, Kmax), n_steps (L,), z0 (L, 3), R, Q (L, 3, 3),
    Q0 (L, 3, 3), wheel_base, offset, point set)."""
    if isinstance(dt, (int, float)) or (isinstance(dt, torch.Tensor) and dt.ndim == 0):
        dt = [dt] * len(controls)
    if len(dt) != len(controls):
        raise ValueError(f"dt must be one float or one entry per loop, got {len(dt)} for {len(controls)} loops")
    pairs = [_controls_and_dt(c, d) for c, d in zip(controls, dt)]
    L = len(pairs)  # noqa: N806
    if L == 0:
        raise ValueError("controls must hold at least one loop")
    n_steps = torch.tensor([p[0].shape[0] for p in pairs])
    k_max = int(n_steps.max())
    u = torch.zeros(L, k_max, 2, dtype=torch.float64)
    dt_t = torch.ones(L, k_max, dtype=torch.float64)  # padded steps: zero speed, any dt
    for i, (ui, di) in enumerate(pairs):
        u[i, : ui.shape[0]] = ui
        dt_t[i, : ui.shape[0]] = di
    z0 = torch.stack([_vector3(z, "z_start") for z in z_start]) if len(z_start) == L else None
    if z0 is None:
        raise ValueError(f"z_start must hold one (3,) observation per loop, got {len(z_start)} for {L} loops")
    R = _noise(motion_noise, "motion_noise")  # noqa: N806
    Q = _noises(mark_noise, "mark_noise", L)  # noqa: N806
    Q0 = Q if start_noise is None else _noises(start_noise, "start_noise", L)  # noqa: N806
    wb = _wheel_base(wheel_base)
    offset = _vector3(mark_offset, "mark_offset")
    if offset_frame not in OFFSET_FRAMES:
        raise ValueError(f"offset_frame must be one of {OFFSET_FRAMES}, got {offset_frame!r}")
    sp = MerweSigmaPoints(3, alpha, beta, kappa)
    return u, dt_t, n_steps, z0, R, Q, Q0, wb, offset, sp


def predict_loop(
    controls: torch.Tensor,
    dt,
    z_start: torch.Tensor,
    *,
    motion_noise: torch.Tensor,
    mark_noise: torch.Tensor,
    wheel_base: float,
    mark_offset: torch.Tensor,
    alpha: float = 1e-5,
    beta: float = 2.0,
    kappa: float = 0.0,
    offset_frame: str = "world",
    start_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward prediction only, ``p(P_k | Z_0)`` (eqs 82-87; the paper's Figure 10).

    Args:
        controls: (K, 2) wheel speeds ``(v_left, v_right)``, control k held from pose k to
            pose k+1, K >= 1  # [unit/s]
        dt: step length, a positive float or a (K,) tensor  # [s]
        z_start: (3,) the mark observation at pose 0, ``(x, y, phi)``  # [unit, unit, rad]
        motion_noise: (3, 3) R, the per-step additive process noise covariance
        mark_noise: (3, 3) Q, the mark observation noise covariance (also the prior's)
        wheel_base: W  # [unit]
        mark_offset: (3,) observation offset of eq 80 (paper: (-4.75, 0, 0) cm, world frame)
        alpha, beta, kappa: sigma-point parameters (eq 84)
        offset_frame: ``"world"`` (paper, constant offset) or ``"body"`` (rotated by the
            heading); see the module docstring.
        start_noise: optional (3, 3) noise covariance of ``z_start`` (the prior's
            covariance); None (default) uses ``mark_noise``.

    Returns:
        ``(mean (K+1, 3), cov (K+1, 3, 3))`` float64.

    Raises:
        ValueError: no steps, non-finite controls, bad shapes, non-PSD noise covariances.
    """
    u, dt_t, n_steps, z0, R, Q, Q0, wb, offset, sp = _setup(  # noqa: N806
        [controls], [dt], [z_start], motion_noise, mark_noise, wheel_base, mark_offset, alpha, beta, kappa,
        offset_frame, start_noise,
    )
    mean, cov = _forward(u, dt_t, n_steps, _prior_mean(z0, offset, offset_frame), Q0, R, wb, sp)
    return mean[0], cov[0]


def smooth_loops(
    controls,
    dt,
    z_start,
    z_end,
    *,
    motion_noise: torch.Tensor,
    mark_noise: torch.Tensor,
    wheel_base: float,
    mark_offset: torch.Tensor,
    alpha: float = 1e-5,
    beta: float = 2.0,
    kappa: float = 0.0,
    offset_frame: str = "world",
    start_noise: torch.Tensor | None = None,
) -> list[SmoothedLoop]:
    """Smooth L loops at once (each as :func:`smooth_loop_full`), padded to the longest.

    Args:
        controls: L (K_t, 2) wheel speeds, K_t >= 1  # [unit/s]
        dt: one positive float for all, or L step lengths (floats or (K_t,) tensors)  # [s]
        z_start, z_end: L (3,) mark observations (a list or an (L, 3) tensor)
        motion_noise: (3, 3) R
        mark_noise: (3, 3) Q for every loop or (L, 3, 3) one per loop
        start_noise: None (= ``mark_noise``), (3, 3) or (L, 3, 3)
        other arguments: as :func:`smooth_loop`
    Returns:
        L :class:`SmoothedLoop`, loop t's of K_t + 1 poses.
    Raises:
        ValueError: as :func:`smooth_loop`, or a count of observations that is not L.
    """
    u, dt_t, n_steps, z0, R, Q, Q0, wb, offset, sp = _setup(  # noqa: N806
        controls, dt, z_start, motion_noise, mark_noise, wheel_base, mark_offset, alpha, beta, kappa, offset_frame,
        start_noise,
    )
    L = u.shape[0]  # noqa: N806
    if len(z_end) != L:
        raise ValueError(f"z_end must hold one (3,) observation per loop, got {len(z_end)} for {L} loops")
    z1 = torch.stack([_vector3(z, "z_end") for z in z_end])
    Wm, Wc = sp.Wm, sp.Wc  # noqa: N806
    rows = torch.arange(L)

    prior_mean, prior_cov = _forward(u, dt_t, n_steps, _prior_mean(z0, offset, offset_frame), Q0, R, wb, sp)

    # Backward: the sigma points of every P_k^- (k = 0..K), as offsets from their centre,
    # driven noise-free to the loop end. Rows k <= j take control j at time j.
    start_delta = sp.offsets(prior_cov, check=False)  # (L, Kmax+1, 7, 3)
    center, delta = _drive_to_end(prior_mean, start_delta, u, dt_t, n_steps, wb)

    z_center, z_delta = _observe(center, delta, offset, offset_frame)  # (L, Kmax+1, 3), (L, Kmax+1, 7, 3)
    z_mean_off, z_spread = weighted_moments(z_delta, Wm, Wc)  # (L, Kmax+1, 3), (L, Kmax+1, 3, 3)
    # Row K holds the sigma points of P_K^- itself: its moments are eqs 90-91 (before Q).
    predicted_mark = z_center[rows, n_steps] + z_mean_off[rows, n_steps]  # (L, 3)
    P_z = z_spread[rows, n_steps] + Q  # (L, 3, 3)  # noqa: N806
    P_kz = _cross_moment(start_delta, z_delta, Wm, Wc)  # (L, Kmax+1, 3, 3), eq 94  # noqa: N806
    gain = _solve_gain(P_kz, P_z)  # (L, Kmax+1, 3, 3), eq 93

    innovation = z1 - predicted_mark
    innovation[:, 2] = wrap_angle(innovation[:, 2])
    shift = (gain @ innovation[:, None, :, None]).squeeze(-1)  # (L, Kmax+1, 3)
    mean = prior_mean + shift  # eq 95
    cov = prior_cov - gain @ P_z.unsqueeze(1) @ gain.transpose(-1, -2)  # eq 96
    cov = 0.5 * (cov + cov.transpose(-1, -2))

    # Eq 92 with innovations Z - z^i = (Z - zbar) - (z^i - zbar_k): offsets of each
    # propagated point from its own row's mean, so the corrected points average to eq 95.
    z_dev = z_delta - z_mean_off.unsqueeze(-2)  # (L, Kmax+1, 7, 3)
    corrected = (
        prior_mean.unsqueeze(-2) + start_delta + shift.unsqueeze(-2) - torch.einsum("lkij,lkpj->lkpi", gain, z_dev)
    )
    out = []
    for i, k in enumerate(n_steps.tolist()):  # slicing the batch into loops, no arithmetic
        n = k + 1
        out.append(SmoothedLoop(mean=mean[i, :n].clone(), cov=cov[i, :n].clone(), prior_mean=prior_mean[i, :n].clone(),
                                prior_cov=prior_cov[i, :n].clone(), corrected_points=corrected[i, :n].clone(),
                                gain=gain[i, :n].clone(), predicted_mark=predicted_mark[i].clone(),
                                predicted_mark_cov=P_z[i].clone(), Wm=Wm, Wc=Wc))
    return out


def smooth_loop_full(
    controls: torch.Tensor,
    dt,
    z_start: torch.Tensor,
    z_end: torch.Tensor,
    *,
    motion_noise: torch.Tensor,
    mark_noise: torch.Tensor,
    wheel_base: float,
    mark_offset: torch.Tensor,
    alpha: float = 1e-5,
    beta: float = 2.0,
    kappa: float = 0.0,
    offset_frame: str = "world",
    start_noise: torch.Tensor | None = None,
) -> SmoothedLoop:
    """Smooth one loop and return every intermediate (see :class:`SmoothedLoop`).

    Arguments as :func:`smooth_loop`; :func:`smooth_loops` does many loops at once.
    """
    return smooth_loops([controls], [dt], [z_start], [z_end], motion_noise=motion_noise, mark_noise=mark_noise,
                        wheel_base=wheel_base, mark_offset=mark_offset, alpha=alpha, beta=beta, kappa=kappa,
                        offset_frame=offset_frame,
                        start_noise=None if start_noise is None else torch.as_tensor(start_noise))[0]


def smooth_loop(
    controls: torch.Tensor,
    dt,
    z_start: torch.Tensor,
    z_end: torch.Tensor,
    *,
    motion_noise: torch.Tensor,
    mark_noise: torch.Tensor,
    wheel_base: float,
    mark_offset: torch.Tensor,
    alpha: float = 1e-5,
    beta: float = 2.0,
    kappa: float = 0.0,
    offset_frame: str = "world",
    start_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Smoothed poses of one loop, ``p(P_k | Z_0, Z_zeta)`` for k = 0..K (eqs 80-96).

    Args:
        controls: (K, 2) wheel speeds ``(v_left, v_right)``, control k held from pose k to
            pose k+1, K >= 1  # [unit/s]
        dt: step length, a positive float or a (K,) tensor  # [s]
        z_start: (3,) mark observation at pose 0 (paper: (45, 25, -pi))  # [unit, unit, rad]
        z_end: (3,) mark observation at pose K
        motion_noise: (3, 3) R per step (paper: diag(1e-5, 1e-5, 5e-5))
        mark_noise: (3, 3) Q of the end observation (paper: 8e-6 I); also the covariance
            of the prior on pose 0 unless ``start_noise`` is given
        wheel_base: W (paper: 8.2 cm)  # [unit]
        mark_offset: (3,) offset of eq 80 (paper: (-4.75, 0, 0))
        alpha, beta, kappa: sigma-point parameters (paper: 1e-5, 2, 0)
        offset_frame: ``"world"`` (paper) or ``"body"``; see the module docstring.
        start_noise: optional (3, 3) noise covariance of ``z_start``, when the two mark
            detections differ (e.g. :func:`torchmap.poses.markmodel.mark_observation` at two
            speeds); None (default) uses ``mark_noise`` for both, as the paper.

    Returns:
        ``(mean (K+1, 3), cov (K+1, 3, 3))`` float64; headings continuous, not wrapped.

    Raises:
        ValueError: no steps, non-finite controls or observations, bad shapes, noise
            covariances that are not symmetric PSD.
    """
    res = smooth_loop_full(
        controls,
        dt,
        z_start,
        z_end,
        motion_noise=motion_noise,
        mark_noise=mark_noise,
        wheel_base=wheel_base,
        mark_offset=mark_offset,
        alpha=alpha,
        beta=beta,
        kappa=kappa,
        offset_frame=offset_frame,
        start_noise=start_noise,
    )
    return res.mean, res.cov
