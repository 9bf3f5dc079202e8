"""Shared test helpers: where the real recordings are (and a skip when they are absent), reading a
written session back, and the ROS 1 PointCloud2 definition the ROS 1 tests generate types from."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA = SHARED / "data"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or a skip saying it is missing (a user's clone has no shared/)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (it lives beside the repo)")
    return path


def read_session(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a ROS 2 MCAP as topic -> [(log_time, decoded message)], in log order."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, m, d in reader.iter_decoded_messages():
            out.setdefault(ch.topic, []).append((m.log_time, d))
    return out


# The full text of ROS 1 sensor_msgs/PointCloud2 with its dependencies, as a bag stores it.
ROS1_POINTCLOUD2 = """\
std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""
