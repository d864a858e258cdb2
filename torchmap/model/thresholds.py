"""The class thresholds of the paper's Table 2 and how they are applied (torch-free).

:class:`ClassThresholds` is the one place its defaults are written: ``torchmap.model.dynmap``
uses it (and re-exports it), and ``torchmap.config``'s ``[classify]`` section takes its
defaults from it, which is why this module imports neither torch nor numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ClassThresholds", "CLASS_RULES"]

#: How :meth:`DynamicMap.classify` decides: "record" (ours, the default: from what the data
#: identify, :func:`classify_record`) or "table2" (the paper: Table 2 on the point estimates).
CLASS_RULES = ("record", "table2")

_PROBABILITY_FIELDS = ("free_a11_below", "free_a22_above", "occ_a11_above", "occ_a22_below", "ld_above",
                       "unknown_low", "unknown_high", "decide")


@dataclass(frozen=True)
class ClassThresholds:
    """Thresholds of the paper's Table 2 (probabilities in (0, 1)) and how they are applied.

    Table 2's rules, applied in this order to each cell; every inequality is **strict**, so a
    value lying exactly on a threshold does not satisfy that rule and falls through to the next:

    1. free:         a11 < free_a11_below     and a22 > free_a22_above
    2. occupied:     a11 > occ_a11_above      and a22 < occ_a22_below
    3. low dynamic:  a11 > ld_above           and a22 > ld_above
    4. unknown:      unknown_low < a11 < unknown_high and unknown_low < a22 < unknown_high
    5. otherwise high dynamic.

    Defaults are the paper's values (0.6, 0.85, 0.85, 0.6, 0.85, 0.47, 0.53). ``rule`` says
    what the boxes are applied to (see :func:`classify_record`): "record" (default) the
    posterior of each cell's own record, "table2" the point estimates a11, a22 (the paper).
    ``static_steps``, ``decide`` and ``min_steps`` are the record rule's: a cell observed in
    one state for less than ``static_steps`` expected steps is static in the other, a class
    needs a posterior share of at least ``decide``, and a dynamic class a cell observed in at
    least ``min_steps`` steps (else "unknown").
    """

    free_a11_below: float = 0.6
    free_a22_above: float = 0.85
    occ_a11_above: float = 0.85
    occ_a22_below: float = 0.6
    ld_above: float = 0.85
    unknown_low: float = 0.47
    unknown_high: float = 0.53
    rule: str = "record"
    static_steps: float = 1.0
    decide: float = 0.5
    min_steps: float = 5.0

    def __post_init__(self) -> None:
        for name in _PROBABILITY_FIELDS:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0):
                raise ValueError(f"ClassThresholds.{name} must be a probability in [0, 1], got {value!r}")
        if self.rule not in CLASS_RULES:
            raise ValueError(f"ClassThresholds.rule must be one of {CLASS_RULES}, got {self.rule!r}")
        for name in ("static_steps", "min_steps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise ValueError(f"ClassThresholds.{name} must be a number of steps >= 0, got {v!r}")
        if not self.unknown_low < self.unknown_high:
            raise ValueError(
                f"ClassThresholds.unknown_low must be < unknown_high, got {self.unknown_low} >= {self.unknown_high}"
            )
