"""Ctrl-C that is never lost during a long fit.

Python turns SIGINT into ``KeyboardInterrupt`` at the next bytecode boundary, wherever that is.
When it lands in a destructor, a weakref callback or a finaliser, Python prints "Exception
ignored" and carries on, and a fit capped at many iterations then runs on. ``sigint_guard``
records the request as well; ``check()``, called by the fit's per-iteration callback, raises it
again from ordinary code, so at most one more iteration runs before the run stops.
"""

from __future__ import annotations

import contextlib
import signal
import threading

__all__ = ["sigint_guard", "check", "requested"]

_requested = False


def requested() -> bool:
    """True once SIGINT arrived inside ``sigint_guard``."""
    return _requested


def check() -> None:
    """Raise ``KeyboardInterrupt`` if SIGINT arrived (inside ``sigint_guard``) and was swallowed."""
    if _requested:
        raise KeyboardInterrupt


def _handler(signum, frame):
    global _requested
    _requested = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigint_guard():
    """Record SIGINT while the block runs (main thread only; elsewhere a no-op)."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested = False
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _requested = False
