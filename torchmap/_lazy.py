"""Packages whose public names are imported on first use, so that light command-line tools
(``python -m torchmap.record``, the config) do not pay for importing torch."""

from __future__ import annotations

import importlib
import sys
from typing import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``.

    Args:
        package: the package's ``__name__``
        exports: public name -> the module that defines it
    Returns:
        (__getattr__, __dir__): the first imports the defining module when a name is asked for
        (AttributeError for any other name), the second lists the package's names and ``exports``
    """

    def __getattr__(name: str):
        if name in exports:
            return getattr(importlib.import_module(exports[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
