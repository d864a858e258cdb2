"""``python -m torchmap.live`` (or ``torchmap-live``): the map kept up to date while the data
arrive, a robot's loops or a lidar log's steps (:mod:`torchmap.cli.live`)."""

from __future__ import annotations

import sys

from torchmap.cli.live import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
