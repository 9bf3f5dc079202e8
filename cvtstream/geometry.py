"""Rigid-body geometry and WGS-84 geodesy: the package's one home for pose maths.

Conventions: a pose is a 4x4 float64 ``parent_from_child`` matrix (a point in the child frame,
multiplied on the left, lands in the parent frame); quaternions are ``(x, y, z, w)``, scalar
last, as ROS messages and scipy's ``Rotation`` order them; angles are radians; geodetic
coordinates are degrees and ellipsoidal metres; ENU is east-north-up metres.

Single poses (one per message, scan or lookup) are converted in plain float arithmetic: scipy's
``Rotation`` costs several times more per call there, and rounds the last bit differently, which
would change every pose an index records. Arrays of rotations go through ``Rotation``.
scipy is imported on first use, so a reader that only decodes poses does not wait for it.

Geodesy is WGS-84 through ECEF, in numpy. pymap3d agrees with it to micrometres (its inverse is
the closer round trip), but not to the bit, and the fleets the simulator writes with GNSS fixes
are pinned to the byte; so the package keeps its own.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cvtstream.errors import CvtstreamError

__all__ = [
    "Matrix",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "interpolate_pose",
    "inverse",
    "matrix_to_quat",
    "pose_from_quat",
    "quat_from_yaw",
    "quat_to_matrix",
    "quats_from_rotations",
    "rotation_from_rpy",
    "rotation_z",
    "rotations_from_quats",
    "scale_rotations",
    "slerp",
]

Matrix = npt.NDArray[np.float64]


def pose_from_quat(
    qx: float, qy: float, qz: float, qw: float, tx: float, ty: float, tz: float
) -> Matrix | None:
    """Pose from a quaternion (normalised here) and a translation, as plain floats; None for a
    zero or non-finite quaternion or a non-finite translation, which no pose can stand for.

    Plain-float arithmetic: this runs once per pose message, where numpy call overhead dominates.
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
    """4x4 pose from a quaternion (x, y, z, w; normalised here) and a translation.

    Raises CvtstreamError for a zero or non-finite quaternion or a non-finite translation.
    """
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    t = np.asarray(t_xyz, dtype=np.float64).reshape(3)
    m = pose_from_quat(*(float(v) for v in q), *(float(v) for v in t))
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


def rotations_from_quats(q_xyzw: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """[N, 3, 3] rotations of [N, 4] quaternions (x, y, z, w; each normalised, none zero)."""
    from scipy.spatial.transform import Rotation

    out: npt.NDArray[np.float64] = Rotation.from_quat(np.asarray(q_xyzw, np.float64)).as_matrix()
    return out


def quats_from_rotations(rotations: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """[N, 4] unit quaternions (x, y, z, w; w >= 0, and where w is 0 the first non-zero
    component positive) of [N, 3, 3] rotations."""
    from scipy.spatial.transform import Rotation

    turns = Rotation.from_matrix(np.asarray(rotations, np.float64))
    out: npt.NDArray[np.float64] = turns.as_quat(canonical=True)
    return out


def scale_rotations(rotations: npt.ArrayLike, fraction: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """[N, 3, 3] rotations turned ``fraction`` [N] of the way from the identity to each of
    ``rotations`` [N, 3, 3], about the same axis (through its rotation vector)."""
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_matrix(np.asarray(rotations, np.float64)).as_rotvec()
    scaled = turn * np.asarray(fraction, np.float64)[:, None]
    out: npt.NDArray[np.float64] = Rotation.from_rotvec(scaled).as_matrix()
    return out


def slerp(
    q0: npt.NDArray[np.float64], q1: npt.NDArray[np.float64], alpha: float
) -> npt.NDArray[np.float64]:
    """Shortest-arc spherical interpolation of unit quaternions, ``alpha`` 0 at q0, 1 at q1."""
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    # Angle between the unit vectors via atan2 of chord lengths: accurate for tiny angles,
    # where acos(dot) loses half the digits (consecutive high-rate poses differ by micro-radians).
    theta = 2.0 * math.atan2(float(np.linalg.norm(q1 - q0)), float(np.linalg.norm(q1 + q0)))
    if theta < 1e-12:
        q = q0 + alpha * (q1 - q0)
    else:
        sin_theta = math.sin(theta)
        q = (math.sin((1.0 - alpha) * theta) / sin_theta) * q0 + (
            math.sin(alpha * theta) / sin_theta
        ) * q1
    out: npt.NDArray[np.float64] = q / np.linalg.norm(q)
    return out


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
    q = slerp(q0, q1, alpha)
    p = (1.0 - alpha) * p0 + alpha * p1
    return quat_to_matrix(q, p)


def inverse(poses: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Inverse of rigid transforms ([..., 4, 4]): the transposed rotation, no general inverse."""
    a = np.asarray(poses, dtype=np.float64)
    r = np.swapaxes(a[..., :3, :3], -1, -2)
    out = np.zeros_like(a)
    out[..., :3, :3] = r
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", r, a[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_z(yaw: float) -> Matrix:
    """4x4 rotation by ``yaw`` about z (counter-clockwise seen from above)."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> npt.NDArray[np.float64]:
    """3x3 ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``: roll about x first, then pitch, then yaw."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


_WGS84_A = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


def _geodetic_to_ecef(
    lat: npt.ArrayLike, lon: npt.ArrayLike, alt: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64))
    h = np.asarray(alt, dtype=np.float64)
    sin_phi = np.sin(phi)
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * sin_phi * sin_phi)
    x = (n + h) * np.cos(phi) * np.cos(lam)
    y = (n + h) * np.cos(phi) * np.sin(lam)
    z = (n * (1.0 - _WGS84_E2) + h) * sin_phi
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def _enu_rotation(lat0: float, lon0: float) -> npt.NDArray[np.float64]:
    """ENU-from-ECEF rotation at (lat0, lon0) degrees."""
    sp, cp = math.sin(math.radians(lat0)), math.cos(math.radians(lat0))
    sl, cl = math.sin(math.radians(lon0)), math.cos(math.radians(lon0))
    return np.array(
        [[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]], dtype=np.float64
    )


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
    enu: npt.NDArray[np.float64] = d @ _enu_rotation(lat0, lon0).T
    return enu


def enu_to_geodetic(
    enu: npt.ArrayLike, lat0: float, lon0: float, alt0: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Latitude, longitude (degrees) and ellipsoidal altitude of ENU metres ``enu`` (..., 3).

    The inverse of :func:`geodetic_to_enu` (to well under a millimetre): ENU to ECEF, then
    ECEF to geodetic by Bowring's method with three refinements.
    """
    rot = _enu_rotation(lat0, lon0)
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
