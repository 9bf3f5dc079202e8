"""Real routes: a recorded trajectory (a KITTI pose file, TUM, CSV) driven again by the simulator.

A fleet on a real route keeps what made the recording a place-recognition problem: where the
vehicle went back to a street, in which direction, how far across the road and how fast. The
route is read with :func:`~cvtstream.sources.pose_files.read_pose_file`, laid flat into the
simulator's map frame (x east, y north, z up, the first pose at the origin heading along +x),
and cut into sessions by frame ranges, as KITTI's place-recognition benchmarks cut one
sequence into a database and queries (for 00: frames 0-2999 and 3200-4540).

Frame conventions. KITTI's odometry ground truth is the left camera's pose (x right, y down,
z forward); LiDAR-frame files (BEVPlace's ``pose.txt``, most SLAM output) are x forward, z up.
Which one a file holds is told from the route itself: the world axis along which the route
moves least is up (a route is nearly level), and the frame axis that points along the motion
is forward. Files without times (plain KITTI) are taken at KITTI's 10 Hz.
"""

from __future__ import annotations

import functools
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError, PoseFileError
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.synth.motion import differences

__all__ = ["FrameRange", "Route", "RouteDrive", "parse_frames", "read_route"]

F64 = npt.NDArray[np.float64]

KITTI_HZ = 10.0  # plain KITTI files number scans; the recordings ran at 10 Hz
_FRAMES = re.compile(r"^\s*(\d+)\s*[-:]\s*(\d+)\s*$")
_STILL = 0.05  # m/s: slower than this the vehicle stands, and keeps its heading


@dataclass(frozen=True)
class FrameRange:
    """Frames ``first`` to ``last`` of a route, both included (as KITTI's splits are given)."""

    first: int
    last: int

    def __str__(self) -> str:
        return f"{self.first}-{self.last}"


def parse_frames(text: str) -> FrameRange:
    """``"0-2999"`` or ``"3200:4540"`` (both ends included)."""
    found = _FRAMES.match(str(text))
    if found is None:
        raise InvalidArgumentError(f"frame range {text!r} is not FIRST-LAST, e.g. 0-2999")
    first, last = int(found[1]), int(found[2])
    if last <= first:
        raise InvalidArgumentError(f"frame range {text!r} ends before it starts")
    return FrameRange(first, last)


@dataclass(frozen=True)
class Route:
    """A recorded route in the map frame: per frame the time (s from the first frame), the
    plan position (m) and the heading (rad, unwrapped)."""

    path: Path
    t: F64
    x: F64
    y: F64
    yaw: F64

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def arc(self) -> F64:
        """Distance driven up to each frame."""
        return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(self.x), np.diff(self.y)))])

    def split(self, parts: int) -> list[FrameRange]:
        """``parts`` consecutive ranges of about equal length covering every frame."""
        if not 1 <= parts <= len(self) // 2:
            raise InvalidArgumentError(
                f"{self.path}: cannot cut {len(self)} frames into {parts} sessions"
            )
        edges = np.linspace(0, len(self), parts + 1).round().astype(int)
        return [FrameRange(int(a), int(b) - 1) for a, b in itertools.pairwise(edges.tolist())]

    def check(self, frames: FrameRange) -> None:
        if frames.last >= len(self):
            raise InvalidArgumentError(
                f"{self.path}: frame range {frames} is past the route's last frame "
                f"({len(self) - 1})"
            )

    def drive(self, frames: FrameRange) -> RouteDrive:
        """The drive of one session: frames ``frames``, its clock starting at the first."""
        self.check(frames)
        k = slice(frames.first, frames.last + 1)
        t = self.t[k] - self.t[frames.first]
        return RouteDrive(t, self.x[k], self.y[k], self.yaw[k])

    def revisits(self, radius: float = 3.0, gap_s: float = 30.0) -> npt.NDArray[np.bool_]:
        """Per frame: whether an earlier frame, at least ``gap_s`` seconds before, lies within
        ``radius`` metres (the route's own loop closures)."""
        from scipy.spatial import cKDTree

        xy = np.stack([self.x, self.y], axis=1)
        tree = cKDTree(xy)
        out = np.zeros(len(self), dtype=np.bool_)
        for i, near in enumerate(tree.query_ball_point(xy, radius)):
            out[i] = any(self.t[j] < self.t[i] - gap_s for j in near)
        return out


@dataclass(frozen=True)
class RouteDrive:
    """One session on a real route, timed as recorded; the interface of
    :class:`~cvtstream.synth.motion.Drive` (``pose``, ``kinematics``, ``arc_at``,
    ``duration``), interpolated linearly between frames."""

    t: F64
    x: F64
    y: F64
    yaw: F64

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @functools.cached_property
    def s(self) -> F64:
        """Distance driven up to each frame (computed once: every sweep looks it up)."""
        return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(self.x), np.diff(self.y)))])

    def arc_at(self, t: npt.ArrayLike) -> F64:
        return np.interp(np.asarray(t, dtype=np.float64), self.t, self.s)

    def pose(self, t: npt.ArrayLike) -> tuple[F64, F64, F64]:
        """x, y and heading at times ``t`` (seconds; clamped to the session)."""
        t = np.asarray(t, dtype=np.float64)
        return (
            np.interp(t, self.t, self.x),
            np.interp(t, self.t, self.y),
            np.interp(t, self.t, self.yaw),
        )

    def kinematics(self, t: npt.ArrayLike, h: float = 0.25) -> tuple[F64, F64, F64]:
        """Speed, acceleration along the route and lateral acceleration (left positive) at
        times ``t``, by central differences over ``h`` seconds."""
        speed, accel, _ = differences(self.arc_at, t, h, self.duration)
        lo = np.clip(np.asarray(t, dtype=np.float64) - h, 0.0, max(self.duration - 2 * h, 0.0))
        _, _, y0 = self.pose(lo)
        _, _, y2 = self.pose(lo + 2.0 * h)
        return speed, accel, speed * (y2 - y0) / (2.0 * h)


def _plane(positions: F64, rotations: F64, name: str) -> tuple[F64, F64, F64]:
    """x, y, heading in a z-up map frame, whatever frame convention the file uses."""
    steps = np.diff(positions, axis=0)
    moving = np.linalg.norm(steps, axis=1) > 1e-3
    if moving.sum() < 2:
        raise PoseFileError(name, "the route does not move: nothing to drive")
    up = int(np.argmin(np.ptp(positions, axis=0)))
    # Which frame axis points along the motion: the body's forward axis.
    local = np.einsum("kji,kj->ki", rotations[:-1][moving], steps[moving])
    forward = int(np.argmax(np.abs(local).sum(axis=0)))
    sign = 1.0 if local[:, forward].sum() >= 0 else -1.0
    ahead = rotations[:, :, forward] * sign  # the forward axis in the world, per frame
    # A right-handed plan frame with z up. KITTI's camera frame has y down: east = z,
    # north = -x there.
    axes = {2: ((0, 1.0), (1, 1.0)), 1: ((2, 1.0), (0, -1.0)), 0: ((1, 1.0), (2, 1.0))}[up]
    plan = np.stack([positions[:, i] * sign_ for i, sign_ in axes], axis=1)
    head = np.stack([ahead[:, i] * sign_ for i, sign_ in axes], axis=1)
    yaw = np.unwrap(np.arctan2(head[:, 1], head[:, 0]))
    # The map frame: the first pose at the origin, heading along +x.
    c, s = math.cos(-yaw[0]), math.sin(-yaw[0])
    rel = plan - plan[0]
    x = c * rel[:, 0] - s * rel[:, 1]
    y = s * rel[:, 0] + c * rel[:, 1]
    return x, y, yaw - yaw[0]


def read_route(path: str | Path) -> Route:
    """Read a pose file as a route (any format :func:`read_pose_file` reads)."""
    poses = read_pose_file(path)
    name = str(path)
    if poses.by_index is not None:
        mats = np.asarray(poses.by_index, dtype=np.float64)
        t = np.arange(len(mats), dtype=np.float64) / KITTI_HZ
    else:
        assert poses.trajectory is not None
        mats = np.asarray(poses.trajectory.matrices, dtype=np.float64)
        stamps = poses.trajectory.stamps_ns
        t = (stamps - stamps[0]).astype(np.float64) / 1e9
        if np.any(np.diff(t) <= 0):
            raise PoseFileError(name, "a route's times must increase from line to line")
    if len(mats) < 2:
        raise PoseFileError(name, "a route needs at least two poses")
    x, y, yaw = _plane(mats[:, :3, 3], mats[:, :3, :3], name)
    return Route(Path(path), t, x, y, yaw)
