"""Message decoding: the PointCloud2 fast path agrees with mcap_ros2 on every real cloud."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cvtstream.errors import MessageDecodeError
from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.messages import MessageDecoder, read_pointcloud2_cdr
from tests.conftest import DATA, shared_path

CLOUD_LOGS = [
    "kitti00_sessionB_revisit.mcap",
    "nebula_real_sensor_scans.mcap",
    "nebula_velodyne_packets_decoded.mcap",
    "ouster_real_sensor_scans.mcap",
    "cloudini_real_cdr_pointcloud2.mcap",
]


@pytest.mark.parametrize("name", CLOUD_LOGS)
def test_fast_pointcloud2_equals_mcap_ros2(name: str) -> None:
    path = shared_path("data", "real", name)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        reference = [
            d
            for s, _c, _m, d in reader.iter_decoded_messages(log_time_order=False)
            if s is not None and s.name == "sensor_msgs/msg/PointCloud2"
        ]
    ours = [
        read_pointcloud2_cdr(m.data)
        for m in McapLog(path).messages()
        if m.schema is not None and m.schema.name == "sensor_msgs/msg/PointCloud2"
    ]
    assert len(ours) == len(reference) > 0

    def key(d: Any) -> tuple[int, int, str]:
        return (d.header.stamp.sec, d.header.stamp.nanosec, d.header.frame_id)

    assert all(o is not None for o in ours)
    for fast, ref in zip(sorted(ours, key=key), sorted(reference, key=key), strict=True):
        assert (fast.header.stamp.sec, fast.header.stamp.nanosec) == (
            ref.header.stamp.sec,
            ref.header.stamp.nanosec,
        )
        assert fast.header.frame_id == ref.header.frame_id
        assert (fast.height, fast.width, fast.point_step, fast.row_step) == (
            ref.height,
            ref.width,
            ref.point_step,
            ref.row_step,
        )
        assert [(f.name, f.offset, f.datatype, f.count) for f in fast.fields] == [
            (f.name, f.offset, f.datatype, f.count) for f in ref.fields
        ]
        assert fast.is_bigendian == ref.is_bigendian and fast.is_dense == ref.is_dense
        assert bytes(fast.data) == bytes(ref.data)


def test_fast_path_declines_what_it_cannot_parse() -> None:
    path = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    (msg,) = [m for m in McapLog(path).messages() if m.topic == "/velodyne_points"]
    assert read_pointcloud2_cdr(msg.data) is not None
    assert read_pointcloud2_cdr(msg.data[: len(msg.data) // 2]) is None  # truncated
    assert read_pointcloud2_cdr(memoryview(bytes(msg.data) + b"\0" * 64)) is None  # trailing
    assert read_pointcloud2_cdr(memoryview(b"\x00\x09\x00\x00")) is None  # not CDR


def test_undecodable_payload_is_a_decode_error(tmp_path: Path) -> None:
    path = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    (msg,) = [m for m in McapLog(path).messages() if m.topic == "/velodyne_points"]
    broken = type(msg)(
        msg.channel, msg.schema, msg.log_time, msg.publish_time, msg.sequence, msg.data[:40]
    )
    with pytest.raises(MessageDecodeError):
        MessageDecoder().decode(broken)
    assert DATA.exists()
