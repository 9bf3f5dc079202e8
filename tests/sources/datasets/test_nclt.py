"""NCLT importer: velodyne_sync decoding, the two axis conventions, ground-truth poses."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import ConfigError, PoseFileError, SourceError
from cvtstream.geometry import quat_to_matrix
from cvtstream.sources.datasets import IMPORTERS, convert, nclt
from tests.conftest import read_session, shared_path

REAL_SCAN = "2012-01-15_1326652795280148.bin"
"""A real velodyne_sync scan under shared/data/real/nclt."""
REAL_UTIME = 1326652795280148
RAW = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])


def decode_reference(data: bytes) -> np.ndarray:
    """NCLT's documented decoding (read_vel_sync.py), written independently of the importer."""
    rec = np.frombuffer(data, dtype=RAW)
    return np.stack([rec[a] * 0.005 - 100.0 for a in "xyz"], axis=1)


def cloud(msg: Any) -> np.ndarray:
    return np.frombuffer(msg.data, dtype="<f4").reshape(-1, 4)


def pose_matrix(pose: Any) -> np.ndarray:
    o, p = pose.orientation, pose.position
    return quat_to_matrix([o.x, o.y, o.z, o.w], [p.x, p.y, p.z])


def encode(points_m: np.ndarray, intensity: int = 7) -> bytes:
    rec = np.zeros(points_m.shape[0], dtype=RAW)
    for c, a in enumerate("xyz"):
        rec[a] = np.round((points_m[:, c] + 100.0) / 0.005).astype(np.uint16)
    rec["i"] = intensity
    rec["l"] = 3
    return rec.tobytes()


def write_groundtruth(path: Path, utime: int) -> None:
    """Ground truth around ``utime``: NaN first row (as NCLT's files have), then two poses."""
    path.write_text(
        f"{utime - 200_000},nan,nan,nan,nan,nan,nan\n"
        f"{utime - 50_000},0.0,4.0,-1.0,0.0,0.0,0.2\n"
        f"{utime + 50_000},10.0,4.0,-1.0,0.0,0.0,0.4\n"
    )


@pytest.fixture
def real_scan() -> bytes:
    return shared_path("data", "real", "nclt", REAL_SCAN).read_bytes()


def test_registry_entry() -> None:
    imp = IMPORTERS["nclt"]
    assert "axes" in imp.options and "body_from_lidar" in imp.options


@pytest.mark.parametrize(("axes", "signs"), [("flu", (1, -1, -1)), ("released", (1, 1, -1))])
def test_real_scan_both_axes(
    tmp_path: Path, real_scan: bytes, axes: str, signs: tuple[int]
) -> None:
    (tmp_path / "velodyne_sync").mkdir()
    (tmp_path / "velodyne_sync" / REAL_SCAN).write_bytes(real_scan)
    write_groundtruth(tmp_path / "groundtruth_2012-01-15.csv", REAL_UTIME)
    out = tmp_path / f"{axes}.mcap"
    res = convert("nclt", tmp_path, out, poses=tmp_path / "groundtruth_2012-01-15.csv", axes=axes)
    assert (res.scans, res.with_pose, res.skipped) == (1, 1, 0)
    s = read_session(out)
    ((stamp, msg),) = s["/velodyne_points"]
    assert stamp == REAL_UTIME * 1000 == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert msg.header.frame_id == "velodyne"
    pts = cloud(msg)
    ref = decode_reference(real_scan)
    assert pts.shape[0] == ref.shape[0] == len(real_scan) // 8 == 23546
    np.testing.assert_allclose(pts[:, :3], ref * np.asarray(signs), atol=1e-5)
    np.testing.assert_array_equal(pts[:, 3], np.frombuffer(real_scan, dtype=RAW)["i"])
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert np.mean((r > 0) & (r < 120)) > 0.99
    assert 5 < np.median(r) < 40
    # z up in both conventions: the scene reaches far up (trees, buildings: ~11 m at the 99th
    # percentile) but only a little down (the ground: ~1.6 m at the 1st); NCLT's raw z is down
    low, high = np.percentile(pts[:, 2], [1, 99])
    assert -3.0 < low < -0.5 and high > 3 * -low

    ((_, pose_msg),) = s["/ground_truth/pose"]
    m = np.diag([*signs, 1]).astype(float)
    nclt_pose = nclt.pose_from_xyzrpy(5.0, 4.0, -1.0, 0.0, 0.0, 0.3)  # interpolated half-way
    np.testing.assert_allclose(pose_matrix(pose_msg.pose), m @ nclt_pose @ m, atol=1e-9)
    # the converted pose maps converted points to the converted world: same world as NCLT's
    world_nclt = ref[:100] @ nclt_pose[:3, :3].T + nclt_pose[:3, 3]
    got = pose_matrix(pose_msg.pose)
    world_conv = pts[:100, :3].astype(float) @ got[:3, :3].T + got[:3, 3]
    np.testing.assert_allclose(world_conv, world_nclt * np.asarray(signs), atol=1e-4)


def test_flu_is_a_rotation_and_released_a_mirror() -> None:
    assert np.linalg.det(nclt.AXES["flu"]) == pytest.approx(1.0)
    assert np.linalg.det(nclt.AXES["released"]) == pytest.approx(-1.0)


def test_pose_from_xyzrpy_matches_nclt_convention() -> None:
    m = nclt.pose_from_xyzrpy(1, 2, 3, 0.1, -0.2, 0.3)

    def rx(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def ry(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def rz(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    np.testing.assert_allclose(m[:3, :3], rz(0.3) @ ry(-0.2) @ rx(0.1), atol=1e-12)
    np.testing.assert_array_equal(m[:3, 3], [1, 2, 3])


def test_scans_sorted_by_utime_and_outside_groundtruth_have_no_pose(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.5, -0.25]])
    for utime in (2000_000, 1000_000, 1100_000):
        (tmp_path / f"{utime}.bin").write_bytes(encode(pts + utime / 1e6))
    (tmp_path / "900000.bin").write_bytes(b"\0" * 12)
    write_groundtruth(tmp_path / "gt.csv", 1050_000)  # covers 1.0 s .. 1.1 s
    with caplog.at_level(logging.WARNING):
        res = convert("nclt", tmp_path, tmp_path / "s.mcap", poses=tmp_path / "gt.csv")
    assert (res.scans, res.with_pose, res.without_pose, res.skipped) == (3, 2, 1, 1)
    assert "900000.bin: size 12 bytes is not a multiple of 8" in caplog.text
    s = read_session(tmp_path / "s.mcap")
    assert [t for t, _ in s["/velodyne_points"]] == [10**9, 11 * 10**8, 2 * 10**9]
    assert [t for t, _ in s["/ground_truth/pose"]] == [10**9, 11 * 10**8]
    first = cloud(s["/velodyne_points"][0][1])
    np.testing.assert_allclose(first[:, :3], (pts + 1.0) * [1, -1, -1], atol=3e-3)
    np.testing.assert_array_equal(first[:, 3], [7, 7])


def test_groundtruth_rows_with_nan_are_skipped(tmp_path: Path) -> None:
    write_groundtruth(tmp_path / "gt.csv", 10**15)
    traj = nclt.read_groundtruth(tmp_path / "gt.csv", axes="released")
    assert len(traj) == 2
    assert traj.span == ((10**15 - 50_000) * 1000, (10**15 + 50_000) * 1000)


def test_body_from_lidar_composes_before_the_axis_change(tmp_path: Path) -> None:
    write_groundtruth(tmp_path / "gt.csv", 10**15)
    ext = nclt.pose_from_xyzrpy(0.002, -0.004, -0.957, 0.014, 0.003, -1.583)
    plain = nclt.read_groundtruth(tmp_path / "gt.csv")
    with_ext = nclt.read_groundtruth(tmp_path / "gt.csv", body_from_lidar=ext)
    f = np.diag([1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(with_ext.matrices[0], plain.matrices[0] @ f @ ext @ f, atol=1e-12)


def test_bad_inputs(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(SourceError, match=r"no \.bin files"):
        convert("nclt", tmp_path / "d", tmp_path / "s.mcap")
    (tmp_path / "d" / "123.bin").write_bytes(encode(np.zeros((2, 3))))
    with pytest.raises(ConfigError, match="axes must be one of"):
        convert("nclt", tmp_path / "d", tmp_path / "s.mcap", axes="enu")
    (tmp_path / "groundtruth_x.csv").write_text("1,2,3\n")
    with pytest.raises(PoseFileError, match="expected 7 values"):
        convert("nclt", tmp_path / "d", tmp_path / "s.mcap", poses=tmp_path / "groundtruth_x.csv")
    (tmp_path / "groundtruth_y.csv").write_text("1,nan,0,0,0,0,0\n")
    with pytest.raises(PoseFileError, match="no valid ground-truth rows"):
        convert("nclt", tmp_path / "d", tmp_path / "s.mcap", poses=tmp_path / "groundtruth_y.csv")
    assert not (tmp_path / "s.mcap").exists()


def test_other_pose_files_are_used_as_given(tmp_path: Path) -> None:
    (tmp_path / "1000000.bin").write_bytes(encode(np.zeros((2, 3))))
    (tmp_path / "poses.tum").write_text("0.5 1 2 3 0 0 0 1\n1.5 3 2 3 0 0 0 1\n")
    res = convert("nclt", tmp_path, tmp_path / "s.mcap", poses=tmp_path / "poses.tum")
    assert res.with_pose == 1
    ((_, msg),) = read_session(tmp_path / "s.mcap")["/ground_truth/pose"]
    np.testing.assert_allclose(pose_matrix(msg.pose)[:3, 3], [2, 2, 3])
