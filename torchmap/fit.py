"""``python -m torchmap.fit`` and ``torchmap-fit``: the command line that maps any source end to
end (:mod:`torchmap.cli.fit`)."""

from __future__ import annotations

import sys

from torchmap.cli.fit import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
