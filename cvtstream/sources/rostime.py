"""Message time stamps as integer nanoseconds, whatever encoding the message came in."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cvtstream.errors import MessageDecodeError

_NS = 1_000_000_000
# ROS 2 (builtin_interfaces/Time), ROS 1 (time), protobuf Timestamp, foxglove JSON.
_SPELLINGS = (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos"), ("sec", "nsec"))


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a decoded time value; an unknown shape is a decode error, not a crash."""
    for sec_name, nsec_name in _SPELLINGS:
        if isinstance(stamp, Mapping):
            if sec_name in stamp and nsec_name in stamp:
                return int(stamp[sec_name]) * _NS + int(stamp[nsec_name])
        elif hasattr(stamp, sec_name) and hasattr(stamp, nsec_name):
            return int(getattr(stamp, sec_name)) * _NS + int(getattr(stamp, nsec_name))
    raise MessageDecodeError(f"unrecognised time value {stamp!r}")
