"""Real routes: KITTI's pose files read as routes, cut into sessions, driven by the simulator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cvtstream.errors import InvalidArgumentError, PoseFileError, SettingsError
from cvtstream.sources.scans import read_scans
from cvtstream.synth import FleetConfig, write_fleet
from cvtstream.synth.route import FrameRange, Route, parse_frames, read_route
from tests.conftest import shared_path


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    idx = np.flatnonzero(mask)
    cuts = np.flatnonzero(np.diff(idx) > 1)
    return [
        (int(idx[a]), int(idx[b]))
        for a, b in zip(np.r_[0, cuts + 1], np.r_[cuts, len(idx) - 1], strict=True)
    ]


@pytest.fixture(scope="module")
def kitti00() -> Route:
    return read_route(shared_path("data", "real", "bevplace-kitti", "00", "pose.txt"))


def test_kitti00_revisits_are_the_ones_the_data_readme_lists(kitti00: Route) -> None:
    # README: queries 1565-1639, 2437-2467, 3280-3849 and 4442-4540 have an earlier scan
    # within 3 m.
    runs = [r for r in _runs(kitti00.revisits(radius=3.0)) if r[1] - r[0] > 10]
    assert [(a, b) for a, b in runs] == [(1565, 1639), (2437, 2467), (3280, 3849), (4442, 4533)]
    assert len(kitti00) == 4541
    assert kitti00.t[1] == pytest.approx(0.1)  # plain KITTI: 10 Hz
    assert kitti00.arc[-1] == pytest.approx(3721, abs=5)  # KITTI 00 is 3.7 km


def test_camera_and_lidar_frame_files_lay_the_route_down_alike(kitti00: Route) -> None:
    """KITTI's own ground truth is the camera's pose (y down, z forward); BEVPlace's file is
    the LiDAR's (z up, x forward). Both give the same plan, heading and direction of turns."""
    camera = read_route(shared_path("data", "real", "kitti00_gt_poses_with_times.txt"))
    plain = read_route(shared_path("data", "real", "kitti00_gt_poses.csv"))
    assert len(camera) == len(plain) == len(kitti00)
    # The camera sits 0.27 m ahead of the LiDAR: the tracks agree to well under a metre.
    gap = np.hypot(camera.x - kitti00.x, camera.y - kitti00.y)
    assert np.percentile(gap, 95) < 1.0, np.percentile(gap, 95)
    turn = np.angle(np.exp(1j * (camera.yaw - kitti00.yaw)))
    assert np.percentile(np.abs(turn), 95) < math.radians(2.0)
    assert np.array_equal(plain.x, camera.x) and np.array_equal(plain.yaw, camera.yaw)
    # Real times: KITTI ran at about 10.36 Hz.
    assert camera.t[-1] == pytest.approx(470.58, abs=0.01)


def test_kitti08_revisits_are_reverse_passes() -> None:
    route = read_route(shared_path("data", "real", "kitti08_gt_poses_with_times.txt"))
    xy = np.stack([route.x, route.y], axis=1)
    # The data README: frames 720 and 1500 are one place, 3.6 m apart, about 150 deg turned.
    assert np.hypot(*(xy[1500] - xy[720])) == pytest.approx(3.6, abs=0.3)
    turn = abs(math.degrees(float(np.angle(np.exp(1j * (route.yaw[1500] - route.yaw[720]))))))
    assert 130 < turn < 180
    revisit = route.revisits(radius=5.0)
    assert revisit[1500] and not revisit[720]


def test_frame_ranges_parse_and_cut() -> None:
    assert parse_frames("0-2999") == FrameRange(0, 2999)
    assert parse_frames(" 3200:4540 ") == FrameRange(3200, 4540)
    for bad in ("3200", "10-5", "a-b", "-1-4"):
        with pytest.raises(InvalidArgumentError, match="frame range"):
            parse_frames(bad)
    t = np.arange(10.0)
    route = Route(Path("r.txt"), t, t, 0 * t, 0 * t)
    assert route.split(3) == [FrameRange(0, 2), FrameRange(3, 6), FrameRange(7, 9)]
    with pytest.raises(InvalidArgumentError, match=r"r\.txt: frame range 5-10 is past"):
        route.drive(FrameRange(5, 10))


def test_a_route_that_does_not_move_or_goes_back_in_time_is_refused(tmp_path: Path) -> None:
    still = tmp_path / "still.txt"
    still.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 5)
    with pytest.raises(PoseFileError, match="does not move"):
        read_route(still)
    back = tmp_path / "back.txt"
    back.write_text("0 1 0 0 0 0 1 0 0 0 0 1 0\n0 1 0 0 1 0 1 0 0 0 0 1 0\n")
    with pytest.raises(PoseFileError, match="times must increase"):
        read_route(back)


def test_a_fleet_on_kitti00_keeps_the_routes_revisits_offsets_and_speeds(tmp_path: Path) -> None:
    """Sessions cut from 00 as its benchmark cuts it (here short pieces of each): the written
    ground truth is the route, and the query session revisits the database's places with the
    route's own lateral offsets, directions and speeds."""
    pose_file = shared_path("data", "real", "bevplace-kitti", "00", "pose.txt")
    route = read_route(pose_file)
    config = FleetConfig(route=pose_file, frames=("40-79", "4490-4529"), sensor="vlp16",
                         seed=3, world="realistic")  # fmt: skip
    logs = write_fleet(tmp_path, config)
    assert [log.path.name for log in logs] == ["00-frames-40-79.mcap", "01-frames-4490-4529.mcap"]
    assert [log.kind for log in logs] == ["route", "route"]
    assert [log.scans for log in logs] == [40, 40]  # 4 s at the sensor's 10 Hz: one a frame
    tracks = []
    for log, first in zip(logs, (40, 4490), strict=True):
        scans = list(read_scans(log.path))
        assert len(scans) == 40
        pos = np.array([s.pose[:2, 3] for s in scans])
        want = np.stack([route.x[first : first + 40], route.y[first : first + 40]], axis=1)
        assert np.abs(pos - want).max() < 1e-6  # the log's ground truth is the route itself
        yaw = np.array([math.atan2(s.pose[1, 0], s.pose[0, 0]) for s in scans])
        turn = np.angle(np.exp(1j * (yaw - route.yaw[first : first + 40])))
        assert np.abs(turn).max() < math.radians(2.5)  # the mount tilts, the heading holds
        tracks.append(pos)
    # Frames 4490-4529 drive back over 43-81 (KITTI 00 ends where it began).
    gap = np.linalg.norm(tracks[1][:, None] - tracks[0][None], axis=2).min(axis=1)
    real = np.linalg.norm(
        np.stack([route.x[4490:4530], route.y[4490:4530]], 1)[:, None]
        - np.stack([route.x[40:80], route.y[40:80]], 1)[None],
        axis=2,
    ).min(axis=1)
    assert np.allclose(gap, real, atol=1e-6)
    assert np.median(gap) < 1.0


def test_a_fleet_on_a_route_is_the_same_bytes_for_the_same_seed(tmp_path: Path) -> None:
    pose_file = shared_path("data", "real", "kitti08_gt_poses_with_times.txt")
    config = FleetConfig(route=pose_file, frames=("700-709",), sensor="vlp16", seed=1,
                         world="realistic")  # fmt: skip
    (a,) = write_fleet(tmp_path / "a", config)
    (b,) = write_fleet(tmp_path / "b", config)
    assert a.path.read_bytes() == b.path.read_bytes()
    capped = FleetConfig(route=pose_file, frames=("700-709",), scans_per_session=4,
                         sensor="vlp16")  # fmt: skip
    (c,) = write_fleet(tmp_path / "c", capped)
    assert c.scans == 4


def test_frames_without_a_route_are_refused() -> None:
    with pytest.raises(SettingsError, match="give route too"):
        FleetConfig(frames=("0-9",))
    with pytest.raises(SettingsError, match="frame range"):
        FleetConfig(route="x.txt", frames=("9-0",))


@pytest.mark.parametrize(
    ("sequence", "frames", "first_loop"),
    [("02", 4661, (4188, 4272)), ("05", 2761, (1292, 1565)), ("06", 1101, (831, 1100))],
)
def test_every_bevplace_sequence_is_a_route_with_its_loops(
    sequence: str, frames: int, first_loop: tuple[int, int]
) -> None:
    route = read_route(shared_path("data", "real", "bevplace-kitti", sequence, "pose.txt"))
    assert len(route) == frames
    runs = [r for r in _runs(route.revisits(radius=5.0)) if r[1] - r[0] > 5]
    assert runs[0] == first_loop
    # a town can be generated around it, and a session driven on it
    drive = route.drive(FrameRange(first_loop[0], first_loop[0] + 9))
    speed, accel, lateral = drive.kinematics(np.arange(0.0, 0.9, 0.1))
    assert (speed > 0).all() and speed.max() < 25.0  # KITTI drives at urban speeds
    assert np.abs(accel).max() < 6.0 and np.abs(lateral).max() < 6.0
