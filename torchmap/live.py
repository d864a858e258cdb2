"""``python -m torchmap.live``: the map kept up to date while a lidar log is replayed step by
step (:mod:`torchmap.cli.live`)."""

from __future__ import annotations

import sys

from torchmap.cli.live import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
