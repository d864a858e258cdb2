"""Inference: the MAP fit of the chains' field under the GRF prior (paper Sections 3-4).

Takes per-step evidence (``Evidence`` or log-odds (T, H, W)) on a grid and the prior's
settings; gives a ``DynamicMap``. :func:`fit_map` composes an emission, a prior and a solver
(``MapSolver``, ``EMSolver``, ``PaperSolver``, ``IndependentSolver``; by name in ``SOLVERS``),
with the convergence monitor;
``tiles`` fits a large map tile by tile (here or on Dask); ``forward_sweeps`` alternates the
forward beam model's mean-field messages with the fit; ``online`` (``OnlineMapper``) filters the
chains step by step as the evidence comes in, with warm refits.
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "fit_map": "torchmap.inference.fit",
    "SOLVERS": "torchmap.inference.solvers",
    "Solver": "torchmap.inference.solvers",
    "MapSolver": "torchmap.inference.solvers",
    "EMSolver": "torchmap.inference.solvers",
    "PaperSolver": "torchmap.inference.solvers",
    "IndependentSolver": "torchmap.inference.solvers",
    "map_objective": "torchmap.inference.solvers",
    "fake_unknown_mask": "torchmap.inference.solvers",
    "ConvergenceMonitor": "torchmap.inference.monitor",
    "fit_tiled": "torchmap.inference.tiles",
    "plan_tiles": "torchmap.inference.tiles",
    "ForwardSweeps": "torchmap.inference.forward_sweeps",
    "OnlineMapper": "torchmap.inference.online",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
