"""read_scans end to end: real recordings, generated logs, bad clouds, pose association."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.sources.scans import read_scans
from cvtstream.sources.session_writer import SessionWriter
from tests.conftest import ROS1_POINTCLOUD2, shared_path

KITTI_T0_NS = 1_317_354_000 * 1_000_000_000
KITTI_A_FRAMES = [0, 5, 15, 52, 88, 94, 95, 198, 199, 850]


def _ros2_clouds(path: Path) -> list[tuple[str, Any]]:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (c.topic, d)
            for s, c, _m, d in reader.iter_decoded_messages()
            if s is not None and s.name == "sensor_msgs/msg/PointCloud2"
        ]


def test_kitti_session_scans_and_tf_poses() -> None:
    path = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    reader = read_scans(path)
    scans = list(reader)
    assert [s.seq for s in scans] == list(range(10))
    assert {s.session for s in scans} == {"kitti00_sessionA_first_pass"}
    assert {s.topic for s in scans} == {"/velodyne_points"}
    assert all(s.points.dtype == np.float32 and s.points.shape[1] == 4 for s in scans)
    assert all(s.pose is not None and s.pose_source and "tf" in s.pose_source for s in scans)
    frame52 = scans[KITTI_A_FRAMES.index(52)]
    assert frame52.pose is not None
    np.testing.assert_allclose(frame52.pose[:3, 3], [48.587, 2.796, 1.334], atol=2e-3)
    assert frame52.frame_id == "velodyne"
    assert reader.report.logs[0].ok and reader.report.logs[0].scans == 10


def test_tf_and_pose_topic_agree_on_kitti() -> None:
    path = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    by_tf = list(read_scans(path, poses="tf"))
    by_topic = list(read_scans(path, poses="topic:/ground_truth/pose"))
    for a, b in zip(by_tf, by_topic, strict=True):
        assert a.pose is not None and b.pose is not None
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)


def test_kitti_revisit_is_three_metres_from_frame_52() -> None:
    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    b = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    scans = list(read_scans([a, b]))
    assert [s.session for s in scans].count("kitti00_sessionB_revisit") == 1
    f52 = next(s for s in scans if s.session.endswith("A_first_pass") and s.seq == 3)
    f4501 = next(s for s in scans if s.session.endswith("B_revisit"))
    assert f52.pose is not None and f4501.pose is not None
    gap = float(np.linalg.norm(f52.pose[:3, 3] - f4501.pose[:3, 3]))
    assert gap == pytest.approx(3.0, abs=0.1)


def test_external_kitti_pose_file_matches_by_stamp() -> None:
    path = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    poses_path = shared_path("data", "real", "kitti00_gt_poses_with_times.txt")
    rows = np.loadtxt(poses_path)
    scans = list(read_scans(path, poses=poses_path, pose_time_offset_ns=KITTI_T0_NS))
    for scan, frame in zip(scans, KITTI_A_FRAMES, strict=True):
        assert scan.pose is not None
        np.testing.assert_allclose(scan.pose[:3, :4], rows[frame, 1:].reshape(3, 4), atol=1e-6)
    # The same file without the offset covers none of the stamps: no pose, counted.
    reader = read_scans(path, poses=poses_path)
    assert all(s.pose is None for s in reader)
    assert sum(reader.report.logs[0].without_pose.values()) == 10


def test_kitti_reverse_revisit_pair_reads() -> None:
    a = shared_path("data", "real", "kitti08_sessionA.mcap")
    b = shared_path("data", "real", "kitti08_sessionB_reverse_revisit.mcap")
    (sa,) = list(read_scans(a))
    (sb,) = list(read_scans(b))
    assert sa.pose is not None and sb.pose is not None
    # 3.64 m between the camera poses of KITTI's ground truth; the logs carry LiDAR poses, and
    # the LiDAR sits ~0.27 m behind the camera, so turned ~150 degrees the gap shrinks to 3.09 m.
    gap = float(np.linalg.norm(sa.pose[:3, 3] - sb.pose[:3, 3]))
    assert gap == pytest.approx(3.09, abs=0.02)
    yaw = np.degrees(
        np.arctan2(sa.pose[1, 0], sa.pose[0, 0]) - np.arctan2(sb.pose[1, 0], sb.pose[0, 0])
    )
    assert abs((yaw + 180) % 360 - 180) > 120  # driven the other way round


@pytest.mark.parametrize(
    "name",
    [
        "nebula_real_sensor_scans.mcap",
        "nebula_velodyne_packets_decoded.mcap",
        "ouster_real_sensor_scans.mcap",
        "cloudini_real_cdr_pointcloud2.mcap",
    ],
)
def test_every_real_sensor_cloud_decodes(name: str) -> None:
    path = shared_path("data", "real", name)
    expected = _ros2_clouds(path)
    reader = read_scans(path)
    scans = list(reader)
    assert len(scans) == len(expected)
    assert reader.report.logs[0].skipped == {}
    for scan in scans:
        assert scan.num_points > 1000
        assert np.isfinite(scan.points[:, :3]).all()
        ranges = np.linalg.norm(scan.points[:, :3], axis=1)
        assert np.median(ranges) < 200.0


def test_ouster_clouds_lose_exactly_their_nan_points() -> None:
    path = shared_path("data", "real", "ouster_real_sensor_scans.mcap")
    expected_kept = []
    expected_dropped = 0
    for _topic, msg in _ros2_clouds(path):
        raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(-1, msg.point_step)
        xyz = raw[:, :12].copy().view(np.float32).reshape(-1, 3)
        finite = np.isfinite(xyz).all(axis=1)
        expected_kept.append(int(finite.sum()))
        expected_dropped += int((~finite).sum())
    reader = read_scans(path)
    scans = list(reader)
    assert [s.num_points for s in scans] == expected_kept
    assert reader.report.logs[0].nonfinite_points == expected_dropped > 0
    assert all(s.points.shape[1] == 3 for s in scans)  # Ouster has reflectivity, no intensity


def test_nebula_clouds_match_driver_pcd_ground_truth() -> None:
    from cvtstream.sources.datasets.pcd import read_pcd

    path = shared_path("data", "real", "nebula_real_sensor_scans.mcap")
    pcd_dir = shared_path("data", "real", "nebula-pcd")
    scans = {s.topic: s for s in read_scans(path)}
    assert len(scans) == 12
    for topic, scan in scans.items():
        vendor, model = topic.strip("/").split("/")[:2]
        truth = read_pcd(pcd_dir / f"{vendor}_{model}.pcd")
        np.testing.assert_array_equal(scan.points[:, :3], truth[:, :3], err_msg=topic)


def test_topic_filter_and_time_window() -> None:
    path = shared_path("data", "real", "nebula_real_sensor_scans.mcap")
    only = list(read_scans(path, topic="/hesai/xt32/points"))
    assert [s.topic for s in only] == ["/hesai/xt32/points"]
    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    all_scans = list(read_scans(kitti))
    start, end = all_scans[2].log_time_ns, all_scans[5].log_time_ns
    window = list(read_scans(kitti, start_ns=start, end_ns=end))
    assert [s.seq for s in window] == [2, 3, 4]  # seq keeps its place in the whole log
    assert all(s.pose is not None for s in window)


@pytest.mark.parametrize("poses", ["auto", "none"])
def test_windows_of_a_many_chunk_log_number_scans_as_the_whole_log(
    tmp_path: Path, poses: str
) -> None:
    path = tmp_path / "long.mcap"
    with SessionWriter(path, lidar_topic="/points", chunk_size=20_000) as writer:
        for i in range(120):  # 30 s at 4 Hz, a chunk every 2-3 scans
            pose = np.eye(4)
            pose[0, 3] = float(i)
            points = np.random.default_rng(i).normal(size=(500, 4)).astype(np.float32)
            writer.write_scan(1_000_000_000 + i * 250_000_000, points, pose)
    assert len(McapLog(path).chunk_spans() or []) > 30
    whole = {s.log_time_ns: s.seq for s in read_scans(path, poses=poses)}
    assert sorted(whole.values()) == list(range(120))
    times = sorted(whole)
    for a, b in ((0, 7), (50, 51), (60, 119), (100, 120)):
        end = times[b] if b < len(times) else None
        window = list(read_scans(path, poses=poses, start_ns=times[a], end_ns=end))
        assert [s.seq for s in window] == list(range(a, b)), (a, b)
        if poses == "auto":
            assert all(s.pose is not None and s.pose[0, 3] == s.seq for s in window)


def _write_session(path: Path, n: int, *, step_ns: int = 100_000_000) -> None:
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as writer:
        for i in range(n):
            pose = np.eye(4)
            pose[0, 3] = float(i)
            points = np.random.default_rng(i).normal(size=(500, 4)).astype(np.float32) * 10
            writer.write_scan(1_000_000_000 + i * step_ns, points, pose)


def test_a_bad_log_among_good_ones_is_reported_and_skipped(tmp_path: Path) -> None:
    good = tmp_path / "good.mcap"
    _write_session(good, 5)
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a log")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    reader = read_scans([bad, cut, good, tmp_path / "missing.mcap"])
    scans = list(reader)
    by_session: dict[str, int] = {}
    for s in scans:
        by_session[s.session] = by_session.get(s.session, 0) + 1
    assert by_session["good"] == 5
    assert by_session.get("bad", 0) == 0
    failed = reader.report.failed
    assert any("missing.mcap" in f for f in failed)
    assert any("bad.mcap" in f and "not an MCAP" in f for f in failed)
    cut_report = next(r for r in reader.report.logs if r.path.endswith("cut.mcap"))
    assert cut_report.damage and cut_report.damage[-1].stopped


def test_interpolated_pose_between_sparse_pose_messages(tmp_path: Path) -> None:
    path = tmp_path / "sparse.mcap"
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as writer:
        pts = np.ones((10, 3), np.float32)
        for i in range(11):  # poses at 0, 1 s, ..., 10 s (x = 10 m/s)
            pose = np.eye(4)
            pose[0, 3] = 10.0 * i
            tf = {
                "header": {"stamp": {"sec": i, "nanosec": 0}, "frame_id": "map"},
                "child_frame_id": "lidar",
                "transform": {
                    "translation": {"x": 10.0 * i, "y": 0.0, "z": 0.0},
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            writer.write_message(
                "/tf", "tf2_msgs/msg/TFMessage", {"transforms": [tf]}, i * 1_000_000_000
            )
            if i < 10:
                writer.write_scan(i * 1_000_000_000 + 250_000_000, pts)
        writer.write_scan(12 * 1_000_000_000, pts)  # after the last pose
    reader = read_scans(path)
    scans = list(reader)
    assert len(scans) == 11
    for i, scan in enumerate(scans[:10]):
        assert scan.pose is not None
        assert scan.pose[0, 3] == pytest.approx(10.0 * i + 2.5)
    assert scans[10].pose is None
    assert sum(reader.report.logs[0].without_pose.values()) == 1


def _bad_cloud(**overrides: Any) -> dict[str, Any]:
    fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")]
    cloud = {
        "header": {"stamp": {"sec": 5, "nanosec": 0}, "frame_id": "lidar"},
        "height": 1,
        "width": 10,
        "fields": fields,
        "is_bigendian": False,
        "point_step": 12,
        "row_step": 120,
        "data": bytes(120),
        "is_dense": True,
    }
    cloud.update(overrides)
    return cloud


def test_bad_point_cloud_layouts_are_skipped_with_a_clear_message(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "layouts.mcap"
    xy_only = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xy")]
    past = [
        {"name": n, "offset": 4 * i + 4, "datatype": 7, "count": 1} for i, n in enumerate("xyz")
    ]
    bad = [
        _bad_cloud(fields=xy_only),  # no z
        _bad_cloud(data=bytes(100)),  # data length disagrees with width * point_step
        _bad_cloud(fields=past),  # z runs past point_step
    ]
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as writer:
        writer.write_message("/points", "sensor_msgs/msg/PointCloud2", _bad_cloud(), 1)
        for i, cloud in enumerate(bad):
            writer.write_message("/points", "sensor_msgs/msg/PointCloud2", cloud, 2 + i)
        writer.write_message("/points", "sensor_msgs/msg/PointCloud2", _bad_cloud(), 10)
    reader = read_scans(path, poses="none")
    scans = list(reader)
    assert [s.seq for s in scans] == [0, 4]
    report = reader.report.logs[0]
    assert report.skipped["bad point cloud"] == 3
    assert len(report.problems) == 3
    for problem, seq in zip(report.problems, (1, 2, 3), strict=True):
        assert str(path) in problem and f"/points #{seq}" in problem
    assert "'z'" in report.problems[0] or " z" in report.problems[0]
    assert "length" in report.problems[1] or "bytes" in report.problems[1]
    assert "point_step" in report.problems[2]
    assert len([r for r in caplog.records if r.levelname == "WARNING"]) >= 3


def test_ros1_and_foxglove_clouds_are_found_by_schema(tmp_path: Path) -> None:
    import base64

    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap.writer import Writer
    from mcap_protobuf.writer import Writer as ProtobufWriter

    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    proto_path = tmp_path / "foxglove_proto.mcap"
    with proto_path.open("wb") as f:
        writer = ProtobufWriter(f)
        msg = PointCloud(frame_id="lidar", point_stride=12, data=pts.tobytes())
        msg.timestamp.FromNanoseconds(7)
        for i, name in enumerate("xyz"):
            msg.fields.append(
                PackedElementField(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
            )
        writer.write_message("/cloud", msg, log_time=7, publish_time=7)
        writer.finish()
    json_path = tmp_path / "foxglove_json.mcap"
    with json_path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.PointCloud", "jsonschema", b"{}")
        cid = w.register_channel("/cloud_json", "json", sid)
        body = {
            "timestamp": {"sec": 0, "nsec": 9},
            "frame_id": "lidar",
            "point_stride": 12,
            "fields": [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate("xyz")],
            "data": base64.b64encode(pts.tobytes()).decode(),
        }
        w.add_message(cid, log_time=9, data=json.dumps(body).encode(), publish_time=9)
        w.finish()
    ros1_path = tmp_path / "ros1.mcap"
    _write_ros1_cloud(ros1_path, pts)
    for path, topic, stamp in (
        (proto_path, "/cloud", 7),
        (json_path, "/cloud_json", 9),
        (ros1_path, "/velodyne_points", 11),
    ):
        (scan,) = list(read_scans(path, poses="none"))
        assert scan.topic == topic and scan.stamp_ns == stamp
        np.testing.assert_array_equal(scan.points, pts)


def _write_ros1_cloud(path: Path, pts: np.ndarray) -> None:
    from io import BytesIO

    from mcap.writer import Writer
    from mcap_ros1._vendor.genpy.dynamic import generate_dynamic

    types = generate_dynamic("sensor_msgs/PointCloud2", ROS1_POINTCLOUD2)
    cloud_t, field_t = types["sensor_msgs/PointCloud2"], types["sensor_msgs/PointField"]
    msg = cloud_t()
    msg.header.stamp.secs, msg.header.stamp.nsecs = 0, 11
    msg.header.frame_id = "velodyne"
    msg.height, msg.width = 1, len(pts)
    msg.fields = [field_t(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    msg.point_step, msg.row_step = 12, 12 * len(pts)
    msg.data = pts.tobytes()
    msg.is_dense = True
    buf = BytesIO()
    msg.serialize(buf)
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="ros1")
        sid = writer.register_schema(
            "sensor_msgs/PointCloud2", "ros1msg", ROS1_POINTCLOUD2.encode()
        )
        cid = writer.register_channel("/velodyne_points", "ros1", sid)
        writer.add_message(cid, log_time=11, data=buf.getvalue(), publish_time=11)
        writer.finish()


def test_pose_file_by_index_only_for_the_whole_sequence(tmp_path: Path) -> None:
    log = tmp_path / "five.mcap"
    _write_session(log, 5)
    rows = []
    for i in range(5):
        m = np.eye(4)[:3]
        m[1, 3] = 100.0 + i
        rows.append(" ".join(f"{v:.6f}" for v in m.ravel()))
    whole, short = tmp_path / "poses.txt", tmp_path / "short.txt"
    whole.write_text("\n".join(rows) + "\n")
    short.write_text("\n".join(rows[:4]) + "\n")
    scans = list(read_scans(log, poses=read_pose_file(whole)))
    assert [s.pose[1, 3] for s in scans if s.pose is not None] == [
        100.0,
        101.0,
        102.0,
        103.0,
        104.0,
    ]
    # One pose short: which scan lacks its pose cannot be told, so none gets a guessed one.
    reader = read_scans(log, poses=read_pose_file(short))
    assert list(reader) == []
    error = reader.report.logs[0].error or ""
    assert "short.txt has 4 poses without times" in error and "/points 5" in error


def test_a_kitti_pose_file_without_times_is_refused_for_one_revisit_frame() -> None:
    # The log is frame 4501 alone; by order it would silently get frame 0's pose.
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    poses = shared_path("data", "real", "kitti00_gt_poses.csv")
    reader = read_scans(log, poses=poses)
    assert list(reader) == []
    assert "4541 poses without times" in (reader.report.logs[0].error or "")
    assert reader.report.failed and "/velodyne_points 1" in reader.report.failed[0]
    timed = shared_path("data", "real", "kitti00_gt_poses_with_times.txt")
    (scan,) = read_scans(log, poses=timed, pose_time_offset_ns=KITTI_T0_NS)
    assert scan.pose is not None
    want = np.loadtxt(timed)[4501, 1:].reshape(3, 4)
    np.testing.assert_allclose(scan.pose[:3, :4], want, atol=1e-6)


def test_nav2_poses_through_the_project_reader() -> None:
    from cvtstream.sources.pose_samples import PoseSample
    from cvtstream.sources.pose_source import Tf
    from cvtstream.sources.pose_tracker import LookupStatus, PoseTracker
    from cvtstream.sources.scans import iter_pose_samples

    path = shared_path("data", "poses", "nav2_turtlebot.mcap")
    samples = list(iter_pose_samples(path))
    forever = 10**15
    tf_odom = PoseTracker(Tf(), fixed_frame="odom", horizon_ns=forever)
    tf_map = PoseTracker(Tf(), fixed_frame="map", horizon_ns=forever)
    for sample in samples:
        tf_odom.add(sample)
        tf_map.add(sample)
    odom = [s for s in samples if isinstance(s, PoseSample) and s.source == "/odom"]
    amcl = [s for s in samples if isinstance(s, PoseSample) and s.source == "/amcl_pose"]
    assert len(odom) == 2639 and len(amcl) == 135
    # /odom and the tf chain odom -> base_link are the same data.
    for sample in odom[::50]:
        result = tf_odom.lookup("base_link", sample.stamp_ns, final=True)
        assert result.status is LookupStatus.READY and result.matrix is not None
        np.testing.assert_allclose(result.matrix, sample.matrix, atol=1e-9)
    # amcl's estimate and the tf chain map -> base_link agree to centimetres.
    gaps = []
    for sample in amcl:
        result = tf_map.lookup("base_link", sample.stamp_ns, final=True)
        if result.status is LookupStatus.READY and result.matrix is not None:
            gaps.append(float(np.linalg.norm(result.matrix[:3, 3] - sample.matrix[:3, 3])))
    assert len(gaps) >= 130
    assert float(np.median(gaps)) < 0.05 and max(gaps) < 0.2


def _write_big_log(path: Path, scans: int, points: int, *, summary: bool) -> None:
    """A log of ``scans`` PointCloud2 messages with tf, written with or without a summary."""
    from mcap.writer import IndexType, Writer

    from cvtstream.sources.ros2_msgdefs import MSGDEFS
    from cvtstream.sources.session_writer import cloud_bytes

    rng = np.random.default_rng(0)
    with path.open("wb") as f:
        writer = Writer(
            f,
            chunk_size=1 << 20,
            index_types=IndexType.ALL if summary else IndexType.NONE,
            repeat_channels=summary,
            repeat_schemas=summary,
            use_statistics=summary,
            use_summary_offsets=summary,
        )
        writer.start(profile="ros2")
        cloud_schema = writer.register_schema(
            "sensor_msgs/msg/PointCloud2",
            "ros2msg",
            MSGDEFS["sensor_msgs/msg/PointCloud2"].encode(),
        )
        channel = writer.register_channel("/points", "cdr", cloud_schema)
        from mcap_ros2._dynamic import serialize_dynamic

        encode = serialize_dynamic(
            "sensor_msgs/msg/PointCloud2", MSGDEFS["sensor_msgs/msg/PointCloud2"]
        )["sensor_msgs/msg/PointCloud2"]
        base = rng.normal(size=(points, 4)).astype(np.float32) * 20
        for i in range(scans):
            data, n = cloud_bytes(base + np.float32(i * 0.01))
            body = encode(
                {
                    "header": {"stamp": {"sec": i, "nanosec": 0}, "frame_id": "lidar"},
                    "height": 1,
                    "width": n,
                    "fields": [
                        {"name": c, "offset": 4 * k, "datatype": 7, "count": 1}
                        for k, c in enumerate(("x", "y", "z", "intensity"))
                    ],
                    "is_bigendian": False,
                    "point_step": 16,
                    "row_step": 16 * n,
                    "data": data,
                    "is_dense": True,
                }
            )
            writer.add_message(channel, log_time=i * 10**9, data=body, publish_time=i * 10**9)
        writer.finish()


@pytest.mark.parametrize("summary", [True, False], ids=["indexed", "no-summary"])
def test_reading_holds_a_bounded_amount_of_memory(tmp_path: Path, summary: bool) -> None:
    """150 clouds of 1 MB each stream through while Python holds a few MB at a time."""
    import tracemalloc

    path = tmp_path / "big.mcap"
    _write_big_log(path, scans=150, points=64_000, summary=summary)
    tracemalloc.start()
    try:
        reader = read_scans(path)
        count = 0
        for scan in reader:
            count += 1
            assert scan.num_points == 64_000
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 150
    assert reader.report.logs[0].mode == ("indexed" if summary else "stream")
    log_bytes = path.stat().st_size
    assert log_bytes > 100e6
    # The pending queue (16 scans without poses at most) plus one chunk: far from the log.
    assert peak < 30e6, f"peak traced memory {peak / 1e6:.1f} MB for a {log_bytes / 1e6:.0f} MB log"


def _header(t_ns: int, frame: str) -> dict[str, Any]:
    return {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": frame}


def test_odometry_composed_with_static_extrinsics(tmp_path: Path) -> None:
    """No tf tree reaches the cloud's frame except through /odom's child: odom then tf_static."""
    path = tmp_path / "odom.mcap"
    pts = np.ones((5, 3), np.float32)
    lever = {
        "header": _header(0, "base_link"),
        "child_frame_id": "lidar",
        "transform": {
            "translation": {"x": 1.0, "y": 0.0, "z": 2.0},
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
    }
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as writer:
        writer.write_message("/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": [lever]}, 0)
        for i in range(5):
            t = i * 10**9
            odom = {
                "header": _header(t, "odom"),
                "child_frame_id": "base_link",
                "pose": {
                    "pose": {
                        "position": {"x": float(i), "y": 0.0, "z": 0.0},
                        "orientation": {
                            "x": 0.0,
                            "y": 0.0,
                            "z": float(np.sin(i * 0.05)),
                            "w": float(np.cos(i * 0.05)),
                        },
                    },
                    "covariance": [0.0] * 36,
                },
                "twist": {
                    "twist": {
                        "linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "angular": {"x": 0.0, "y": 0.0, "z": 0.0},
                    },
                    "covariance": [0.0] * 36,
                },
            }
            writer.write_message("/odom", "nav_msgs/msg/Odometry", odom, t)
            writer.write_scan(t, pts)
    scans = list(read_scans(path, poses="topic:/odom"))
    assert len(scans) == 5
    for i, scan in enumerate(scans):
        assert scan.pose is not None
        yaw = i * 0.1
        expected = np.array([i + np.cos(yaw) * 1.0, np.sin(yaw) * 1.0, 2.0])
        np.testing.assert_allclose(scan.pose[:3, 3], expected, atol=1e-9)


def test_navsatfix_gives_metres_east_north_up(tmp_path: Path) -> None:
    path = tmp_path / "gps.mcap"
    pts = np.ones((5, 3), np.float32)
    lat0, lon0 = 48.0, 11.0
    with SessionWriter(path, lidar_topic="/points", frame_id="lidar") as writer:
        for i in range(4):
            t = i * 10**9
            fix = {
                "header": _header(t, "gps"),
                "status": {"status": 0, "service": 1},
                "latitude": lat0 + i * 1e-5,  # about 1.11 m north per step
                "longitude": lon0,
                "altitude": 500.0,
                "position_covariance": [0.0] * 9,
                "position_covariance_type": 0,
            }
            writer.write_message("/gps/fix", "sensor_msgs/msg/NavSatFix", fix, t)
            writer.write_scan(t + 500_000_000, pts)
    reader = read_scans(path)
    scans = list(reader)
    assert len(scans) == 4
    for i, scan in enumerate(scans[:3]):
        assert scan.pose is not None and scan.pose_source == "navsatfix:/gps/fix"
        north = (i + 0.5) * 1e-5 * np.pi / 180 * 6_366_000  # metres per degree of latitude
        np.testing.assert_allclose(scan.pose[:3, 3], [0.0, north, 0.0], atol=0.02)
        np.testing.assert_allclose(scan.pose[:3, :3], np.eye(3))
    assert scans[3].pose is None  # after the last fix


def test_indexed_log_without_poses_is_not_held_back(tmp_path: Path) -> None:
    path = tmp_path / "nopose.mcap"
    _write_big_log(path, scans=5, points=100, summary=True)
    reader = read_scans(path)
    first = next(reader)
    assert first.pose is None and first.seq == 0
    assert len(list(reader)) == 4
    assert reader.report.logs[0].without_pose == {"log has no pose source": 5}


def test_a_window_from_mid_log_still_gets_the_static_transforms_its_poses_need(
    tmp_path: Path,
) -> None:
    # /odom gives base_link in odom; the sensor's pose needs base_link -> sensor from the
    # /tf_static written once at the start, which a window from mid-log used to miss
    from cvtstream.synth import FleetConfig, write_fleet

    (written,) = write_fleet(tmp_path, FleetConfig(sessions=1, scans_per_session=70,
                                                   sensor="vlp16", seed=4))  # fmt: skip
    whole = list(read_scans(written.path, poses="topic:/odom"))
    assert len(whole) == 70 and all(s.pose is not None for s in whole)
    start = whole[60].log_time_ns  # 6 s in: past the pose margin and the first chunks
    assert McapLog(written.path).chunk_spans()[0].end_ns < start - 2_000_000_000
    window = list(read_scans(written.path, poses="topic:/odom", start_ns=start))
    assert [s.seq for s in window] == [s.seq for s in whole[60:]]
    for got, want in zip(window, whole[60:], strict=True):
        assert got.pose is not None and want.pose is not None
        np.testing.assert_allclose(got.pose, want.pose, atol=1e-9)
