"""``python -m torchmap.plot``: re-render a finished run's figures without refitting
(:mod:`torchmap.cli.plot`)."""

from __future__ import annotations

import sys

from torchmap.cli.plot import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
