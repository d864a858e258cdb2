"""torchmap: HMM-based dynamic mapping with Gaussian random fields, in PyTorch.

State index 0 = occupied, 1 = free everywhere. See README.md and docs/ for the data flow.
"""

from torchmap.grid import Grid
from torchmap.samples import RobotSamples

__all__ = ["Grid", "RobotSamples"]
__version__ = "0.1.0"
