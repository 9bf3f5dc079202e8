"""KITTI odometry importer: a folder of ``NNNNNN.bin`` Velodyne scans plus optional poses.

KITTI publishes scans as raw float32 files and ground truth in the left camera's frame; sessions
need LiDAR poses, so this module converts the poses while it streams the scans one file at a time.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

from cvtstream.errors import ConfigError, SourceError
from cvtstream.sources.datasets._common import (
    Frame,
    SkipHandler,
    check_rigid,
    list_scan_files,
    pose_at,
    read_records,
    read_times_file,
    report_skip,
)
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.sources.trajectory import StampedTrajectory

__all__ = [
    "AXES_CAM_FROM_VELO",
    "FRAME_ID",
    "LIDAR_TOPIC",
    "camera_to_lidar_poses",
    "iter_frames",
    "read_bin",
    "read_calib",
]

log = logging.getLogger(__name__)

LIDAR_TOPIC = "/velodyne_points"
FRAME_ID = "velodyne"
_POINT = np.dtype(("<f4", (4,)))
RECORD_SIZE = _POINT.itemsize
"""Bytes per point (16): x, y, z, intensity as little-endian float32."""

AXES_CAM_FROM_VELO: npt.NDArray[np.float64] = np.array(
    [[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64
)
"""Pure axis change velo (x forward, y left, z up) -> cam (x right, y down, z forward).

Stands in for a sequence's ``Tr`` when no calib file is given. It ignores the real mounting
(about 0.3 m and half a degree on KITTI): on sequence 00 the poses then drift up to ~1.9 m and
~1 degree from the calibrated ones within 850 frames, fine for coarse place-recognition ground
truth but not for evaluation at metre thresholds; pass ``calib`` when you have it.
"""

PoseFrame = Literal["auto", "camera", "lidar"]
_INDEX = re.compile(r"^\d+$")


def read_bin(path: str | Path) -> npt.NDArray[np.float32]:
    """One KITTI scan as [N, 4] float32 (x, y, z, reflectance); SourceError if it is malformed."""
    data = read_records(Path(path), _POINT, "x, y, z, intensity float32")
    return data.reshape(-1, 4).astype(np.float32, copy=False)


def read_calib(path: str | Path) -> npt.NDArray[np.float64]:
    """``Tr`` (cam_from_velo, 4x4) of a KITTI odometry ``calib.txt``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(p, f"cannot read calib file: {exc}") from exc
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key.strip() not in ("Tr", "Tr_velo_to_cam"):
            continue
        try:
            values = [float(v) for v in rest.split()]
        except ValueError:
            raise SourceError(p, f"{key.strip()}: line is not 12 numbers") from None
        if len(values) != 12:
            raise SourceError(p, f"{key.strip()}: line has {len(values)} numbers, expected 12")
        tr = np.eye(4, dtype=np.float64)
        tr[:3, :] = np.asarray(values, dtype=np.float64).reshape(3, 4)
        check_rigid(tr, p, "Tr")
        return tr
    raise SourceError(p, "no 'Tr:' line (velo -> cam, 12 numbers) in calib file")


def camera_to_lidar_poses(
    cam_poses: npt.NDArray[np.float64], cam_from_velo: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """KITTI ground truth (world_cam0 from cam0) to LiDAR poses: inv(Tr) @ P @ Tr.

    The world frame becomes the first LiDAR frame too, so the trajectory starts at identity and
    its z axis points up, as a LiDAR odometry would report it. Works on [4,4] or [N,4,4].
    """
    inv = np.linalg.inv(cam_from_velo)
    out: npt.NDArray[np.float64] = inv @ cam_poses @ cam_from_velo
    return out


def _scan_folder(src: Path) -> tuple[Path, Path | None]:
    """Scans folder and, for a KITTI sequence folder (with ``velodyne/``), the sequence folder."""
    velodyne = src / "velodyne"
    if velodyne.is_dir():
        return velodyne, src
    return src, None


def iter_frames(
    src: str | Path,
    *,
    poses: str | Path | None = None,
    calib: str | Path | None = None,
    times: str | Path | None = None,
    start_ns: int = 0,
    rate: float = 10.0,
    pose_frame: PoseFrame = "auto",
    on_skip: SkipHandler | None = None,
) -> Iterator[Frame]:
    """Frames of a KITTI scan folder in frame-index order, read one file at a time.

    ``src`` is a folder of ``NNNNNN.bin`` files (the number is the frame index) or a sequence
    folder holding ``velodyne/``, whose ``calib.txt`` and ``times.txt`` are then used unless
    given. ``poses``: a KITTI pose file (row i is frame i; 13 columns carry the time first) or
    any file ``read_pose_file`` reads. KITTI poses are in the left camera frame
    (``pose_frame="auto"`` treats KITTI-format files so and TUM/CSV files as LiDAR poses); they
    become LiDAR poses via ``calib``'s ``Tr``, or without calib via :data:`AXES_CAM_FROM_VELO`,
    a pure axis change. Stamps: ``times`` file, else the pose file's times, else the sequence's
    ``times.txt``, else ``rate`` Hz from the index; ``start_ns`` is added to all.

    Setup errors (no scans, unusable pose/calib/times file) raise here; a malformed scan file is
    skipped with a warning and reported to ``on_skip``.
    """
    if rate <= 0:
        raise ConfigError(f"rate must be positive: {rate}")
    if pose_frame not in get_args(PoseFrame):
        raise ConfigError(f"pose_frame must be one of {', '.join(get_args(PoseFrame))}: "
                          f"{pose_frame!r}")  # fmt: skip
    folder, sequence = _scan_folder(Path(src))
    indexed: dict[int, Path] = {}
    for path in list_scan_files(folder, ".bin"):
        if not _INDEX.match(path.stem):
            report_skip(log, SourceError(path, "name is not a frame number (NNNNNN.bin)"), on_skip)
            continue
        index = int(path.stem)
        if index in indexed:
            raise SourceError(folder, f"frame {index} twice: {indexed[index].name}, {path.name}")
        indexed[index] = path
    if not indexed:
        raise SourceError(folder, "no NNNNNN.bin scan files in this folder")
    order = sorted(indexed)

    seq_times: Path | None = None
    if sequence is not None:
        if calib is None and (sequence / "calib.txt").is_file():
            calib = sequence / "calib.txt"
        if (sequence / "times.txt").is_file():
            seq_times = sequence / "times.txt"

    by_index: npt.NDArray[np.float64] | None = None
    trajectory: StampedTrajectory | None = None
    file_times: list[int] | None = None
    if poses is not None:
        pf = read_pose_file(poses, time_offset_ns=start_ns)
        kitti_format = pf.format in ("kitti", "kitti-times")
        frame = pose_frame if pose_frame != "auto" else ("camera" if kitti_format else "lidar")
        if pf.format == "kitti-times" and pf.trajectory is not None:
            by_index = np.array(pf.trajectory.matrices, dtype=np.float64)
            file_times = [int(t) for t in pf.trajectory.stamps_ns]
        elif pf.by_index is not None:
            by_index = np.array(pf.by_index, dtype=np.float64)
        else:
            trajectory = pf.trajectory
        if frame == "camera":
            tr = read_calib(calib) if calib is not None else AXES_CAM_FROM_VELO
            if by_index is not None:
                by_index = camera_to_lidar_poses(by_index, tr)
            elif trajectory is not None:
                trajectory = StampedTrajectory(
                    trajectory.stamps_ns, camera_to_lidar_poses(trajectory.matrices, tr)
                )
    elif calib is not None:
        read_calib(calib)  # a given calib file must at least be valid

    stamps: list[int] | None = None
    stamps_from: object = None
    if times is not None:
        stamps, stamps_from = read_times_file(Path(times), start_ns), times
    elif file_times is not None:
        stamps, stamps_from = file_times, poses
    elif seq_times is not None:
        stamps, stamps_from = read_times_file(seq_times, start_ns), seq_times
    if stamps is not None and order[-1] >= len(stamps):
        raise SourceError(
            stamps_from,
            f"has {len(stamps)} times but the folder has frame {order[-1]}",
        )
    return _frames(indexed, order, stamps, start_ns, rate, by_index, trajectory, on_skip)


def _frames(
    indexed: dict[int, Path],
    order: list[int],
    stamps: list[int] | None,
    start_ns: int,
    rate: float,
    by_index: npt.NDArray[np.float64] | None,
    trajectory: StampedTrajectory | None,
    on_skip: SkipHandler | None,
) -> Iterator[Frame]:
    for index in order:
        path = indexed[index]
        try:
            points = read_bin(path)
        except SourceError as err:
            report_skip(log, err, on_skip)
            continue
        if stamps is not None:
            stamp = stamps[index]
        else:
            stamp = start_ns + round(index * 1e9 / rate)
        pose = pose_at(by_index, trajectory, index, stamp)
        yield Frame(stamp_ns=stamp, points=points, pose=pose, name=path.name)
