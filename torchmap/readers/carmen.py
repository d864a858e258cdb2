"""CARMEN lidar logs: reading ``FLASER`` lines, cutting time windows, one log-odds grid per window.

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
:func:`timestamp_report` says so, the reader then keeps the file order, and
:func:`step_indices` cuts such a log into steps by scan count or by passes of the robot
through places it saw before instead of time windows (never one silent window).

Poses: the corrected poses are treated as exact (known poses, ``pose_points="mean"`` with no
covariance): the logs carry no pose uncertainty, and a SLAM-corrected pose is accurate to a few
centimetres, below the 0.1-0.2 m cells used for lidar maps.

Units are metres, seconds and radians throughout this module.
"""

from __future__ import annotations

import gzip
import math
import os
from collections import Counter
from dataclasses import dataclass, field

import torch

from torchmap.model.grid import Grid
from torchmap.sensing.beam import BeamModel, ScanLayout
from torchmap.sensing.step_evidence import loop_evidence

__all__ = [
    "LaserScans",
    "read_carmen",
    "carmen_beam_angles",
    "window_indices",
    "timestamp_report",
    "scan_count_indices",
    "pass_indices",
    "step_indices",
    "STEP_KINDS",
    "lidar_beam_model",
    "grid_for_scans",
    "build_window_grids",
    "MALFORMED_KINDS",
    "AUTO_WINDOWS",
    "AUTO_MIN_STEPS",
    "min_steps_for",
    "auto_window",
    "auto_scans_per_step",
    "RANGE_MAX_ATOL",
    "RANGE_MAX_RTOL",
    "range_max_tolerance",
    "detect_range_max",
]

#: Kinds of skipped ``FLASER`` lines counted by :func:`read_carmen`.
MALFORMED_KINDS = ("wrong_count", "non_numeric", "non_finite", "other_beam_count")

# Reading counts reported by step_evidence.loop_log_odds (from BeamModel.readings), summed per log.
_READING_KEYS = ("readings", "valid", "hits", "no_return", "nan", "negative", "below_min")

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


def window_indices(t: torch.Tensor, window: float = 120.0, *, keep_empty: bool = True) -> list[torch.Tensor]:
    """Split scan times into fixed windows of ``window`` seconds from the first scan.

    Window k holds the scans with ``t0 + k * window <= t < t0 + (k + 1) * window``, t0 = t.min().
    Empty windows are kept by default: a window is one step of every cell's Markov chain, so
    dropping an empty one would silently make that step twice as long; an empty window gives
    an all-zero log-odds grid, which is exactly "not observed" for the HMM.

    Args:
        t: (N,) scan times  # [s]
        window: window length  # [s], > 0
        keep_empty: keep windows holding no scan (True) or drop them (False)
    Returns:
        list of (n_k,) int64 index tensors into ``t``, in time order (indices sorted)
    Raises:
        ValueError: if ``t`` is not a finite 1-D tensor or ``window`` is not positive.
    """
    t = torch.as_tensor(t, dtype=torch.float64)
    if t.ndim != 1 or not bool(torch.isfinite(t).all()):
        raise ValueError(f"t must be a finite (N,) tensor of times, got shape {tuple(t.shape)}")
    if not (isinstance(window, (int, float)) and math.isfinite(window) and window > 0):
        raise ValueError(f"window must be a positive number of seconds, got {window!r}")
    if t.numel() == 0:
        return []
    k = torch.floor((t - t.min()) / window).to(torch.int64)  # (N,) window of each scan
    n_windows = int(k.max()) + 1
    order = torch.argsort(k, stable=True)
    sizes = torch.bincount(k, minlength=n_windows).tolist()
    parts = [torch.sort(p).values for p in torch.split(order, sizes)]
    if not keep_empty:
        parts = [p for p in parts if p.numel() > 0]
    return parts


#: Ways of cutting a log into steps (``input.step``): "auto" = "time" when the timestamps are
#: usable for the window, else "scans" (and the report says why).
STEP_KINDS = ("auto", "time", "scans", "passes")


def timestamp_report(t: torch.Tensor, window: float | None = None) -> dict:
    """Are these scan times usable to cut the log, and to cut it into windows of ``window`` s?

    Unusable: no scans; all zero; all equal; fewer than half of the scans with a stamp of their
    own (low-precision printing such as ``1.13486e+09``, where hundreds of scans share one value);
    or, for a given window, a typical gap between distinct stamps (their median) of at least
    the window, or all scans in one window (nothing to step through).

    Args:
        t: (N,) scan times in file order  # [s]
        window: the window length  # [s], or None to judge the stamps alone
    Returns:
        dict: ``usable`` (bool), ``orderable`` (bool: the stamps can order the scans: not all
        equal, most scans distinct), ``reason`` (str, None when usable), ``n_scans``,
        ``n_distinct``, ``resolution`` (median gap between distinct sorted stamps [s], nan for
        fewer than two), ``span`` [s], ``shared_fraction`` (fraction of scans sharing their
        stamp), ``n_windows`` (for a given window)
    """
    t = torch.as_tensor(t, dtype=torch.float64).reshape(-1)
    n = int(t.numel())
    rep = {"usable": False, "orderable": False, "reason": None, "n_scans": n, "n_distinct": 0,
           "resolution": math.nan, "span": math.nan, "shared_fraction": math.nan, "n_windows": None}
    if n == 0:
        rep["reason"] = "no scans"
        return rep
    u, counts = torch.unique(t, return_counts=True)
    rep["n_distinct"] = int(u.numel())
    rep["span"] = float(t.max() - t.min())
    rep["shared_fraction"] = float(counts[counts > 1].sum()) / n
    if u.numel() >= 2:
        rep["resolution"] = float(torch.median(u.diff()))
    rep["orderable"] = u.numel() >= 2 and rep["shared_fraction"] < 0.5
    if bool((t == 0).all()):
        rep["reason"] = f"all {n} timestamps are 0"
    elif u.numel() == 1:
        rep["reason"] = f"all {n} timestamps are equal ({float(u[0]):.6g})"
    elif rep["shared_fraction"] >= 0.5:
        rep["reason"] = (f"low-precision timestamps: {n} scans share {rep['n_distinct']} distinct values "
                         f"(median gap {rep['resolution']:.6g} s)")
    elif window is not None:
        n_windows = int(math.floor(rep["span"] / window)) + 1
        rep["n_windows"] = n_windows
        if rep["resolution"] >= window:
            rep["reason"] = (f"timestamps too coarse for {window:g} s windows (median gap between distinct "
                             f"stamps {rep['resolution']:.6g} s)")
        elif n_windows < 2:
            rep["reason"] = f"the log spans {rep['span']:.6g} s, a single window of {window:g} s"
    rep["usable"] = rep["reason"] is None
    return rep


def scan_count_indices(n_scans: int, per_step: int) -> list[torch.Tensor]:
    """Steps of ``per_step`` consecutive scans (in the scans' order); the last may be shorter.

    A last step shorter than half of ``per_step`` is merged into the one before (a step of a
    few scans would be a step of the chain that observes almost nothing).

    Args:
        n_scans: number of scans N
        per_step: scans per step, >= 1
    Returns:
        list of (n_k,) int64 index tensors, covering 0..N-1 in order
    """
    if int(per_step) != per_step or per_step < 1:
        raise ValueError(f"per_step must be a positive integer, got {per_step!r}")
    idx = torch.arange(int(n_scans), dtype=torch.int64)
    parts = list(torch.split(idx, int(per_step)))
    if len(parts) >= 2 and parts[-1].numel() < per_step / 2:
        parts = parts[:-2] + [torch.cat(parts[-2:])]
    return parts


def pass_indices(pose: torch.Tensor, *, radius: float = 3.0, min_travel: float = 20.0,
                 min_scans: int = 5) -> list[torch.Tensor]:
    """Steps by passes: a new step begins when the robot comes back to a place of the current step.

    Scans are taken in order with their cumulative travelled distance s_i (sum of the xy steps
    between consecutive poses). The current step starts at scan a; scan i opens a new step when
    some scan j of the current step (a <= j < i) lies within ``radius`` of it while the robot
    has travelled more than ``min_travel`` since j: the robot has left that place and come back.
    So within one step each place is passed once, and a place seen again belongs to a later
    step: every step is one pass, the unit in which a cell's state can have changed. A step
    shorter than ``min_scans`` scans is not cut (the revisit test waits), and a last step
    shorter than that is merged into the one before.

    Args:
        pose: (N, 3) or (N, 2) poses in order  # [m]
        radius: how close counts as the same place  # [m], > 0
        min_travel: how far the robot must have gone in between  # [m], > radius
        min_scans: smallest number of scans in a step, >= 1
    Returns:
        list of (n_k,) int64 index tensors covering 0..N-1 in order (one step when the robot
        never comes back)
    """
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius must be a positive number of metres, got {radius!r}")
    if not (min_travel > radius and math.isfinite(min_travel)):
        raise ValueError(f"min_travel must be a finite distance > radius, got {min_travel!r}")
    if int(min_scans) != min_scans or min_scans < 1:
        raise ValueError(f"min_scans must be a positive integer, got {min_scans!r}")
    xy = torch.as_tensor(pose, dtype=torch.float64)[:, :2]
    n = int(xy.shape[0])
    if n == 0:
        return []
    s = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum((xy[1:] - xy[:-1]).norm(dim=1), 0)])
    starts = [0]
    a = 0
    for i in range(1, n):
        if i - a < min_scans:
            continue
        near = (xy[a:i] - xy[i]).norm(dim=1) < radius
        far = (s[i] - s[a:i]) > min_travel
        if bool((near & far).any()):
            starts.append(i)
            a = i
    if len(starts) >= 2 and n - starts[-1] < min_scans:
        starts.pop()
    bounds = starts + [n]
    return [torch.arange(bounds[k], bounds[k + 1], dtype=torch.int64) for k in range(len(starts))]


#: ``input.window = "auto"``: the step lengths tried, longest first [s]. The longest one that gives
#: enough steps is used; 120 s, the fixed default, is the longest (on the timed Radish logs a
#: 120 s window holds about 40 scans and the robot covers a few rooms in it).
AUTO_WINDOWS = (120.0, 90.0, 60.0, 45.0, 30.0, 20.0, 15.0, 10.0, 5.0, 2.0, 1.0)

#: ``input.window = "auto"``: the fewest steps a run should have. A held-out score fits on the
#: first steps and scores the later ones, and a chain needs several steps to show a change.
AUTO_MIN_STEPS = 10


def min_steps_for(train_fraction: float, floor: int = AUTO_MIN_STEPS) -> int:
    """The fewest steps T >= ``floor`` whose held-out split has >= 2 training and >= 1 test step.

    The split is the pipeline's: ``n_train = min(T - 1, max(1, int(T * train_fraction)))``
    training steps, the other T - n_train scored.

    Args:
        train_fraction: ``heldout.train_fraction``, in (0, 1)
        floor: the smallest number of steps wanted (:data:`AUTO_MIN_STEPS`)
    Returns:
        T (int)
    Raises:
        ValueError: ``train_fraction`` outside (0, 1) or ``floor`` < 2.
    """
    if not (isinstance(train_fraction, (int, float)) and 0 < train_fraction < 1):
        raise ValueError(f"train_fraction must be a fraction in the open interval (0, 1), got {train_fraction!r}")
    if int(floor) != floor or floor < 2:
        raise ValueError(f"floor must be an integer >= 2, got {floor!r}")
    T = int(floor)
    while min(T - 1, max(1, int(T * train_fraction))) < 2:
        T += 1
    return T


def _nonempty_windows(t: torch.Tensor, window: float) -> int:
    return int(torch.unique(torch.floor((t - t.min()) / window)).numel())


def auto_window(t: torch.Tensor, *, min_steps: int = AUTO_MIN_STEPS,
                windows: tuple[float, ...] = AUTO_WINDOWS) -> tuple[float | None, dict]:
    """The step length of ``input.window = "auto"``: the longest of ``windows`` giving >= ``min_steps`` steps.

    Steps are counted as the windows holding at least one scan (an empty window scores
    nothing). Only windows longer than the stamps' resolution (:func:`timestamp_report`) are
    tried. When none gives ``min_steps`` steps (a short log), the one giving the most steps is
    used (the longest of those) and ``info["reached"]`` is False.

    Args:
        t: (N,) scan times  # [s]
        min_steps: the fewest steps wanted (:func:`min_steps_for`)
        windows: the candidate lengths  # [s], each > 0
    Returns:
        (window [s] or None when the stamps are unusable or no candidate is longer than their
        resolution, info): info holds ``min_steps``, ``reached`` (bool), ``span`` [s],
        ``tried`` ([window, non-empty steps] pairs, longest first), ``reason`` (one sentence)
    """
    t = torch.as_tensor(t, dtype=torch.float64).reshape(-1)
    rep = timestamp_report(t)
    info = {"min_steps": int(min_steps), "reached": False, "span": rep["span"], "tried": [], "reason": None}
    if not rep["usable"]:
        info["reason"] = f"timestamps unusable ({rep['reason']})"
        return None, info
    res = rep["resolution"]
    candidates = sorted((float(w) for w in windows if not (w <= res)), reverse=True)
    if not candidates:
        info["reason"] = f"every candidate window is at most the stamps' resolution ({res:.6g} s)"
        return None, info
    for w in candidates:
        n = _nonempty_windows(t, w)
        info["tried"].append([w, n])
        if n >= min_steps:
            info.update(reached=True, reason=(f"the longest of {_seconds(candidates)} s that cuts the "
                                              f"{rep['span']:.6g} s of scans into at least {min_steps} steps"))
            return w, info
    best = max(info["tried"], key=lambda wn: wn[1])  # first maximum: the longest of the best
    info["reason"] = (f"no window of {_seconds(candidates)} s cuts the {rep['span']:.6g} s of scans into "
                      f"{min_steps} steps; {best[0]:g} s gives the most ({best[1]})")
    return best[0], info


def _seconds(windows) -> str:
    return ", ".join(f"{w:g}" for w in windows)


def auto_scans_per_step(n_scans: int, *, min_steps: int = AUTO_MIN_STEPS, max_per_step: int = 40) -> tuple[int, dict]:
    """Scans per step for ``input.window = "auto"`` on a log without usable stamps.

    The largest count <= ``max_per_step`` (``input.scans_per_step``) whose steps
    (:func:`scan_count_indices`) number at least ``min_steps``; 1 when even that is too few.

    Args:
        n_scans: number of scans N
        min_steps: the fewest steps wanted
        max_per_step: the largest count, >= 1
    Returns:
        (scans per step, info): info holds ``min_steps``, ``reached``, ``n_steps``, ``reason``
    """
    if int(max_per_step) != max_per_step or max_per_step < 1:
        raise ValueError(f"max_per_step must be a positive integer, got {max_per_step!r}")
    for per in range(int(max_per_step), 0, -1):  # at most input.scans_per_step tries, each O(1) steps
        n = len(scan_count_indices(n_scans, per))
        if n >= min_steps:
            return per, {"min_steps": int(min_steps), "reached": True, "n_steps": n,
                         "reason": f"the largest count <= input.scans_per_step = {max_per_step} that cuts the "
                                   f"{n_scans} scans into at least {min_steps} steps"}
    return 1, {"min_steps": int(min_steps), "reached": False, "n_steps": int(n_scans),
               "reason": f"{n_scans} scans cannot make {min_steps} steps; one scan per step"}


def step_indices(
    scans: "LaserScans",
    *,
    step: str = "auto",
    window: float | str = 120.0,
    keep_empty: bool = True,
    scans_per_step: int = 40,
    pass_radius: float = 3.0,
    pass_min_travel: float = 20.0,
    min_steps: int = AUTO_MIN_STEPS,
) -> tuple[list[torch.Tensor], dict]:
    """Cut a log into the steps of every cell's chain: time windows, scan counts or passes.

    ``step="time"``: windows of ``window`` seconds (:func:`window_indices`); refused with a
    message naming the alternatives when the timestamps are unusable (:func:`timestamp_report`).
    ``"scans"``: :func:`scan_count_indices`. ``"passes"``: :func:`pass_indices`. ``"auto"``:
    time windows when the timestamps are usable, else steps of ``scans_per_step`` scans, and
    ``info["message"]`` says why. (Scans rather than passes: on the shipped logs the robot comes
    back to a place only 2-9 times, too few steps for a chain; 40 scans are about 120 s at the
    timed logs' median of 3 s per scan.)

    ``window="auto"`` chooses the step length for at least ``min_steps`` steps: the window by
    :func:`auto_window` (at most 120 s); and when ``step="auto"`` falls back to scan counts
    (unusable stamps), the count by :func:`auto_scans_per_step` (at most ``scans_per_step``).
    An explicit ``step="scans"`` keeps ``scans_per_step`` as given; passes have no length.

    Returns:
        (steps, info): info holds ``kind`` (the kind used), ``requested``, ``timestamps`` (the
        report for the window used), ``message`` (None or what was decided and why), ``n_steps``,
        ``description`` (e.g. "window of 120 s"), ``window`` (the window used [s], None for
        other kinds), ``scans_per_step`` (the count used, None for other kinds), ``auto`` (None,
        or what ``window="auto"`` chose and why: ``choice``, ``reason``, ``reached``,
        ``min_steps``, ...)
    Raises:
        ValueError: an unknown ``step`` or a bad ``window``; "time" with unusable timestamps;
            fewer than 2 steps (with the numbers and what to change).
    """
    if step not in STEP_KINDS:
        raise ValueError(f"step must be one of {STEP_KINDS}, got {step!r}")
    auto = isinstance(window, str)
    if auto and window != "auto":
        raise ValueError(f'window must be a positive number of seconds or "auto", got {window!r}')
    if not auto and not (isinstance(window, (int, float)) and math.isfinite(window) and window > 0):
        raise ValueError(f'window must be a positive number of seconds or "auto", got {window!r}')
    name = scans.meta.get("path", "log")
    auto_info = None
    if auto:
        chosen, auto_info = auto_window(scans.t, min_steps=min_steps) if step in ("auto", "time") else (None, None)
        # Judge the stamps at the chosen window (or, with none, at the longest candidate: its reason is the one to say).
        rep = timestamp_report(scans.t, chosen if chosen is not None else AUTO_WINDOWS[0])
        window_s = chosen
    else:
        rep = timestamp_report(scans.t, window)
        window_s = float(window)
    info = {"requested": step, "timestamps": rep, "message": None, "window": None, "scans_per_step": None,
            "auto": None}
    kind = step
    window_text = '"auto" windows' if auto else f"{window:g} s windows"
    if step == "auto":
        kind = "time" if rep["usable"] else "scans"
    elif step == "time" and not rep["usable"]:
        raise ValueError(f"{name}: cannot cut time windows: {rep['reason']}; "
                         f"set input.step = \"passes\" (the robot coming back to a place) or \"scans\" "
                         f"(input.scans_per_step scans per step), or \"auto\"")
    per_step = int(scans_per_step)
    if kind == "time":
        if auto:
            info["auto"] = {**auto_info, "choice": f"{window_s:g} s"}
        steps = window_indices(scans.t, window_s, keep_empty=keep_empty)
        desc = f"window of {window_s:g} s"
        info["window"] = window_s
    elif kind == "scans":
        if auto and step == "auto":
            per_step, scan_info = auto_scans_per_step(scans.n_scans, min_steps=min_steps, max_per_step=scans_per_step)
            info["auto"] = {**scan_info, "choice": f"{per_step} scans"}
        if step == "auto":
            info["message"] = (f"{name}: timestamps unusable ({rep['reason']}); cutting the log into steps of "
                               f"{per_step} scans instead of {window_text}; input.step = \"passes\" cuts it "
                               f"where the robot comes back to a place")
        steps = scan_count_indices(scans.n_scans, per_step)
        desc = f"{per_step} scans"
        info["scans_per_step"] = per_step
    else:
        steps = pass_indices(scans.pose, radius=pass_radius, min_travel=pass_min_travel)
        desc = f"pass (revisit within {pass_radius:g} m after {pass_min_travel:g} m)"
    info.update(kind=kind, n_steps=len(steps), description=desc)
    if len(steps) < 2:
        hint = {"time": "a shorter input.window", "scans": "a smaller input.scans_per_step",
                "passes": "a smaller input.pass_min_travel or input.step = \"scans\""}[kind]
        raise ValueError(f"{name}: {scans.n_scans} scans make {len(steps)} step(s) "
                         f"({desc}); an HMM needs at least 2: try {hint}")
    return steps, info


#: "At the laser's range_max": a reading within max(RANGE_MAX_ATOL, RANGE_MAX_RTOL * range_max)
#: below the laser's range_max (or above it) is its no-return value, never a hit. 1 cm is the
#: printing resolution of CARMEN logs (ROS float32 ranges are far finer); 0.2 % is about twice
#: the widest spread of a no-return pile-up in the shared Radish logs (edmonton and acapulco
#: read 51.09-51.16 m for 51.15 m: 0.14 %). A true return that close to range_max cannot be told
#: from the laser's clamp, and losing it costs one hit at the edge of the laser's reach.
RANGE_MAX_ATOL = 0.01  # [m]
RANGE_MAX_RTOL = 0.002

# detect_range_max: a pile-up is one reading value held by at least this share of the finite
# readings (and this many), with few readings above it, standing this many times above the
# readings just below it, and read from scans whose poses span at least this distance.
_PILEUP_MIN_SHARE = 1e-3
_PILEUP_MIN_COUNT = 20
_PILEUP_MAX_ABOVE = 0.1  # readings above the pile-up, as a fraction of the pile-up
_PILEUP_MIN_CONTRAST = 10.0
_PILEUP_BAND = 0.1  # the readings just below: from (1 - this) * value to the pile-up
_PILEUP_MIN_SPREAD = 1.0  # [m]


def range_max_tolerance(range_max: float) -> float:
    """How far below a laser's ``range_max`` a reading still counts as "at range_max" [m].

    Args:
        range_max: the laser's range_max  # [m]
    Returns:
        max(:data:`RANGE_MAX_ATOL`, :data:`RANGE_MAX_RTOL` * range_max)  # [m]
    """
    return max(RANGE_MAX_ATOL, RANGE_MAX_RTOL * float(range_max))


def detect_range_max(ranges: torch.Tensor, pose: torch.Tensor | None = None) -> dict:
    """The laser's range_max read from the data: the value its no-return readings pile up at.

    A CARMEN log has no range_max field, but a laser reports "no return" as one fixed value
    (50 m, 51.15 m, 81.91 m, 32.767 m in the shared Radish logs), so its readings pile up at
    the top of their range. The pile-up value v is the largest reading value held by at least
    0.1 % of the finite readings (and at least 20). It is accepted as the laser's range_max only
    if it looks like one: at most 10 % as many readings above v + tol as within tol of v (it is
    the top of the data); its readings within tol stand at least 10 times above the density of
    the readings in the 10 % of range just below (a spike, not the mode of a room's walls); and,
    with poses, the scans holding them span at least 1 m (a wall at a fixed distance from a
    laser that does not move piles up too). tol = :func:`range_max_tolerance` (v).

    Args:
        ranges: (N, B) raw readings  # [m]; NaN and inf are left out
        pose: (N, 3) or (N, 2) laser poses  # [m], or None to skip the motion test
    Returns:
        dict: ``detected`` (bool), ``value`` (the pile-up value [m], None if none), ``tolerance``
        [m], ``count`` (readings within tol of it), ``share`` (of the finite readings), ``above``
        (readings above value + tol), ``contrast`` (count over the density just below, per
        2 tol), ``pose_spread`` (diagonal of the bounding box of the scans holding it [m]),
        ``n_readings`` (finite readings > 0), ``reason`` (one sentence: why it was or was not taken)
    """
    z_all = torch.as_tensor(ranges, dtype=torch.float64)
    finite = torch.isfinite(z_all) & (z_all > 0)
    z = z_all[finite]
    n = int(z.numel())
    out = {"detected": False, "value": None, "tolerance": None, "count": 0, "share": 0.0, "above": 0,
           "contrast": None, "pose_spread": None, "n_readings": n, "reason": None}
    need = max(_PILEUP_MIN_COUNT, math.ceil(_PILEUP_MIN_SHARE * n))
    if n == 0:
        out["reason"] = "no finite reading"
        return out
    values, counts = torch.unique(z, return_counts=True)
    held = values[counts >= need]
    if held.numel() == 0:
        out["reason"] = f"no reading value is held by {need} readings (0.1 % of {n}, at least {_PILEUP_MIN_COUNT})"
        return out
    v = float(held.max())
    tol = range_max_tolerance(v)
    near = (z >= v - tol) & (z <= v + tol)
    count = int(near.sum())
    above = int((z > v + tol).sum())
    lo = (1.0 - _PILEUP_BAND) * v
    band = int(((z >= lo) & (z < v - tol)).sum())
    width = max(v - tol - lo, tol)
    contrast = count / (band * (2 * tol) / width + 1.0)  # +1: a band with no reading is not an infinite contrast
    out.update(value=v, tolerance=tol, count=count, share=count / n, above=above, contrast=contrast)
    if above > _PILEUP_MAX_ABOVE * count:
        out["reason"] = (f"the largest value held by {need} readings, {v:g} m, has {above} readings above it: "
                         f"not the top of the data")
        return out
    if contrast < _PILEUP_MIN_CONTRAST:
        out["reason"] = (f"{v:g} m ({count} readings) stands only {contrast:.3g} times above the readings just "
                         f"below it: a common distance, not a no-return value")
        return out
    if pose is not None:
        rows = torch.nonzero((finite & (z_all >= v - tol) & (z_all <= v + tol)).any(dim=1)).reshape(-1)
        xy = torch.as_tensor(pose, dtype=torch.float64)[rows, :2]
        spread = float((xy.max(dim=0).values - xy.min(dim=0).values).norm()) if rows.numel() else 0.0
        out["pose_spread"] = spread
        if spread < _PILEUP_MIN_SPREAD:
            out["reason"] = (f"{v:g} m ({count} readings) is read from poses within {spread:.3g} m of each other: "
                             f"a surface at a fixed distance cannot be told from a no-return value")
            return out
    out["detected"] = True
    out["reason"] = (f"{count} readings ({100 * count / n:.2f} % of {n}) pile up within {tol:.3g} m of {v:g} m, "
                     f"{contrast:.3g} times the readings just below it and {above} above it")
    return out


def lidar_beam_model(
    *,
    p_occ_hit: float = 0.7,
    p_free_hit: float = 0.3,
    p_occ_pass: float = 0.4,
    p_free_pass: float = 0.6,
    min_range: float = 0.05,
    max_range: float = 15.0,
) -> BeamModel:
    """The beam model with lidar defaults (metres).

    Why these defaults: a 180-beam scan every few seconds puts tens of beams through a cell in
    one window and those beams are far from independent (same pose error, same surface), so the
    per-beam evidence must be mild; hit 0.7 / 0.3 and pass 0.4 / 0.6 (log-odds +0.85 / -0.41,
    the usual lidar occupancy-grid values) keep one window's log-odds in the tens, not the
    hundreds the paper's IR values (0.998 / 0.008) would give. ``max_range`` = 15 m: 96 % of the
    shipped logs' readings are shorter, longer rays are the least accurate (angular error grows
    with range) and cost the most cells to trace; readings >= 15 m, including the 50 / 51.1 m
    'no return' values, become free rays of 15 m with no hit. ``min_range`` = 0.05 m drops only
    zero / garbage readings (the logs' shortest reading is 0.32 m).

    Returns:
        BeamModel
    """
    return BeamModel(
        p_occ_hit=p_occ_hit,
        p_free_hit=p_free_hit,
        p_occ_pass=p_occ_pass,
        p_free_pass=p_free_pass,
        min_range=min_range,
        max_range=max_range,
    )


def grid_for_scans(scans: LaserScans, *, resolution: float = 0.2, margin: float = 15.0) -> Grid:
    """The grid covering every laser pose plus ``margin`` on each side.

    Args:
        scans: the scans
        resolution: cell side  # [m]
        margin: extra border around the poses' bounding box, normally the modelling
            max_range so that every traced ray stays on the grid  # [m]
    Returns:
        Grid
    Raises:
        ValueError: if there are no scans, or resolution / margin are not positive / >= 0.
    """
    if scans.n_scans == 0:
        raise ValueError("scans must hold at least one scan to size a grid")
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"margin must be a non-negative number of metres, got {margin!r}")
    lo = scans.pose[:, :2].min(dim=0).values - margin
    hi = scans.pose[:, :2].max(dim=0).values + margin
    return Grid.covering(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]), resolution)


def build_window_grids(
    scans: LaserScans,
    windows: list[torch.Tensor],
    grid: Grid,
    model: BeamModel,
    *,
    beam_step: int = 1,
    scan_chunk: int = 256,
    hit_rule: str = "end",
) -> tuple[torch.Tensor, dict]:
    """One log-odds grid (and hit / pass counts) per time window, corrected poses taken as exact.

    Every scan of window k is traced through ``model`` by
    :func:`torchmap.sensing.step_evidence.loop_log_odds` with no pose covariance (``pose_points="mean"``) and the laser at the pose itself (mount
    (0, 0, 0)); the window's grid is the sum of its scans' log-odds (independent beams, eq 1).
    Scans of a window are passed ``scan_chunk`` at a time (loop_log_odds bounds its own memory
    further); log-odds add, so the result does not depend on the chunking.

    Args:
        scans: the scans of one log
        windows: list of T index tensors into the scans (from :func:`window_indices`)
        grid: the grid  # [m]
        model: the beam model (metres)
        beam_step: use every ``beam_step``-th beam (1 = all)
        scan_chunk: scans traced at once
        hit_rule: which cell a hit is attributed to (:data:`torchmap.sensing.step_evidence.HIT_RULES`)
    Returns:
        log_odds: (T, H, W) float64, 0 where a window did not observe a cell
        stats: dict: ``n_scans`` list of T scan counts, ``n_beams`` beams per scan used,
            ``readings`` beam-reading counts summed over the log (``readings``, ``valid``,
            ``hits``, ``no_return``, ``nan``, ``negative``, ``below_min``, see
            :meth:`BeamModel.readings`), ``observations`` (T, H, W) int64 number of readings
            whose rays touched each cell in each window, ``hits`` and ``passes`` (T, H, W)
            float64 counts (the evidence of :class:`torchmap.model.evidence.Evidence`)
    Raises:
        ValueError: on a bad ``beam_step`` / ``scan_chunk`` or an index outside the scans.
    """
    if int(beam_step) != beam_step or beam_step < 1:
        raise ValueError(f"beam_step must be a positive integer, got {beam_step!r}")
    if int(scan_chunk) != scan_chunk or scan_chunk < 1:
        raise ValueError(f"scan_chunk must be a positive integer, got {scan_chunk!r}")
    angles = scans.angles[::beam_step]  # (B',)
    ranges_all = scans.ranges[:, ::beam_step]  # (N, B')
    mounts = torch.zeros(angles.shape[0], 3, dtype=torch.float64)  # laser at the logged pose
    H, W = grid.shape
    out = torch.zeros(len(windows), H, W, dtype=torch.float64)
    observations = torch.zeros(len(windows), H, W, dtype=torch.int64)
    hits = torch.zeros(len(windows), H, W, dtype=torch.float64)
    passes = torch.zeros(len(windows), H, W, dtype=torch.float64)
    readings: Counter = Counter()
    for k, idx in enumerate(windows):
        idx = torch.as_tensor(idx, dtype=torch.int64)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= scans.n_scans):
            raise ValueError(f"windows[{k}] holds indices outside [0, {scans.n_scans})")
        for chunk in torch.split(idx, int(scan_chunk)):
            ev = loop_evidence(grid, scans.pose[chunk], None, ranges_all[chunk], angles, mounts, model,
                               pose_points="mean", hit_rule=hit_rule)
            st = ev.stats
            out[k] += ev.log_odds
            hits[k] += ev.hits
            passes[k] += ev.passes
            observations[k] += st["observations"].reshape(H, W)
            for key in _READING_KEYS:
                readings[key] += int(st[key])
    stats = {
        "n_scans": [int(torch.as_tensor(w).numel()) for w in windows],
        "n_beams": int(angles.shape[0]),
        "readings": {key: int(readings[key]) for key in _READING_KEYS},
        "observations": observations,
        "hits": hits,
        "passes": passes,
    }
    return out, stats
