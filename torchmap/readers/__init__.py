"""Readers: every input format into arrays, nothing modelled yet.

Takes bytes and files (the robot's TM1 telemetry, a serial port, CARMEN logs, ROS bags); gives
``RobotSamples`` cut into loops at the marks, or ``LaserScans`` (stamps, poses, ranges, beam
angles) with the reader's counts of what it read and skipped.

- :mod:`.samples`, :mod:`.telemetry`, :mod:`.loops`, :mod:`.record`: the robot's side
- :mod:`.carmen`, :mod:`.rosbag` (with :mod:`.tf`, the bag's transform tree): lidar logs
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use, so that the recorder,
# python -m torchmap.record, imports no torch)
_EXPORTS = {
    "RobotSamples": "torchmap.readers.samples",
    "StreamParser": "torchmap.readers.telemetry",
    "read_recording": "torchmap.readers.telemetry",
    "split_loops": "torchmap.readers.loops",
    "RecorderError": "torchmap.readers.record",
    "LaserScans": "torchmap.readers.carmen",
    "read_carmen": "torchmap.readers.carmen",
    "read_rosbag": "torchmap.readers.rosbag",
    "bag_topics": "torchmap.readers.rosbag",
    "TransformTree": "torchmap.readers.tf",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
