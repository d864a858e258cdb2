"""torchmap: HMM-based dynamic mapping with Gaussian random fields, in PyTorch.

State index 0 = occupied, 1 = free everywhere. See README.md, and docs/design.md "Data flow" for
the data flow. The modules are in folders by stage, in the order the data meets them: readers/,
sim/, sensing/, poses/, sources/, model/, prior/, inference/, evaluation/, pipeline/, cli/.

The public names below are imported lazily, so that light command-line tools
(``python -m torchmap.record``) do not pay for importing torch.
"""

from __future__ import annotations

import os

from torchmap._lazy import lazy_exports

# Reproducible BLAS: Intel MKL (torch's CPU BLAS and LAPACK) otherwise picks its code path by
# the memory alignment of the buffers it is handed, so the same matrix-vector or batched
# matrix product can round differently in two processes whose heaps are laid out differently
# (a numpy-backed tensor is only 16-byte aligned), and a fit that starts a rounding apart ends
# visibly apart. "AUTO,STRICT" keeps the CPU's fastest code path and makes it independent of
# alignment. MKL reads the variable at its first call, so it is set here, before torch is
# imported by any torchmap module; a value already set is kept.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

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
