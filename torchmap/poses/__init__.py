"""Poses: where the robot was at every sample of a loop, with an honest uncertainty.

Takes a loop's commanded wheel speeds and its two mark detections; gives the poses (K+1, 3)
and covariances (K+1, 3, 3) of the unscented loop-closure smoother, the mark observations
(detection lag, the follower's state from its commands), the map-based alignment of every loop,
and the consistency checks (NEES, closure NIS).

- :mod:`.motion`, :mod:`.sigma`, :mod:`.smoother`: differential drive, sigma points, smoother
- :mod:`.markmodel`, :mod:`.follower`: the mark observation; :mod:`.align`: poses from the map
- :mod:`.consistency`: is a pose covariance honest?
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "diff_drive_step": "torchmap.poses.motion",
    "wrap_angle": "torchmap.poses.motion",
    "MerweSigmaPoints": "torchmap.poses.sigma",
    "smooth_loop": "torchmap.poses.smoother",
    "smooth_loop_full": "torchmap.poses.smoother",
    "smooth_loops": "torchmap.poses.smoother",
    "loop_mark_observations": "torchmap.poses.markmodel",
    "fit_follower": "torchmap.poses.follower",
    "LoopTrack": "torchmap.poses.align",
    "align_loops": "torchmap.poses.align",
    "loop_consistency": "torchmap.poses.consistency",
    "closure_nis": "torchmap.poses.consistency",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
