"""KITTI importer: folder of NNNNNN.bin + camera-frame poses -> LiDAR-pose ROS 2 session."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import ConfigError, PoseFileError, SourceError
from cvtstream.geometry import matrix_to_quat, quat_to_matrix
from cvtstream.sources.datasets import IMPORTERS, ConvertResult, convert, kitti
from tests.conftest import read_session, shared_path

REAL_FRAMES = [0, 5, 15, 52, 88, 94, 95, 198, 199, 850]
SEQ00_TR = (
    "4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01"
)
START_NS = 1317354000 * 10**9


def pose_matrix(pose: Any) -> np.ndarray:
    o, p = pose.orientation, pose.position
    return quat_to_matrix([o.x, o.y, o.z, o.w], [p.x, p.y, p.z])


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two rotations, accurate near zero (unlike acos of the trace)."""
    qa, _ = matrix_to_quat(a)
    qb, _ = matrix_to_quat(b)
    return float(2 * np.arctan2(np.linalg.norm(qa - qb), np.linalg.norm(qa + qb)))


def cam_pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    """A camera-frame pose turning about the camera's y (down) axis, as a car turns."""
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    m[:3, 3] = t
    return m


def write_kitti_poses(path: Path, poses: list[np.ndarray], times: list[float] | None) -> None:
    lines = []
    for i, p in enumerate(poses):
        row = " ".join(f"{v:.12e}" for v in p[:3].reshape(-1))
        lines.append(f"{times[i]:.6f} {row}" if times is not None else row)
    path.write_text("\n".join(lines) + "\n")


def make_scans(folder: Path, frames: list[int], n: int = 50) -> dict[int, np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    clouds = {}
    for f in frames:
        pts = rng.normal(0, 10, (n + f, 4)).astype(np.float32)
        (folder / f"{f:06d}.bin").write_bytes(pts.tobytes())
        clouds[f] = pts
    return clouds


def test_registry_and_defaults() -> None:
    assert set(IMPORTERS) >= {"kitti", "nclt", "pcd"}
    imp = IMPORTERS["kitti"]
    assert (imp.lidar_topic, imp.frame_id) == ("/velodyne_points", "velodyne")
    assert {"calib", "times", "start_ns", "rate"} <= set(imp.options)


def test_convert_without_calib_uses_axis_change(tmp_path: Path) -> None:
    clouds = make_scans(tmp_path / "velo", [0, 1, 2, 5])
    poses = [cam_pose(0.1 * i, (0.2 * i, 0.0, 1.5 * i)) for i in range(6)]
    write_kitti_poses(tmp_path / "poses.txt", poses, None)
    out = tmp_path / "s.mcap"
    res = convert("kitti", tmp_path / "velo", out, poses=tmp_path / "poses.txt", start_ns=1000)
    assert res == ConvertResult(out, 4, 4, 0, 0)
    session = read_session(out)
    clouds_out = session["/velodyne_points"]
    assert [t for t, _ in clouds_out] == [1000 + i * 100_000_000 for i in (0, 1, 2, 5)]
    for (_, msg), f in zip(clouds_out, [0, 1, 2, 5], strict=True):
        assert msg.header.frame_id == "velodyne"
        np.testing.assert_array_equal(np.frombuffer(msg.data, "<f4").reshape(-1, 4), clouds[f])
    a = kitti.AXES_CAM_FROM_VELO
    for (_, msg), f in zip(session["/ground_truth/pose"], [0, 1, 2, 5], strict=True):
        expected = np.linalg.inv(a) @ poses[f] @ a
        np.testing.assert_allclose(pose_matrix(msg.pose), expected, atol=1e-9)
    # camera z (forward) became LiDAR x (forward); camera yaw about y (down) is LiDAR yaw about -z
    last = pose_matrix(session["/ground_truth/pose"][-1][1].pose)
    np.testing.assert_allclose(last[:3, 3], [7.5, -1.0, 0.0], atol=1e-9)
    assert last[1, 0] == pytest.approx(-np.sin(0.5))


def test_times_precedence_and_13_column_file(tmp_path: Path) -> None:
    make_scans(tmp_path / "velo", [0, 2])
    poses = [cam_pose(0.0, (0, 0, float(i))) for i in range(3)]
    write_kitti_poses(tmp_path / "p13.txt", poses, [0.0, 0.103, 0.2071])
    res = convert("kitti", tmp_path / "velo", tmp_path / "a.mcap", poses=tmp_path / "p13.txt")
    assert res.with_pose == 2
    s = read_session(tmp_path / "a.mcap")
    assert [t for t, _ in s["/velodyne_points"]] == [0, 207_100_000]
    np.testing.assert_allclose(pose_matrix(s["/ground_truth/pose"][1][1].pose)[:3, 3], [2, 0, 0])
    # an explicit times file wins over the pose file's times
    (tmp_path / "times.txt").write_text("1.5\n1.6\n1.75\n")
    convert(
        "kitti",
        tmp_path / "velo",
        tmp_path / "b.mcap",
        poses=tmp_path / "p13.txt",
        times=tmp_path / "times.txt",
        start_ns=10,
    )
    s = read_session(tmp_path / "b.mcap")
    assert [t for t, _ in s["/velodyne_points"]] == [1_500_000_010, 1_750_000_010]
    assert [t for t, _ in s["/ground_truth/pose"]] == [1_500_000_010, 1_750_000_010]


def test_sequence_folder_uses_its_calib_and_times(tmp_path: Path) -> None:
    make_scans(tmp_path / "velodyne", [0, 1])
    (tmp_path / "times.txt").write_text("0.000000e+00\n1.037359e-01\n")
    (tmp_path / "calib.txt").write_text(f"P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: {SEQ00_TR}\n")
    tr = kitti.read_calib(tmp_path / "calib.txt")
    poses = [cam_pose(0.0, (0, 0, 0)), cam_pose(0.2, (0.1, 0.0, 1.0))]
    write_kitti_poses(tmp_path / "poses.txt", poses, None)
    convert("kitti", tmp_path, tmp_path / "s.mcap", poses=tmp_path / "poses.txt")
    s = read_session(tmp_path / "s.mcap")
    assert [t for t, _ in s["/velodyne_points"]] == [0, 103_735_900]
    got = pose_matrix(s["/ground_truth/pose"][1][1].pose)
    np.testing.assert_allclose(got, np.linalg.inv(tr) @ poses[1] @ tr, atol=1e-9)


def test_more_frames_than_poses_leaves_the_rest_without_pose(tmp_path: Path) -> None:
    make_scans(tmp_path / "velo", [0, 1, 2])
    write_kitti_poses(tmp_path / "poses.txt", [np.eye(4), np.eye(4)], None)
    res = convert("kitti", tmp_path / "velo", tmp_path / "s.mcap", poses=tmp_path / "poses.txt")
    assert (res.scans, res.with_pose, res.without_pose) == (3, 2, 1)
    assert len(read_session(tmp_path / "s.mcap")["/ground_truth/pose"]) == 2


def test_bad_scan_files_are_skipped_and_counted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    make_scans(tmp_path / "velo", [0, 1, 3])
    (tmp_path / "velo" / "000002.bin").write_bytes(b"\0" * 30)
    (tmp_path / "velo" / "000004.bin").write_bytes(b"")
    (tmp_path / "velo" / "extra.bin").write_bytes(b"\0" * 16)
    (tmp_path / "velo" / "README.txt").write_text("not a scan")
    with caplog.at_level(logging.WARNING, logger="cvtstream.sources.datasets.kitti"):
        res = convert("kitti", tmp_path / "velo", tmp_path / "s.mcap")
    assert (res.scans, res.skipped, res.with_pose, res.without_pose) == (3, 3, 0, 3)
    text = caplog.text
    assert "000002.bin: size 30 bytes is not a multiple of 16" in text
    assert "000004.bin: empty scan file" in text
    assert "extra.bin: name is not a frame number" in text
    assert [t for t, _ in read_session(tmp_path / "s.mcap")["/velodyne_points"]] == [
        0,
        100_000_000,
        300_000_000,
    ]


def test_unusable_inputs_raise_and_leave_no_output(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    out = tmp_path / "s.mcap"
    with pytest.raises(SourceError, match=r"empty: no \.bin files"):
        convert("kitti", tmp_path / "empty", out)
    with pytest.raises(SourceError, match="no such folder"):
        convert("kitti", tmp_path / "missing", out)
    make_scans(tmp_path / "velo", [0, 1])
    (tmp_path / "bad_poses.txt").write_text("1 2 3\n")
    with pytest.raises(PoseFileError, match=r"bad_poses\.txt"):
        convert("kitti", tmp_path / "velo", out, poses=tmp_path / "bad_poses.txt")
    (tmp_path / "times.txt").write_text("0.0\n")
    with pytest.raises(SourceError, match="has 1 times but the folder has frame 1"):
        convert("kitti", tmp_path / "velo", out, times=tmp_path / "times.txt")
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    write_kitti_poses(tmp_path / "poses.txt", [np.eye(4)] * 2, None)
    with pytest.raises(SourceError, match="no 'Tr:' line"):
        convert(
            "kitti",
            tmp_path / "velo",
            out,
            poses=tmp_path / "poses.txt",
            calib=tmp_path / "calib.txt",
        )
    (tmp_path / "velo" / "000000.bin").write_bytes(b"\0" * 17)
    (tmp_path / "velo" / "000001.bin").write_bytes(b"\0" * 17)
    with pytest.raises(SourceError, match=r"no readable scans \(2 skipped\)"):
        convert("kitti", tmp_path / "velo", out)
    with pytest.raises(ConfigError, match="no option 'axes'"):
        convert("kitti", tmp_path / "velo", out, axes="flu")
    with pytest.raises(ConfigError, match="unknown dataset kind"):
        convert("lyft", tmp_path / "velo", out)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".s.mcap")]


def test_calib_must_be_rigid(tmp_path: Path) -> None:
    (tmp_path / "calib.txt").write_text("Tr: 2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SourceError, match="not a rigid transform"):
        kitti.read_calib(tmp_path / "calib.txt")


def test_writer_options_pass_through(tmp_path: Path) -> None:
    make_scans(tmp_path / "velo", [0])
    convert("kitti", tmp_path / "velo", tmp_path / "s.mcap", lidar_topic="/lidar", frame_id="top")
    s = read_session(tmp_path / "s.mcap")
    assert list(s) == ["/lidar"]
    assert s["/lidar"][0][1].header.frame_id == "top"


def test_real_kitti00_round_trip_matches_the_recorded_session(tmp_path: Path) -> None:
    real_session = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    real_poses = shared_path("data", "real", "kitti00_gt_poses_with_times.txt")
    original = read_session(real_session)
    clouds = original["/velodyne_points"]
    assert len(clouds) == len(REAL_FRAMES)
    velo = tmp_path / "velodyne"
    velo.mkdir()
    for frame, (_, msg) in zip(REAL_FRAMES, clouds, strict=True):
        pts = np.frombuffer(msg.data, dtype="<f4").reshape(-1, 4)
        (velo / f"{frame:06d}.bin").write_bytes(pts.tobytes())
    calib = tmp_path / "calib.txt"
    calib.write_text(f"Tr: {SEQ00_TR}\n")
    out = tmp_path / "converted.mcap"
    res = convert("kitti", velo, out, poses=real_poses, calib=calib, start_ns=START_NS)
    assert res == ConvertResult(out, 10, 10, 0, 0)

    converted = read_session(out)
    assert set(converted) == {"/velodyne_points", "/ground_truth/pose", "/tf"}
    for (t0, a), (t1, b) in zip(clouds, converted["/velodyne_points"], strict=True):
        assert abs(t0 - t1) <= 1000
        assert a.width == b.width and a.header.frame_id == b.header.frame_id
        assert a.data == b.data
    gt = original["/ground_truth/pose"]
    new = converted["/ground_truth/pose"]
    assert len(gt) == len(new) == 10
    for (t0, a), (t1, b) in zip(gt, new, strict=True):
        assert abs(t0 - t1) <= 1000
        ma, mb = pose_matrix(a.pose), pose_matrix(b.pose)
        assert np.linalg.norm(ma[:3, 3] - mb[:3, 3]) < 1e-4
        assert rotation_angle(ma, mb) < 1e-5
    # without calib the axis-only fallback is off by the real mounting (metres after 850 frames)
    res = convert("kitti", velo, tmp_path / "nocalib.mcap", poses=real_poses, start_ns=START_NS)
    approx = read_session(tmp_path / "nocalib.mcap")["/ground_truth/pose"]
    worst = max(
        np.linalg.norm(pose_matrix(a.pose)[:3, 3] - pose_matrix(b.pose)[:3, 3])
        for (_, a), (_, b) in zip(gt, approx, strict=True)
    )
    assert 0.1 < worst < 5.0


def test_tum_poses_are_lidar_poses_unless_told_otherwise(tmp_path: Path) -> None:
    make_scans(tmp_path / "velo", [0, 1])
    (tmp_path / "poses.tum").write_text("0.0 0 0 0 0 0 0 1\n0.1 1 2 3 0 0 0 1\n")
    convert("kitti", tmp_path / "velo", tmp_path / "a.mcap", poses=tmp_path / "poses.tum")
    got = pose_matrix(read_session(tmp_path / "a.mcap")["/ground_truth/pose"][1][1].pose)
    np.testing.assert_allclose(got[:3, 3], [1, 2, 3])
    convert(
        "kitti",
        tmp_path / "velo",
        tmp_path / "b.mcap",
        poses=tmp_path / "poses.tum",
        pose_frame="camera",
    )
    got = pose_matrix(read_session(tmp_path / "b.mcap")["/ground_truth/pose"][1][1].pose)
    np.testing.assert_allclose(got[:3, 3], [3, -1, -2], atol=1e-12)  # cam (x,y,z) -> velo (z,-x,-y)
