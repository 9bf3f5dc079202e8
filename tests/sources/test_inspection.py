"""inspect_log gives true answers on every real recording and on damaged files."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.records import Message
from mcap.stream_reader import StreamReader

from cvtstream.sources.inspection import inspect_log
from tests.conftest import DATA, shared_path

REAL = sorted((DATA / "real").glob("*.mcap")) + sorted((DATA / "poses").glob("*.mcap"))


def _counts(path: Path) -> dict[str, int]:
    """Per-topic message counts from the mcap package's plain stream reader."""
    channels: dict[int, str] = {}
    counts: dict[str, int] = {}
    with path.open("rb") as f:
        for record in StreamReader(f).records:
            if type(record).__name__ == "Channel":
                channels[record.id] = record.topic  # type: ignore[attr-defined]
            elif isinstance(record, Message):
                topic = channels[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
    return counts


@pytest.mark.parametrize("path", REAL, ids=lambda p: p.stem)
def test_inspection_of_real_recordings_is_true(path: Path) -> None:
    info = inspect_log(path)
    assert info.error is None and info.damage is None
    counts = _counts(path)
    assert info.messages == sum(counts.values())
    assert {t.topic: t.count for t in info.topics if t.count} == counts
    for cloud in info.point_cloud_topics:
        assert cloud.scans == counts[cloud.topic] and cloud.bad_scans == 0
        assert cloud.fields[:3] == ["x", "y", "z"]
        assert 0 < cloud.points_min <= cloud.points_max
    as_dict = info.to_dict()
    for key in (
        "path",
        "summary",
        "messages",
        "topics",
        "point_cloud_topics",
        "pose_topics",
        "damage",
    ):
        assert key in as_dict


def test_inspection_details_of_known_logs() -> None:
    kitti = inspect_log(shared_path("data", "real", "kitti00_sessionA_first_pass.mcap"))
    assert kitti.summary is True
    (cloud,) = kitti.point_cloud_topics
    assert cloud.topic == "/velodyne_points" and cloud.frame_id == "velodyne"
    assert cloud.fields == ["x", "y", "z", "intensity"]
    assert {p.topic for p in kitti.pose_topics} == {"/tf", "/ground_truth/pose"}
    tf = next(p for p in kitti.pose_topics if p.topic == "/tf")
    assert tf.frames == ["map->velodyne"]
    ouster = inspect_log(shared_path("data", "real", "ouster_real_sensor_scans.mcap"))
    assert sum(c.nonfinite_points for c in ouster.point_cloud_topics) > 0
    nav2 = inspect_log(shared_path("data", "poses", "nav2_turtlebot.mcap"))
    assert nav2.point_cloud_topics == []
    assert {p.topic for p in nav2.pose_topics} >= {"/tf", "/tf_static", "/odom", "/amcl_pose"}
    velodyne = inspect_log(shared_path("data", "real", "nebula_velodyne_packets_decoded.mcap"))
    vlp16 = next(c for c in velodyne.point_cloud_topics if c.topic == "/velodyne/vlp16/points")
    assert vlp16.rate_hz == pytest.approx(10.0, rel=0.05)


def test_damaged_and_foreign_files_are_described(tmp_path: Path) -> None:
    source = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(source.read_bytes()[:200_000])
    info = inspect_log(cut)
    assert info.summary is False and info.damage is not None
    assert "byte" in info.damage
    text = tmp_path / "x.mcap"
    text.write_text("hello")
    assert "not an MCAP file" in (inspect_log(text).error or "")


def test_a_file_that_is_no_log_keeps_its_real_size(tmp_path: Path) -> None:
    six = tmp_path / "six.mcap"
    six.write_bytes(b"abcdef")
    info = inspect_log(six)
    assert info.size_bytes == 6
    assert info.error is not None and info.error.startswith("not an MCAP file")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert inspect_log(empty).size_bytes == 0 and "empty file" in (inspect_log(empty).error or "")
    assert inspect_log(tmp_path / "missing.mcap").size_bytes is None  # nothing to measure
    assert inspect_log(tmp_path).size_bytes is None  # a directory is no file
