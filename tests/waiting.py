"""Polling helper shared by the tests that watch a subprocess or a port."""

import time


def wait_for(predicate, timeout: float, what: str = "condition") -> None:
    """Return once ``predicate()`` is true; fail after ``timeout`` seconds naming ``what``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")
