"""rosbag2 SQLite and ROS 1 bags read as MCAP is: real KITTI and Ouster logs rewritten with
rosbags' own writers give the same sessions, topics, seqs, stamps, points, poses and (bit for
bit) descriptors as the MCAP they came from; damaged bags are one line each, and the run goes on."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as ds
import pytest

from cvtstream.errors import SourceError
from cvtstream.sources.logs import open_log
from cvtstream.sources.mcap_log import Damage
from cvtstream.sources.rosbag_log import RosbagLog
from cvtstream.sources.scans import Scan, read_scans
from tests.conftest import run_cli, shared_path
from tests.sources.bags import mcap_to_bag, mcap_to_db3

KITTI = "kitti00_sessionA_first_pass"  # 10 scans with /tf and /ground_truth/pose
OUSTER = "ouster_real_sensor_scans"  # 8 scans on six topics, NaN points, no poses


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Path]]:
    """Each real log as MCAP, as a rosbag2 folder (KITTI split into 5 .db3 files, as
    ``ros2 bag record --max-bag-size`` leaves it) and as a ROS 1 .bag, under the MCAP's name."""
    root = tmp_path_factory.mktemp("bags")
    out: dict[str, dict[str, Path]] = {"mcap": {}, "db3": {}, "bag": {}}
    for name, split in ((KITTI, 6), (OUSTER, None)):
        src = shared_path("data", "real", f"{name}.mcap")
        out["mcap"][name] = src
        (root / "db3").mkdir(exist_ok=True)
        (root / "bag").mkdir(exist_ok=True)
        out["db3"][name] = mcap_to_db3(src, root / "db3" / name, split_every=split)
        out["bag"][name] = mcap_to_bag(src, root / "bag" / f"{name}.bag")
    return out


def _index(sources: list[Path], out: Path) -> Any:
    result = run_cli(
        "index", *sources, "--out", out, "--descriptor", "scancontext", "--workers", "1"
    )
    assert result.returncode == 0, result.stdout + result.stderr
    table = ds.dataset(out / "descriptors").to_table().to_pandas()
    return table.sort_values(["session", "seq"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def mcap_index(tmp_path_factory: pytest.TempPathFactory, logs: dict[str, dict[str, Path]]) -> Any:
    return _index(list(logs["mcap"].values()), tmp_path_factory.mktemp("mcap") / "i")


def _scans(path: Path, **kwargs: Any) -> list[Scan]:
    reader = read_scans(path, quiet=True, **kwargs)
    scans = list(reader)
    assert not reader.report.failed and not reader.report.damage
    return scans


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_a_bag_indexes_to_the_descriptors_of_its_mcap_bit_for_bit(
    fmt: str, logs: dict[str, dict[str, Path]], mcap_index: Any, tmp_path: Path
) -> None:
    bag = _index(list(logs[fmt].values()), tmp_path / "i")
    assert len(bag) == len(mcap_index) == 18
    assert sorted(set(bag.session)) == sorted(set(mcap_index.session))
    assert "kitti00_sessionA_first_pass" in set(bag.session)  # the folder's name, split or not
    assert f"{OUSTER}@ouster.os_1_128.points" in set(bag.session)  # one session per LiDAR
    for column in ("session", "topic", "seq", "stamp_ns", "log_time_ns", "frame_id", "num_points"):
        assert bag[column].tolist() == mcap_index[column].tolist(), column
    for column in ("x", "y", "z", "qx", "qy", "qz", "qw"):  # KITTI's tf poses; Ouster has none
        assert np.array_equal(bag[column], mcap_index[column], equal_nan=True), column
    assert bag.x.notna().sum() == 10
    for column in ("descriptor", "yaw_signature"):
        for got, want in zip(bag[column], mcap_index[column], strict=True):
            assert np.array_equal(np.asarray(got), np.asarray(want)), column  # exact, not close
    # A re-run finds every unit done: a bag folder's fingerprint is stable.
    again = run_cli("index", *logs[fmt].values(), "--out", tmp_path / "i",
                    "--descriptor", "scancontext", "--workers", "1")  # fmt: skip
    assert again.returncode == 0 and "0 indexed now" in again.stdout, again.stdout


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_bag_scans_are_the_mcap_scans_also_in_a_time_window(
    fmt: str, logs: dict[str, dict[str, Path]]
) -> None:
    want = _scans(logs["mcap"][KITTI])
    got = _scans(logs[fmt][KITTI])
    assert [(s.session, s.topic, s.seq, s.stamp_ns, s.frame_id) for s in got] == [
        (s.session, s.topic, s.seq, s.stamp_ns, s.frame_id) for s in want
    ]
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a.points, b.points)
        assert a.pose is not None and b.pose is not None and np.array_equal(a.pose, b.pose)
        assert a.pose_source == b.pose_source
    # A window in the middle still numbers scans as the whole log, and still finds poses.
    start, end = want[4].log_time_ns, want[7].log_time_ns
    window = _scans(logs[fmt][KITTI], start_ns=start, end_ns=end)
    assert [s.seq for s in window] == [4, 5, 6]
    assert all(s.pose is not None for s in window)


def test_a_bag_presents_channels_schemas_and_counts_as_an_mcap_summary(
    logs: dict[str, dict[str, Path]],
) -> None:
    db3, bag = open_log(logs["db3"][KITTI]), open_log(logs["bag"][KITTI])
    assert isinstance(db3, RosbagLog) and isinstance(bag, RosbagLog)
    for log, encoding, schema in ((db3, "cdr", "sensor_msgs/msg/PointCloud2"),
                                  (bag, "ros1", "sensor_msgs/PointCloud2")):  # fmt: skip
        clouds = [c for c in log.topics().values() if c.topic == "/velodyne_points"]
        assert len(clouds) == 1 and clouds[0].message_encoding == encoding
        assert log.summary.schemas[clouds[0].schema_id].name == schema
        assert log.summary.statistics is not None
        assert log.summary.statistics.message_count == 30
        spans = log.chunk_spans()
        assert spans is not None and len(spans) == 1
        assert spans[0].messages == {"/velodyne_points": 10, "/tf": 10, "/ground_truth/pose": 10}
        times = [m.log_time for m in log.messages()]
        assert times == sorted(times) and len(times) == 30
        assert times[0] == spans[0].start_ns and times[-1] == spans[0].end_ns
        assert [m.topic for m in log.messages(topics=["/tf"])] == ["/tf"] * 10


def test_a_db3_without_stored_definitions_gets_them_from_the_typestore(
    logs: dict[str, dict[str, Path]], tmp_path: Path
) -> None:
    """Humble and older write no message_definitions: the reader generates them."""
    bag = shutil.copytree(logs["db3"][OUSTER], tmp_path / "humble")
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE message_definitions SET encoded_message_definition = ''")
    conn.close()
    got, want = _scans(bag), _scans(logs["mcap"][OUSTER])
    assert [s.topic for s in got] == [s.topic for s in want]
    assert all(np.array_equal(a.points, b.points) for a, b in zip(got, want, strict=True))


def test_a_lone_db3_file_is_read_as_its_own_log(
    logs: dict[str, dict[str, Path]], tmp_path: Path
) -> None:
    (db,) = logs["db3"][OUSTER].glob("*.db3")
    lone = shutil.copy(db, tmp_path / "lone.db3")
    scans = _scans(Path(lone))
    assert len(scans) == 8 and {s.session for s in scans} == {"lone"}


def _damaged(logs: dict[str, dict[str, Path]], root: Path) -> dict[str, Path]:
    """A truncated and a garbled rosbag2 bag, a truncated and a garbled ROS 1 bag."""
    out = {}
    for how in ("truncated", "garbled"):
        db3 = shutil.copytree(logs["db3"][OUSTER], root / f"{how}-db3")
        bag = Path(shutil.copy(logs["bag"][OUSTER], root / f"{how}.bag"))
        (part,) = db3.glob("*.db3")
        for path in (part, bag):
            size = path.stat().st_size
            if how == "truncated":
                with path.open("r+b") as f:
                    f.truncate(size // 2)
            else:  # SQLite pages mid-file; a ROS 1 bag has no checksums: its first chunk
                with path.open("r+b") as f:
                    f.seek(size // 2 if path == part else 4_200)
                    f.write(b"\xff" * 20_000)
        out[f"{how} db3"], out[f"{how} bag"] = db3, bag
    return out


def test_damaged_bags_are_one_line_each_and_the_run_goes_on(
    logs: dict[str, dict[str, Path]], tmp_path: Path
) -> None:
    damaged = _damaged(logs, tmp_path)
    good = logs["bag"][KITTI]
    result = run_cli("scans", *damaged.values(), good, "--limit", "0")
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    for what, path in damaged.items():
        mine = [line for line in lines if f"{path}:" in line]
        assert len(mine) == 1, (what, lines)
        assert "bag" in mine[0] and ("damaged" in mine[0] or "unreadable" in mine[0]), mine
    assert result.stdout.count(KITTI) >= 10  # every scan of the good bag was read
    # The library says the same: a SourceError naming the file, or damage after what was read.
    with pytest.raises(SourceError, match=r"truncated\.bag: unreadable ROS 1 bag"):
        RosbagLog(damaged["truncated bag"])
    with pytest.raises(SourceError, match=r"truncated-db3: unreadable rosbag2 bag"):
        RosbagLog(damaged["truncated db3"])
    garbled = RosbagLog(damaged["garbled db3"])
    read = list(garbled.messages())
    assert 0 < len(read) < 8
    assert len(garbled.damage) == 1 and garbled.damage[0].stopped
    assert str(garbled.damage[0]).startswith(f"rosbag2 bag damaged after {len(read)} messages")
    assert Damage.parse(str(garbled.damage[0])) == garbled.damage[0]  # no byte offset to give


def test_index_reports_damaged_bags_and_indexes_the_rest(
    logs: dict[str, dict[str, Path]], tmp_path: Path
) -> None:
    damaged = _damaged(logs, tmp_path)
    good = logs["db3"][KITTI]
    out = tmp_path / "i"
    result = run_cli("index", *damaged.values(), good, "--out", out,
                     "--descriptor", "scancontext", "--workers", "1")  # fmt: skip
    assert result.returncode == 1
    failed = result.stdout.split("inputs that failed or are damaged:")[1].splitlines()
    for path in damaged.values():
        assert len([line for line in failed if f"{path}:" in line]) == 1, (path, failed)
    table = ds.dataset(out / "descriptors").to_table()
    assert table.filter(ds.field("session") == KITTI).num_rows == 10


def test_scans_and_inspect_on_both_formats_say_what_the_mcap_says(
    logs: dict[str, dict[str, Path]],
) -> None:
    def inspect(path: Path) -> dict[str, Any]:
        result = run_cli("inspect", "--json", path)
        assert result.returncode == 0, result.stderr
        info: dict[str, Any] = json.loads(result.stdout)
        return info

    for name in (KITTI, OUSTER):
        want = inspect(logs["mcap"][name])
        for fmt in ("db3", "bag"):
            got = inspect(logs[fmt][name])
            assert got["path"] == str(logs[fmt][name]) and got["error"] is None
            assert got["damage"] is None and got["size_bytes"] > 0
            for key in ("messages", "start_ns", "end_ns", "point_cloud_topics"):
                assert got[key] == want[key] or _same_clouds(got[key], want[key]), key
            assert [(t["topic"], t["count"]) for t in got["topics"]] == [
                (t["topic"], t["count"]) for t in want["topics"]
            ]
            assert [(p["topic"], p["count"], p["frames"]) for p in got["pose_topics"]] == [
                (p["topic"], p["count"], p["frames"]) for p in want["pose_topics"]
            ]
            scans = run_cli("scans", "--json", "--limit", "0", logs[fmt][name])
            rows = [json.loads(line) for line in scans.stdout.splitlines()]
            read = [r for r in rows if r["event"] == "scan"]
            assert len(read) == (10 if name == KITTI else 8)
            assert rows[-1]["event"] == "summary" and rows[-1]["exit_code"] == 0
            assert {r["session"] for r in read} == {name}


def _same_clouds(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> bool:
    """Cloud listings agree but for the schema name (ROS 1 names it the ROS 1 way)."""
    strip = [{k: v for k, v in c.items() if k != "schema"} for c in got]
    return strip == [{k: v for k, v in c.items() if k != "schema"} for c in want]


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_reading_a_bag_holds_one_message_or_chunk_not_the_log(fmt: str, tmp_path: Path) -> None:
    """24 MB of messages read with a Python heap peak of a few MB (rosbag2: an SQLite cursor;
    ROS 1: one chunk decompressed at a time)."""
    import tracemalloc

    from rosbags.rosbag1 import Writer as Bag1Writer
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Bag2Writer

    from tests.sources.bags import ROS1, ROS2

    payload = ROS2.types["std_msgs/msg/UInt8MultiArray"]
    layout = ROS2.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    blob = payload(layout=layout, data=np.zeros(200_000, dtype=np.uint8))
    typename = "std_msgs/msg/UInt8MultiArray"
    path = tmp_path / ("big" if fmt == "db3" else "big.bag")
    if fmt == "db3":
        with Bag2Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
            conn = writer.add_connection("/blob", typename, typestore=ROS2)
            for k in range(120):
                writer.write(conn, k * 1000, ROS2.serialize_cdr(blob, typename))
    else:
        with Bag1Writer(path) as writer:
            conn = writer.add_connection("/blob", typename, typestore=ROS1)
            for k in range(120):
                writer.write(
                    conn, k * 1000, ROS2.cdr_to_ros1(ROS2.serialize_cdr(blob, typename), typename)
                )
    log = RosbagLog(path)
    tracemalloc.start()
    try:
        n = sum(len(m.data) for m in log.messages())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert n > 24_000_000
    assert peak < 6_000_000, peak
