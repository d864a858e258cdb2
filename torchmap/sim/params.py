"""The simulated run's parameters and their defaults, torch- and numpy-free.

:class:`SimSettings` is the one place the defaults are written: :class:`torchmap.sim.run.SimParams`
is a SimSettings with its checks, and ``torchmap.config``'s ``[sim]``, ``[robot]``, ``[sensor]``
and ``[run]`` sections take their defaults from it, which is why this module imports neither
torch nor numpy. The attributes are documented on SimParams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SimSettings", "IR_ANGLE_DEG"]

#: The two IR sensors look at +-this angle off the heading  # [deg] (paper)
IR_ANGLE_DEG = 30.0


@dataclass(frozen=True)
class SimSettings:
    """Every parameter of a simulated run with its default (attributes: :class:`torchmap.sim.run.SimParams`)."""

    loops: int = 100
    seed: int = 0
    dt: float = 0.05
    speed: float = 12.0
    lookahead: float = 5.0
    max_wheel_speed: float = 30.0
    wheel_base: float = 8.2
    head_offset: float = 4.75
    motion_noise: tuple[float, float, float] = (1e-5, 1e-5, 5e-5)
    ir_mounts: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, math.radians(IR_ANGLE_DEG)), (0.0, 0.0, -math.radians(IR_ANGLE_DEG)))
    ir_noise_volts: float = 0.01
    ir_noise_rel: float = 0.02
    ir_far_distance: float = 40.0
    ir_coef: float = 12.08
    ir_power: float = -1.058
    adc_vref: float = 3.3
    max_loop_factor: float = 3.0
    vscale: int = 10
