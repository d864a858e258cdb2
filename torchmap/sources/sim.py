"""The simulator as a source: the paper's experiment simulated (torchmap.sim), loop by loop.

The simulated robot's samples go through the robot sources' half (torchmap.sources.robot:
loops, smoothed poses, per-loop evidence, the alignment rounds); the simulator's truth comes
along for the evaluation (Table 3, recall, the evidence block) and the truth figures.
Stages: "simulate", "split_loops", "poses_and_grids".
"""

from __future__ import annotations

import math
from pathlib import Path

import torchmap.sim as sim
from torchmap.config import Config, ConfigError
from torchmap.sources import robot
from torchmap.sources.base import InputError, RunContext, Source, SourceRun
from torchmap.sources.robot import mark_geometry

__all__ = ["SOURCE", "simulate"]


def simulate(cfg: Config):
    """(World, SimRun) of the config's [sim] section (torchmap.sim.simulate), as the fit maps it."""
    world = sim.World.from_toml(cfg.sim.world)
    angle = math.radians(cfg.robot.ir_angle_deg)
    fx, fy = cfg.robot.ir_offset
    s = cfg.sim
    run = sim.simulate(
        world, loops=cfg.run.loops, seed=cfg.run.seed, dt=s.dt, speed=s.speed, lookahead=s.lookahead,
        max_wheel_speed=s.max_wheel_speed, wheel_base=cfg.robot.wheel_base, head_offset=s.head_offset,
        motion_noise=tuple(s.motion_noise), ir_mounts=((fx, fy, angle), (fx, fy, -angle)),
        ir_noise_volts=s.ir_noise_volts, ir_noise_rel=s.ir_noise_rel, ir_far_distance=s.ir_far_distance,
        ir_coef=cfg.sensor.sharp_coef, ir_power=cfg.sensor.sharp_power, adc_vref=cfg.sensor.adc_vref,
        max_loop_factor=s.max_loop_factor,
    )
    return world, run


def _check(cfg: Config) -> None:
    """The world file exists and reads, ``pose.mark`` does not contradict its mark, and the
    follower window (``pose.mark_spread = "estimate"``) fits on the straight before it."""
    if not Path(cfg.sim.world).is_file():
        raise ConfigError(f"sim.world: world file {cfg.sim.world!r} does not exist")

    try:
        world = sim.World.from_toml(cfg.sim.world)
    except (ValueError, OSError) as err:
        raise ConfigError(f"sim.world: {err}") from None
    mark_geometry(cfg, world)  # a pose.mark that contradicts the world is an error now
    p = cfg.pose
    if p.mark_model == "detection" and p.mark_spread == "estimate" and \
            p.follower_window > world.track.straight_before_mark:
        raise ConfigError(f"pose.follower_window must fit on the {world.track.straight_before_mark:.3g} of straight track "
                          f"before the mark of {cfg.sim.world!r}, got {p.follower_window!r}")


def _load(ctx: RunContext) -> SourceRun:
    cfg = ctx.cfg
    world, sim_run = simulate(cfg)
    ctx.lap("simulate")
    grid = robot.grid_for(cfg, world)
    loops, loop_report = robot.split_loops(cfg, sim_run.samples)
    if len(loops) < 2:
        raise InputError(f"only {len(loops)} loop(s) found between marks; an HMM needs at least 2")
    ctx.lap("split_loops")
    return robot.loops_run(ctx, grid, loops, loop_report, world=world, truth=sim_run.truth)


SOURCE = Source("sim", load=_load, check=_check, description="the paper's experiment, simulated (torchmap.sim)")
