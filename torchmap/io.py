"""Atomic file writes: an output file is either the old one, the complete new one, or absent.

Every writer goes through :func:`_atomic_open`: the data goes to a temporary file in the
destination's own directory (so that ``os.replace`` is a rename on one file system, which
POSIX makes atomic), is flushed and ``fsync``ed, and only then replaces the destination. If
the writer raises midway, the temporary file is removed and the destination is untouched.
An interrupted ``python -m torchmap.fit`` therefore never leaves a truncated ``map.npz`` or
``report.json`` that ``--resume`` or a reader would trust.

The file gets the mode an ordinary ``open(path, "w")`` would give it, ``0o666 & ~umask``
(``mkstemp`` alone makes it 0600, which a map_server running as another user cannot read).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_savez", "save_figure", "jsonable"]


def _umask() -> int:
    """The process umask, read without changing it where Linux says it (/proc/self/status)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o022)  # elsewhere: set and restore (the only portable way to read it)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def _atomic_open(path: str | os.PathLike) -> Iterator[io.BufferedWriter]:
    """Yield a binary file that becomes ``path`` only if the ``with`` block completes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 -> what open() would give
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    # Make the rename itself durable (best effort: not every platform can fsync a directory).
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"data must be bytes, got {type(data).__name__}")
    with _atomic_open(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode(encoding))


def jsonable(obj: Any, *, finite: bool = False) -> Any:
    """Plain JSON types from numpy / torch scalars and arrays, tuples and paths.

    ``finite``: NaN and infinities become None (JSON's null: strict JSON, one line per record);
    otherwise they stay floats, which ``json`` writes as its ``NaN`` / ``Infinity`` extensions.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v, finite=finite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, finite=finite) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), finite=finite)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        obj = float(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "detach") and hasattr(obj, "tolist"):  # a torch tensor, without importing torch
        return jsonable(obj.detach().cpu().tolist(), finite=finite)
    if finite and isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (numpy / torch values converted); returns the path.

    NaN and infinities are written as JSON's ``NaN`` / ``Infinity`` extensions, which Python's
    ``json`` reads back; a value that is not JSON-able raises ValueError before any write.
    """
    try:
        text = json.dumps(jsonable(obj), indent=indent, sort_keys=False)
    except TypeError as err:
        raise ValueError(f"obj must be JSON-able (numbers, strings, lists, dicts, arrays): {err}") from None
    return atomic_write_text(path, text + "\n")


def atomic_savez(path: str | os.PathLike, compresslevel: int | None = None, **arrays: Any) -> Path:
    """``numpy.savez_compressed`` to ``path`` atomically (no pickled objects); returns the path.

    Args:
        path: destination; numpy would append ``.npz`` to a bare name, this writes ``path`` as given.
        compresslevel: the zlib level 1-9 of every member; None = numpy's (zlib's default, 6).
            Level 1 writes the run's per-loop grid checkpoint (mostly zeros) 3.4x faster for a
            1.6x larger file; ``numpy.load`` reads either.
        **arrays: name -> array-like (torch tensors are moved to CPU numpy).
    """
    if compresslevel is not None and (type(compresslevel) is not int or not 1 <= compresslevel <= 9):
        raise ValueError(f"compresslevel must be None or an int in 1..9, got {compresslevel!r}")
    plain = {}
    for name, value in arrays.items():
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        a = np.asarray(value)
        if a.dtype == object:
            raise ValueError(f"array {name!r} has dtype object; only plain numeric, bool or string arrays are saved")
        plain[name] = a
    with _atomic_open(path) as f:
        if compresslevel is None:
            np.savez_compressed(f, **plain)
        else:
            # numpy.savez_compressed's layout (one NAME.npy member per array), at the given level
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel,
                                 allowZip64=True) as zf:
                for name, a in plain.items():
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, a, allow_pickle=False)
    return Path(path)


def save_figure(fig, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG atomically; returns the path. Does not close the figure.

    zlib level 1 (Pillow's default is 6): the same pixels, files about 14 % larger, and the
    run's 17 figures are written about 0.8 s of CPU time faster.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", pil_kwargs={"compress_level": 1})
    return atomic_write_bytes(path, buf.getvalue())
