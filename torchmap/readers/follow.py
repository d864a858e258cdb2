"""The bytes of a growing file, as they are appended: ``tail -f`` for recordings.

:func:`follow` yields what a file holds now, then whatever is appended to it (by
``python -m torchmap.record``, or by the recorder thread of ``python -m torchmap.live --port``),
until it is told to stop or the file has not grown for ``idle`` seconds. It never reads past
what was written and never loses a byte: a chunk is yielded as soon as a read returns it.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable, Iterator

__all__ = ["follow", "FollowError"]


class FollowError(Exception):
    """The followed file cannot be read on (it vanished or shrank); the message says which."""


def follow(path, *, idle: float | None = 0.0, poll: float = 0.1, chunk: int = 1 << 16,
           stop: threading.Event | None = None, wait_for_file: float = 0.0,
           sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic) -> Iterator[bytes]:
    """Yield the bytes of ``path`` as they arrive.

    Args:
        path: the file to follow
        idle: stop after the file has not grown for this long  # [s]; 0: at the current end
            (a plain read of a finished recording); None: never (only ``stop`` ends it)
        poll: pause between reads at the end of the file  # [s]
        chunk: most bytes per yielded chunk
        stop: set it to stop after the chunk being read
        wait_for_file: how long a missing file may take to appear  # [s] (a recorder that has
            not created it yet)
        sleep, clock: for tests
    Yields:
        non-empty bytes, in file order
    Raises:
        FollowError: the file does not exist (after ``wait_for_file``) or got shorter than
            what was read (truncated or replaced)
    """
    if idle is not None and not idle >= 0:
        raise ValueError(f"idle must be >= 0 [s] or None, got {idle!r}")
    if not poll > 0 or not chunk >= 1:
        raise ValueError(f"poll must be > 0 [s] and chunk >= 1, got {poll!r}, {chunk!r}")
    path = os.fspath(path)
    deadline = clock() + wait_for_file
    while not os.path.exists(path):
        if clock() >= deadline or (stop is not None and stop.is_set()):
            raise FollowError(f"{path} does not exist")
        sleep(poll)
    with open(path, "rb", buffering=0) as fh:
        position = 0
        last_growth = clock()
        while stop is None or not stop.is_set():
            data = fh.read(chunk)
            if data:
                position += len(data)
                last_growth = clock()
                yield data
                continue
            try:
                size = os.stat(path).st_size
            except FileNotFoundError:
                raise FollowError(f"{path} was removed while being followed ({position} bytes read)") from None
            if size < position:
                raise FollowError(f"{path} shrank to {size} bytes after {position} were read (truncated or replaced)")
            if idle is not None and clock() - last_growth >= idle:
                return
            sleep(poll)
