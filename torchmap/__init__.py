"""torchmap: HMM-based dynamic mapping with Gaussian random fields, in PyTorch.

State index 0 = occupied, 1 = free everywhere. See README.md, and docs/design.md "Data flow" for
the data flow. The modules are in folders by stage, in the order the data meets them: readers/,
sim/, sensing/, poses/, sources/, model/, prior/, inference/, evaluation/, pipeline/, cli/.

The public names below are imported lazily, so that light command-line tools
(``python -m torchmap.record``) do not pay for importing torch.
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    "Grid": "torchmap.model.grid",
    "RobotSamples": "torchmap.readers.samples",
    "forward_backward": "torchmap.model.hmm",
    "OUKernel": "torchmap.prior.kernel",
    "fit_map": "torchmap.inference.fit",
    "DynamicMap": "torchmap.model.dynmap",
    "smooth_loop": "torchmap.poses.smoother",
    "loop_log_odds": "torchmap.sensing.step_evidence",
    "BeamModel": "torchmap.sensing.beam",
    "load_config": "torchmap.config",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
