"""A ROS bag as a source: sensor_msgs/LaserScan with poses from /tf or a pose topic (torchmap.readers.rosbag).

Read with the pure-Python ``rosbags`` package (``pip install torchmap[ros]``) into the same
LaserScans a CARMEN log gives, then windowed and mapped as one (torchmap.sources.lidar).
"""

from __future__ import annotations

from torchmap.config import Config, ConfigError, require
from torchmap.readers.rosbag import bag_topics, check_topics, read_rosbag
from torchmap.sources.base import RunContext, Source, SourceRun
from torchmap.sources.lidar import scans_run

__all__ = ["SOURCE", "read_scans"]


def _validate(cfg: Config) -> None:
    require(cfg, cfg.input.path != "", "input.path",
            'a ROS bag (a .bag file or a ROS 2 bag folder) when input.source is "rosbag" (set it with --set input.path=BAG)')
    require(cfg, cfg.input.unit == "m", "input.unit", '"m" when input.source is "rosbag" (REP 103)')


def _check(cfg: Config) -> None:
    """The bag opens and holds the topics, before any work."""
    try:
        topics = bag_topics(cfg.input.path)
    except ImportError as err:
        raise ConfigError(f"input.source: {err}") from None
    except ValueError as err:
        raise ConfigError(f"input.path: {err}") from None
    try:
        check_topics(topics, cfg.input.scan_topic, cfg.input.pose_source)
    except ValueError as err:
        raise ConfigError(f"input.scan_topic / input.pose_source: {err}") from None


def read_scans(cfg: Config):
    """(LaserScans, reader counts) of the config's bag (torchmap.readers.rosbag.read_rosbag)."""
    i = cfg.input
    return read_rosbag(i.path, scan_topic=i.scan_topic, pose_source=i.pose_source, map_frame=i.map_frame,
                       base_frame=i.base_frame, pose_tolerance=i.pose_tolerance,
                       min_scan_interval=i.min_scan_interval)


def _load(ctx: RunContext) -> SourceRun:
    return scans_run(ctx, lambda: read_scans(ctx.cfg))


SOURCE = Source("rosbag", load=_load, validate=_validate, check=_check,
                description="a ROS 1 / ROS 2 bag of sensor_msgs/LaserScan (torchmap.readers.rosbag)")
