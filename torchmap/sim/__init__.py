"""Simulator of the paper's experiment (Section 6): a 3pi robot on a closed track with a mark,
two IR sensors and objects that appear and disappear between loops.

``simulate(World.from_toml(path), loops=100, seed=0)`` returns a :class:`SimRun` whose
``samples`` are exactly what the robot sends (``RobotSamples``) and whose ``truth`` (true
poses, per-loop presence, truth labels and occupancy on a grid) is kept apart from them.
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use, so that torchmap.sim.params,
# which torchmap.config reads its defaults from, imports without torch)
_EXPORTS = {
    "World": "torchmap.sim.world", "WorldObject": "torchmap.sim.world", "Track": "torchmap.sim.track",
    "PurePursuit": "torchmap.sim.robot", "ir_adc": "torchmap.sim.robot", "ir_voltage_std": "torchmap.sim.robot",
    "SimParams": "torchmap.sim.run", "SimRun": "torchmap.sim.run", "SimTruth": "torchmap.sim.run",
    "simulate": "torchmap.sim.run", "SimSettings": "torchmap.sim.params",
    "FREE": "torchmap.sim.world", "OCCUPIED": "torchmap.sim.world", "LOW_DYNAMIC": "torchmap.sim.world",
    "HIGH_DYNAMIC": "torchmap.sim.world", "PAPER_WORLD": "torchmap.sim.world",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
