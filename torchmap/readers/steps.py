"""A scan log cut into steps: time windows, or scan counts or passes where the stamps are unusable.

Every step is one chain observation of the map's cells, so the cut decides what the HMM sees:
:func:`step_indices` picks the kind (``STEP_KINDS``), :func:`auto_window` the longest window of
``AUTO_WINDOWS`` giving enough non-empty steps, :func:`timestamp_report` whether the stamps can be
used at all. Units: seconds; scans are indices into the log.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "window_indices",
    "STEP_KINDS",
    "timestamp_report",
    "scan_count_indices",
    "pass_indices",
    "AUTO_WINDOWS",
    "AUTO_MIN_STEPS",
    "min_steps_for",
    "auto_window",
    "auto_scans_per_step",
    "step_indices",
]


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
