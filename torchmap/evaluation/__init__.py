"""Evaluation: how good a map is, against the truth or against the future.

Takes a fitted map with its evidence and, for a simulated run, the truth; gives Table 3's
confusion, precision / recall / F1 per class, Table 1, the evidence per true class, and for a
lidar log the held-out one-step predictions of the map and of the baselines users run
(OctoMap, IMAC, FreMEn, forgetting grids) scored by one protocol.

- :mod:`.metrics`: against the truth; :mod:`.heldout`: held-out scores; :mod:`.baselines`;
  :mod:`.online`: held-out scores of the online mapper, each step predicted before it is fed
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "confusion": "torchmap.evaluation.metrics",
    "evaluate_map": "torchmap.evaluation.metrics",
    "identifiable_cells": "torchmap.evaluation.metrics",
    "heldout_evaluation": "torchmap.evaluation.heldout",
    "BASELINES": "torchmap.evaluation.baselines",
    "predict_online": "torchmap.evaluation.online",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
