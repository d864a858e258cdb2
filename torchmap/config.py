"""Every default of a torchmap run in one dataclass tree, TOML loading and ``--set`` overrides.

The tree is flat on purpose (nanoGPT style): one section per stage, each field a plain value
with its unit and its origin ("paper" = a value the paper states, "ours" = a choice of this
project) in a comment. A config file is a TOML file whose tables are these sections; it only
needs the keys it changes. Command-line overrides ``section.key=value`` go on top, the value
written as a TOML literal (``3``, ``0.5``, ``true``, ``"em"``, ``[1, 2]``; a bare word such as
``cuda`` is taken as a string).

Everything is checked before any work: an unknown section or key (in a file or an override)
raises :class:`ConfigError` naming the dotted key and the closest valid one, a value of the
wrong type raises naming the key and the expected type, and :func:`validate` checks the values
(probabilities in (0, 1), positive lengths, ...). The name ``input.source`` and the keys only
one source reads (``input.path``, ...) are the sources' to check (``torchmap.sources.validate``,
called by the CLI and by the pipeline): this module imports no source, no torch and no numpy.

A default that a domain dataclass also has is written once, there, and read here: ``[classify]``
from :class:`torchmap.model.thresholds.ClassThresholds`, ``[sensor]``'s beam model from
:class:`torchmap.sensing.beam_params.BeamParams`, ``[sim]``, ``[robot]``, the Sharp calibration
and ``run.loops`` / ``run.seed`` from :class:`torchmap.sim.params.SimSettings` (torch-free
modules; tests/test_config.py checks every such pair).

Example:
    >>> cfg = load_config(None, ["run.loops=5", "fit.solver=map"])
    >>> cfg.run.loops, cfg.fit.solver
    (5, 'map')
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable

from torchmap.model.thresholds import ClassThresholds as _Thresholds
from torchmap.sensing.beam_params import BeamParams as _Beam
from torchmap.sim.params import IR_ANGLE_DEG as _IR_ANGLE_DEG
from torchmap.sim.params import SimSettings as _Sim

__all__ = [
    "ConfigError",
    "Config",
    "RunConfig",
    "InputConfig",
    "SimConfig",
    "RobotConfig",
    "SensorConfig",
    "PoseConfig",
    "EmissionConfig",
    "AlignConfig",
    "GridConfig",
    "PriorConfig",
    "FitConfig",
    "ClassifyConfig",
    "EvaluateConfig",
    "HeldoutConfig",
    "load_config",
    "apply_overrides",
    "validate",
    "require",
    "config_to_dict",
    "config_to_toml",
    "default_config_path",
]


class ConfigError(ValueError):
    """A config key that does not exist, a value of the wrong type or an invalid value."""


# --------------------------------------------------------------------------------------
# The tree of defaults
# --------------------------------------------------------------------------------------
@dataclass
class RunConfig:
    name: str = "paper"  # run name, used in the report title (ours)
    seed: int = _Sim.seed  # seed of the simulator and of every random choice (ours)
    loops: int = _Sim.loops  # number of loops = time instants T (paper: 100)
    device: str = "cpu"  # "cpu" or "cuda" for the map estimator (ours)
    dtype: str = "float64"  # "float64" or "float32" for the map estimator; poses are always float64 (ours)
    out: str = "runs/paper"  # output directory, relative to the working directory (ours)
    progress: bool = True  # tqdm bars over loops and fit iterations (ours)
    figures: bool = True  # write figures/*.png (ours)
    checkpoint_every: int = 10  # fit iterations between checkpoints for --resume (ours)
    threads: int = 0  # torch CPU threads; 0 = torch's default. 1 is far faster on a loaded machine (ours)


@dataclass
class InputConfig:
    source: str = "sim"  # a name in torchmap.sources.SOURCES: "sim" (simulate the experiment), "telemetry" (a recording), "carmen" (a lidar log), "rosbag" (a ROS 1 / ROS 2 bag) (ours)
    path: str = ""  # recording or log file for source != "sim", relative to the config file (ours)
    unit: str = "cm"  # length unit of poses, ranges and the grid; cm for the paper's experiment (paper)
    # The keys below apply to the lidar sources, "carmen" and "rosbag" (torchmap.readers.carmen).
    # Length of one time window = one step of every cell's chain [s], or "auto": the longest of
    # 120, 90, 60, ... s giving at least 10 steps and a held-out split (torchmap.readers.steps.auto_window);
    # without usable timestamps, "auto" also shortens the scan-count steps (input.step = "auto").
    window: float | str = 120.0  # (ours)
    keep_empty_windows: bool = True  # an empty window stays a step with no observation (ours; see steps.window_indices)
    beam_step: int = 1  # use every beam_step-th beam of a scan (ours: all)
    # The laser's own range_max [m]: readings at it (within range_max.range_max_tolerance) are
    # no-returns, and no-returns are free only out to it. 0 = from the data: a ROS bag's
    # LaserScan range_max, a CARMEN log's pile-up of readings at one top value (range_max.detect_range_max).
    laser_range_max: float = 0.0  # (ours)
    # How a CARMEN log is cut into steps (torchmap.readers.steps.step_indices): "time" (windows of
    # input.window s), "scans" (input.scans_per_step scans each), "passes" (a new step when the
    # robot comes back within input.pass_radius m of a place of the current step after more
    # than input.pass_min_travel m of travel) or "auto" (time when the timestamps are usable,
    # else scans, and the run says why).
    step: str = "auto"  # (ours)
    scans_per_step: int = 40  # (ours: about 120 s at the timed Radish logs' median of 3 s per scan)
    pass_radius: float = 3.0  # [m] (ours)
    pass_min_travel: float = 20.0  # [m] (ours)
    # The keys below apply to source = "rosbag" only (torchmap.readers.rosbag; the steps and grids are
    # those of a CARMEN log, with the keys above: torchmap.sources.lidar).
    scan_topic: str = "/scan"  # the sensor_msgs/LaserScan topic (ours)
    pose_source: str = "tf"  # "tf" (/tf + /tf_static, map frame -> scan frame) or a nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped topic (ours)
    map_frame: str = "map"  # the frame the map is built in (ours: REP 105's name)
    base_frame: str = ""  # the frame a pose topic gives the pose of; "" = Odometry's child_frame_id, or the scan's frame (ours)
    pose_tolerance: float = 0.0  # a scan stamp may lie this far outside the tf / pose messages (nearest one used)  # [s] (ours: tf2's 0)
    min_scan_interval: float = 0.0  # keep a scan only this long after the last kept one; 0 = every scan  # [s] (ours)


@dataclass
class SimConfig:
    # Mapped onto torchmap.sim.SimParams; robot.* and sensor.* supply its geometry and calibration.
    world: str = "worlds/paper.toml"  # world file (objects, track, mark), relative to the config file (ours: a replica of Fig. 4/5)
    dt: float = _Sim.dt  # sample and control period  # [s] (ours; the paper does not give it)
    speed: float = _Sim.speed  # forward speed of the line follower  # [cm/s] (ours)
    lookahead: float = _Sim.lookahead  # pure-pursuit look-ahead  # [cm] (ours)
    max_wheel_speed: float = _Sim.max_wheel_speed  # commanded wheel speed limit  # [cm/s] (ours)
    head_offset: float = _Sim.head_offset  # centre to reflectance sensors, where the mark is detected  # [cm] (paper: the 4.75 of eq 89)
    motion_noise: tuple[float, float, float] = _Sim.motion_noise  # diagonal of the TRUE process noise per step  # [cm^2, cm^2, rad^2] (paper's R)
    ir_noise_volts: float = _Sim.ir_noise_volts  # electrical noise std of the IR voltage  # [V] (ours)
    ir_noise_rel: float = _Sim.ir_noise_rel  # optical noise std as a fraction of the distance (ours)
    ir_far_distance: float = _Sim.ir_far_distance  # what a ray with no object closer reads as  # [cm] (ours)
    max_loop_factor: float = _Sim.max_loop_factor  # abort when a loop takes this many times the track length (ours)


@dataclass
class RobotConfig:
    wheel_base: float = _Sim.wheel_base  # distance W between the wheels  # [cm] (paper)
    diameter: float = 9.5  # robot diameter  # [cm] (paper)
    ir_angle_deg: float = _IR_ANGLE_DEG  # the two IR sensors look at +-this angle off the heading  # [deg] (paper)
    ir_offset: tuple[float, float] = (0.0, 0.0)  # (forward, left) position of both IR sensors on the robot  # [cm] (ours: the centre)


@dataclass
class SensorConfig:
    p_occ_hit: float = _Beam.p_occ_hit  # p(z | occupied) for the hit cell (paper)
    p_free_hit: float = _Beam.p_free_hit  # p(z | free) for the hit cell (paper)
    p_occ_pass: float = _Beam.p_occ_pass  # p(z | occupied) for a cell the beam passes (paper)
    p_free_pass: float = _Beam.p_free_pass  # p(z | free) for a cell the beam passes (paper)
    min_range: float = _Beam.min_range  # smallest valid IR reading  # [cm] (GP2Y0A41SK0F datasheet)
    max_range: float = _Beam.max_range  # readings beyond are free beams of this length  # [cm] (paper)
    sharp_coef: float = _Sim.ir_coef  # distance at 1 V of d = coef * V**power  # [cm] (public datasheet fit)
    sharp_power: float = _Sim.ir_power  # exponent of the power law (public datasheet fit)
    adc_vref: float = _Sim.adc_vref  # mbed LPC1768 ADC reference  # [V] (hardware)
    adc_bits: int = 12  # mbed LPC1768 ADC resolution  # [bit] (hardware)
    # Which cell a hit reading is attributed to: "end" (paper: the cell holding the end point)
    # or "entry" (ours: the cell whose entry along the ray is nearest the reading, the first
    # occupied cell of a forward model; removes the half-cell bias towards the sensor).
    hit_rule: str = "entry"
    # The closing mark sample of a loop is also the first sample of the next loop, read in the
    # next loop's world (sim/run.py): false (ours) uses it in the next loop only; true counts it
    # in both (the project's behaviour before, which lets a loop see the next loop's objects).
    use_closing_sample: bool = False
    # The conservative rule of dynamic-point removal (DUFOMap): a cell the ray leaves less than
    # this far before its reading is not counted as passed (space seen empty only with a margin
    # for pose and range error testifies to change); 0 = off, the default  # [unit] (ours)
    pass_margin: float = 0.0


@dataclass
class EmissionConfig:
    # The observation model (torchmap.model.emission) mapped onto fit_map(emission=..., emission_options=...).
    # "paper": the fixed log-odds of sensor.p_* (eqs 26-31). "learned" (ours): per-step hit and
    # pass counts with hit rates q_occ, q_free learned in the same objective as the chains.
    # "counts_fixed": the same counts model with the rates held at init_q_*. "forward" (ours, the
    # default): the forward beam model below; a source that gives no rays (the lidar logs) is
    # fitted with "learned" instead, and the run says so.
    model: str = "forward"
    init_q_occ: float = 0.5  # starting p(a reading that reaches an occupied cell stops there) (ours)
    init_q_free: float = 0.01  # starting p(... a free cell) (ours)
    prior_occ: tuple[float, float] = (1.0, 1.0)  # Beta (a, b) prior of q_occ; (1, 1) is flat (ours)
    prior_free: tuple[float, float] = (1.0, 1.0)  # Beta (a, b) prior of q_free (ours)
    every: int = 10  # "map" solver: LBFGS iterations between emission updates (ours)
    # "forward" (ours; torchmap.sensing.forward_model): a reading is explained by the cells along its
    # ray (first stopping cell, range noise, junk readings), coupled to the chains by mean field.
    forward_sweeps: int = 2  # mean-field sweeps per fit (per alignment round for the robot) (ours)
    forward_damping: float = 0.5  # weight of a sweep's new messages against the previous ones (ours)
    forward_window: int = 5  # most cells around a reading whose joint states are enumerated (ours)
    forward_reach: float = 3.0  # the window holds the cells within this many sigma of the reading (ours)
    # Where a stopping cell's surface lies (torchmap.sensing.forward_model.SURFACES): "entry" (ours)
    # where the ray enters it, the entry hit rule's model; "chord" anywhere along the ray's chord.
    forward_surface: str = "entry"
    forward_sigma: float = 0.5  # starting range noise sd, learned  # [cells] (ours)
    forward_eps: float = 0.01  # starting share of junk readings, learned (ours)
    forward_pose_scale: float = 1.0  # starting share of the pose covariance's spread a reading carries, learned (ours)
    prior_eps: tuple[float, float] = (1.0, 1.0)  # Beta (a, b) prior of the junk share; (1, 1) is flat (ours)


@dataclass
class AlignConfig:
    # Map-based refinement of every loop's poses (torchmap.poses.align, ours): after a first fit, each
    # loop's trajectory is re-estimated against the map the other loops predict for it, then
    # the evidence is rebuilt at the refined poses and the map refitted (warm-started), once per
    # entry of range_sd: the spread s of a reading about the surface in that round, coarse to
    # fine, so that a first, smeared map still pulls the loops in ([] = off: the paper's poses).
    range_sd: tuple[float, ...] = (1.5, 0.8, 0.5)  # [unit] (ours: from a loop's smoother spread down to the IR noise)
    outlier: float = 0.01  # likelihood floor of a reading far from any predicted surface (ours)
    # Keep each step's correction, averaged over loops, within anchor_sd of 0 (torchmap.poses.align).
    # Off (0) by default: on the ell world 0.02 kept the position error from growing over the
    # rounds (0.72 -> 0.68 -> 0.67 -> 0.71 cm, without: 0.72 -> 0.64 -> 0.69 -> 0.80) but did not
    # win on recall (occupied +0.02, low dynamic -0.05, high dynamic -0.02).
    anchor_sd: float = 0.0  # [unit] (ours)
    # After each round, subtract the loops' mean correction along the loop (torchmap.poses.align.
    # remove_mean_correction): the trajectories and the map can drift together between the marks
    # (paper world: +0.43 cm by the first box after three rounds without it). "mean" (ours) or "none".
    gauge: str = "mean"
    max_iter: int = 100  # LBFGS iterations of the alignment per round (ours)
    fit_max_iter: int = 50  # LBFGS iterations of the map fits between rounds (ours; the last fit uses fit.*)
    # The live command aligns each new loop alone, over the same rounds, with this many LBFGS
    # iterations per round: the three rounds then cost about one batch round (a loop's update
    # within 2 s of CPU). Measured on the paper and static worlds, 34 a round gave the same live
    # map quality as 100 (docs/results.md "Live map").
    live_max_iter: int = 34  # (ours)
    pose_points: str = "mean"  # beam mixture at the refined poses (ours: "mean"; see pose.pose_points)


@dataclass
class PoseConfig:
    motion_noise: tuple[float, float, float] = (1e-5, 1e-5, 5e-5)  # diagonal of R per step  # [cm^2, cm^2, rad^2] (paper)
    mark_noise: tuple[float, float, float] = (8e-6, 8e-6, 8e-6)  # diagonal of Q of the mark observation  # [cm^2, cm^2, rad^2] (paper)
    alpha: float = 1e-5  # sigma-point spread of the smoother (paper)
    beta: float = 2.0  # sigma-point prior knowledge term (paper)
    kappa: float = 0.0  # sigma-point secondary scaling (paper)
    mark: tuple[float, float, float] = (45.0, 25.0, -math.pi)  # pose observed at the mark (x, y, phi)  # [cm, cm, rad] (paper)
    # Simulated runs take the mark (and the heading there) from the world file, so a world
    # with its mark elsewhere is mapped with the right poses; pose.mark and a world-frame
    # pose.mark_offset are then read as stated for pose.mark's heading and rotated to the world's.
    # false: pose.mark is used and must match the world's mark (a mismatch is a config error).
    mark_from_world: bool = True  # (ours)
    # Diagnostic (simulated runs only): map with the simulator's true poses and zero covariance,
    # to measure how much of the map's error the poses cause (variant forward_oracle in
    # docs/results.md "Every world, every piece on and off").
    oracle_poses: bool = False  # (ours)
    mark_offset: tuple[float, float, float] = (-4.75, 0.0, 0.0)  # observation offset of eq 89  # [cm, cm, rad] (paper)
    offset_frame: str = "world"  # mark_offset in the world frame (paper, constant) or "body" (rotated by the heading)
    # Point set of the beam mixture of eq 74/97: "merwe1" (positive-weight sigma points, see
    # docs/design.md "Pose mixture"), "mean" (the mean pose alone) or a sample count. Ours: "mean" -
    # the mixture spreads every hit over the pose spread and lowered free recall on every world.
    pose_points: str = "mean"
    # The mark observation (torchmap.poses.markmodel). "fixed" is the paper: z = pose.mark and
    # Q = pose.mark_noise at both loop ends. "detection" (ours) models how the mark is seen:
    # the flag comes at the first sample after the sensors cross the line, so the pose lies
    # past the mark by U[0, v dt] along the heading (v, dt from the loop's commands and
    # timestamps: bias v dt / 2, variance (v dt)^2 / 12), plus the line follower's spread
    # across the track and in heading below; pose.mark_noise is then unused.
    mark_model: str = "detection"  # "detection" or "fixed" (paper) (ours)
    # Defaults measured on the simulator's line follower: RMS about the nominal mark pose of the
    # wheel-axis centre over 1000 detections (10 seeds x 100 loops, paper world, 12 cm/s, 20 Hz):
    # across 0.0342 cm (sd 0.0322 +- 0.0007 around a mean of -0.011), heading 0.0113 rad (sd
    # 0.0112 +- 0.0003). With offset_frame = "body" give the sensors' spread instead (~0.066 cm).
    mark_cross_sd: float = 0.034  # cross-track sd at the mark  # [cm] (ours, measured in the simulator)
    mark_heading_sd: float = 0.0113  # heading sd at the mark  # [rad] (ours, measured in the simulator)
    # Where the follower's state at the mark comes from (detection model; torchmap.poses.follower).
    # "estimate" (ours): the line follower is fitted to its commands over the last
    # pose.follower_window before every detection (a linear feedback of its cross-track and
    # heading errors), and the mark model takes the detections' mean offset (a follower that
    # has not settled after a corner arrives off the line by the same amount loop after loop)
    # and their spread, plus the fitted offset's own uncertainty. A component the commands do
    # not identify, or a run of fewer than 10 loops, keeps the two values above and no offset.
    # "fixed": pose.mark_cross_sd and pose.mark_heading_sd, no offset (e.g. measured by hand).
    mark_spread: str = "estimate"  # "estimate" or "fixed" (ours)
    follower_window: float = 8.0  # track before the mark the follower is fitted on; must lie on the straight there  # [cm] (ours)
    # A loop starting at sequence number 0 (the recording's first sample: the robot was put
    # down on the mark, as the simulator does) has no detection lag at its start: z = pose.mark,
    # Q = diag(cross_sd^2, cross_sd^2, heading_sd^2). Detection model only.
    mark_start_placed: bool = True  # (ours)


@dataclass
class GridConfig:
    from_world: bool = True  # use the grid the world file suggests; the three keys below apply only when false (ours)
    origin: tuple[float, float] = (0.0, 0.0)  # lower-left corner of cell (0, 0)  # [cm] (ours)
    resolution: float = 1.0  # cell side  # [cm] (ours: 1 cm cells, the kernel's l = 3 is in cells)
    shape: tuple[int, int] = (70, 90)  # (H, W) rows along y, columns along x (ours: covers the replica world)
    margin: float = 15.0  # source = "carmen": the grid covers the laser poses plus this border, normally sensor.max_range  # [unit] (ours)


@dataclass
class PriorConfig:
    lengthscale: float = 3.0  # OU kernel length-scale l  # [cm] (paper)
    variance: float = 25.0  # OU kernel signal variance sigma_f^2 (paper)
    # Prior means (ours: 0.5, logit 0; the paper's are 0.9 = log 9 and 0.99 = log 99). A cell
    # that is never seen occupied carries almost no information on a11 (and one never seen
    # free none on a22), so a converged MAP puts those parameters at the prior mean: with the
    # paper's 0.9 every free cell ends up "low dynamic" (a11 > 0.85 and a22 > 0.85) and every
    # static face "low dynamic" through a22 = 0.99. The paper's own figures come from stopping
    # its optimiser near the initial 0.5. With 0.5, an uninformed parameter sits at Table 2's
    # "unknown" value, which is what Table 2 means by unknown. docs/design.md "Prior means" has the reasons.
    mean_a11: float = 0.5  # prior mean of a11 (ours; paper 0.9)
    mean_a22: float = 0.5  # prior mean of a22 (ours; paper 0.99)
    init_a: float = 0.5  # initial a11 and a22 of the optimisation (paper)
    kind: str = "auto"  # "dense" (Cholesky), "fft" (circulant embedding) or "auto" by size (ours)


@dataclass
class FitConfig:
    # Mapped onto torchmap.inference.fit.fit_map(solver, max_iter, tol, options).
    # "map" (ours) maximises the same posterior as "em" (tests show the same optimum) but by
    # LBFGS on all parameters at once, which converges in far fewer passes over the data than
    # EM, whose rate is slow for the nearly uninformed a11 of free cells. "paper" reproduces
    # the paper's optimiser.
    solver: str = "map"  # "em", "map", "paper" or "independent"
    max_iter: int = 0  # iteration cap; 0 = the solver's (map: map_max_iter; em 200, paper 800 (paper), independent 200)
    tol: float = -1.0  # relative objective change to stop; < 0 = the solver's (map: map_tol; em 1e-10, paper 0)
    em_mstep_max_iter: int = 50  # LBFGS iterations per M-step of "em" (ours)
    map_max_iter: int = 150  # "map" with max_iter = 0: LBFGS iterations (ours; the classes settle well before)
    map_tol: float = 1e-8  # "map" with tol < 0: relative change of the log posterior to stop (ours)
    map_history_size: int = 0  # "map": LBFGS curvature pairs; 0 = the solver's (30 within 512 MiB) (ours)
    map_keep_curvature: bool = False  # "map": keep LBFGS's pairs across emission updates (ours; docs/speed.md)
    paper_halt_at: float = 0.995  # "paper": a cell stops being searched when its a reaches this (paper)
    paper_fake_more_than: int = 95  # "paper": cells with more free observations than this ... (paper)
    paper_fake_n: int = 45  # ... get this many of them replaced by 'unknown' (paper)


@dataclass
class ClassifyConfig:
    # Field names are those of torchmap.model.dynmap.ClassThresholds; all inequalities are strict.
    free_a11_below: float = _Thresholds.free_a11_below  # free: a11 < this and a22 > free_a22_above (paper, Table 2)
    free_a22_above: float = _Thresholds.free_a22_above  # (paper, Table 2)
    occ_a11_above: float = _Thresholds.occ_a11_above  # occupied: a11 > this and a22 < occ_a22_below (paper, Table 2)
    occ_a22_below: float = _Thresholds.occ_a22_below  # (paper, Table 2)
    ld_above: float = _Thresholds.ld_above  # low dynamic: a11 > this and a22 > this (paper, Table 2)
    unknown_low: float = _Thresholds.unknown_low  # unknown: both in (unknown_low, unknown_high) (paper, Table 2)
    unknown_high: float = _Thresholds.unknown_high  # (paper, Table 2)
    # What the boxes are applied to (torchmap.model.dynmap.classify_record): "record" (ours) the
    # posterior of each cell's own record (a wall never seen free is occupied whatever its
    # a22; a class needs posterior probability >= decide, else unknown), "table2" the point
    # estimates a11, a22 (the paper).
    rule: str = _Thresholds.rule
    static_steps: float = _Thresholds.static_steps  # record rule: < this many expected observed steps in a state = never in it (ours)
    decide: float = _Thresholds.decide  # record rule: least posterior probability of the class given (ours)
    min_steps: float = _Thresholds.min_steps  # record rule: observed steps a cell needs for a dynamic class (ours)


@dataclass
class EvaluateConfig:
    table1_targets: tuple[int, int, int, int] = (19, 55, 89, 100)  # free-observation counts of the paper's Table 1 points (paper)
    table1_observed_only: bool = True  # Table 1 points are chosen among observed cells (paper)


@dataclass
class HeldoutConfig:
    # Held-out prediction without ground truth (torchmap.evaluation.heldout), run for the lidar sources ("carmen", "rosbag").
    enabled: bool = True  # score static / independent / GRF-HMM one-step predictions (ours)
    train_fraction: float = 0.5  # parameters are fitted on the first this fraction of the windows (ours)
    threshold: float = 2.0  # a cell is a confident label of window t where |L_t| > threshold (ours)
    eps: float = 1e-6  # predictions are clipped to [eps, 1 - eps] before log-loss and Brier (ours)
    predictor: str = "hmm"  # HMM models' prediction: "hmm" (one-step filter) or "bma" (averaged with the static grid) (ours)


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    input: InputConfig = field(default_factory=InputConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    emission: EmissionConfig = field(default_factory=EmissionConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    classify: ClassifyConfig = field(default_factory=ClassifyConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    heldout: HeldoutConfig = field(default_factory=HeldoutConfig)


# Fields holding paths that a config file states relative to its own directory.
_RELATIVE_PATHS = (("sim", "world"), ("input", "path"))


# --------------------------------------------------------------------------------------
# Typed assignment
# --------------------------------------------------------------------------------------
def _sections() -> dict[str, type]:
    return {f.name: typing.get_type_hints(Config)[f.name] for f in dataclasses.fields(Config)}


def _field_types(section_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(section_cls)


def _closest(name: str, options: Iterable[str], prefix: str = "") -> str:
    match = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f"; did you mean '{prefix}{match[0]}'?" if match else ""


def _type_name(tp: Any) -> str:
    if isinstance(tp, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} {_type_name(args[0])}"
    return {int: "int", float: "float", str: "string", bool: "bool"}.get(tp, str(tp))


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Check ``value`` against the field type ``tp``; return it converted (int -> float, list -> tuple).

    Raises:
        ConfigError: naming ``key`` and the expected type.
    """
    wrong = ConfigError(f"{key} must be {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    if isinstance(tp, types.UnionType):  # e.g. float | str: the first member that takes the value
        for member in typing.get_args(tp):
            try:
                return _coerce(key, value, member)
            except ConfigError:
                pass
        raise wrong
    if tp is bool:
        if not isinstance(value, bool):
            raise wrong
        return value
    if tp is int:
        # bool is a subclass of int in Python; "true" for a count is a mistake, not 1.
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise wrong
        return value
    if typing.get_origin(tp) is tuple:
        if not isinstance(value, (list, tuple)):
            raise wrong
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise wrong
            elem_types = list(args)
        return tuple(_coerce(f"{key}[{i}]", v, t) for i, (v, t) in enumerate(zip(value, elem_types)))
    raise ConfigError(f"{key}: unsupported field type {tp!r}")  # a bug in this module, not in the config


def _set(cfg: Config, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    sections = _sections()
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"config key {dotted!r} must have the form section.key (sections: {', '.join(sections)})")
    section, key = parts
    if section not in sections:
        raise ConfigError(f"unknown config section {section!r} in {dotted!r}{_closest(section, sections)}")
    types = _field_types(sections[section])
    if key not in types:
        raise ConfigError(f"unknown config key {dotted!r}{_closest(key, types, prefix=section + '.')}")
    setattr(getattr(cfg, section), key, _coerce(dotted, value, types[key]))


def _apply_tree(cfg: Config, tree: dict, source: str) -> None:
    sections = _sections()
    for section, table in tree.items():
        if section not in sections:
            raise ConfigError(f"{source}: unknown config section {section!r}{_closest(section, sections)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {section!r} must be a table [{section}], got {table!r}")
        for key, value in table.items():
            if isinstance(value, dict):
                raise ConfigError(f"{source}: unknown config key '{section}.{key}' (sections are flat)")
            try:
                _set(cfg, f"{section}.{key}", value)
            except ConfigError as err:
                raise ConfigError(f"{source}: {err}") from None


def _parse_value(text: str) -> Any:
    """A TOML literal; a bare word that is not one (``cuda``, ``runs/x``) is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """Apply ``section.key=value`` strings in order, in place; returns ``cfg``.

    Raises:
        ConfigError: an override without ``=``, an unknown key, or a wrong type.
    """
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must have the form section.key=value")
        dotted, text = item.split("=", 1)
        try:
            _set(cfg, dotted.strip(), _parse_value(text.strip()))
        except ConfigError as err:
            raise ConfigError(f"--set {item!r}: {err}") from None
    return cfg


# --------------------------------------------------------------------------------------
# Value checks
# --------------------------------------------------------------------------------------
def require(cfg: Config, ok: bool, key: str, what: str) -> None:
    """ConfigError ``"<key> must be <what>, got <value>"`` unless ``ok`` (``key`` = "section.name")."""
    if not ok:
        section, name = key.split(".")
        raise ConfigError(f"{key} must be {what}, got {getattr(getattr(cfg, section), name)!r}")


def validate(cfg: Config) -> Config:
    """Check every value that a module would reject later, so a run fails before any work.

    Raises:
        ConfigError: naming the first offending dotted key and the allowed values.
    """

    def need(ok: bool, key: str, what: str) -> None:
        require(cfg, ok, key, what)

    def finite(x) -> bool:
        return all(math.isfinite(v) for v in (x if isinstance(x, tuple) else (x,)))

    r = cfg.run
    need(r.loops >= 2, "run.loops", "an integer >= 2 (an HMM needs two time instants)")
    need(r.device in ("cpu", "cuda") or r.device.startswith("cuda:"), "run.device", '"cpu" or "cuda"')
    need(r.dtype in ("float64", "float32"), "run.dtype", '"float64" or "float32"')
    need(r.out != "", "run.out", "a non-empty directory path")
    need(r.checkpoint_every >= 1, "run.checkpoint_every", "an integer >= 1")
    need(r.threads >= 0, "run.threads", "an integer >= 0 (0 = torch's default)")
    # input.source and the keys only one source reads (input.path, ...) are checked by
    # torchmap.sources.validate (the CLI and the pipeline call it): this module imports no source.
    need(cfg.input.scan_topic != "", "input.scan_topic", "a topic name such as \"/scan\"")
    need(cfg.input.pose_source != "", "input.pose_source", '"tf" or a pose topic name such as "/odom"')
    need(cfg.input.map_frame.lstrip("/") != "", "input.map_frame", "a frame id such as \"map\"")
    need(cfg.input.pose_tolerance >= 0 and finite(cfg.input.pose_tolerance), "input.pose_tolerance",
         "a number of seconds >= 0")
    need(cfg.input.min_scan_interval >= 0 and finite(cfg.input.min_scan_interval), "input.min_scan_interval",
         "a number of seconds >= 0")
    need(cfg.input.unit in ("cm", "m", "mm"), "input.unit", '"cm", "m" or "mm"')
    w = cfg.input.window
    need(w == "auto" or (not isinstance(w, str) and w > 0 and finite(w)), "input.window",
         'a positive number of seconds or "auto"')
    need(cfg.input.laser_range_max >= 0 and finite(cfg.input.laser_range_max), "input.laser_range_max",
         "a length >= 0 (0 = from the data)")
    need(cfg.input.beam_step >= 1, "input.beam_step", "an integer >= 1")
    need(cfg.input.step in ("auto", "time", "scans", "passes"), "input.step", '"auto", "time", "scans" or "passes"')
    need(cfg.input.scans_per_step >= 1, "input.scans_per_step", "an integer >= 1")
    need(cfg.input.pass_radius > 0 and finite(cfg.input.pass_radius), "input.pass_radius", "a positive distance")
    need(cfg.input.pass_min_travel > cfg.input.pass_radius and finite(cfg.input.pass_min_travel),
         "input.pass_min_travel", "a finite distance > input.pass_radius")
    s = cfg.sim
    need(s.world != "", "sim.world", "a world file path")
    for name in ("dt", "speed", "lookahead", "max_wheel_speed", "ir_far_distance", "max_loop_factor"):
        need(getattr(s, name) > 0 and finite(getattr(s, name)), f"sim.{name}", "a positive finite number")
    need(s.speed <= s.max_wheel_speed, "sim.speed", "at most sim.max_wheel_speed")
    for name in ("head_offset", "ir_noise_volts", "ir_noise_rel"):
        need(getattr(s, name) >= 0 and finite(getattr(s, name)), f"sim.{name}", "a finite number >= 0")
    need(all(v >= 0 for v in s.motion_noise) and finite(s.motion_noise), "sim.motion_noise", "three variances >= 0")
    b = cfg.robot
    need(b.wheel_base > 0 and finite(b.wheel_base), "robot.wheel_base", "a positive length")
    need(b.diameter > 0 and finite(b.diameter), "robot.diameter", "a positive length")
    need(0 <= b.ir_angle_deg <= 180, "robot.ir_angle_deg", "an angle in [0, 180] degrees")
    need(finite(b.ir_offset), "robot.ir_offset", "two finite numbers")
    e = cfg.sensor
    for name in ("p_occ_hit", "p_free_hit", "p_occ_pass", "p_free_pass"):
        need(0 < getattr(e, name) < 1, f"sensor.{name}", "a probability in the open interval (0, 1)")
    need(e.min_range >= 0, "sensor.min_range", "a length >= 0")
    need(e.max_range > e.min_range and finite(e.max_range), "sensor.max_range", "a finite length > sensor.min_range")
    need(e.sharp_coef > 0, "sensor.sharp_coef", "a positive number [cm at 1 V]")
    need(e.sharp_power < 0, "sensor.sharp_power", "a negative exponent")
    need(e.adc_vref > 0, "sensor.adc_vref", "a positive voltage")
    need(1 <= e.adc_bits <= 16, "sensor.adc_bits", "an integer in [1, 16]")
    need(e.hit_rule in ("end", "entry"), "sensor.hit_rule", '"end" or "entry"')
    need(finite(e.pass_margin) and e.pass_margin >= 0, "sensor.pass_margin", "a length >= 0 (0 = off)")
    need(not cfg.pose.oracle_poses or cfg.input.source == "sim", "pose.oracle_poses", "false unless input.source is \"sim\"")
    em = cfg.emission
    need(em.model in ("paper", "learned", "counts_fixed", "forward"), "emission.model",
         '"paper", "learned", "counts_fixed" or "forward"')
    need(em.forward_sweeps >= 1, "emission.forward_sweeps", "an integer >= 1")
    need(0 < em.forward_damping <= 1, "emission.forward_damping", "a weight in (0, 1]")
    need(1 <= em.forward_window <= 8, "emission.forward_window", "an integer in 1..8")
    need(finite(em.forward_reach) and em.forward_reach > 0, "emission.forward_reach", "a positive number of sigma")
    need(em.forward_surface in ("entry", "chord"), "emission.forward_surface", '"entry" or "chord"')
    need(finite(em.forward_sigma) and em.forward_sigma > 0, "emission.forward_sigma", "a positive number of cells")
    need(0 < em.forward_eps < 1, "emission.forward_eps", "a probability in (0, 1)")
    need(finite(em.forward_pose_scale) and em.forward_pose_scale >= 0, "emission.forward_pose_scale", "a number >= 0")
    need(0 < em.init_q_free < em.init_q_occ < 1, "emission.init_q_free", "a probability below emission.init_q_occ (0 < q_free < q_occ < 1)")
    for name in ("prior_occ", "prior_free", "prior_eps"):
        need(all(v >= 1 and finite(v) for v in getattr(em, name)), f"emission.{name}", "Beta parameters (a, b) >= 1")
    need(em.every >= 1, "emission.every", "an integer >= 1")
    al = cfg.align
    need(all(v > 0 and finite(v) for v in al.range_sd), "align.range_sd", "a list of positive lengths (one per round)")
    need(0 < al.outlier < 1, "align.outlier", "a number in (0, 1)")
    need(al.anchor_sd >= 0 and finite(al.anchor_sd), "align.anchor_sd", "a length >= 0 (0 = off)")
    need(al.max_iter >= 1, "align.max_iter", "an integer >= 1")
    need(al.gauge in ("mean", "none"), "align.gauge", '"mean" (hold the loops\' mean correction at 0) or "none"')
    need(al.fit_max_iter >= 1, "align.fit_max_iter", "an integer >= 1")
    need(al.live_max_iter >= 1, "align.live_max_iter", "an integer >= 1")
    need(al.pose_points in ("merwe1", "mean") or (al.pose_points.isdigit() and int(al.pose_points) >= 1),
         "align.pose_points", '"merwe1", "mean" or a positive sample count')
    need(em.model == "paper" or cfg.fit.solver != "paper", "emission.model", '"paper" when fit.solver is "paper"')
    p = cfg.pose
    need(all(v > 0 for v in p.motion_noise) and finite(p.motion_noise), "pose.motion_noise", "three positive variances")
    need(all(v > 0 for v in p.mark_noise) and finite(p.mark_noise), "pose.mark_noise", "three positive variances")
    need(p.alpha > 0, "pose.alpha", "a positive number")
    need(p.beta >= 0, "pose.beta", "a number >= 0")
    need(finite(p.mark) and finite(p.mark_offset), "pose.mark", "three finite numbers")
    need(p.pose_points != "", "pose.pose_points", "the name of a point set")
    need(p.offset_frame in ("world", "body"), "pose.offset_frame", '"world" or "body"')
    need(p.mark_model in ("detection", "fixed"), "pose.mark_model", '"detection" or "fixed" (the paper)')
    need(p.mark_cross_sd >= 0 and finite(p.mark_cross_sd), "pose.mark_cross_sd", "a finite length >= 0")
    need(p.mark_heading_sd >= 0 and finite(p.mark_heading_sd), "pose.mark_heading_sd", "a finite angle >= 0 [rad]")
    need(p.mark_spread in ("estimate", "fixed"), "pose.mark_spread", '"estimate" or "fixed"')
    need(p.follower_window > 0 and finite(p.follower_window), "pose.follower_window", "a positive length")
    g = cfg.grid
    need(finite(g.origin), "grid.origin", "two finite numbers")
    need(g.resolution > 0 and finite(g.resolution), "grid.resolution", "a positive length")
    need(all(n >= 1 for n in g.shape), "grid.shape", "two positive integers (H, W)")
    need(g.margin >= 0 and finite(g.margin), "grid.margin", "a finite length >= 0")
    q = cfg.prior
    need(q.lengthscale > 0 and finite(q.lengthscale), "prior.lengthscale", "a positive length")
    need(q.variance > 0 and finite(q.variance), "prior.variance", "a positive number")
    for name in ("mean_a11", "mean_a22", "init_a"):
        need(0 < getattr(q, name) < 1, f"prior.{name}", "a probability in the open interval (0, 1)")
    need(q.kind in ("dense", "fft", "auto"), "prior.kind", '"dense", "fft" or "auto"')
    f = cfg.fit
    need(f.solver in ("em", "map", "paper", "independent"), "fit.solver", '"em", "map", "paper" or "independent"')
    need(f.max_iter >= 0, "fit.max_iter", "an integer >= 1, or 0 for the solver's default")
    need(finite(f.tol), "fit.tol", "a finite number (>= 0, or < 0 for the solver's default)")
    need(f.em_mstep_max_iter >= 1, "fit.em_mstep_max_iter", "an integer >= 1")
    need(f.map_max_iter >= 1, "fit.map_max_iter", "an integer >= 1")
    need(f.map_history_size >= 0, "fit.map_history_size", "an integer >= 1, or 0 for the solver's default")
    need(finite(f.map_tol) and f.map_tol >= 0, "fit.map_tol", "a finite number >= 0")
    need(0.5 < f.paper_halt_at <= 1, "fit.paper_halt_at", "a probability in (0.5, 1]")
    need(f.paper_fake_more_than >= 0, "fit.paper_fake_more_than", "a count >= 0")
    need(f.paper_fake_n >= 0, "fit.paper_fake_n", "a count >= 0")
    c = cfg.classify
    for name in dataclasses.fields(c):
        if name.name not in ("rule", "static_steps", "min_steps"):
            need(0 <= getattr(c, name.name) <= 1, f"classify.{name.name}", "a probability in [0, 1]")
    need(c.rule in ("record", "table2"), "classify.rule", '"record" (ours) or "table2" (the paper)')
    need(finite(c.static_steps) and c.static_steps >= 0, "classify.static_steps", "a number of steps >= 0")
    need(finite(c.min_steps) and c.min_steps >= 0, "classify.min_steps", "a number of steps >= 0")
    need(c.unknown_low < c.unknown_high, "classify.unknown_low", "below classify.unknown_high")
    need(all(t >= 0 for t in cfg.evaluate.table1_targets), "evaluate.table1_targets", "four counts >= 0")
    h = cfg.heldout
    need(0 < h.train_fraction < 1, "heldout.train_fraction", "a fraction in the open interval (0, 1)")
    need(h.threshold >= 0 and finite(h.threshold), "heldout.threshold", "a finite log-odds >= 0")
    need(0 < h.eps < 0.5, "heldout.eps", "a number in (0, 0.5)")
    need(h.predictor in ("hmm", "bma"), "heldout.predictor", '"hmm" or "bma"')
    return cfg


# --------------------------------------------------------------------------------------
# Loading and writing
# --------------------------------------------------------------------------------------
def default_config_path() -> Path:
    """The packaged ``torchmap/configs/paper.toml`` (editable install, wheel or source tree)."""
    return Path(str(resources.files("torchmap").joinpath("configs", "paper.toml")))


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Config:
    """Defaults, then the TOML file, then the overrides; checked and validated.

    Paths in the file (``sim.world``, ``input.path``) are relative to the file's directory and
    are returned absolute, so that the resolved config written next to the outputs still
    points at the same files. Overridden paths are relative to the working directory.

    Args:
        path: a TOML config file; None means the packaged paper config.
        overrides: ``section.key=value`` strings applied after the file, in order.
    Returns:
        The resolved :class:`Config`.
    Raises:
        ConfigError: a missing or malformed file, an unknown key, a wrong type or a bad value.
    """
    cfg = Config()
    file = default_config_path() if path is None else Path(path)
    try:
        tree = tomllib.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {str(file)!r} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {str(file)!r} is not valid TOML: {err}") from None
    _apply_tree(cfg, tree, str(file))
    base = file.resolve().parent
    for section, key in _RELATIVE_PATHS:
        value = getattr(getattr(cfg, section), key)
        if value:
            setattr(getattr(cfg, section), key, str((base / value).resolve()))
    overrides = list(overrides)
    apply_overrides(cfg, overrides)
    for section, key in _RELATIVE_PATHS:
        value = getattr(getattr(cfg, section), key)
        if value and any(o.split("=", 1)[0].strip() == f"{section}.{key}" for o in overrides):
            setattr(getattr(cfg, section), key, str(Path(value).resolve()))
    return validate(cfg)


def config_to_dict(cfg: Config) -> dict:
    """The config as a plain nested dict of TOML/JSON types (tuples become lists)."""

    def plain(v):
        return [plain(x) for x in v] if isinstance(v, (tuple, list)) else v

    return {s: {k: plain(v) for k, v in vars(getattr(cfg, s)).items()} for s in _sections()}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # shortest round-trip form; TOML reads 1e-05 and -3.141592653589793
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_to_toml(cfg: Config) -> str:
    """The resolved config as TOML text that :func:`load_config` reads back to an equal config."""
    lines = []
    for section, table in config_to_dict(cfg).items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in table.items())
        lines.append("")
    return "\n".join(lines)
