"""Whole simulated fleets, read back by the project's reader and by mcap's own."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cvtstream.errors import ConfigError
from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.scans import Scan, read_scans
from cvtstream.synth import GROUND_TRUTH_TOPIC, FleetConfig, SessionLog, write_fleet
from cvtstream.synth.sensors import sensor

SCANS = 24


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> list[SessionLog]:
    out = tmp_path_factory.mktemp("fleet")
    config = FleetConfig(sessions=5, scans_per_session=SCANS, sensor="vlp16", seed=3, gnss=True)
    return write_fleet(out, config)


@pytest.fixture(scope="module")
def scans(fleet: list[SessionLog]) -> dict[str, list[Scan]]:
    return {log.kind: list(read_scans(log.path)) for log in fleet}


def test_one_log_per_session_named_by_kind(fleet: list[SessionLog]) -> None:
    names = [log.path.name for log in fleet]
    assert names == ["00-base.mcap", "01-reverse.mcap", "02-lane.mcap", "03-partial.mcap",
                     "04-repeat.mcap"]  # fmt: skip
    assert all(log.scans == SCANS for log in fleet)
    assert len({log.start_ns // 86_400_000_000_000 for log in fleet}) == 5  # one day each


def test_mcap_s_own_reader_decodes_every_message(fleet: list[SessionLog]) -> None:
    for log in fleet:
        counts: dict[str, int] = {}
        last = 0
        with log.path.open("rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes  # indexed, with summary
            assert {i.compression for i in summary.chunk_indexes} == {"zstd"}
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
                assert message.log_time >= last  # written in log-time order, as recorded
                last = message.log_time
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                assert decoded is not None
        assert counts == {
            "/tf_static": 1,
            "/tf": SCANS * 6,  # odom -> base_link at 50 Hz, map -> odom at 10 Hz
            "/odom": SCANS * 5,
            GROUND_TRUTH_TOPIC: SCANS,
            "/gnss/fix": SCANS,
            "/velodyne_points": SCANS,
        }


def test_the_project_s_reader_finds_no_damage(fleet: list[SessionLog]) -> None:
    for log in fleet:
        mcap = McapLog(log.path)
        assert mcap.summary is not None
        assert sum(1 for _ in mcap.messages()) == SCANS * 14 + 1
        assert not mcap.damage


def test_clouds_look_like_the_sensor(scans: dict[str, list[Scan]], fleet: list[SessionLog]) -> None:
    model = sensor("vlp16")
    with fleet[0].path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        _, _, _, cloud = next(reader.iter_decoded_messages(topics=["/velodyne_points"]))
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "ring", "time"]
    assert cloud.point_step == 22 and cloud.height == 1 and cloud.header.frame_id == "velodyne"
    raw = np.frombuffer(bytes(cloud.data), dtype=np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("ring", "<u2"), ("t", "<f4")]
    ))  # fmt: skip
    assert set(np.unique(raw["ring"]).tolist()) == set(range(16))
    assert raw["t"].min() >= 0.0 and raw["t"].max() < 0.1  # firing times inside the sweep
    elevation = np.degrees(np.arctan2(raw["z"], np.hypot(raw["x"], raw["y"])))
    for ring in range(16):  # every point on its beam: ring 0 is the lowest, -15 deg
        beam = elevation[raw["ring"] == ring]
        assert np.abs(beam - (-15.0 + 2.0 * ring)).max() < 0.01
    for scan in scans["base"]:
        r = np.linalg.norm(scan.points[:, :3], axis=1)
        assert r.min() >= model.min_range - 0.1 and r.max() <= model.max_range
        assert 0.4 * 16 * 1800 < scan.num_points < 16 * 1800
        assert scan.frame_id == "velodyne" and scan.points.shape[1] == 4


def test_every_scan_has_its_ground_truth_pose(fleet: list[SessionLog]) -> None:
    for log in fleet:
        tf = list(read_scans(log.path))
        truth = list(read_scans(log.path, poses=f"topic:{GROUND_TRUTH_TOPIC}"))
        assert len(tf) == len(truth) == SCANS
        for a, b in zip(tf, truth, strict=True):
            assert a.pose_source == "tf:map->velodyne"
            assert a.pose is not None and b.pose is not None
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)  # map->odom->base->lidar
            assert a.pose[2, 3] == pytest.approx(1.73)


def test_odometry_drifts_and_gnss_is_metre_level(fleet: list[SessionLog]) -> None:
    log = fleet[0]
    truth = [s.pose for s in read_scans(log.path)]
    odom = [s.pose for s in read_scans(log.path, poses="topic:/odom")]
    fix = [s.pose for s in read_scans(log.path, poses="navsatfix:/gnss/fix")]
    moved = [t[:3, 3] - truth[0][:3, 3] for t in truth]
    odom_moved = [o[:3, 3] - odom[0][:3, 3] for o in odom if o is not None]
    yaw0 = math.atan2(truth[0][1, 0], truth[0][0, 0])
    c, s = math.cos(yaw0), math.sin(yaw0)
    gap = [
        np.hypot(c * o[0] - s * o[1] - m[0], s * o[0] + c * o[1] - m[1])
        for o, m in zip(odom_moved, moved[-len(odom_moved) :], strict=True)
    ]
    assert 0.0 < max(gap) < 0.05 * np.linalg.norm(moved[-1]) + 0.5
    fixes = [f for f in fix if f is not None]
    assert len(fixes) >= SCANS - 2  # interpolation needs a fix either side
    steps = [np.linalg.norm(f[:2, 3] - fixes[0][:2, 3]) for f in fixes]
    true_steps = [np.linalg.norm(m[:2]) for m in moved[-len(fixes) :]]
    assert np.abs(np.array(steps) - np.array(true_steps)).max() < 5.0


def _nearest(query: list[Scan], base: list[Scan]) -> tuple[np.ndarray, np.ndarray]:
    q = np.array([s.pose[:2, 3] for s in query])  # type: ignore[index]
    b = np.array([s.pose[:2, 3] for s in base])  # type: ignore[index]
    gap = np.linalg.norm(q[:, None] - b[None], axis=2)
    return gap.argmin(axis=1), gap.min(axis=1)


def test_revisits_are_where_they_should_be(scans: dict[str, list[Scan]]) -> None:
    base = scans["base"]
    for kind in ("reverse", "lane", "repeat"):
        _, gap = _nearest(scans[kind], base)
        assert (gap < 5.0).mean() > 0.7, kind
    # (How much "partial" overlaps depends on the session length: see test_routes.)


def _voxels(scan: Scan, size: float = 1.0) -> set[tuple[int, int, int]]:
    assert scan.pose is not None
    world = scan.points[:, :3].astype(np.float64) @ scan.pose[:3, :3].T + scan.pose[:3, 3]
    world = world[world[:, 2] > 0.3]  # structure, not the ground every scan shares
    return set(map(tuple, np.floor(world / size).astype(np.int64).tolist()))


def test_the_reverse_session_sees_the_same_place_turned_around(
    scans: dict[str, list[Scan]],
) -> None:
    base, reverse = scans["base"], scans["reverse"]
    nearest, gap = _nearest(reverse, base)
    j = int(np.argmin(gap))
    a, b = reverse[j], base[nearest[j]]
    assert a.pose is not None and b.pose is not None
    turn = math.atan2(a.pose[1, 0], a.pose[0, 0]) - math.atan2(b.pose[1, 0], b.pose[0, 0])
    assert abs(abs(math.remainder(turn, 2 * math.pi)) - math.pi) < 0.2  # facing the other way
    # In the sensor's frame the clouds are half a turn apart; put in the world by their poses
    # they overlap best with the base scan taken at the same place (what differs is what
    # changed between the days and the view from the other lane).
    va = _voxels(a)
    overlap = [len(va & _voxels(s)) / len(va) for s in base]
    assert abs(int(np.argmax(overlap)) - int(nearest[j])) <= 2
    assert max(overlap) > 0.4


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    def digest(folder: Path, seed: int) -> list[str]:
        config = FleetConfig(sessions=2, scans_per_session=3, sensor="vlp16", seed=seed)
        return [hashlib.sha256(log.path.read_bytes()).hexdigest()
                for log in write_fleet(folder, config)]  # fmt: skip

    first = digest(tmp_path / "a", 5)
    assert digest(tmp_path / "b", 5) == first
    assert digest(tmp_path / "c", 6) != first


def test_an_ouster_log_is_organized_with_its_no_returns_dropped(tmp_path: Path) -> None:
    (log,) = write_fleet(tmp_path, FleetConfig(sessions=1, scans_per_session=2, sensor="os1-128"))
    with log.path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        _, _, _, cloud = next(reader.iter_decoded_messages(topics=["/ouster/points"]))
    assert (cloud.height, cloud.width, cloud.point_step) == (128, 1024, 48)
    raw = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(128 * 1024, 12)
    returns = int(np.count_nonzero(np.any(raw[:, :3] != 0, axis=1)))
    assert 0 < returns < 128 * 1024
    reader_scans = list(read_scans(log.path))
    assert reader_scans[0].num_points == returns
    assert reader_scans[0].frame_id == "os_lidar"


def test_bad_configs_name_the_problem() -> None:
    with pytest.raises(ConfigError, match="unknown sensor 'hdl-32e'"):
        FleetConfig(sensor="hdl-32e")
    with pytest.raises(ConfigError, match="sessions"):
        FleetConfig(sessions=0)
    with pytest.raises(ConfigError, match="scans_per_session"):
        FleetConfig(scans_per_session="many")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="speed"):
        FleetConfig(speed=3)  # type: ignore[call-arg]
