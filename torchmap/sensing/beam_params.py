"""The paper's inverse sensor model's numbers (Section 6.4), torch-free.

:class:`BeamParams` is the one place their defaults are written: :class:`torchmap.sensing.beam.BeamModel`
is a BeamParams with its checks and range rules, and ``torchmap.config``'s ``[sensor]`` section
takes its defaults from it, which is why this module imports neither torch nor numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BeamParams"]


@dataclass(frozen=True)
class BeamParams:
    """p(z | state) of the hit cell and of a passed cell, and the valid range interval.

    Attributes:
        p_occ_hit, p_free_hit: p(z | occupied), p(z | free) for the hit cell (paper)
        p_occ_pass, p_free_pass: p(z | occupied), p(z | free) for a cell the beam passes (paper)
        min_range: smallest valid reading  # [unit] (4 cm for the GP2Y0A41SK0F datasheet)
        max_range: largest reading with a hit; longer ones are no-return beams  # [unit] (paper: 20 cm)
    """

    p_occ_hit: float = 0.998
    p_free_hit: float = 0.002
    p_occ_pass: float = 0.008
    p_free_pass: float = 0.992
    min_range: float = 4.0
    max_range: float = 20.0
