"""Differential-drive motion model of the 3pi robot (paper Section 6.3.1, eqs 76-79).

A pose is ``(x, y, phi)``: the midpoint between the wheels in world coordinates and the
heading from the world x axis. Wheel speeds are ``(v_left, v_right)`` held constant for
``dt``. Integrating eq 76 exactly over ``dt`` gives a circular arc (eq 78) that degenerates
to a straight segment (eq 77) when ``v_right == v_left``. The paper switches between the
two formulas; here one expression covers both without dividing by ``v_right - v_left``:

    dphi = (v_r - v_l) dt / W
    x'   = x + v dt cos(phi + dphi / 2) sinc(dphi / 2),     v = (v_l + v_r) / 2
    y'   = y + v dt sin(phi + dphi / 2) sinc(dphi / 2),     sinc(u) = sin(u) / u
    phi' = phi + dphi

From ``sin(a + d) - sin(a) = 2 cos(a + d/2) sin(d/2)`` (and the same for cosine) this is
exactly eq 78 for ``dphi != 0``, and at ``dphi = 0`` it is exactly eq 77. It is smooth
(analytic) in the wheel speeds, which the sigma-point smoother needs.

Headings are *not* wrapped by the step: a loop driven clockwise ends near ``-3 pi`` when it
starts at ``-pi``, which keeps trajectories continuous. Use :func:`wrap_angle` where an
angle in ``(-pi, pi]`` is wanted (residuals, display).

Units: positions and ``wheel_base`` in the run's unit (cm in the paper), speeds in that
unit per second, ``dt`` in seconds, angles in radians.
"""

from __future__ import annotations

import math

import torch

__all__ = ["wrap_angle", "diff_drive_step", "diff_drive_step_delta", "step_increments", "integrate_steps", "rollout"]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-pi, pi]``.

    Written as ``pi - ((pi - a) mod 2 pi)`` so that ``pi`` maps to ``pi`` and ``-pi`` maps to
    ``pi`` (the half-open interval), and the gradient is 1 almost everywhere.

    Args:
        angle: (...) angles  # [rad]

    Returns:
        (...) the same angles in ``(-pi, pi]``  # [rad]
    """
    angle = torch.as_tensor(angle)
    return math.pi - torch.remainder(math.pi - angle, 2.0 * math.pi)


def _check_wheel_base(wheel_base: float) -> float:
    wb = float(wheel_base)
    if not (math.isfinite(wb) and wb > 0.0):
        raise ValueError(f"wheel_base must be a positive finite number, got {wheel_base!r}")
    return wb


def _as_dt(dt, like: torch.Tensor) -> torch.Tensor:
    dt_t = torch.as_tensor(dt, dtype=like.dtype, device=like.device)
    if not bool(torch.all(torch.isfinite(dt_t) & (dt_t > 0))):
        raise ValueError(f"dt must be positive and finite (seconds), got {dt!r}")
    return dt_t


def _sinc(u: torch.Tensor) -> torch.Tensor:
    """Unnormalised sinc ``sin(u) / u`` with ``sinc(0) = 1`` (torch.sinc is sin(pi u)/(pi u))."""
    return torch.sinc(u / math.pi)


def _step_increment(
    phi: torch.Tensor, wheel_speed: torch.Tensor, dt: torch.Tensor, wheel_base: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pieces shared by the step and its difference form.

    Returns ``(chord, mid_heading, dphi)`` where the position moves by
    ``chord * (cos(mid_heading), sin(mid_heading))`` and the heading by ``dphi``.
    """
    v_left, v_right = wheel_speed[..., 0], wheel_speed[..., 1]
    dphi = (v_right - v_left) * dt / wheel_base  # (...)  [rad]
    half = 0.5 * dphi
    chord = 0.5 * (v_left + v_right) * dt * _sinc(half)  # (...)  signed chord length [unit]
    return chord, phi + half, dphi


def diff_drive_step(
    pose: torch.Tensor, wheel_speed: torch.Tensor, dt, wheel_base: float
) -> torch.Tensor:
    """One noise-free step of the differential-drive model, eq 77/78 (= F of eq 79).

    Exact integration of eq 76 with the wheel speeds held for ``dt``; see the module
    docstring for the division-free form and why it equals eqs 77 and 78.

    Args:
        pose: (..., 3) poses ``(x, y, phi)``  # [unit, unit, rad]
        wheel_speed: (..., 2) ``(v_left, v_right)``, broadcast against ``pose[..., 0]``
            # [unit/s]
        dt: step length, a positive float or a tensor broadcastable to the batch  # [s]
        wheel_base: distance between the wheels, W  # [unit]

    Returns:
        (..., 3) the poses after ``dt`` (heading not wrapped).

    Raises:
        ValueError: if the last dimensions are not 3 and 2, ``dt`` or ``wheel_base`` is not
            positive and finite.
    """
    pose = torch.as_tensor(pose)
    wheel_speed = torch.as_tensor(wheel_speed, dtype=pose.dtype, device=pose.device)
    if pose.ndim < 1 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (..., 3) = (x, y, phi), got {tuple(pose.shape)}")
    if wheel_speed.ndim < 1 or wheel_speed.shape[-1] != 2:
        raise ValueError(
            f"wheel_speed must have shape (..., 2) = (v_left, v_right), got {tuple(wheel_speed.shape)}"
        )
    wb = _check_wheel_base(wheel_base)
    dt_t = _as_dt(dt, pose)
    chord, mid, dphi = _step_increment(pose[..., 2], wheel_speed, dt_t, wb)
    x = pose[..., 0] + chord * torch.cos(mid)
    y = pose[..., 1] + chord * torch.sin(mid)
    phi = pose[..., 2] + dphi
    x, y, phi = torch.broadcast_tensors(x, y, phi)
    return torch.stack([x, y, phi], dim=-1)


def diff_drive_step_delta(
    center: torch.Tensor, delta: torch.Tensor, wheel_speed: torch.Tensor, dt, wheel_base: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Step a reference pose and poses given as offsets from it, without cancellation.

    Sigma points with alpha = 1e-5 sit about 1e-5 standard deviations from their mean; storing
    them as absolute poses (x ~ 45 cm) would lose most of their significant digits. This
    steps ``center`` and ``center + delta`` by the same wheel speeds and returns the new
    centre and the new offsets, computing ``F(c + d) - F(c)`` from differences of sines
    (``cos(a + e) - cos(a) = -2 sin(a + e/2) sin(e/2)``) so offsets keep full relative
    precision. All poses of one batch element share the wheel speeds, so the heading offset
    is unchanged by a step.

    Args:
        center: (..., 3) reference poses  # [unit, unit, rad]
        delta: (..., P, 3) offsets of P poses from their reference
        wheel_speed: (..., 2) ``(v_left, v_right)`` per reference pose  # [unit/s]
        dt: step length  # [s]
        wheel_base: W  # [unit]

    Returns:
        ``(center', delta')``: (..., 3) and (..., P, 3) with
        ``center' + delta' == diff_drive_step(center + delta, ...)`` up to round-off in
        ``center'`` only.
    """
    wb = _check_wheel_base(wheel_base)
    dt_t = _as_dt(dt, center)
    chord, mid, dphi = _step_increment(center[..., 2], wheel_speed, dt_t, wb)  # (...)
    new_center = torch.stack(
        torch.broadcast_tensors(
            center[..., 0] + chord * torch.cos(mid),
            center[..., 1] + chord * torch.sin(mid),
            center[..., 2] + dphi,
        ),
        dim=-1,
    )
    e = delta[..., 2]  # (..., P) heading offsets
    mid_p = mid.unsqueeze(-1) + 0.5 * e  # (..., P)
    two_sin = 2.0 * torch.sin(0.5 * e)  # (..., P)
    chord_p = chord.unsqueeze(-1)
    dx = delta[..., 0] - chord_p * torch.sin(mid_p) * two_sin
    dy = delta[..., 1] + chord_p * torch.cos(mid_p) * two_sin
    dx, dy, e = torch.broadcast_tensors(dx, dy, e)
    return new_center, torch.stack([dx, dy, e], dim=-1)


def step_increments(
    wheel_speed: torch.Tensor, dt: torch.Tensor, wheel_base: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What each step adds to a pose, independent of the pose: ``(chord, half, dphi)``.

    A step from heading phi moves the position by ``chord * (cos(phi + half), sin(phi + half))``
    and the heading by ``dphi`` (module docstring). No checks: see :func:`diff_drive_step`.

    Args:
        wheel_speed: (..., K, 2) ``(v_left, v_right)``  # [unit/s]
        dt: (..., K) or broadcastable step lengths  # [s]
        wheel_base: W  # [unit]
    Returns:
        (..., K) each: signed chord length [unit], half the heading change [rad], heading change [rad]
    """
    chord, mid, dphi = _step_increment(torch.zeros((), dtype=wheel_speed.dtype, device=wheel_speed.device),
                                       wheel_speed, dt, float(wheel_base))
    return chord, mid, dphi


def _interleaved_cumsum(first: torch.Tensor, a: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """(..., K+1) running sums ``s_0 = first``, ``s_{k+1} = (s_k + a_k) + b_k``, in that order.

    torch.cumsum on the CPU adds its terms one after the other, so summing the sequence
    ``first, a_0, b_0, a_1, b_1, ...`` and keeping every second entry rounds exactly as a loop
    over steps that adds a step's increment and then its noise.
    """
    if b is None:
        return torch.cumsum(torch.cat([first.unsqueeze(-1), a], dim=-1), dim=-1)
    terms = torch.stack([a, b], dim=-1).flatten(-2)  # (..., 2K): a_0, b_0, a_1, b_1, ...
    return torch.cumsum(torch.cat([first.unsqueeze(-1), terms], dim=-1), dim=-1)[..., ::2]


def _reverse_running_sums(last: torch.Tensor, a: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """(..., K+1) sums from the end: ``s_K = last``, ``s_k = (s_{k+1} + a_k) + b_k``."""
    return _interleaved_cumsum(last, a.flip(-1), None if b is None else b.flip(-1)).flip(-1)


class _IntegrateSteps(torch.autograd.Function):
    """:func:`integrate_steps` with the gradient in pose0 and the noise only (constant increments).

    The backward pass is the rollout's adjoint as reverse running sums: with G_k the gradient
    of the loss in pose k (all its uses), the position parts are G^x_k = g^x_k + G^x_{k+1}
    (g the loss's own gradient in pose k) and the heading's
    G^phi_k = (G^phi_{k+1} + g^phi_k) + chord_k (-sin(mid_k) G^x_{k+1} + cos(mid_k) G^y_{k+1}).
    The terms are added in the order autograd adds them through a loop of
    :func:`diff_drive_step` calls, so the gradient is that loop's to the last bit as well.
    """

    @staticmethod
    def forward(ctx, pose0, noise, chord, half, dphi):  # noqa: D102
        nx, ny, nphi = noise[..., 0], noise[..., 1], noise[..., 2]
        phi = _interleaved_cumsum(pose0[..., 2], dphi, nphi)
        mid = phi[..., :-1] + half
        x = _interleaved_cumsum(pose0[..., 0], chord * torch.cos(mid), nx)
        y = _interleaved_cumsum(pose0[..., 1], chord * torch.sin(mid), ny)
        ctx.save_for_backward(chord, mid)
        return torch.stack([x, y, phi], dim=-1)

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        chord, mid = ctx.saved_tensors
        g = grad
        gx = _reverse_running_sums(g[..., -1, 0], g[..., :-1, 0], None)  # (..., K+1)
        gy = _reverse_running_sums(g[..., -1, 1], g[..., :-1, 1], None)
        g_mid = (gx[..., 1:] * chord) * (-torch.sin(mid)) + (gy[..., 1:] * chord) * torch.cos(mid)
        gphi = _reverse_running_sums(g[..., -1, 2], g[..., :-1, 2], g_mid)
        total = torch.stack([gx, gy, gphi], dim=-1)  # (..., K+1, 3) gradient in each pose
        return total[..., 0, :], total[..., 1:, :], None, None, None


def integrate_steps(
    pose0: torch.Tensor,
    chord: torch.Tensor,
    half: torch.Tensor,
    dphi: torch.Tensor,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """All poses of a rollout at once, from the steps' increments (eq 79, no loop over steps).

    The heading is a running sum of the heading changes (and noise); each position increment
    ``chord_k (cos, sin)(phi_k + half_k)`` then depends only on the heading before step k, so
    the positions are running sums too. The sums are taken in the order of
    :func:`diff_drive_step` followed by ``+ noise``: step by step, the result is the same to
    the last bit up to the rounding of cos and sin on vectors.

    Args:
        pose0: (..., 3) start poses  # [unit, unit, rad]
        chord, half, dphi: (..., K) from :func:`step_increments`, broadcast against ``pose0``
        noise: optional (..., K, 3) additive noise added after each step
    Returns:
        (..., K+1, 3) poses 0..K (headings not wrapped); differentiable in every input. With
        noise and constant increments (the alignment's case) the gradient in ``pose0`` and
        ``noise`` is computed by reverse running sums, bit for bit a step-by-step rollout's.
    """
    batch = torch.broadcast_shapes(pose0.shape[:-1], chord.shape[:-1])
    K = chord.shape[-1]
    pose0 = pose0.expand(*batch, 3)
    chord, half, dphi = (t.expand(*batch, K) for t in (chord, half, dphi))
    nx = ny = nphi = None
    if noise is not None:
        noise = noise.expand(*batch, K, 3)
        if not (chord.requires_grad or half.requires_grad or dphi.requires_grad):
            return _IntegrateSteps.apply(pose0, noise, chord, half, dphi)
        nx, ny, nphi = noise[..., 0], noise[..., 1], noise[..., 2]
    phi = _interleaved_cumsum(pose0[..., 2], dphi, nphi)  # (..., K+1)
    mid = phi[..., :-1] + half
    x = _interleaved_cumsum(pose0[..., 0], chord * torch.cos(mid), nx)
    y = _interleaved_cumsum(pose0[..., 1], chord * torch.sin(mid), ny)
    return torch.stack([x, y, phi], dim=-1)


def rollout(
    pose0: torch.Tensor,
    controls: torch.Tensor,
    dt,
    wheel_base: float,
    *,
    process_noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Drive a batch of start poses through a whole control sequence (eq 79).

    Args:
        pose0: (..., 3) start poses  # [unit, unit, rad]
        controls: (K, 2) or (..., K, 2) wheel speeds ``(v_left, v_right)``, control k held
            from pose k to pose k+1  # [unit/s]
        dt: a positive float or a (K,) tensor of step lengths  # [s]
        wheel_base: W  # [unit]
        process_noise: optional (..., K, 3) additive noise W_k of eq 79 (draw it from
            N(0, R) yourself), added after step k; None for the noise-free model.

    Returns:
        (..., K+1, 3) poses 0..K, pose 0 being ``pose0``.

    Raises:
        ValueError: on wrong shapes, non-finite controls, or bad ``dt`` / ``wheel_base``.
    """
    pose0 = torch.as_tensor(pose0)
    controls = torch.as_tensor(controls, dtype=pose0.dtype, device=pose0.device)
    if pose0.ndim < 1 or pose0.shape[-1] != 3:
        raise ValueError(f"pose0 must have shape (..., 3), got {tuple(pose0.shape)}")
    if controls.ndim < 2 or controls.shape[-1] != 2:
        raise ValueError(
            f"controls must have shape (K, 2) or (..., K, 2) = (v_left, v_right), got {tuple(controls.shape)}"
        )
    if not bool(torch.all(torch.isfinite(controls))):
        raise ValueError("controls must be finite")
    n_steps = controls.shape[-2]
    _check_wheel_base(wheel_base)
    dt_t = _as_dt(dt, pose0)
    if dt_t.ndim > 0 and dt_t.shape != (n_steps,):
        raise ValueError(f"dt must be a float or a ({n_steps},) tensor, got shape {tuple(dt_t.shape)}")
    if process_noise is not None:
        process_noise = torch.as_tensor(process_noise, dtype=pose0.dtype, device=pose0.device)
        if process_noise.ndim < 2 or process_noise.shape[-2:] != (n_steps, 3):
            raise ValueError(
                f"process_noise must have shape (..., {n_steps}, 3), got {tuple(process_noise.shape)}"
            )
    chord, half, dphi = step_increments(controls, dt_t, wheel_base)  # (..., K)
    batch = torch.broadcast_shapes(pose0.shape[:-1], chord.shape[:-1],
                                   () if process_noise is None else process_noise.shape[:-2])
    chord, half, dphi = (t.expand(*batch, n_steps) for t in (chord, half, dphi))
    return integrate_steps(pose0.expand(*batch, 3), chord, half, dphi, process_noise)
