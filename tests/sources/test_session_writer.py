"""SessionWriter and the ROS 2 message definitions: what we write must read back exactly."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cvtstream.errors import InvalidArgumentError, OutputError
from cvtstream.geometry import quat_to_matrix
from cvtstream.sources.ros2_msgdefs import MSGDEFS
from cvtstream.sources.session_writer import SessionWriter, cloud_bytes
from tests.conftest import shared_path


def read_all(path: Path) -> list[tuple[str, str, int, int, Any]]:
    """(topic, schema name, log_time, publish_time, decoded message) of every message."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (ch.topic, sc.name if sc else "", m.log_time, m.publish_time, d)
            for sc, ch, m, d in reader.iter_decoded_messages(log_time_order=False)
        ]


def pose_matrix(pose: Any) -> np.ndarray:
    o, p = pose.orientation, pose.position
    return quat_to_matrix([o.x, o.y, o.z, o.w], [p.x, p.y, p.z])


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def test_round_trip_clouds_poses_and_tf(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(0, 20, (1000, 4)).astype(np.float32)
    b = rng.normal(0, 20, (500, 3))  # float64, no intensity
    b[7] = np.nan
    b[9, 2] = np.inf
    pose_a = make_pose(0.3, (1.0, -2.0, 0.5))
    pose_c = make_pose(-2.9, (100.0, 50.0, -3.0))
    out = tmp_path / "s.mcap"
    stamps = [1_317_354_000_000_000_000, 1_317_354_000_100_000_001, 1_317_354_000_250_000_000]
    with SessionWriter(out, lidar_topic="/velodyne_points", frame_id="velodyne") as w:
        w.write_scan(stamps[0], a, pose_a)
        w.write_scan(stamps[1], b)
        w.write_scan(stamps[2], a[:10], pose_c)
    msgs = read_all(out)

    by_topic: dict[str, list[tuple[str, str, int, int, Any]]] = {}
    for m in msgs:
        by_topic.setdefault(m[0], []).append(m)
    assert set(by_topic) == {"/velodyne_points", "/ground_truth/pose", "/tf"}
    assert {m[1] for m in by_topic["/velodyne_points"]} == {"sensor_msgs/msg/PointCloud2"}
    assert {m[1] for m in by_topic["/ground_truth/pose"]} == {"geometry_msgs/msg/PoseStamped"}
    assert {m[1] for m in by_topic["/tf"]} == {"tf2_msgs/msg/TFMessage"}
    assert [len(by_topic[t]) for t in ("/velodyne_points", "/ground_truth/pose", "/tf")] == [
        3,
        2,
        2,
    ]

    clouds = by_topic["/velodyne_points"]
    expected_points = [a, np.c_[np.delete(b, [7, 9], axis=0), np.zeros(498)], a[:10]]
    for (_, _, log_time, pub_time, msg), stamp, exp in zip(
        clouds, stamps, expected_points, strict=True
    ):
        assert log_time == pub_time == stamp == stamp_ns(msg.header.stamp)
        assert msg.header.frame_id == "velodyne"
        assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
        assert {(f.datatype, f.count) for f in msg.fields} == {(7, 1)}
        assert [f.offset for f in msg.fields] == [0, 4, 8, 12]
        assert (msg.height, msg.point_step, msg.row_step) == (1, 16, 16 * msg.width)
        assert msg.is_dense is True and msg.is_bigendian is False
        got = np.frombuffer(msg.data, dtype="<f4").reshape(-1, 4)
        assert msg.width == got.shape[0] == exp.shape[0]
        np.testing.assert_array_equal(got, exp.astype(np.float32))

    for (_, _, log_time, _, msg), stamp, pose in zip(
        by_topic["/ground_truth/pose"], [stamps[0], stamps[2]], [pose_a, pose_c], strict=True
    ):
        assert log_time == stamp == stamp_ns(msg.header.stamp)
        assert msg.header.frame_id == "map"
        np.testing.assert_allclose(pose_matrix(msg.pose), pose, atol=1e-12)
    for (_, _, log_time, _, msg), stamp, pose in zip(
        by_topic["/tf"], [stamps[0], stamps[2]], [pose_a, pose_c], strict=True
    ):
        (tf,) = msg.transforms
        assert log_time == stamp == stamp_ns(tf.header.stamp)
        assert (tf.header.frame_id, tf.child_frame_id) == ("map", "velodyne")
        tr, q = tf.transform.translation, tf.transform.rotation
        tf_pose = quat_to_matrix([q.x, q.y, q.z, q.w], [tr.x, tr.y, tr.z])
        np.testing.assert_allclose(tf_pose, pose, atol=1e-12)


def test_structured_clouds_are_written_as_the_driver_laid_them_out(tmp_path: Path) -> None:
    """A driver's point type (padding, integer fields, organized rows) goes out as it is."""
    from cvtstream.sources.scans import read_scans

    point = np.dtype(
        {"names": ["x", "y", "z", "ring"], "formats": ["<f4", "<f4", "<f4", "<u2"],
         "offsets": [0, 4, 8, 16], "itemsize": 20}
    )  # fmt: skip
    cloud = np.zeros((2, 3), dtype=point)
    cloud["x"] = [[1, 2, 0], [4, 5, 6]]
    cloud["ring"] = [[0, 0, 0], [1, 1, 1]]
    out = tmp_path / "organized.mcap"
    with SessionWriter(out, lidar_topic="/points") as w:
        w.write_scan(5_000_000_000, cloud, log_time_ns=5_100_000_000)
    ((topic, _, log_time, _, msg),) = read_all(out)
    assert (topic, log_time) == ("/points", 5_100_000_000)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (2, 3, 20, 60)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("ring", 16, 4)
    ]  # fmt: skip
    (scan,) = read_scans(out, poses="none")
    assert scan.stamp_ns == 5_000_000_000 and scan.log_time_ns == 5_100_000_000
    assert scan.points[:, 0].tolist() == [1, 2, 4, 5, 6]  # (0, 0, 0): no return, dropped
    with pytest.raises(InvalidArgumentError, match="cannot carry"):
        bad = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("c", "<c8")])
        w2 = SessionWriter(tmp_path / "bad.mcap")
        try:
            w2.write_scan(1, bad)
        finally:
            w2.abort()


def test_summary_has_chunk_indexes_and_statistics(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    pts = np.random.default_rng(2).normal(size=(20_000, 4)).astype(np.float32)
    with SessionWriter(out, chunk_size=256 * 1024) as w:
        for i in range(5):
            w.write_scan(i * 100_000_000, pts, np.eye(4))
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 15
    assert len(summary.chunk_indexes) >= 5  # 320 kB per cloud > chunk size
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert sorted(s.name for s in summary.schemas.values()) == [
        "geometry_msgs/msg/PoseStamped",
        "sensor_msgs/msg/PointCloud2",
        "tf2_msgs/msg/TFMessage",
    ]
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}


def test_exception_inside_with_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    with pytest.raises(RuntimeError, match="boom"), SessionWriter(out) as w:
        w.write_scan(1, np.zeros((10, 3), np.float32))
        assert w.temp_path.exists()
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_abort_keeps_an_existing_target_untouched(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    out.write_bytes(b"previous session")
    with pytest.raises(InvalidArgumentError), SessionWriter(out) as w:
        w.write_scan(1, np.zeros((10, 3), np.float32))
        w.write_scan(2, np.zeros((10, 2), np.float32))  # bad shape
    assert out.read_bytes() == b"previous session"
    assert list(tmp_path.iterdir()) == [out]


def test_failed_rename_removes_temp_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "s.mcap"

    def fail(*_args: object) -> None:
        raise OSError(28, "No space left on device")

    w = SessionWriter(out)
    w.write_scan(1, np.zeros((10, 3), np.float32))
    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(
        OutputError, match=r"s\.mcap: cannot write: No space left on device \(disk full"
    ):
        w.close()
    assert list(tmp_path.iterdir()) == []


def test_close_replaces_target_and_is_idempotent(tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    out.write_bytes(b"old")
    w = SessionWriter(out)
    w.write_scan(5, np.ones((3, 4), np.float32))
    w.close()
    w.close()
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert [m[2] for m in read_all(out)] == [5]
    with pytest.raises(InvalidArgumentError, match="closed"):
        w.write_scan(6, np.ones((3, 4), np.float32))


def test_missing_output_folders_are_created(tmp_path: Path) -> None:
    out = tmp_path / "no" / "such" / "s.mcap"
    with SessionWriter(out) as w:
        w.write_scan(0, np.zeros((3, 3), np.float32))
    assert out.is_file()


def test_unwritable_output_is_an_output_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OutputError, match=r"s\.mcap: cannot write: \S+/file: File exists"):
        SessionWriter(blocker / "s.mcap")  # a file where the folder should be


@pytest.mark.parametrize(
    ("points", "stamp", "pose", "match"),
    [
        (np.zeros((4, 2), np.float32), 0, None, "shape"),
        (np.zeros((4, 3), np.int32), 0, None, "float"),
        (np.zeros((4, 3), np.float32), -1, None, "outside"),
        (np.zeros((4, 3), np.float32), 2**31 * 10**9, None, "outside"),
        (np.zeros((4, 3), np.float32), 0, np.eye(3), "4x4"),
        (np.zeros((4, 3), np.float32), 0, np.full((4, 4), np.nan), "finite"),
    ],
)
def test_bad_arguments_write_nothing(
    tmp_path: Path, points: np.ndarray, stamp: int, pose: np.ndarray | None, match: str
) -> None:
    out = tmp_path / "s.mcap"
    with SessionWriter(out) as w:
        with pytest.raises(InvalidArgumentError, match=match):
            w.write_scan(stamp, points, pose)
        w.write_scan(7, np.ones((2, 3), np.float32))
    assert [(m[0], m[2]) for m in read_all(out)] == [("/points", 7)]


def test_topic_cannot_change_schema(tmp_path: Path) -> None:
    with SessionWriter(tmp_path / "s.mcap") as w:
        w.write_scan(1, np.ones((2, 3), np.float32))
        with pytest.raises(InvalidArgumentError, match="already carries"):
            w.write_message("/points", "nav_msgs/msg/Odometry", {}, 2)
        with pytest.raises(InvalidArgumentError, match="unknown schema"):
            w.write_message("/x", "std_msgs/msg/String", {"data": "x"}, 2)


def test_every_msgdef_round_trips_through_mcap_ros2(tmp_path: Path) -> None:
    header = {"stamp": {"sec": 12, "nanosec": 345}, "frame_id": "map"}
    cov = [float(i) for i in range(36)]
    messages: dict[str, dict[str, Any]] = {
        "nav_msgs/msg/Odometry": {
            "header": header,
            "child_frame_id": "base_link",
            "pose": {
                "pose": {
                    "position": {"x": 1.0, "y": 2.0, "z": 3.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.6, "w": 0.8},
                },
                "covariance": cov,
            },
            "twist": {
                "twist": {
                    "linear": {"x": 0.5, "y": 0, "z": 0},
                    "angular": {"x": 0, "y": 0, "z": 1},
                },
                "covariance": cov[::-1],
            },
        },
        "sensor_msgs/msg/NavSatFix": {
            "header": header,
            "status": {"status": -1, "service": 1},
            "latitude": 49.0,
            "longitude": 8.4,
            "altitude": 112.5,
            "position_covariance": [0.1] * 9,
            "position_covariance_type": 2,
        },
        "geometry_msgs/msg/PoseStamped": {
            "header": header,
            "pose": {
                "position": {"x": 1.0, "y": 2.0, "z": 3.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        },
    }
    assert set(MSGDEFS) == {
        "sensor_msgs/msg/PointCloud2",
        "geometry_msgs/msg/PoseStamped",
        "tf2_msgs/msg/TFMessage",
        "nav_msgs/msg/Odometry",
        "sensor_msgs/msg/NavSatFix",
    }
    out = tmp_path / "s.mcap"
    with SessionWriter(out) as w:
        for i, (name, msg) in enumerate(messages.items()):
            w.write_message(f"/t{i}", name, msg, 12_000_000_345)
    got = {m[1]: m for m in read_all(out)}
    assert set(got) == set(messages)
    odom = got["nav_msgs/msg/Odometry"][4]
    assert odom.child_frame_id == "base_link"
    assert list(odom.pose.covariance) == cov
    assert odom.pose.pose.orientation.z == 0.6 and odom.twist.twist.angular.z == 1.0
    fix = got["sensor_msgs/msg/NavSatFix"][4]
    assert (fix.status.status, fix.status.service) == (-1, 1)
    assert (fix.latitude, fix.longitude, fix.altitude) == (49.0, 8.4, 112.5)
    assert fix.position_covariance_type == 2 and list(fix.position_covariance) == [0.1] * 9
    for _, name, log_time, _, msg in got.values():
        assert log_time == 12_000_000_345 == stamp_ns(msg.header.stamp), name


def test_msgdefs_equal_those_in_a_real_session() -> None:
    with shared_path("data", "real", "kitti00_sessionA_first_pass.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {s.name: s.data.decode() for s in summary.schemas.values()}
    assert len(schemas) == 3
    for name, text in schemas.items():
        assert MSGDEFS[name] == text, name


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from([np.float32, np.float64]),
        shape=st.tuples(st.integers(0, 40), st.integers(3, 6)),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=32),
    )
)
def test_cloud_bytes_keeps_exactly_the_finite_points(points: np.ndarray) -> None:
    data, n = cloud_bytes(points)
    got = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    keep = np.isfinite(points[:, :3]).all(axis=1)
    assert n == got.shape[0] == int(keep.sum())
    np.testing.assert_array_equal(got[:, :3], points[keep, :3].astype(np.float32))
    if points.shape[1] >= 4:
        inten = points[keep, 3].astype(np.float32)
        np.testing.assert_array_equal(got[:, 3], np.where(np.isfinite(inten), inten, 0))
    else:
        assert not got[:, 3].any()
    assert np.isfinite(got).all()


def test_float64_beyond_float32_range_is_dropped() -> None:
    pts = np.array([[1.0, 2.0, 3.0], [1e300, 0.0, 0.0], [4.0, 5.0, 6.0]])
    data, n = cloud_bytes(pts)
    assert n == 2
    np.testing.assert_array_equal(
        np.frombuffer(data, "<f4").reshape(-1, 4), [[1, 2, 3, 0], [4, 5, 6, 0]]
    )


def test_finished_log_is_world_readable(tmp_path: Path) -> None:
    with SessionWriter(tmp_path / "s.mcap") as w:
        w.write_scan(1, np.ones((2, 3), np.float32))
    assert (tmp_path / "s.mcap").stat().st_mode & 0o777 == 0o644
