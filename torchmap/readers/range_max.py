"""The laser's range_max, read from the readings when the log does not state it.

A laser reports 'no return' as a reading at its range_max, which a beam model must not take
for a hit: :func:`detect_range_max` finds the pile-up of readings at one value at the top of the
range, :func:`range_max_tolerance` how close to it a reading counts as one. Units: metres.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "RANGE_MAX_ATOL",
    "RANGE_MAX_RTOL",
    "range_max_tolerance",
    "detect_range_max",
]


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
