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


def readline(stream, timeout: float, what: str = "a line") -> str:
    """One ``stream.readline()`` that fails after ``timeout`` seconds instead of blocking forever.

    The read runs in a daemon thread; on a timeout it is left blocked there (it ends when the
    writer closes the pipe, e.g. when the test kills the process) and AssertionError names ``what``.
    """
    import queue
    import threading

    box: queue.Queue = queue.Queue(maxsize=1)
    threading.Thread(target=lambda: box.put(stream.readline()), daemon=True).start()
    try:
        return box.get(timeout=timeout)
    except queue.Empty:
        raise AssertionError(f"timed out after {timeout} s waiting for {what}") from None
