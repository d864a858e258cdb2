"""CARMEN lidar logs: reading ``FLASER`` lines into :class:`LaserScans`.

A CARMEN ``FLASER`` line is::

    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp

with n ranges in metres, beams spread evenly over 180 degrees from -90 to +90 degrees about
the laser heading (first and last beam exactly at -90 / +90 degrees, step pi / (n - 1), the
CARMEN convention), ``x y theta`` the (here SLAM-corrected) laser pose [m, m, rad] and
``odom_*`` the raw odometry pose, which is not used.

Time: every scan is stamped with its ``ipc_timestamp``, the time the laser module published the
scan (the closest available stamp to the acquisition time). ``logger_timestamp`` is the time the
logger wrote it; in the shipped logs the two are equal. Some logs carry no usable time (all 0,
all equal, or printed with 6 significant digits so that hundreds of scans share one stamp):
:func:`torchmap.readers.steps.timestamp_report` says so, and :func:`torchmap.readers.steps.step_indices`
then cuts the log into steps by scan count or by passes instead of time windows.

Poses: the corrected poses are treated as exact (known poses, ``pose_points="mean"`` with no
covariance): the logs carry no pose uncertainty, and a SLAM-corrected pose is accurate to a few
centimetres, below the 0.1-0.2 m cells used for lidar maps. The per-step evidence of the scans is
:mod:`torchmap.sensing.scan_evidence`; the laser's range_max, :mod:`torchmap.readers.range_max`.

Units are metres, seconds and radians throughout this module.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import gzip
import math
import os

import torch

from torchmap.readers.steps import timestamp_report
from torchmap.sensing.beam import READING_KEYS, ScanLayout  # READING_KEYS: re-exported, summed per log

__all__ = [
    "READING_KEYS",
    "MALFORMED_KINDS",
    "LaserScans",
    "carmen_beam_angles",
    "read_carmen",
]


#: Kinds of skipped ``FLASER`` lines counted by :func:`read_carmen`.
MALFORMED_KINDS = ("wrong_count", "non_numeric", "non_finite", "other_beam_count")



# Tokens after the ranges: x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp
_N_TAIL = 9


@dataclass(frozen=True)
class LaserScans:
    """The laser scans of one log, in time order.

    Attributes:
        t: (N,) float64 scan times, the ``ipc_timestamp`` of each line  # [s]
        pose: (N, 3) float64 corrected laser poses (x, y, theta)  # [m, m, rad]
        ranges: (N, B) float64 raw range readings  # [m]
        angles: (B,) float64 beam angles relative to the laser heading, -pi/2 .. +pi/2  # [rad]
        max_reading: the largest reading in the log (the sensor's 'no return' value, 50 m or
            51.1 m in the shipped logs; nan for an empty log)  # [m]
        meta: dict: ``path``, ``time_field`` ("ipc_timestamp"), ``n_beams``
    """

    t: torch.Tensor
    pose: torch.Tensor
    ranges: torch.Tensor
    angles: torch.Tensor
    max_reading: float
    meta: dict = field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_beams(self) -> int:
        return int(self.angles.shape[0])


def carmen_beam_angles(n_beams: int) -> torch.Tensor:
    """Beam angles of an ``n_beams`` CARMEN ``FLASER`` scan: evenly from -pi/2 to +pi/2 inclusive.

    Args:
        n_beams: number of readings in the scan (180 or 181 in practice)
    Returns:
        (n_beams,) float64 angles relative to the laser heading  # [rad]
    """
    if int(n_beams) != n_beams or n_beams < 2:
        raise ValueError(f"n_beams must be an integer >= 2, got {n_beams!r}")
    return ScanLayout.fan(int(n_beams), math.pi, endpoint=True).beam_angles


def _open_text(path: str | os.PathLike):
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, "rt", encoding="ascii", errors="replace")


def _parse_flaser(tokens: list[str]) -> tuple[str, tuple | None]:
    """Parse the tokens of one FLASER line; return (kind, record or None)."""
    try:
        n = int(tokens[1])
    except (IndexError, ValueError):
        return "wrong_count", None
    if n < 2 or len(tokens) != 2 + n + _N_TAIL:
        return "wrong_count", None
    try:
        ranges = [float(v) for v in tokens[2 : 2 + n]]
        x, y, theta = (float(v) for v in tokens[2 + n : 5 + n])
        t_ipc = float(tokens[2 + n + 6])
        float(tokens[2 + n + 8])  # the logger timestamp must be a number too
    except ValueError:
        return "non_numeric", None
    values = ranges + [x, y, theta, t_ipc]
    if not all(math.isfinite(v) for v in values):
        return "non_finite", None
    return "ok", (n, t_ipc, (x, y, theta), ranges)


def read_carmen(path: str | os.PathLike) -> tuple[LaserScans, dict]:
    """Read the ``FLASER`` scans of a CARMEN log (plain text or gzip, detected by content).

    Malformed ``FLASER`` lines are counted by kind and skipped, never raised on:
    ``wrong_count`` (beam count not an integer >= 2, or the number of tokens is not
    ``n + 11``, which includes lines cut short), ``non_numeric`` (a range, pose or timestamp
    field that is not a number), ``non_finite`` (NaN or inf in a range, the pose or the
    time). A log that mixes beam counts keeps the scans of its most common count (the first
    one seen on a tie) and counts the others as ``other_beam_count``: one scan layout per log
    keeps the grid builder batched, and real logs mix counts only when a second laser or a
    reconfiguration is involved, which a user should split by hand. A gzip file cut short is
    read up to the cut and counted as ``truncated_gzip``. Scans are sorted by time (stable) when
the timestamps can order them (:func:`timestamp_report` ``orderable``), else kept in file
order; ``scans.meta["timestamps"]`` holds the report and ``meta["order"]`` says which.

    Args:
        path: the log file
    Returns:
        scans: :class:`LaserScans`
        counts: dict of int: ``lines`` (all lines read), ``flaser`` (FLASER lines), ``scans``
            (kept), one entry per malformed kind in :data:`MALFORMED_KINDS`, ``other_messages``
            (ODOM, PARAM, ... lines, ignored), ``comments`` (``#`` and blank lines),
            ``truncated_gzip`` (0 or 1)
    Raises:
        ValueError: if ``path`` is not an existing file.
    """
    if not os.path.isfile(path):
        raise ValueError(f"path must be an existing CARMEN log file, got {str(path)!r}")
    counts = {"lines": 0, "flaser": 0, "scans": 0, "other_messages": 0, "comments": 0, "truncated_gzip": 0}
    counts.update({k: 0 for k in MALFORMED_KINDS})
    records = []
    with _open_text(path) as fh:
        try:
            for line in fh:
                counts["lines"] += 1
                tokens = line.split()
                if not tokens or tokens[0].startswith("#"):
                    counts["comments"] += 1
                    continue
                if tokens[0] != "FLASER":
                    counts["other_messages"] += 1
                    continue
                counts["flaser"] += 1
                kind, rec = _parse_flaser(tokens)
                if rec is None:
                    counts[kind] += 1
                else:
                    records.append(rec)
        except (EOFError, gzip.BadGzipFile):
            counts["truncated_gzip"] = 1

    by_n = Counter(r[0] for r in records)
    if records:
        # most_common keeps insertion order on ties, so the first count seen wins a tie.
        n_keep = by_n.most_common(1)[0][0]
        counts["other_beam_count"] = sum(c for n, c in by_n.items() if n != n_keep)
        records = [r for r in records if r[0] == n_keep]
    else:
        n_keep = 180  # the shipped logs' count; only used to shape the empty tensors
    counts["scans"] = len(records)

    t = torch.tensor([r[1] for r in records], dtype=torch.float64)
    pose = torch.tensor([r[2] for r in records], dtype=torch.float64).reshape(-1, 3)
    ranges = torch.tensor([r[3] for r in records], dtype=torch.float64).reshape(-1, n_keep)
    report = timestamp_report(t)
    if report["orderable"]:
        order = torch.argsort(t, stable=True)
        t, pose, ranges = t[order], pose[order], ranges[order]
    max_reading = float(ranges.max()) if ranges.numel() else float("nan")
    scans = LaserScans(
        t=t,
        pose=pose,
        ranges=ranges,
        angles=carmen_beam_angles(n_keep),
        max_reading=max_reading,
        meta={"path": str(path), "time_field": "ipc_timestamp", "n_beams": n_keep, "timestamps": report,
              "order": "time" if report["orderable"] else "file"},
    )
    return scans, counts
