"""Sensing: range readings at known poses -> what each beam says about each cell.

Takes poses (P, 3) with their covariances and range readings (P, B) (IR distances of the robot,
lidar scans); gives exact ray traversals, the paper's beam model, per-step evidence grids
(hits, passes, log-odds) and, for the forward beam model, the readings as rays with their
mean-field messages.

- :mod:`.beam`: ray traversal, ``BeamModel``, scan geometry; :mod:`.irsensor`: the Sharp IR
  sensor and the ADC
- :mod:`.step_evidence`: one step's evidence grids; :mod:`.forward_model`: the forward beam model
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "traverse": "torchmap.sensing.beam",
    "BeamModel": "torchmap.sensing.beam",
    "ScanLayout": "torchmap.sensing.beam",
    "SharpIR": "torchmap.sensing.irsensor",
    "loop_evidence": "torchmap.sensing.step_evidence",
    "loop_log_odds": "torchmap.sensing.step_evidence",
    "stack_loops": "torchmap.sensing.step_evidence",
    "Rays": "torchmap.sensing.forward_model",
    "ForwardParams": "torchmap.sensing.forward_model",
    "loop_rays": "torchmap.sensing.forward_model",
    "ray_messages": "torchmap.sensing.forward_model",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
