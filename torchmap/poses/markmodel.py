"""What a mark detection says about the pose: the observation ``z`` and its noise ``Q``.

The smoother (:mod:`torchmap.poses.smoother`) anchors each loop at a mark on the floor through
the observation of eq 80, ``Z = P + mark_offset + V`` with ``V ~ N(0, Q)``. The paper reads
the nominal mark pose as ``Z`` and takes ``Q = 8e-6 I`` (0.003 cm standard deviation). A
real detection is not that good, for two reasons this module models.

Detection lag. The reflectance sensors are polled once per sample (every ``dt`` seconds) and
the mark flag is set at the first sample *after* the sensors crossed the mark line. Between
the crossing and that sample the robot drives on at speed ``v``, so the detected pose lies
past the mark by a lag ``s ~ U[0, v dt]`` along the heading (the crossing time is uniform
within the sample period when nothing else is synchronised to it):

    E[s] = v dt / 2,        Var[s] = (v dt)^2 / 12.

At the paper's 12 cm/s and 20 Hz that is a bias of 0.3 cm and a standard deviation of
0.17 cm, sixty times the paper's 0.003 cm.

Line follower. Across the track and in heading the robot is where its line follower holds
it, with standard deviations ``cross_sd`` and ``heading_sd`` at the mark (configured; the
defaults in :class:`torchmap.config.PoseConfig` were measured on the simulator's follower).

Together, in the track frame at the mark (along the heading ``phi``, across it, heading),
the observation of a detection is

    z = mark + (E[s] cos phi, E[s] sin phi, 0),
    Q = Rot(phi) diag(Var[s], cross_sd^2, heading_sd^2) Rot(phi)^T    (xy block rotated),

``mark`` being the nominal mark observation ``(x, y, phi)`` (the paper's (45, 25, -pi)).
Where the follower's state at the detection is known better than by two spreads (an offset
it repeats at every detection, a correlation of its cross-track and heading errors, both
estimated from its commands by :mod:`torchmap.poses.follower`), :func:`mark_observation` takes it
as ``state_mean = (e, psi)`` and ``state_cov`` (2, 2) instead: ``z`` moves by ``e`` across the
track and ``psi`` in heading, and the (cross, heading) block of ``Q`` is ``state_cov``.
``z`` is the expected observation: the smoother's ``P = z - mark_offset - V`` then has the
mean and covariance of the true pose at detection. (With ``offset_frame = "body"`` the
observation is the sensors' point, not the wheel axis: give the cross-track spread of that
point, which includes ``head_offset * heading error``.)

A placed start. The robot can also start a run put down on the mark by hand (the simulator
does: sample 0 is flagged with the sensors exactly on the line). There is no lag then;
:func:`placed_observation` gives ``z = mark`` and ``Q = diag(cross_sd^2, cross_sd^2,
heading_sd^2)``: placed as well as the follower holds the line.

``mark_model = "fixed"`` keeps the paper: ``z = mark``, ``Q = mark_noise`` at both ends.

Units: the run's length unit (cm in the paper), seconds, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "MARK_MODELS",
    "MarkObservations",
    "detection_lag_moments",
    "detection_speed",
    "loop_mark_observations",
    "mark_observation",
    "placed_observation",
]

MARK_MODELS = ("detection", "fixed")


@dataclass(frozen=True)
class MarkObservations:
    """The two mark observations of one loop, ready for :func:`torchmap.poses.smoother.smooth_loop`.

    Attributes:
        z_start: (3,) observation at pose 0  # [unit, unit, rad]
        start_noise: (3, 3) its covariance (the smoother's ``start_noise``)
        z_end: (3,) observation at pose K
        end_noise: (3, 3) its covariance (the smoother's ``mark_noise``)
    """

    z_start: torch.Tensor
    start_noise: torch.Tensor
    z_end: torch.Tensor
    end_noise: torch.Tensor


def _mark3(mark) -> torch.Tensor:
    m = torch.as_tensor(mark, dtype=torch.float64)
    if m.shape != (3,) or not bool(torch.all(torch.isfinite(m))):
        raise ValueError(f"mark must be three finite numbers (x, y, phi), got {mark!r}")
    return m


def _sd(value, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a finite standard deviation >= 0, got {value!r}")
    return v


def detection_lag_moments(speed: float, dt: float) -> tuple[float, float]:
    """Mean and variance of the detection lag ``s ~ U[0, v dt]`` along the heading.

    Args:
        speed: forward speed ``v`` at the detection step (negative: driving backwards, the
            lag is then behind the heading)  # [unit/s]
        dt: the sample period of the mark sensor  # [s]

    Returns:
        ``(mean, variance)`` = ``(v dt / 2, (v dt)^2 / 12)``  # [unit], [unit^2]

    Raises:
        ValueError: a non-finite speed or a dt that is not positive and finite.
    """
    v, d = float(speed), float(dt)
    if not math.isfinite(v):
        raise ValueError(f"speed must be finite, got {speed!r}")
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"dt must be positive and finite (seconds), got {dt!r}")
    step = v * d
    return 0.5 * step, step * step / 12.0


def _state(cross_sd, heading_sd, state_mean, state_cov) -> tuple[torch.Tensor, torch.Tensor]:
    """(2,) mean and (2, 2) covariance of (cross-track, heading) at a detection."""
    if state_cov is None:
        if cross_sd is None or heading_sd is None:
            raise ValueError("give cross_sd and heading_sd, or state_cov")
        cs, hs = _sd(cross_sd, "cross_sd"), _sd(heading_sd, "heading_sd")
        cov = torch.diag(torch.tensor([cs * cs, hs * hs], dtype=torch.float64))
    else:
        cov = torch.as_tensor(state_cov, dtype=torch.float64)
        if cov.shape != (2, 2) or not bool(torch.all(torch.isfinite(cov))):
            raise ValueError(f"state_cov must be a finite (2, 2) covariance, got shape {tuple(cov.shape)}")
        cov = 0.5 * (cov + cov.T)
        if bool(torch.linalg.eigvalsh(cov)[0] < -1e-12 * max(1.0, float(cov.abs().max()))):
            raise ValueError("state_cov must be positive semi-definite")
    mean = torch.zeros(2, dtype=torch.float64) if state_mean is None else torch.as_tensor(state_mean, dtype=torch.float64)
    if mean.shape != (2,) or not bool(torch.all(torch.isfinite(mean))):
        raise ValueError(f"state_mean must be two finite numbers (cross-track, heading), got {state_mean!r}")
    return mean, cov


def _track_frame_obs(m: torch.Tensor, along: float, var_along: float, mean: torch.Tensor, cov: torch.Tensor):
    """z and Q from the along-track lag and the (cross, heading) state, rotated to the world frame."""
    phi = float(m[2])
    c, s = math.cos(phi), math.sin(phi)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    local = torch.zeros(3, 3, dtype=torch.float64)
    local[0, 0] = var_along
    local[1:, 1:] = cov
    q = rot @ local @ rot.T
    z = m + rot @ torch.stack([torch.tensor(along, dtype=torch.float64), mean[0], mean[1]])
    return z, 0.5 * (q + q.T)


def mark_observation(
    mark, speed: float, dt: float, *, cross_sd: float | None = None, heading_sd: float | None = None, state_mean=None,
    state_cov=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The expected observation of a mark detection and its covariance (module docstring).

    Args:
        mark: (3,) nominal mark observation ``(x, y, phi)``, phi the driving direction
            there (paper: (45, 25, -pi))  # [unit, unit, rad]
        speed: forward speed ``(v_left + v_right) / 2`` at the detection step  # [unit/s]
        dt: sample period of the mark sensor  # [s]
        cross_sd: standard deviation across the track at the mark (needed unless
            ``state_cov`` is given)  # [unit]
        heading_sd: standard deviation of the heading at the mark (likewise)  # [rad]
        state_mean: optional (2,) mean (cross-track, heading) error at the detection, left of
            the driving direction positive  # [unit, rad]; None = (0, 0)
        state_cov: optional (2, 2) covariance of that error, in place of
            ``diag(cross_sd^2, heading_sd^2)``

    Returns:
        ``(z (3,), Q (3, 3))`` float64: ``z = mark + E[s] (cos phi, sin phi, 0)`` (+ the state
        mean across the track and in heading), ``Q`` the lag variance along the heading and
        the state covariance across it and in heading, in the world frame.

    Raises:
        ValueError: bad mark, speed, dt, standard deviations or state.
    """
    m = _mark3(mark)
    mean, var = detection_lag_moments(speed, dt)
    smean, scov = _state(cross_sd, heading_sd, state_mean, state_cov)
    return _track_frame_obs(m, mean, var, smean, scov)


def placed_observation(mark, *, cross_sd: float, heading_sd: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The observation of a robot put down on the mark: no lag, ``cross_sd`` in x and y.

    Args:
        mark: (3,) nominal mark observation  # [unit, unit, rad]
        cross_sd: placement standard deviation in each position axis  # [unit]
        heading_sd: placement standard deviation of the heading  # [rad]

    Returns:
        ``(z (3,), Q (3, 3))`` = ``(mark, diag(cross_sd^2, cross_sd^2, heading_sd^2))``.
    """
    m = _mark3(mark)
    cs, hs = _sd(cross_sd, "cross_sd"), _sd(heading_sd, "heading_sd")
    return m.clone(), torch.diag(torch.tensor([cs * cs, cs * cs, hs * hs], dtype=torch.float64))


def detection_speed(controls, dt, *, end: bool) -> tuple[float, float]:
    """Forward speed and sample period at a loop's start or end detection.

    The end detection (pose K) came after step K-1, driven at ``controls[K-1]``. The step
    before the start detection belongs to the previous loop, so the start uses the speed
    commanded at the mark sample itself, ``controls[0]`` (a line follower arriving on a
    straight keeps its speed across the mark). The period is the step's duration, capped
    at the loop's median step: a sample lost in transmission lengthens ``dt`` but not the
    sensor's polling period.

    Args:
        controls: (K, 2) commanded wheel speeds ``(v_left, v_right)``  # [unit/s]
        dt: (K,) step durations  # [s]
        end: True for the end detection, False for the start

    Returns:
        ``(speed, period)``  # [unit/s], [s]
    """
    u = np.asarray(controls, dtype=np.float64)
    d = np.asarray(dt, dtype=np.float64).reshape(-1)
    if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] == 0:
        raise ValueError(f"controls must have shape (K, 2) with K >= 1, got {u.shape}")
    if d.shape[0] == 1 and u.shape[0] > 1:
        d = np.full(u.shape[0], d[0])
    if d.shape != (u.shape[0],):
        raise ValueError(f"dt must have shape ({u.shape[0]},), got {d.shape}")
    k = u.shape[0] - 1 if end else 0
    return float(0.5 * (u[k, 0] + u[k, 1])), float(min(d[k], np.median(d)))


def loop_mark_observations(
    mark,
    controls,
    dt,
    *,
    model: str,
    mark_noise,
    cross_sd: float,
    heading_sd: float,
    placed_start: bool = False,
    start_state=None,
    end_state=None,
) -> MarkObservations:
    """The start and end observations of one loop under a mark model.

    Args:
        mark: (3,) nominal mark observation  # [unit, unit, rad]
        controls: (K, 2) the loop's commanded wheel speeds  # [unit/s]
        dt: (K,) the loop's step durations  # [s]
        model: ``"detection"`` (lag + line follower, this module) or ``"fixed"`` (the paper:
            ``z = mark`` and ``Q = mark_noise`` at both ends)
        mark_noise: (3, 3) the fixed model's Q
        cross_sd: line follower's cross-track standard deviation at the mark  # [unit]
        heading_sd: its heading standard deviation at the mark  # [rad]
        placed_start: the loop starts with the robot put down on the mark (detection model
            only: :func:`placed_observation` at the start)
        start_state, end_state: optional ``(state_mean (2,), state_cov (2, 2))`` of the
            (cross-track, heading) error at that detection (:func:`mark_observation`), in
            place of ``cross_sd`` and ``heading_sd``; a placed start ignores ``start_state``

    Returns:
        :class:`MarkObservations`.

    Raises:
        ValueError: an unknown model or bad inputs.
    """
    if model not in MARK_MODELS:
        raise ValueError(f"mark model must be one of {MARK_MODELS}, got {model!r}")
    m = _mark3(mark)
    if model == "fixed":
        q = torch.as_tensor(mark_noise, dtype=torch.float64)
        if q.shape != (3, 3):
            raise ValueError(f"mark_noise must have shape (3, 3), got {tuple(q.shape)}")
        return MarkObservations(z_start=m.clone(), start_noise=q, z_end=m.clone(), end_noise=q)

    def state_kw(state):
        if state is None:
            return {"cross_sd": cross_sd, "heading_sd": heading_sd}
        return {"state_mean": state[0], "state_cov": state[1]}

    v1, p1 = detection_speed(controls, dt, end=True)
    z1, q1 = mark_observation(m, v1, p1, **state_kw(end_state))
    if placed_start:
        z0, q0 = placed_observation(m, cross_sd=cross_sd, heading_sd=heading_sd)
    else:
        v0, p0 = detection_speed(controls, dt, end=False)
        z0, q0 = mark_observation(m, v0, p0, **state_kw(start_state))
    return MarkObservations(z_start=z0, start_noise=q0, z_end=z1, end_noise=q1)
