"""``simulate``: the paper's experiment (Section 6), producing exactly what the robot sends.

Time line of one run, sample k at ``t_k = k dt``:

1. the IR sensors read at the true pose ``P_k`` (against the objects present in the sample's
   loop);
2. the controller computes the wheel speeds from ``P_k`` (line following on the true pose),
   rounds them to the wire's resolution (``1 / vscale``: whole mm/s for a cm run) and
   commands those, ``u_k``; they are held until ``t_{k+1}``;
3. the robot moves: ``P_{k+1} = F(P_k, u_k) + w_k``, F the motion model of eqs 76-78
   (``torchmap.poses.motion.diff_drive_step``, evaluated in scalar form), ``w_k ~ N(0, R)`` (eq 79);
4. sample k+1 has the mark flag when the head (``head_offset`` ahead of the centre, where the
   reflectance sensors are) crossed the mark line between ``P_k`` and ``P_{k+1}``.

The robot starts on the mark: its head at the mark, heading along the track there (-pi in the
paper), so sample 0 has the mark flag. The run ends at the sample where the mark is
detected for the ``loops``-th time; there are ``loops + 1`` flagged samples and the robot is
told to stop (wheel speeds 0) at the last one. Nothing is snapped back: the true poses keep
their drift and the controller re-aligns the robot with the line.

Exact replay: the samples are on the TM1 wire grid (docs/telemetry.md), so that
``decode_bytes(encode_samples(run.samples))`` gives back identical arrays. Timestamps are whole
milliseconds built as ``(k * dt_ms) / 1000`` (``k * dt`` is off that grid for some k); the
commanded speeds are rounded before the true motion uses them (the robot executes exactly
what it sends, as the real 3pi executes the integer speeds the mbed sends it); the IR values
are ``read_u16`` integers (uint16).

World changes: loop t covers the samples from its start mark to the next mark. The objects
take loop t's state when loop t starts, so a mark sample shared by loops t-1 and t reads the
world of loop t (the last sample of the run reads the world of loop T-1).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from torchmap.model.grid import Grid
from torchmap.sensing.irsensor import SharpIR
from torchmap.readers.samples import RobotSamples
from torchmap.sim.params import SimSettings
from torchmap.sim.robot import PurePursuit, ir_adc
from torchmap.sim.world import World

__all__ = ["SimParams", "SimTruth", "SimRun", "simulate"]


@dataclass(frozen=True)
class SimParams(SimSettings):
    """Every parameter of a simulated run, with its default (paper value or ours).

    Attributes:
        loops: number of complete loops T (paper: 100)
        seed: seed of the numpy Generator that draws all noise
        dt: sample (and control) period  # [s], a whole number of milliseconds (the wire's
            time resolution); ours: 0.05 s = 20 Hz, which the XBee link carries
        speed: forward speed of the line follower  # [cm/s]; ours: 12 cm/s (a slow 3pi)
        lookahead: pure-pursuit look-ahead  # [cm]; ours: 5 cm, about the head offset
        max_wheel_speed: commanded wheel speed limit  # [cm/s]; ours
        wheel_base: W  # [cm]; paper: 8.2
        head_offset: distance from the centre to the reflectance sensors  # [cm]; paper: 4.75
        motion_noise: diagonal of R, process noise per step  # [cm^2, cm^2, rad^2];
            paper: (1e-5, 1e-5, 5e-5)
        ir_mounts: (x forward, y left, angle) of each IR sensor in the robot frame
            # [cm, cm, rad]; paper: angles +-30 degrees; ours: both at the robot's centre
            (as ``beam.ScanLayout.ir_pair()``)
        ir_noise_volts: electrical noise std of the IR voltage  # [V]; ours
        ir_noise_rel: optical noise std as a fraction of the distance; ours
        ir_far_distance: what a ray with no object closer reads as  # [cm]; ours
        ir_coef, ir_power: Sharp calibration ``d = coef V^power``  # [cm]; public fit
        adc_vref: ADC reference  # [V]; mbed LPC1768: 3.3
        max_loop_factor: abort when a loop takes more than this many times the track length
        vscale: commanded wheel speeds are rounded to multiples of ``1 / vscale``  # [unit/s];
            the TM1 wire's integers per unit/s, 10 = whole mm/s for a cm run
    """

    # the fields and their defaults: SimSettings (torchmap.sim.params)

    def __post_init__(self) -> None:
        if isinstance(self.loops, bool) or not isinstance(self.loops, int) or self.loops < 1:
            raise ValueError(f"loops must be a positive integer, got {self.loops!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        for name in ("dt", "speed", "lookahead", "max_wheel_speed", "wheel_base", "ir_far_distance",
                     "ir_coef", "adc_vref", "max_loop_factor"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be a positive number, got {val!r}")
        for name in ("head_offset", "ir_noise_volts", "ir_noise_rel"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {val!r}")
        if abs(self.dt * 1000.0 - round(self.dt * 1000.0)) > 1e-9:
            raise ValueError(f"dt must be a whole number of milliseconds (the wire's time resolution), got {self.dt!r}")
        if isinstance(self.vscale, bool) or not isinstance(self.vscale, int) or self.vscale < 1:
            raise ValueError(f"vscale must be a positive integer (wire units per unit/s), got {self.vscale!r}")
        if not (self.ir_power < 0):
            raise ValueError(f"ir_power must be negative, got {self.ir_power!r}")
        r = np.asarray(self.motion_noise, dtype=np.float64)
        if r.shape != (3,) or not np.all(np.isfinite(r)) or np.any(r < 0):
            raise ValueError(f"motion_noise must be the diagonal of R, three variances >= 0, got {self.motion_noise!r}")
        m = np.asarray(self.ir_mounts, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 1 or not np.all(np.isfinite(m)):
            raise ValueError(f"ir_mounts must be a list of (x, y, angle) triples, got {self.ir_mounts!r}")
        if self.max_wheel_speed < self.speed:
            raise ValueError(f"max_wheel_speed ({self.max_wheel_speed}) must be >= speed ({self.speed})")


def _quantize_speed(v: float, vscale: int) -> float:
    """Scalar :func:`torchmap.readers.telemetry.quantize_wheel_speed`: ``round_half_even(v * vscale) / vscale``.

    Python's ``round`` rounds half to even like ``numpy.round``, and an integer divided by
    ``vscale`` is one correctly rounded division either way, so both give the same float
    (``tests/test_sim_stream.py`` checks it on every command of a run).
    """
    return round(v * vscale) / vscale


@dataclass
class SimTruth:
    """What really happened; never given to the estimator.

    Attributes:
        world: the simulated world
        poses: (N, 3) true pose (x, y, phi) at each sample  # [cm, cm, rad]; phi is
            continuous (not wrapped): it falls by 2 pi per clockwise loop
        loop_index: (N,) int64 loop whose world each sample's readings saw (see module doc)
        mark_index: (T+1,) int64 indices of the samples with the mark flag
        presence: (T, n_objects) bool, object k present in loop t
        ranges: (N, S) true distance from each IR sensor to the first object, inf for none  # [cm]
        hit_object: (N, S) int64 id of the object each IR ray hit, -1 for none
        volts: (N, S) noisy voltages the ADC digitised  # [V]
    """

    world: World
    poses: np.ndarray
    loop_index: np.ndarray
    mark_index: np.ndarray
    presence: np.ndarray
    ranges: np.ndarray
    hit_object: np.ndarray
    volts: np.ndarray

    @property
    def n_loops(self) -> int:
        return int(self.presence.shape[0])

    def labels(self, grid: Grid) -> torch.Tensor:
        """(H, W) int64 truth class per cell: 0 free, 1 occupied, 2 low dynamic, 3 high dynamic.

        A cell belongs to an object when its centre is inside it; where objects overlap the most
        dynamic class wins.
        """
        return self.world.labels(grid)

    def occupancy(self, grid: Grid) -> torch.Tensor:
        """(T, H, W) bool: the cell's centre is inside an object present in loop t."""
        return self.world.occupancy(grid, self.n_loops)


@dataclass
class SimRun:
    """A simulated run: the robot's telemetry and, kept apart, the truth.

    Attributes:
        samples: what the robot sends (the estimator's only input)
        truth: what really happened
        params: the parameters of the run
    """

    samples: RobotSamples
    truth: SimTruth
    params: SimParams


def _diff_drive_scalar(x: float, y: float, phi: float, vl: float, vr: float, dt: float,
                       wheel_base: float) -> tuple[float, float, float]:
    """Scalar form of :func:`torchmap.poses.motion.diff_drive_step` (eqs 76-78, division-free).

    Same formula, in Python floats: one torch call per step costs ~60 us, which is most of a
    100-loop run. ``tests/test_sim.py`` checks that the true poses replay exactly through
    ``torchmap.poses.motion`` and that their one-step residuals against it have covariance R.
    """
    dphi = (vr - vl) * dt / wheel_base
    half = 0.5 * dphi
    sinc = math.sin(half) / half if half != 0.0 else 1.0
    chord = 0.5 * (vl + vr) * dt * sinc
    return x + chord * math.cos(phi + half), y + chord * math.sin(phi + half), phi + dphi


def simulate(world: World, params: SimParams | None = None, **overrides) -> SimRun:
    """Simulate the paper's experiment on ``world``.

    Args:
        world: objects, track and mark
        params: all parameters (default ``SimParams()``)
        **overrides: any :class:`SimParams` field, e.g. ``loops=5, seed=3, dt=0.02``

    Returns:
        SimRun with ``samples`` (N samples, ``loops + 1`` of them flagged) and ``truth``.

    Raises:
        ValueError: on an unknown or bad parameter (named).
        RuntimeError: if the robot fails to reach the mark (e.g. it lost the track).
    """
    names = {f.name for f in fields(SimParams)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown simulate parameter {unknown[0]!r} (known: {', '.join(sorted(names))})")
    p = SimParams(**{**(asdict(params) if params is not None else {}), **overrides})
    rng = np.random.default_rng(p.seed)
    track = world.track

    # --- trajectory: a loop over time steps; everything per step is a few scalars ---------
    controller = PurePursuit(track, speed=p.speed, lookahead=p.lookahead, wheel_base=p.wheel_base,
                             max_wheel_speed=p.max_wheel_speed)
    heading0 = track.mark_heading
    head0 = track.mark
    x, y, phi = (float(head0[0]) - p.head_offset * math.cos(heading0),
                 float(head0[1]) - p.head_offset * math.sin(heading0), heading0)
    controller.reset(0)
    r_std = np.sqrt(np.asarray(p.motion_noise, dtype=np.float64))
    steps_per_loop = track.length / (p.speed * p.dt)
    max_steps = int(math.ceil(p.max_loop_factor * steps_per_loop * p.loops)) + 10
    block = 4096  # process noise drawn in blocks: same stream for a seed, fewer calls
    noise: list = []
    mx, my = float(track.mark[0]), float(track.mark[1])
    tx, ty = float(track.mark_tangent[0]), float(track.mark_tangent[1])

    poses, commands, marks = [(x, y, phi)], [], [0]
    prev_along = 0.0  # head position past the mark line at the last sample
    progress = 0.0  # arc length driven since the last mark, to ignore a mark not a loop away
    last_index = 0
    k = 0
    while len(marks) < p.loops + 1:
        if k >= max_steps:
            raise RuntimeError(
                f"the robot did not complete {p.loops} loops in {max_steps} steps "
                f"({len(marks) - 1} done): it lost the track or speed/dt do not fit"
            )
        if k % block == 0:
            noise = (rng.standard_normal((block, 3)) * r_std).tolist()  # w_k ~ N(0, diag R)
        vl, vr = controller.command((x, y, phi))
        # The robot executes what it sends: the wire's integer speeds, not the controller's floats.
        vl, vr = _quantize_speed(vl, p.vscale), _quantize_speed(vr, p.vscale)
        progress += ((controller.index - last_index) % track.n_points) * track.spacing
        last_index = controller.index
        commands.append((vl, vr))
        w = noise[k % block]
        x, y, phi = _diff_drive_scalar(x, y, phi, vl, vr, p.dt, p.wheel_base)
        x, y, phi = x + w[0], y + w[1], phi + w[2]
        poses.append((x, y, phi))
        k += 1
        # Head (reflectance sensors) relative to the mark line.
        hx, hy = x + p.head_offset * math.cos(phi) - mx, y + p.head_offset * math.sin(phi) - my
        along, across = hx * tx + hy * ty, -hx * ty + hy * tx
        if prev_along < 0.0 <= along and abs(across) <= track.mark_half_width and progress > 0.5 * track.length:
            marks.append(k)
            progress = 0.0
        prev_along = along
    commands.append((0.0, 0.0))  # the robot stops at the last mark
    poses = np.asarray(poses)  # (N, 3)
    wheel = np.asarray(commands)  # (N, 2)
    n = poses.shape[0]
    mark_index = np.asarray(marks, dtype=np.int64)
    mark = np.zeros(n, dtype=bool)
    mark[mark_index] = True

    # --- truth of the world per sample ------------------------------------------------------
    loop_index = np.minimum(np.cumsum(mark) - 1, p.loops - 1).astype(np.int64)  # (N,)
    presence = world.presence(p.loops)  # (T, K)

    # --- IR: all samples and sensors in one vectorised cast ----------------------------------
    mounts = np.asarray(p.ir_mounts, dtype=np.float64)  # (S, 3)
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])  # (N, 1)
    ox = poses[:, 0:1] + c * mounts[:, 0] - s * mounts[:, 1]  # (N, S)
    oy = poses[:, 1:2] + s * mounts[:, 0] + c * mounts[:, 1]
    ang = poses[:, 2:3] + mounts[:, 2]  # (N, S)
    origins = np.stack([ox, oy], axis=-1).reshape(-1, 2)
    directions = np.stack([np.cos(ang), np.sin(ang)], axis=-1).reshape(-1, 2)
    n_s = mounts.shape[0]
    ray_present = np.repeat(presence[loop_index], n_s, axis=0)  # (N*S, K)
    dist, hit = world.cast(origins, directions, ray_present)
    ranges = dist.reshape(n, n_s)
    ids = np.asarray(world.ids + [-1], dtype=np.int64)
    hit_object = ids[hit].reshape(n, n_s)  # index -1 picks the trailing -1
    sensor = SharpIR(coef=p.ir_coef, power=p.ir_power)
    adc, volts = ir_adc(ranges, rng, sensor=sensor, noise_volts=p.ir_noise_volts, noise_rel=p.ir_noise_rel,
                        far_distance=p.ir_far_distance, vref=p.adc_vref)

    dt_ms = int(round(p.dt * 1000.0))  # whole milliseconds (checked by SimParams)
    rate_hz = 1000 // dt_ms if 1000 % dt_ms == 0 else 1000.0 / dt_ms
    samples = RobotSamples(
        # Integers divided once: every t is exactly what the wire's t_ms decodes to.
        seq=np.arange(n), t=(np.arange(n, dtype=np.int64) * dt_ms) / 1000.0, wheel_speed=wheel,
        ir_adc=adc.astype(np.uint16), mark=mark,
        meta={"source": "torchmap.sim", "world": world.name, "unit": world.unit, "dt": p.dt,
              "n_sensors": n_s, "rate_hz": rate_hz, "vscale": p.vscale},
    )
    truth = SimTruth(world=world, poses=poses, loop_index=loop_index, mark_index=mark_index,
                     presence=presence, ranges=ranges, hit_object=hit_object, volts=volts)
    return SimRun(samples=samples, truth=truth, params=p)
