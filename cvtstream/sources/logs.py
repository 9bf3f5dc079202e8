"""One entry point for every log format: MCAP files, rosbag2 SQLite bags and ROS 1 bags.

Readers of logs (scans, inspection, index planning, readback) open logs through
:func:`open_log` and use only what :class:`~cvtstream.sources.mcap_log.McapLog` and
:class:`~cvtstream.sources.rosbag_log.RosbagLog` both offer, so each reading rule lives once.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypeAlias

from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.rosbag_log import RosbagLog, is_rosbag

__all__ = ["AnyLog", "open_log"]

AnyLog: TypeAlias = McapLog | RosbagLog
"""A log opened for reading, whatever its format."""


def open_log(path: str | Path) -> AnyLog:
    """The log at ``path``: a bag (``.bag``, ``.db3``, a rosbag2 folder) through rosbags,
    anything else as MCAP; raises :class:`~cvtstream.errors.SourceError` if unreadable."""
    path = Path(path)
    return RosbagLog(path) if is_rosbag(path) else McapLog(path)
