"""``python -m torchmap.record``: record robot telemetry from a serial port to a file
(:mod:`torchmap.cli.record`)."""

from __future__ import annotations

import sys

from torchmap.cli.record import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
