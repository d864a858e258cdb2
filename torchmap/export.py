"""``python -m torchmap.export``: a finished run's map as ROS map_server files
(:mod:`torchmap.cli.export`)."""

from __future__ import annotations

import sys

from torchmap.cli.export import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
