"""Write ROS 2 MCAP session logs that look like what a recorder (rosbag2) would have written.

Dataset importers turn folders of scans into sessions with this, so the rest of the pipeline only
ever reads one input format. Output is crash-safe: a half-written file never takes the target's
name, so a killed conversion cannot leave a truncated log that later looks valid.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.records import Schema
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from cvtstream.atomic import AtomicFile, CommitOnExit
from cvtstream.errors import InvalidArgumentError
from cvtstream.geometry import matrix_to_quat
from cvtstream.sources.ros2_msgdefs import MSGDEFS

__all__ = ["POINT_FIELDS", "SessionWriter"]

_FLOAT32 = 7
POINT_FIELDS: list[dict[str, Any]] = [
    {"name": n, "offset": 4 * i, "datatype": _FLOAT32, "count": 1}
    for i, n in enumerate(("x", "y", "z", "intensity"))
]
"""The fixed layout of every cloud we write: x, y, z, intensity as little-endian float32."""

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_MAX_SEC = 2**31 - 1


def _stamp(stamp_ns: int) -> dict[str, int]:
    """builtin_interfaces/Time of a nanosecond stamp (sec is int32 in ROS 2)."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def _check_stamp(stamp_ns: int) -> int:
    """Reject stamps MCAP (uint64 log time) or ROS 2 (int32 seconds) cannot hold."""
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise InvalidArgumentError(f"stamp_ns must be an int, got {type(stamp_ns).__name__}")
    value = int(stamp_ns)
    if value < 0 or value // 1_000_000_000 > _MAX_SEC:
        raise InvalidArgumentError(f"stamp_ns {value} is outside 0 .. 2**31 s")
    return value


def cloud_bytes(points: np.ndarray) -> tuple[bytes, int]:
    """Pack x, y, z[, intensity] into the 16-byte point layout; returns (data, points kept).

    Points whose x, y or z is not finite as float32 are dropped (so ``is_dense`` holds); a
    non-finite intensity alone becomes 0 rather than costing the point.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InvalidArgumentError(f"points must be [N, 3 or more], got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        raise InvalidArgumentError(f"points must be float32 or float64, got {pts.dtype}")
    if pts.dtype == np.dtype("<f4") and pts.shape[1] == 4 and np.isfinite(pts).all():
        return pts.tobytes(), int(pts.shape[0])  # the common case (KITTI): one copy
    out = np.empty((pts.shape[0], 4), dtype="<f4")
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 -> inf
        out[:, :3] = pts[:, :3]
        if pts.shape[1] >= 4:
            out[:, 3] = pts[:, 3]
        else:
            out[:, 3] = 0.0
    if not np.isfinite(out).all():
        out[~np.isfinite(out[:, 3]), 3] = 0.0
        out = out[np.isfinite(out[:, :3]).all(axis=1)]
    return out.tobytes(), int(out.shape[0])


_NUMPY_TO_POINTFIELD = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def _cloud_fields(points: np.ndarray) -> dict[str, Any]:
    """PointCloud2 geometry of a cloud: the 16-byte float layout, or a structured array's own.

    A structured array (a driver's point type, padding and all) is written as it is: its
    fields become PointFields, a 2-D array becomes an organized cloud (height = rows).
    """
    dtype = points.dtype
    if dtype.names is None:
        data, n = cloud_bytes(points)
        return {"height": 1, "width": n, "fields": POINT_FIELDS, "point_step": 16, "data": data}
    if points.ndim not in (1, 2):
        raise InvalidArgumentError(f"a structured cloud must be 1-D or 2-D, got {points.shape}")
    fields = []
    for name in dtype.names:
        sub, offset = dtype.fields[name][:2]  # type: ignore[index]
        code = _NUMPY_TO_POINTFIELD.get(sub.str.lstrip("<|"))
        if code is None or sub.byteorder == ">":
            raise InvalidArgumentError(f"field {name!r} has a type PointCloud2 cannot carry: {sub}")
        fields.append({"name": name, "offset": offset, "datatype": code, "count": 1})
    height, width = (1, points.shape[0]) if points.ndim == 1 else points.shape
    return {
        "height": int(height),
        "width": int(width),
        "fields": fields,
        "point_step": dtype.itemsize,
        "data": np.ascontiguousarray(points).tobytes(),
    }


def _check_pose(pose: np.ndarray) -> np.ndarray:
    m = np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InvalidArgumentError(f"pose must be a finite 4x4 matrix, got shape {m.shape}")
    return m


class SessionWriter(CommitOnExit):
    """Writes one ROS 2 session log as a recorder would: PointCloud2, ground-truth PoseStamped, /tf.

    Crash-safe: writes to a temporary file beside the target, fsyncs, renames on close; on error
    the temporary file is removed and the target is untouched.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        lidar_topic: str = "/points",
        frame_id: str = "lidar",
        world_frame: str = "map",
        pose_topic: str = "/ground_truth/pose",
        chunk_size: int = 4 * 1024 * 1024,
        compression: str = "zstd",
    ) -> None:
        if compression not in _COMPRESSION:
            raise InvalidArgumentError(
                f"compression must be one of {sorted(_COMPRESSION)}: {compression!r}"
            )
        if chunk_size <= 0:
            raise InvalidArgumentError(f"chunk_size must be positive: {chunk_size}")
        self.path = Path(path)
        self.lidar_topic = lidar_topic
        self.frame_id = frame_id
        self.world_frame = world_frame
        self.pose_topic = pose_topic
        self.tf_topic = "/tf"
        self.scans_written = 0
        self.poses_written = 0
        self.messages_written = 0
        self._schemas: dict[str, Schema] = {}
        self._topic_schema: dict[str, str] = {}
        self._closed = False
        self._out = AtomicFile(self.path)
        self._file: IO[bytes] = self._out.file
        try:
            self._writer = Ros2Writer(
                self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression]
            )
        except BaseException:
            self.abort()
            raise

    @property
    def temp_path(self) -> Path:
        """Where the log is written until :meth:`close` renames it to :attr:`path`."""
        return self._out.temp_path

    def _schema(self, name: str) -> Schema:
        schema = self._schemas.get(name)
        if schema is None:
            text = MSGDEFS.get(name)
            if text is None:
                raise InvalidArgumentError(f"unknown schema {name!r}; known: {sorted(MSGDEFS)}")
            schema = self._writer.register_msgdef(name, text)
            self._schemas[name] = schema
        return schema

    def _write(self, topic: str, schema_name: str, msg: dict[str, Any], stamp_ns: int) -> None:
        if self._closed:
            raise InvalidArgumentError(f"{self.path}: writer is closed")
        known = self._topic_schema.setdefault(topic, schema_name)
        if known != schema_name:
            raise InvalidArgumentError(f"topic {topic} already carries {known}, not {schema_name}")
        self._writer.write_message(
            topic, self._schema(schema_name), msg, log_time=stamp_ns, publish_time=stamp_ns
        )
        self.messages_written += 1

    def write_scan(
        self,
        stamp_ns: int,
        points: np.ndarray,
        pose: np.ndarray | None = None,
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write one cloud and, when ``pose`` (world_from_sensor 4x4) is given, its pose and /tf.

        ``points`` is float [N, 3 or 4] (x, y, z, intensity) or a structured array written
        as it is (see :func:`_cloud_fields`). ``log_time_ns`` is when the recorder received the
        cloud (default: its stamp). Everything is validated before anything is written, so a
        bad argument leaves the log consistent (no pose without its cloud).
        """
        stamp = _check_stamp(stamp_ns)
        log_time = stamp if log_time_ns is None else _check_stamp(log_time_ns)
        geometry = _cloud_fields(points)
        m = _check_pose(pose) if pose is not None else None
        header = {"stamp": _stamp(stamp), "frame_id": self.frame_id}
        if m is not None:
            q, t = matrix_to_quat(m)
            pos = {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])}
            quat = {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}
            world_header = {"stamp": _stamp(stamp), "frame_id": self.world_frame}
            self._write(
                self.pose_topic,
                "geometry_msgs/msg/PoseStamped",
                {"header": world_header, "pose": {"position": pos, "orientation": quat}},
                stamp,
            )
            tf = {
                "header": world_header,
                "child_frame_id": self.frame_id,
                "transform": {"translation": pos, "rotation": quat},
            }
            self._write(self.tf_topic, "tf2_msgs/msg/TFMessage", {"transforms": [tf]}, stamp)
            self.poses_written += 1
        cloud = {
            "header": header,
            **geometry,
            "is_bigendian": False,
            "row_step": geometry["point_step"] * geometry["width"],
            "is_dense": True,
        }
        self._write(self.lidar_topic, "sensor_msgs/msg/PointCloud2", cloud, log_time)
        self.scans_written += 1

    def write_message(
        self, topic: str, schema_name: str, msg: dict[str, Any], stamp_ns: int
    ) -> None:
        """Write any other message of :data:`MSGDEFS` (Odometry, NavSatFix, ...) as given."""
        self._write(topic, schema_name, msg, _check_stamp(stamp_ns))

    def close(self) -> None:
        """Finish the log (summary, indexes), fsync it and move it onto the target path."""
        if self._closed:
            return
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        except BaseException:
            self.abort()
            raise
        self._out.commit()
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far; the target path is left as it was."""
        self._closed = True
        self._out.abort()
