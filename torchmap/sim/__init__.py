"""Simulator of the paper's experiment (Section 6): a 3pi robot on a closed track with a mark,
two IR sensors and objects that appear and disappear between loops.

``simulate(World.from_toml(path), loops=100, seed=0)`` returns a :class:`SimRun` whose
``samples`` are exactly what the robot sends (``RobotSamples``) and whose ``truth`` (true
poses, per-loop presence, truth labels and occupancy on a grid) is kept apart from them.
"""

from torchmap.sim.robot import PurePursuit, ir_adc, ir_voltage_std
from torchmap.sim.run import SimParams, SimRun, SimTruth, simulate
from torchmap.sim.track import Track
from torchmap.sim.world import (
    FREE,
    HIGH_DYNAMIC,
    LOW_DYNAMIC,
    OCCUPIED,
    PAPER_WORLD,
    World,
    WorldObject,
)

__all__ = [
    "World", "WorldObject", "Track", "PurePursuit", "ir_adc", "ir_voltage_std",
    "SimParams", "SimRun", "SimTruth", "simulate",
    "FREE", "OCCUPIED", "LOW_DYNAMIC", "HIGH_DYNAMIC", "PAPER_WORLD",
]
