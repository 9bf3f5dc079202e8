"""NCLT importer: ``velodyne_sync/<utime>.bin`` scans and ``groundtruth_<date>.csv`` poses.

NCLT stores points as scaled uint16 in its own x forward / y right / z down body convention; this
module decodes them and rotates points and poses into one consistent axis convention.

Two conventions exist on purpose:

* ``"flu"`` (default): (x, -y, -z), a 180 degree rotation about x into ROS' x forward, y left,
  z up. The scene keeps its handedness, so the session is a faithful copy of the drive.
* ``"released"``: (x, y, -z), exactly what CVTNet's released NCLT reader (``gen_ri_bev.py``,
  ``flip=True``) feeds the network. It mirrors the scene (left and right swap), but the published
  NCLT weights were trained on such mirrored clouds, so reproducing their numbers needs it.

Ground-truth poses are converted with the same matrix M on both sides (world and body):
P' = M P M, so the poses stay consistent with the converted points in either convention (for
"released" the rotation part stays a proper rotation because M appears twice).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.choices import Axes
from cvtstream.errors import ConfigError, PoseFileError, SourceError
from cvtstream.geometry import rotation_from_rpy
from cvtstream.sources.datasets._common import (
    Frame,
    SkipHandler,
    list_scan_files,
    pose_at,
    read_records,
    report_skip,
)
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.sources.trajectory import StampedTrajectory

__all__ = [
    "AXES",
    "FRAME_ID",
    "LIDAR_TOPIC",
    "iter_frames",
    "pose_from_xyzrpy",
    "read_groundtruth",
    "read_velodyne_sync",
]

log = logging.getLogger(__name__)

LIDAR_TOPIC = "/velodyne_points"
FRAME_ID = "velodyne"
_RAW = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
RECORD_SIZE = _RAW.itemsize
"""Bytes per point (8): x, y, z uint16 little-endian, intensity uint8, laser id uint8."""
SCALE = 0.005
OFFSET = -100.0

AXES: dict[str, npt.NDArray[np.float64]] = {
    "flu": np.diag([1.0, -1.0, -1.0]),
    "released": np.diag([1.0, 1.0, -1.0]),
}
"""3x3 matrices taking NCLT coordinates to each output convention (see the module docstring)."""

_UTIME = re.compile(r"(\d+)$")


def read_velodyne_sync(path: str | Path) -> npt.NDArray[np.float32]:
    """One velodyne_sync scan in NCLT's own axes as [N, 4] float32 (x, y, z metres, intensity)."""
    raw = read_records(Path(path), _RAW, "x, y, z uint16, intensity, laser id")
    out = np.empty((raw.shape[0], 4), dtype=np.float32)
    for c, name in enumerate(("x", "y", "z")):
        out[:, c] = raw[name] * SCALE + OFFSET
    out[:, 3] = raw["i"]
    return out


def convert_points(points: npt.NDArray[np.float32], axes: Axes) -> npt.NDArray[np.float32]:
    """Apply an axis convention to NCLT points (only signs change: exact in float32)."""
    signs = np.diag(AXES[axes]).astype(np.float32)
    out = points.copy()
    out[:, :3] *= signs
    return out


def pose_from_xyzrpy(
    x: float, y: float, z: float, roll: float, pitch: float, yaw: float
) -> npt.NDArray[np.float64]:
    """NCLT pose (metres, radians) as a 4x4: R = Rz(yaw) Ry(pitch) Rx(roll), as NCLT defines it."""
    out = np.eye(4)
    out[:3, :3] = rotation_from_rpy(roll, pitch, yaw)
    out[:3, 3] = (x, y, z)
    return out


def _is_groundtruth(path: Path) -> bool:
    """NCLT ground truth: ``groundtruth_*.csv`` or 7 comma-separated numbers, utime first."""
    if path.name.startswith("groundtruth_"):
        return True
    try:
        with path.open("r", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.strip() and not line.startswith("#"):
                    fields = line.strip().split(",")
                    return len(fields) == 7 and fields[0].strip().isdigit()
    except OSError:
        return False
    return False


def read_groundtruth(
    path: str | Path,
    *,
    axes: Axes = "flu",
    body_from_lidar: npt.NDArray[np.float64] | None = None,
) -> StampedTrajectory:
    """NCLT ground truth (utime, x, y, z, roll, pitch, yaw per line) in the chosen axes.

    Rows with NaN (NCLT's files start with some) are skipped. ``body_from_lidar`` (NCLT body
    convention) turns body poses into sensor poses; without it the poses are the body's, as the
    published place-recognition ground truth uses them.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseFileError(p, f"cannot read ground truth: {exc}") from exc
    m = np.eye(4)
    m[:3, :3] = AXES[axes]
    extra = np.eye(4) if body_from_lidar is None else np.asarray(body_from_lidar, dtype=float)
    stamps: list[int] = []
    mats: list[npt.NDArray[np.float64]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = [f.strip() for f in line.split(",")]
        if not line.strip() or line.startswith("#"):
            continue
        if len(fields) != 7:
            raise PoseFileError(
                p,
                f"line {lineno}: expected 7 values (utime,x,y,z,roll,pitch,yaw), found "
                f"{len(fields)}",
            )
        try:
            utime = int(fields[0])
            values = [float(v) for v in fields[1:]]
        except ValueError:
            if lineno == 1:
                continue  # a header row
            raise PoseFileError(p, f"line {lineno}: not numbers: {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in values):
            continue
        stamps.append(utime * 1000)
        mats.append(m @ pose_from_xyzrpy(*values) @ extra @ m)
    if not mats:
        raise PoseFileError(p, "no valid ground-truth rows")
    return StampedTrajectory(np.asarray(stamps, dtype=np.int64), np.stack(mats))


def _scan_folder(src: Path) -> Path:
    sync = src / "velodyne_sync"
    return sync if sync.is_dir() else src


def iter_frames(
    src: str | Path,
    *,
    poses: str | Path | None = None,
    axes: Axes = "flu",
    body_from_lidar: npt.NDArray[np.float64] | None = None,
    on_skip: SkipHandler | None = None,
) -> Iterator[Frame]:
    """Frames of an NCLT ``velodyne_sync`` folder (or a session folder holding one), by utime.

    The utime (microseconds) is the trailing number of each file name; stamp = utime * 1000 ns.
    ``poses``: NCLT ground truth, interpolated to each scan's utime and converted to ``axes``;
    any other pose file ``read_pose_file`` reads is used as it is (it must already describe
    the sensor in the chosen axes). Bad scan files are skipped with a warning.
    """
    if axes not in AXES:
        raise ConfigError(f"axes must be one of {sorted(AXES)}: {axes!r}")
    if body_from_lidar is not None and np.asarray(body_from_lidar).shape != (4, 4):
        raise ConfigError("body_from_lidar must be a 4x4 matrix")
    folder = _scan_folder(Path(src))
    timed: dict[int, Path] = {}
    for path in list_scan_files(folder, ".bin"):
        match = _UTIME.search(path.stem)
        if match is None:
            report_skip(
                log, SourceError(path, "name does not end in a utime (<utime>.bin)"), on_skip
            )
            continue
        utime = int(match.group(1))
        if utime in timed:
            raise SourceError(folder, f"utime {utime} twice: {timed[utime].name}, {path.name}")
        timed[utime] = path
    if not timed:
        raise SourceError(folder, "no <utime>.bin scan files in this folder")

    trajectory: StampedTrajectory | None = None
    by_index: npt.NDArray[np.float64] | None = None
    if poses is not None:
        pose_path = Path(poses)
        if _is_groundtruth(pose_path):
            trajectory = read_groundtruth(pose_path, axes=axes, body_from_lidar=body_from_lidar)
        else:
            pf = read_pose_file(pose_path)
            trajectory, by_index = pf.trajectory, pf.by_index
    return _frames(timed, axes, trajectory, by_index, on_skip)


def _frames(
    timed: dict[int, Path],
    axes: Axes,
    trajectory: StampedTrajectory | None,
    by_index: npt.NDArray[np.float64] | None,
    on_skip: SkipHandler | None,
) -> Iterator[Frame]:
    for index, utime in enumerate(sorted(timed)):
        path = timed[utime]
        try:
            points = convert_points(read_velodyne_sync(path), axes)
        except SourceError as err:
            report_skip(log, err, on_skip)
            continue
        stamp = utime * 1000
        pose = pose_at(by_index, trajectory, index, stamp)
        yield Frame(stamp_ns=stamp, points=points, pose=pose, name=path.name)
