"""follow(): the bytes of a growing file, in order, none lost; clear errors when it cannot go on."""

from __future__ import annotations

import os
import threading
import time

import pytest

from torchmap.readers.follow import FollowError, follow


def _writer(path, parts, pause, start=None):
    def run():
        if start is not None:
            start.wait()
        with open(path, "ab", buffering=0) as fh:
            for part in parts:
                fh.write(part)
                time.sleep(pause)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_bytes_appended_while_following_all_arrive_in_order(tmp_path):
    path = tmp_path / "rec.tm1"
    path.write_bytes(b"head:")
    parts = [bytes([65 + k % 26]) * (1 + 37 * k % 500) for k in range(40)]
    t = _writer(path, parts, 0.005)
    got = b"".join(follow(path, idle=0.5, poll=0.01, chunk=64))
    t.join()
    assert got == b"head:" + b"".join(parts)


def test_idle_zero_reads_to_the_current_end(tmp_path):
    path = tmp_path / "done.tm1"
    data = os.urandom(200_000)
    path.write_bytes(data)
    chunks = list(follow(path, idle=0.0, chunk=4096))
    assert b"".join(chunks) == data and max(len(c) for c in chunks) <= 4096


def test_a_file_that_appears_late_is_waited_for(tmp_path):
    path = tmp_path / "late.tm1"
    go = threading.Event()
    t = _writer(path, [b"abc", b"def"], 0.01, start=go)
    threading.Timer(0.2, go.set).start()
    assert b"".join(follow(path, idle=0.5, poll=0.01, wait_for_file=5.0)) == b"abcdef"
    t.join()


def test_missing_and_shrinking_files_raise(tmp_path):
    with pytest.raises(FollowError, match="does not exist"):
        list(follow(tmp_path / "nope.tm1"))
    path = tmp_path / "shrink.tm1"
    path.write_bytes(b"x" * 100)
    it = follow(path, idle=2.0, poll=0.01)
    assert next(it) == b"x" * 100
    path.write_bytes(b"y" * 10)  # truncated and rewritten by someone else
    with pytest.raises(FollowError, match="shrank"):
        next(it)


def test_stop_ends_it(tmp_path):
    path = tmp_path / "rec.tm1"
    path.write_bytes(b"a")
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    start = time.monotonic()
    assert b"".join(follow(path, idle=None, poll=0.01, stop=stop)) == b"a"
    assert time.monotonic() - start < 5.0


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match="idle"):
        list(follow(tmp_path / "x", idle=-1.0))
    with pytest.raises(ValueError, match="poll"):
        list(follow(tmp_path / "x", poll=0.0))
