"""Evaluation: how good a map is, against the truth or against the future.

Takes a fitted map with its evidence and, for a simulated run, the truth; gives Table 3's
confusion, precision / recall / F1 per class, Table 1, the evidence per true class, and for a
lidar log the held-out one-step predictions of the map and of the baselines users run
(OctoMap, IMAC, FreMEn, forgetting grids) scored by one protocol.

- :mod:`.metrics`: against the truth; :mod:`.heldout`: held-out scores; :mod:`.baselines`
"""

from __future__ import annotations

import importlib

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "confusion": "torchmap.evaluation.metrics",
    "evaluate_map": "torchmap.evaluation.metrics",
    "identifiable_cells": "torchmap.evaluation.metrics",
    "heldout_evaluation": "torchmap.evaluation.heldout",
    "BASELINES": "torchmap.evaluation.baselines",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
