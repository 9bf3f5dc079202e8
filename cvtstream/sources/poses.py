"""Poses for scans: pose samples from ROS messages, interpolation and a streaming pose tracker.

A scan needs world_from_sensor at its header stamp. Logs carry that information in several
shapes (a tf tree, a pose or odometry topic, GNSS fixes); this module turns each message into
small immutable samples and answers lookups from them while the log is still being read, with
bounded memory, so a reader never has to load a whole log's poses first.

Conventions: matrices are 4x4 float64 ``parent_from_child`` (a point in the child frame,
multiplied on the left, lands in the parent frame); quaternions are ``(x, y, z, w)``; stamps are
integer nanoseconds. Frame ids are compared without a leading ``/`` (ROS 1 tf spelled ``/map``).
"""

from __future__ import annotations

import bisect
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.errors import ConfigError, CvtstreamError, MessageDecodeError
from cvtstream.sources import rostime

Matrix = npt.NDArray[np.float64]

_NS = 1_000_000_000


def _frozen_matrix(matrix: Any) -> Matrix:
    """A read-only float64 4x4 copy, so a frozen sample cannot change under the tracker."""
    arr = np.array(matrix, dtype=np.float64)
    if arr.shape != (4, 4):
        raise CvtstreamError(f"pose matrix must be 4x4, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class TransformSample:
    """One edge of the tf tree at one stamp: ``matrix`` is parent_from_child.

    ``static`` edges (from /tf_static) hold for all time; their stamp is ignored.
    Compared by identity (``eq=False``): the matrix is an array.
    """

    parent: str
    child: str
    stamp_ns: int
    matrix: Matrix
    static: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _frozen_matrix(self.matrix))


@dataclass(frozen=True, eq=False)
class PoseSample:
    """One message of a pose topic: ``matrix`` is frame_from_child.

    ``child`` is None when the message does not name the body frame (PoseStamped,
    PoseWithCovarianceStamped, Odometry with an empty child_frame_id): the pose is then taken
    as the sensor's pose directly.
    """

    source: str
    frame: str
    child: str | None
    stamp_ns: int
    matrix: Matrix

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _frozen_matrix(self.matrix))


@dataclass(frozen=True)
class FixSample:
    """One sensor_msgs/NavSatFix: degrees and metres as published; ``status`` < 0 is no fix.

    ``variance_enu`` is the diagonal of the published position covariance (m^2, east, north,
    up), None when the message says its covariance is unknown (type 0) or it is not finite.
    """

    source: str
    frame: str
    stamp_ns: int
    latitude: float
    longitude: float
    altitude: float
    status: int
    variance_enu: tuple[float, float, float] | None = None


Sample = TransformSample | PoseSample | FixSample

_TF_SCHEMAS = frozenset({"tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage", "tf/tfMessage"})
_ODOM_SCHEMAS = frozenset({"nav_msgs/msg/Odometry", "nav_msgs/Odometry"})
_POSE_STAMPED_SCHEMAS = frozenset({"geometry_msgs/msg/PoseStamped", "geometry_msgs/PoseStamped"})
_POSE_COV_SCHEMAS = frozenset(
    {"geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/PoseWithCovarianceStamped"}
)
FIX_SCHEMAS = frozenset({"sensor_msgs/msg/NavSatFix", "sensor_msgs/NavSatFix"})
_POSE_MSG_SCHEMAS = _ODOM_SCHEMAS | _POSE_STAMPED_SCHEMAS | _POSE_COV_SCHEMAS
"""Messages carrying one stamped pose (the pose of PoseStamped, pose.pose of the others)."""

POSE_SCHEMAS: frozenset[str] = _TF_SCHEMAS | _POSE_MSG_SCHEMAS | FIX_SCHEMAS
"""Schema names :func:`samples_from_message` understands (ROS 2 and ROS 1 spellings)."""


# --------------------------------------------------------------------------------------------
# Rotation and pose maths (numpy only: no scipy in the dependency set)
# --------------------------------------------------------------------------------------------


def _matrix_from_floats(
    qx: float, qy: float, qz: float, qw: float, tx: float, ty: float, tz: float
) -> Matrix | None:
    """Pose matrix from plain floats, or None for a zero or non-finite quaternion/translation.

    Plain-float arithmetic: this runs once per tf message, where numpy call overhead dominates.
    """
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    if not (math.isfinite(n2) and n2 > 1e-24) or not (
        math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)
    ):
        return None
    s = 1.0 / math.sqrt(n2)
    x, y, z, w = qx * s, qy * s, qz * s, qw * s
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy), tx],
            [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx), ty],
            [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy), tz],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=np.float64,
    )


def quat_to_matrix(q_xyzw: npt.ArrayLike, t_xyz: npt.ArrayLike) -> Matrix:
    """4x4 float64 pose from a quaternion (x, y, z, w; normalised here) and a translation.

    Raises CvtstreamError for a zero or non-finite quaternion or a non-finite translation,
    which no rotation can stand for.
    """
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    t = np.asarray(t_xyz, dtype=np.float64).reshape(3)
    m = _matrix_from_floats(*(float(v) for v in q), *(float(v) for v in t))
    if m is None:
        raise CvtstreamError(f"invalid pose: quaternion {q.tolist()}, translation {t.tolist()}")
    return m


def matrix_to_quat(m: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(unit quaternion x, y, z, w with w >= 0, translation) of a 4x4 (or 3x4) pose.

    Shepperd's method: picks the largest diagonal term, so it stays accurate near 180 degrees.
    """
    a = np.asarray(m, dtype=np.float64)
    if a.shape not in ((4, 4), (3, 4)):
        raise CvtstreamError(f"pose matrix must be 4x4 or 3x4, got shape {a.shape}")
    r = a[:3, :3]
    r00, r01, r02 = float(r[0, 0]), float(r[0, 1]), float(r[0, 2])
    r10, r11, r12 = float(r[1, 0]), float(r[1, 1]), float(r[1, 2])
    r20, r21, r22 = float(r[2, 0]), float(r[2, 1]), float(r[2, 2])
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    q = np.array([x, y, z, w], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not (math.isfinite(norm) and norm > 0.0):
        raise CvtstreamError("pose matrix has no valid rotation")
    q /= norm
    if q[3] < 0.0:
        q = -q
    return q, a[:3, 3].copy()


def _slerp(q0: npt.NDArray[np.float64], q1: npt.NDArray[np.float64], alpha: float) -> Any:
    """Shortest-arc spherical interpolation of unit quaternions."""
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    # Angle between the unit vectors via atan2 of chord lengths: accurate for tiny angles,
    # where acos(dot) loses half the digits (consecutive 100 Hz poses differ by micro-radians).
    theta = 2.0 * math.atan2(float(np.linalg.norm(q1 - q0)), float(np.linalg.norm(q1 + q0)))
    if theta < 1e-12:
        q = q0 + alpha * (q1 - q0)
    else:
        sin_theta = math.sin(theta)
        q = (math.sin((1.0 - alpha) * theta) / sin_theta) * q0 + (
            math.sin(alpha * theta) / sin_theta
        ) * q1
    return q / np.linalg.norm(q)


def interpolate_pose(t0: int, m0: npt.ArrayLike, t1: int, m1: npt.ArrayLike, t: int) -> Matrix:
    """Pose at stamp t between (t0, m0) and (t1, m1): linear translation, slerp rotation.

    The endpoints come back exactly (copies of m0 / m1), so a lookup at a sample's own stamp
    returns that sample untouched. Stamps outside [t0, t1] extrapolate; callers that must not
    extrapolate check the bracket first.
    """
    a0 = np.asarray(m0, dtype=np.float64)
    a1 = np.asarray(m1, dtype=np.float64)
    if t == t1 or t1 == t0:
        return np.array(a1, dtype=np.float64)
    if t == t0:
        return np.array(a0, dtype=np.float64)
    alpha = (t - t0) / (t1 - t0)  # exact int subtraction before the float division
    q0, p0 = matrix_to_quat(a0)
    q1, p1 = matrix_to_quat(a1)
    q = _slerp(q0, q1, alpha)
    p = (1.0 - alpha) * p0 + alpha * p1
    return quat_to_matrix(q, p)


# WGS-84
_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


def _geodetic_to_ecef(lat: Any, lon: Any, alt: Any) -> Any:
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64))
    h = np.asarray(alt, dtype=np.float64)
    sin_phi = np.sin(phi)
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * sin_phi * sin_phi)
    x = (n + h) * np.cos(phi) * np.cos(lam)
    y = (n + h) * np.cos(phi) * np.sin(lam)
    z = (n * (1.0 - _WGS84_E2) + h) * sin_phi
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def geodetic_to_enu(
    lat: npt.ArrayLike,
    lon: npt.ArrayLike,
    alt: npt.ArrayLike,
    lat0: float,
    lon0: float,
    alt0: float,
) -> npt.NDArray[np.float64]:
    """East-north-up metres of (lat, lon, alt) relative to (lat0, lon0, alt0), WGS-84 via ECEF.

    Degrees and ellipsoidal metres, as NavSatFix carries them. Exact (no flat-earth
    approximation), so it stays right over kilometres. Arrays broadcast; result shape (..., 3).
    """
    d = _geodetic_to_ecef(lat, lon, alt) - _geodetic_to_ecef(lat0, lon0, alt0)
    phi = math.radians(lat0)
    lam = math.radians(lon0)
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    rot = np.array(
        [[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]], dtype=np.float64
    )
    enu: npt.NDArray[np.float64] = d @ rot.T
    return enu


def enu_to_geodetic(
    enu: npt.ArrayLike, lat0: float, lon0: float, alt0: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Latitude, longitude (degrees) and ellipsoidal altitude of ENU metres ``enu`` (..., 3).

    The inverse of :func:`geodetic_to_enu` (to well under a millimetre): ENU to ECEF, then
    ECEF to geodetic by Bowring's method with three refinements.
    """
    phi0, lam0 = math.radians(lat0), math.radians(lon0)
    sp, cp, sl, cl = math.sin(phi0), math.cos(phi0), math.sin(lam0), math.cos(lam0)
    rot = np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])
    ecef = np.asarray(enu, dtype=np.float64) @ rot + _geodetic_to_ecef(lat0, lon0, alt0)
    x, y, z = ecef[..., 0], ecef[..., 1], ecef[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _WGS84_E2))
    for _ in range(3):
        n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - _WGS84_E2 * n / (n + alt)))
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    alt = p / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), alt


# --------------------------------------------------------------------------------------------
# Trajectory: an immutable, sorted pose series
# --------------------------------------------------------------------------------------------


class Trajectory:
    """Time-sorted poses of one frame; interpolation at any stamp inside its span.

    Used for pose files and whole-log results. Stamps need not arrive sorted; equal stamps are
    kept (a lookup at such a stamp returns the last of them).
    """

    def __init__(self, stamps_ns: npt.ArrayLike, matrices: npt.ArrayLike) -> None:
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        mats = np.asarray(matrices, dtype=np.float64)
        if mats.ndim != 3 or mats.shape[1:] != (4, 4) or mats.shape[0] != stamps.shape[0]:
            raise CvtstreamError(
                f"trajectory needs [N] stamps and [N,4,4] matrices, got {stamps.shape} and "
                f"{mats.shape}"
            )
        if stamps.shape[0] == 0:
            raise CvtstreamError("trajectory needs at least one pose")
        order = np.argsort(stamps, kind="stable")
        self._stamps = stamps[order]
        self._matrices = mats[order].copy()
        self._stamps.setflags(write=False)
        self._matrices.setflags(write=False)

    def __len__(self) -> int:
        return int(self._stamps.shape[0])

    @property
    def stamps_ns(self) -> npt.NDArray[np.int64]:
        """Sorted stamps (read-only view)."""
        return self._stamps

    @property
    def matrices(self) -> npt.NDArray[np.float64]:
        """Poses in stamp order (read-only view), [N,4,4]."""
        return self._matrices

    @property
    def span(self) -> tuple[int, int]:
        """(first, last) stamp in ns; ``at`` answers inside it, both ends included."""
        return int(self._stamps[0]), int(self._stamps[-1])

    def at(self, stamp_ns: int) -> Matrix | None:
        """Pose at stamp_ns, interpolated between the bracketing poses; None outside the span."""
        stamps = self._stamps
        i = int(np.searchsorted(stamps, stamp_ns, side="right")) - 1
        if i < 0:
            return None
        t0 = int(stamps[i])
        if t0 == stamp_ns:
            return np.array(self._matrices[i], dtype=np.float64)
        if i + 1 >= stamps.shape[0]:
            return None
        return interpolate_pose(
            t0, self._matrices[i], int(stamps[i + 1]), self._matrices[i + 1], stamp_ns
        )


# --------------------------------------------------------------------------------------------
# Message adapters
# --------------------------------------------------------------------------------------------


def _field(obj: Any, name: str) -> Any:
    """Attribute of a decoded message, or key of a JSON-decoded one."""
    if isinstance(obj, Mapping):
        return obj[name]
    return getattr(obj, name)


def _has(obj: Any, name: str) -> bool:
    return name in obj if isinstance(obj, Mapping) else hasattr(obj, name)


def _frame_id(value: Any) -> str:
    """Frame id without the leading slash ROS 1 tf allowed, as tf2 compares them."""
    return str(value).strip().lstrip("/")


def _pose_from(topic: str, what: str, position: Any, orientation: Any) -> Matrix:
    t = [float(_field(position, n)) for n in ("x", "y", "z")]
    q = [float(_field(orientation, n)) for n in ("x", "y", "z", "w")]
    m = _matrix_from_floats(q[0], q[1], q[2], q[3], t[0], t[1], t[2])
    if m is None:
        raise MessageDecodeError(
            f"{topic}: {what} has a zero or non-finite quaternion {q} or non-finite translation {t}"
        )
    return m


def _fix_variance(msg: Any) -> tuple[float, float, float] | None:
    """The diagonal of a NavSatFix's position covariance, when it says it has one."""
    if not _has(msg, "position_covariance_type") or not int(
        _field(msg, "position_covariance_type")
    ):
        return None
    cov = [float(v) for v in _field(msg, "position_covariance")]
    diag = (cov[0], cov[4], cov[8]) if len(cov) == 9 else ()
    if len(diag) != 3 or not all(math.isfinite(v) and v > 0 for v in diag):
        return None
    return diag


def is_static_topic(topic: str) -> bool:
    """A tf topic whose transforms hold for all time (the ROS convention)."""
    return topic == "tf_static" or topic.endswith("/tf_static")


def samples_from_message(schema_name: str, topic: str, msg: Any) -> list[Sample]:
    """Pose samples carried by one decoded message; [] for a schema not in POSE_SCHEMAS.

    Duck-typed over mcap_ros2 / mcap_ros1 objects (and JSON dicts). TFMessage gives one
    TransformSample per transform, static when the topic is /tf_static (the ROS convention;
    the schema is the same). Raises MessageDecodeError for a message that lacks the fields its
    schema promises, an empty frame id, a zero/NaN quaternion or a non-finite translation: a
    pose the tracker would silently turn into garbage.
    """
    try:
        if schema_name in _TF_SCHEMAS:
            static = is_static_topic(topic)
            out: list[Sample] = []
            for tf in _field(msg, "transforms"):
                header = _field(tf, "header")
                parent = _frame_id(_field(header, "frame_id"))
                child = _frame_id(_field(tf, "child_frame_id"))
                if not parent or not child:
                    raise MessageDecodeError(f"{topic}: transform with an empty frame id")
                if parent == child:
                    raise MessageDecodeError(f"{topic}: transform from {parent!r} to itself")
                transform = _field(tf, "transform")
                matrix = _pose_from(
                    topic,
                    f"transform {parent}->{child}",
                    _field(transform, "translation"),
                    _field(transform, "rotation"),
                )
                out.append(
                    TransformSample(
                        parent, child, rostime.stamp_ns(_field(header, "stamp")), matrix, static
                    )
                )
            return out
        if schema_name in _POSE_MSG_SCHEMAS:
            header = _field(msg, "header")
            pose = _field(msg, "pose")
            if schema_name not in _POSE_STAMPED_SCHEMAS:
                pose = _field(pose, "pose")  # Odometry / PoseWithCovarianceStamped nest it
            body: str | None = None
            if schema_name in _ODOM_SCHEMAS:
                body = _frame_id(_field(msg, "child_frame_id")) or None
            matrix = _pose_from(
                topic, "pose", _field(pose, "position"), _field(pose, "orientation")
            )
            return [
                PoseSample(
                    topic,
                    _frame_id(_field(header, "frame_id")),
                    body,
                    rostime.stamp_ns(_field(header, "stamp")),
                    matrix,
                )
            ]
        if schema_name in FIX_SCHEMAS:
            header = _field(msg, "header")
            status = _field(msg, "status")
            return [
                FixSample(
                    topic,
                    _frame_id(_field(header, "frame_id")),
                    rostime.stamp_ns(_field(header, "stamp")),
                    float(_field(msg, "latitude")),
                    float(_field(msg, "longitude")),
                    float(_field(msg, "altitude")),
                    int(_field(status, "status")),
                    _fix_variance(msg),
                )
            ]
    except MessageDecodeError:
        raise
    except (AttributeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise MessageDecodeError(
            f"{topic}: {schema_name} message lacks a pose field: {type(exc).__name__}: {exc}"
        ) from exc
    return []


# --------------------------------------------------------------------------------------------
# Streaming tracker
# --------------------------------------------------------------------------------------------


class LookupStatus(enum.Enum):
    """Whether a pose lookup has its answer now, may get one later, or never will."""

    READY = "ready"
    WAIT = "wait"
    NONE = "none"


@dataclass(frozen=True, eq=False)
class PoseLookup:
    """Answer of :meth:`PoseTracker.lookup`.

    ``matrix`` is world_from_frame (READY only). ``source`` says where the answer came from or
    was sought ("tf:map->velodyne", "topic:/odom", "navsatfix:/gps/fix"). ``reason`` says why
    there is no matrix (set for WAIT and NONE).
    """

    status: LookupStatus
    matrix: Matrix | None
    source: str | None
    reason: str | None


class _Series:
    """Stamp-sorted poses of one dynamic edge or topic, pruned from the old end."""

    __slots__ = ("mats", "pruned", "stamps")

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.mats: list[Matrix] = []
        self.pruned = False

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp: int, matrix: Matrix, horizon_ns: int) -> None:
        stamps = self.stamps
        if not stamps or stamp > stamps[-1]:
            stamps.append(stamp)
            self.mats.append(matrix)
        else:
            i = bisect.bisect_left(stamps, stamp)
            if stamps[i] == stamp:
                self.mats[i] = matrix  # a re-sent stamp: the later message wins
            else:
                stamps.insert(i, stamp)
                self.mats.insert(i, matrix)
        if stamps[0] < stamps[-1] - horizon_ns:
            # Drop in batches: deleting a list prefix is O(n), so only do it once a quarter of
            # the list (or 64 samples) has gone stale. Memory stays within ~4/3 of the horizon.
            i = bisect.bisect_right(stamps, stamps[-1] - horizon_ns) - 1
            if i >= 64 or 4 * i >= len(stamps):
                self.drop_first(i)

    def drop_first(self, count: int) -> None:
        if count > 0:
            del self.stamps[:count]
            del self.mats[:count]
            self.pruned = True

    def prune(self, before_ns: int) -> None:
        """Keep the last sample at or before before_ns and everything after it."""
        self.drop_first(bisect.bisect_right(self.stamps, before_ns) - 1)

    def at(self, stamp: int) -> tuple[LookupStatus, Matrix | None, str | None]:
        stamps = self.stamps
        if not stamps:
            return LookupStatus.WAIT, None, "no samples yet"
        if stamp < stamps[0]:
            if self.pruned:
                return LookupStatus.NONE, None, "older than the pose buffer horizon (pruned)"
            return LookupStatus.NONE, None, "before first pose"
        if stamp > stamps[-1]:
            return LookupStatus.WAIT, None, "after last pose"
        i = bisect.bisect_right(stamps, stamp) - 1
        if stamps[i] == stamp:
            return LookupStatus.READY, self.mats[i], None
        m = interpolate_pose(stamps[i], self.mats[i], stamps[i + 1], self.mats[i + 1], stamp)
        return LookupStatus.READY, m, None


class _Edge:
    """One parent->child tf edge: a constant matrix (static) or a series (dynamic)."""

    __slots__ = ("series", "static")

    def __init__(self) -> None:
        self.static: Matrix | None = None
        self.series: _Series | None = None


@dataclass
class _FixTopic:
    origin: tuple[float, float, float] | None
    series: _Series


_Partial = tuple[LookupStatus, Matrix | None, str | None]

_IDENTITY = np.eye(4, dtype=np.float64)
_IDENTITY.setflags(write=False)


class PoseTracker:
    """Streaming pose lookup: fed pose samples in log order, answers world-from-sensor at a stamp.

    Bounded memory: samples older than the horizon are pruned (keep one sample before it per
    edge/source). The horizon is measured from the newest stamp of each edge or topic, so one
    source with a skewed clock cannot empty the others.

    ``source`` picks where poses come from:

    - ``"tf"``: the tf tree. World is ``fixed_frame`` when given, else the root of the tree
      holding the frame *at lookup time* (pass ``fixed_frame="map"`` for nav2 logs, whose early
      scans may predate the first map->odom). Each edge on the path is interpolated at the
      stamp; static edges are constant. A child published under a new parent is reparented
      (the latest parent wins, as in ROS).
    - ``"topic:/name"``: that pose topic's trajectory. When its samples name a child frame
      (Odometry's child_frame_id) other than the scan's frame, the tf path child->frame is
      composed on the right; without a child (PoseStamped) the pose is the sensor pose.
    - ``"navsatfix:/name"``: ENU metres from the topic's first fix with status >= 0 (fixes
      with status < 0 or non-finite values are ignored), identity rotation, linear in time.
    - ``"auto"``: tf when the frame appears in the tf tree; else the first PoseStamped /
      PoseWithCovarianceStamped topic seen, else the first Odometry topic; else the first
      NavSatFix topic with a fix; else nothing. Decided afresh at each lookup from what has been
      seen so far.
    - ``"none"``: every lookup is NONE.
    """

    def __init__(
        self,
        source: str = "auto",
        *,
        fixed_frame: str | None = None,
        horizon_ns: int = 10_000_000_000,
    ) -> None:
        if source in ("auto", "tf", "none"):
            self._kind, self._name = source, ""
        elif source.startswith("topic:") and len(source) > len("topic:"):
            self._kind, self._name = "topic", source[len("topic:") :]
        elif source.startswith("navsatfix:") and len(source) > len("navsatfix:"):
            self._kind, self._name = "navsatfix", source[len("navsatfix:") :]
        else:
            raise ConfigError(
                f"pose source {source!r}: expected 'auto', 'tf', 'topic:/name', "
                "'navsatfix:/name' or 'none'"
            )
        if horizon_ns <= 0:
            raise ConfigError(f"pose horizon must be positive, got {horizon_ns} ns")
        self._fixed = _frame_id(fixed_frame) if fixed_frame else None
        self._horizon = int(horizon_ns)
        self._edges: dict[tuple[str, str], _Edge] = {}  # (parent, child) -> edge
        self._parent: dict[str, str] = {}  # child -> current parent
        self._frames: set[str] = set()  # every frame named by an edge
        self._topics: dict[str, tuple[str | None, _Series]] = {}  # topic -> (child, series)
        self._fixes: dict[str, _FixTopic] = {}

    # ---------------------------------------------------------------- feeding

    def _wants_tf(self) -> bool:
        return self._kind in ("auto", "tf", "topic")

    def add(self, sample: Sample) -> None:
        """Take one sample; samples the configured source can never use are dropped."""
        if isinstance(sample, TransformSample):
            if self._wants_tf():
                self._add_tf(sample)
        elif isinstance(sample, PoseSample):
            if self._kind == "auto" or (self._kind == "topic" and sample.source == self._name):
                entry = self._topics.get(sample.source)
                if entry is None:
                    entry = (sample.child, _Series())
                elif entry[0] != sample.child:
                    entry = (sample.child, entry[1])  # the latest child frame wins
                self._topics[sample.source] = entry
                entry[1].add(sample.stamp_ns, sample.matrix, self._horizon)
        elif self._kind == "auto" or (self._kind == "navsatfix" and sample.source == self._name):
            self._add_fix(sample)

    def _add_tf(self, s: TransformSample) -> None:
        parent, child = _frame_id(s.parent), _frame_id(s.child)
        key = (parent, child)
        edge = self._edges.get(key)
        if edge is None:
            edge = self._edges[key] = _Edge()
        self._parent[child] = parent
        self._frames.add(parent)
        self._frames.add(child)
        if s.static:
            edge.static = s.matrix
            edge.series = None
        else:
            edge.static = None
            if edge.series is None:
                edge.series = _Series()
            edge.series.add(s.stamp_ns, s.matrix, self._horizon)

    def _add_fix(self, s: FixSample) -> None:
        if s.status < 0 or not all(math.isfinite(v) for v in (s.latitude, s.longitude, s.altitude)):
            return
        entry = self._fixes.get(s.source)
        if entry is None:
            entry = self._fixes[s.source] = _FixTopic(None, _Series())
        if entry.origin is None:
            entry.origin = (s.latitude, s.longitude, s.altitude)
        lat0, lon0, alt0 = entry.origin
        m = np.eye(4, dtype=np.float64)
        m[:3, 3] = geodetic_to_enu(s.latitude, s.longitude, s.altitude, lat0, lon0, alt0)
        entry.series.add(s.stamp_ns, m, self._horizon)

    def prune(self, before_ns: int) -> None:
        """Drop samples no future lookup at >= before_ns needs (keeps one before, per series)."""
        for edge in self._edges.values():
            if edge.series is not None:
                edge.series.prune(before_ns)
        for _, series in self._topics.values():
            series.prune(before_ns)
        for fix in self._fixes.values():
            fix.series.prune(before_ns)

    @property
    def sample_count(self) -> int:
        """Samples held now (static edges count one each): the measure of the tracker's memory."""
        n = 0
        for edge in self._edges.values():
            n += 1 if edge.static is not None else len(edge.series or ())
        n += sum(len(series) for _, series in self._topics.values())
        n += sum(len(fix.series) for fix in self._fixes.values())
        return n

    # ---------------------------------------------------------------- tf paths

    def _ancestors(self, frame: str) -> list[str] | None:
        """[frame, parent, ..., root]; None on a cycle (a broken tree that may still heal)."""
        path = [frame]
        seen = {frame}
        parent = self._parent.get(frame)
        while parent is not None:
            if parent in seen:
                return None
            path.append(parent)
            seen.add(parent)
            parent = self._parent.get(parent)
        return path

    def _down(self, path: list[str], stamp: int) -> _Partial:
        """top_from_bottom along ``path`` = [bottom, ..., top], composing each edge at stamp."""
        result = _IDENTITY
        pending: str | None = None
        for i in range(len(path) - 1, 0, -1):
            parent, child = path[i], path[i - 1]
            edge = self._edges[(parent, child)]
            if edge.static is not None:
                m: Matrix | None = edge.static
            else:
                assert edge.series is not None
                status, m, why = edge.series.at(stamp)
                if status is LookupStatus.NONE:
                    return status, None, f"tf {parent}->{child}: {why}"
                if status is LookupStatus.WAIT:
                    pending = pending or f"tf {parent}->{child}: {why}"
                    continue
            if pending is None:
                assert m is not None
                result = result @ m
        if pending is not None:
            return LookupStatus.WAIT, None, pending
        return LookupStatus.READY, np.array(result, dtype=np.float64), None

    def _relative(self, target: str, frame: str, stamp: int) -> _Partial:
        """target_from_frame at stamp through the tf tree (via their lowest common ancestor)."""
        if target == frame:
            return LookupStatus.READY, np.eye(4, dtype=np.float64), None
        up_frame = self._ancestors(frame)
        up_target = self._ancestors(target)
        if up_frame is None or up_target is None:
            return LookupStatus.WAIT, None, f"tf tree above {frame!r} has a cycle"
        in_target = {f: k for k, f in enumerate(up_target)}
        i = next((k for k, f in enumerate(up_frame) if f in in_target), -1)
        if i < 0:
            return (
                LookupStatus.WAIT,
                None,
                f"frame {frame!r} not connected to {target!r} in the tf tree",
            )
        j = in_target[up_frame[i]]
        s1, lca_from_frame, w1 = self._down(up_frame[: i + 1], stamp)
        if j == 0:
            return s1, lca_from_frame, w1
        s2, lca_from_target, w2 = self._down(up_target[: j + 1], stamp)
        if s1 is LookupStatus.NONE:
            return s1, None, w1
        if s2 is LookupStatus.NONE:
            return s2, None, w2
        if lca_from_frame is None or lca_from_target is None:
            return LookupStatus.WAIT, None, w1 or w2
        return LookupStatus.READY, np.linalg.inv(lca_from_target) @ lca_from_frame, None

    # ---------------------------------------------------------------- lookups

    def _lookup_tf(self, frame: str, stamp: int) -> tuple[_Partial, str]:
        if frame not in self._frames:
            return (
                (LookupStatus.WAIT, None, f"frame {frame!r} not connected to the tf tree"),
                "tf",
            )
        if self._fixed is not None:
            world = self._fixed
        else:
            path = self._ancestors(frame)
            if path is None:
                return (LookupStatus.WAIT, None, f"tf tree above {frame!r} has a cycle"), "tf"
            world = path[-1]
        return self._relative(world, frame, stamp), f"tf:{world}->{frame}"

    def _lookup_topic(self, topic: str, frame: str, stamp: int) -> _Partial:
        entry = self._topics.get(topic)
        if entry is None:
            return LookupStatus.WAIT, None, f"no samples on {topic}"
        child, series = entry
        status, m, why = series.at(stamp)
        if status is LookupStatus.NONE:
            return status, None, why
        if child is None or child == frame:
            return status, (None if m is None else np.array(m, dtype=np.float64)), why
        s2, child_from_frame, why2 = self._relative(child, frame, stamp)
        if s2 is LookupStatus.NONE:
            return s2, None, why2
        if status is LookupStatus.WAIT:
            return status, None, why
        if child_from_frame is None:
            return LookupStatus.WAIT, None, f"{why2} (child frame of {topic})"
        assert m is not None
        return LookupStatus.READY, m @ child_from_frame, None

    def _lookup_fix(self, topic: str, stamp: int) -> _Partial:
        entry = self._fixes.get(topic)
        if entry is None:
            return LookupStatus.WAIT, None, f"no fix with status >= 0 on {topic}"
        status, m, why = entry.series.at(stamp)
        return status, (None if m is None else np.array(m, dtype=np.float64)), why

    def _auto_source(self, frame: str) -> str | None:
        if frame in self._frames:
            return "tf"
        for topic, (child, _) in self._topics.items():
            if child is None:
                return f"topic:{topic}"
        for topic in self._topics:
            return f"topic:{topic}"
        for topic in self._fixes:
            return f"navsatfix:{topic}"
        return None

    def lookup(self, frame_id: str, stamp_ns: int, *, final: bool = False) -> PoseLookup:
        """world_from_frame_id at stamp_ns, or why not (yet).

        READY: the matrix, interpolated between the samples bracketing the stamp on every
        dynamic edge or topic it needs (static tf edges are constant; no extrapolation).
        WAIT: may still come, because later samples have not been seen yet (a dynamic
        edge/topic whose newest sample is older than the stamp, a frame not yet connected, no
        source seen yet). NONE: never will (the stamp is before the first kept sample of a
        needed series, the source is "none", ...). With ``final=True`` (end of log, or the
        caller's buffer is full) WAIT is never returned: READY if possible, else NONE with the
        reason it was waiting for.
        """
        frame = _frame_id(frame_id)
        stamp = int(stamp_ns)
        kind, name = self._kind, self._name
        if kind == "none":
            return PoseLookup(LookupStatus.NONE, None, None, "pose source disabled ('none')")
        if kind == "auto":
            chosen = self._auto_source(frame)
            if chosen is None:
                status = LookupStatus.NONE if final else LookupStatus.WAIT
                return PoseLookup(status, None, None, "no pose source")
            kind, _, name = chosen.partition(":")
        if kind == "tf":
            (status, m, why), source = self._lookup_tf(frame, stamp)
        elif kind == "topic":
            status, m, why = self._lookup_topic(name, frame, stamp)
            source = f"topic:{name}"
        else:
            status, m, why = self._lookup_fix(name, stamp)
            source = f"navsatfix:{name}"
        if status is LookupStatus.READY:
            return PoseLookup(status, m, source, None)
        if final:
            status = LookupStatus.NONE
        return PoseLookup(status, None, source, why)
