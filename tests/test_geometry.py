"""Rigid-body geometry and geodesy: conversions against independent computations (scipy's
Rotation, textbook formulas), round trips, and the edge cases (half turns, tiny angles)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation, Slerp

from cvtstream.errors import CvtstreamError
from cvtstream.geometry import (
    enu_to_geodetic,
    geodetic_to_enu,
    interpolate_pose,
    inverse,
    matrix_to_quat,
    pose_from_quat,
    quat_from_yaw,
    quat_to_matrix,
    quats_from_rotations,
    rotation_from_rpy,
    rotation_z,
    rotations_from_quats,
    scale_rotations,
    slerp,
)
from tests.pose_helpers import angle_between, rot_z

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: sum(v * v for v in q) > 0.01)
trans = st.tuples(*(st.floats(-1e4, 1e4, allow_nan=False) for _ in range(3)))


@settings(max_examples=200, deadline=None)
@given(quats, trans)
def test_quat_matrix_round_trip(q: tuple[float, ...], t: tuple[float, ...]) -> None:
    m = quat_to_matrix(q, t)
    assert m.shape == (4, 4) and m.dtype == np.float64
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(m[3], [0, 0, 0, 1])
    q2, t2 = matrix_to_quat(m)
    assert q2[3] >= 0.0
    qn = np.asarray(q) / np.linalg.norm(q)
    # q and -q are the same rotation; matrix_to_quat picks the w >= 0 one
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_allclose(quat_to_matrix(q2, t2), m, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_matrix_to_quat_half_turns(axis: int) -> None:
    """180-degree rotations (trace -1) are where naive conversions divide by zero."""
    q = np.zeros(4)
    q[axis] = 1.0
    m = quat_to_matrix(q, [1, 2, 3])
    q2, _ = matrix_to_quat(m)
    np.testing.assert_allclose(np.abs(q2), np.abs(q), atol=1e-12)


def test_quat_to_matrix_known_rotation_and_normalisation() -> None:
    m = quat_to_matrix([0, 0, 2 * math.sin(math.pi / 4), 2 * math.cos(math.pi / 4)], [1, 2, 3])
    # 90 degrees about z (quaternion given with length 2): x axis goes to y, then translated
    np.testing.assert_allclose(m @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-15)
    with pytest.raises(CvtstreamError):
        quat_to_matrix([0, 0, 0, 0], [0, 0, 0])
    with pytest.raises(CvtstreamError):
        quat_to_matrix([0, 0, 0, 1], [0, math.nan, 0])


def test_interpolate_endpoints_exact_and_midpoint() -> None:
    m0 = rot_z(0.0, (0.0, 0.0, 0.0))
    m1 = rot_z(math.pi / 2, (2.0, 4.0, -6.0))
    assert np.array_equal(interpolate_pose(10, m0, 20, m1, 10), m0)
    assert np.array_equal(interpolate_pose(10, m0, 20, m1, 20), m1)
    mid = interpolate_pose(10, m0, 20, m1, 15)
    np.testing.assert_allclose(mid, rot_z(math.pi / 4, (1.0, 2.0, -3.0)), atol=1e-12)
    quarter = interpolate_pose(0, m0, 4, m1, 1)
    np.testing.assert_allclose(quarter, rot_z(math.pi / 8, (0.5, 1.0, -1.5)), atol=1e-12)
    # equal stamps: no division by zero, the later pose
    assert np.array_equal(interpolate_pose(5, m0, 5, m1, 5), m1)


def test_slerp_takes_the_short_way_round() -> None:
    """170 deg -> -170 deg is a 20 deg turn through 180, not 340 deg back through 0."""
    m0, m1 = rot_z(math.radians(170)), rot_z(math.radians(-170))
    mid = interpolate_pose(0, m0, 2, m1, 1)
    np.testing.assert_allclose(mid[:3, :3], rot_z(math.pi)[:3, :3], atol=1e-12)


def test_slerp_keeps_tiny_rotations_accurate() -> None:
    """Poses 0.1 micro-radian apart: acos-based slerp would lose this angle entirely."""
    m0, m1 = rot_z(0.3), rot_z(0.3 + 1e-7)
    mid = interpolate_pose(0, m0, 4, m1, 1)
    assert angle_between(m0, mid) == pytest.approx(0.25e-7, rel=1e-5)


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.0, 1.0))
def test_slerp_is_linear_in_angle(a0: float, a1: float, alpha: float) -> None:
    m = interpolate_pose(0, rot_z(a0), 1_000_000, rot_z(a1), round(alpha * 1_000_000))
    expected = a0 + (a1 - a0) * round(alpha * 1_000_000) / 1_000_000
    if abs(a1 - a0) < math.pi - 1e-6:
        np.testing.assert_allclose(m[:3, :3], rot_z(expected)[:3, :3], atol=1e-9)


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    out[:, :3, 3] = rng.normal(0.0, 50.0, (n, 3))
    return out


def test_quaternions_agree_with_scipy_in_the_xyzw_order() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4)) * rng.choice([1e-3, 1.0, 1e3], (500, 1))
    ours = np.stack([quat_to_matrix(v, [0, 0, 0])[:3, :3] for v in q])
    np.testing.assert_allclose(ours, Rotation.from_quat(q).as_matrix(), atol=2e-15)
    np.testing.assert_allclose(rotations_from_quats(q), ours, atol=2e-15)
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    unit *= np.where(unit[:, 3:] < 0, -1.0, 1.0)
    np.testing.assert_allclose(quats_from_rotations(ours), unit, atol=2e-15)
    for pose in _random_poses(500):
        got, t = matrix_to_quat(pose)
        want = Rotation.from_matrix(pose[:3, :3]).as_quat(canonical=True)
        assert got[3] >= 0.0  # the canonical sign: w >= 0
        np.testing.assert_allclose(got, want, atol=2e-15)
        np.testing.assert_array_equal(t, pose[:3, 3])
    with pytest.raises(CvtstreamError, match="4x4 or 3x4"):
        matrix_to_quat(np.eye(3))


def test_pose_from_quat_refuses_what_no_pose_stands_for() -> None:
    assert pose_from_quat(0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0) is None
    assert pose_from_quat(0.0, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0) is None
    assert pose_from_quat(0.0, 0.0, 0.0, 1.0, 0.0, math.nan, 0.0) is None
    m = pose_from_quat(0.0, 0.0, 0.0, -2.0, 1.0, 2.0, 3.0)  # -q is q: the identity
    assert m is not None
    np.testing.assert_array_equal(m, [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 1)])
def test_half_turns_round_trip_about_any_axis(axis: tuple[float, ...]) -> None:
    """Trace -1: the case where a conversion from the trace alone divides by zero."""
    u = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    m = quat_to_matrix([*u, 0.0], [0, 0, 0])
    np.testing.assert_allclose(np.trace(m[:3, :3]), -1.0, atol=1e-15)
    q, _ = matrix_to_quat(m)
    np.testing.assert_allclose(np.abs(q), [*np.abs(u), 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q, [0, 0, 0]), m, atol=1e-15)


def test_slerp_agrees_with_scipy() -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        r = Rotation.random(2, random_state=rng)
        q0, q1 = (np.asarray(matrix_to_quat(quat_to_matrix(q, [0, 0, 0]))[0]) for q in r.as_quat())
        alpha = float(rng.uniform())
        want = Slerp([0.0, 1.0], r)([alpha]).as_matrix()[0]
        np.testing.assert_allclose(quat_to_matrix(slerp(q0, q1, alpha), [0, 0, 0])[:3, :3], want,
                                   atol=1e-12)  # fmt: skip


def test_interpolation_moves_linearly_and_turns_at_a_constant_rate() -> None:
    m0, m1 = _random_poses(2, seed=3)
    total = angle_between(m0, m1)
    for t in (1, 250, 500, 999):
        m = interpolate_pose(0, m0, 1000, m1, t)
        np.testing.assert_allclose(m[:3, 3], m0[:3, 3] + t / 1000 * (m1[:3, 3] - m0[:3, 3]))
        assert angle_between(m0, m) == pytest.approx(total * t / 1000, abs=1e-9)


def test_inverse_is_the_rigid_inverse() -> None:
    poses = _random_poses(100, seed=4)
    inv = inverse(poses)
    np.testing.assert_allclose(inv, np.linalg.inv(poses), atol=1e-12)
    np.testing.assert_allclose(inv @ poses, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12)
    np.testing.assert_allclose(inverse(poses[0]), np.linalg.inv(poses[0]), atol=1e-12)
    np.testing.assert_allclose(inverse(inv), poses, atol=1e-12)


def test_scaled_rotations_turn_part_of_the_way_about_the_same_axis() -> None:
    rotations = Rotation.random(50, random_state=np.random.default_rng(5)).as_matrix()
    half = scale_rotations(rotations, np.full(50, 0.5))
    np.testing.assert_allclose(half @ half, rotations, atol=1e-12)
    np.testing.assert_allclose(scale_rotations(rotations, np.ones(50)), rotations, atol=1e-12)
    back = scale_rotations(rotations, np.full(50, -1.0))
    np.testing.assert_allclose(back @ rotations, np.broadcast_to(np.eye(3), (50, 3, 3)),
                               atol=1e-12)  # fmt: skip


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0, math.pi, 7.0])
def test_yaw_rotations_agree_with_scipy(yaw: float) -> None:
    want = Rotation.from_euler("z", yaw)
    m = rotation_z(yaw)
    np.testing.assert_allclose(m[:3, :3], want.as_matrix(), atol=1e-15)
    np.testing.assert_array_equal(m[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(m[:3, 3], 0.0)
    q = np.asarray(quat_from_yaw(yaw))
    np.testing.assert_allclose(quat_to_matrix(q, [0, 0, 0]), m, atol=1e-15)


def test_roll_pitch_yaw_is_z_y_x_intrinsic() -> None:
    rng = np.random.default_rng(6)
    for roll, pitch, yaw in rng.uniform(-3.0, 3.0, (100, 3)):
        want = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        np.testing.assert_allclose(rotation_from_rpy(roll, pitch, yaw), want, atol=1e-15)


def _meridian_and_normal_radii(lat_deg: float) -> tuple[float, float]:
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    s2 = math.sin(math.radians(lat_deg)) ** 2
    return a * (1 - e2) / (1 - e2 * s2) ** 1.5, a / math.sqrt(1 - e2 * s2)


@pytest.mark.parametrize("lat0", [0.0, 45.0, 49.0112, -33.9])
def test_geodetic_to_enu_small_offsets(lat0: float) -> None:
    lon0, alt0 = 8.4, 110.0
    m_radius, n_radius = _meridian_and_normal_radii(lat0)
    north = geodetic_to_enu(lat0 + 1e-6, lon0, alt0, lat0, lon0, alt0)
    # arc length at height alt0 above the ellipsoid: (M + h) dphi
    assert north[1] == pytest.approx((m_radius + alt0) * math.radians(1e-6), rel=1e-7)
    assert 0.1105 < north[1] < 0.1118  # 1e-6 degree of latitude is about 0.11 m
    assert abs(north[0]) < 1e-9 and abs(north[2]) < 1e-6
    east = geodetic_to_enu(lat0, lon0 + 1e-6, alt0, lat0, lon0, alt0)
    expected_east = (n_radius + alt0) * math.cos(math.radians(lat0)) * math.radians(1e-6)
    assert east[0] == pytest.approx(expected_east, rel=1e-7)
    assert abs(east[1]) < 1e-8
    up = geodetic_to_enu(lat0, lon0, alt0 + 10.0, lat0, lon0, alt0)
    np.testing.assert_allclose(up, [0, 0, 10.0], atol=1e-8)
    np.testing.assert_allclose(geodetic_to_enu(lat0, lon0, alt0, lat0, lon0, alt0), 0, atol=1e-9)


def test_geodetic_to_enu_broadcasts_and_is_exact_far_away() -> None:
    out = geodetic_to_enu(np.array([0.0, 1.0]), np.array([0.0, 0.0]), 0.0, 0.0, 0.0, 0.0)
    assert out.shape == (2, 3)
    # one degree north along the meridian: the chord is below the tangent plane (up < 0)
    assert out[1, 1] == pytest.approx(110_568, rel=1e-3)
    assert out[1, 2] < -900


@given(
    st.floats(-80, 80),
    st.floats(-179, 179),
    st.floats(-500, 3000),
    hnp.arrays(np.float64, (5, 3), elements=st.floats(-20_000, 20_000)),
)
@settings(max_examples=60, deadline=None)
def test_enu_to_geodetic_inverts_geodetic_to_enu(
    lat0: float, lon0: float, alt0: float, enu: np.ndarray
) -> None:
    lat, lon, alt = enu_to_geodetic(enu, lat0, lon0, alt0)
    back = geodetic_to_enu(lat, lon, alt, lat0, lon0, alt0)
    np.testing.assert_allclose(back, enu, atol=1e-4)  # a tenth of a millimetre over 20 km


def test_geodesy_agrees_with_the_textbook_ecef_formulas() -> None:
    """Written out here: WGS-84 geodetic to ECEF, then the ENU rotation at the origin."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)

    def ecef(lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
        phi, lam = np.radians(lat), np.radians(lon)
        n = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
        return np.stack([(n + h) * np.cos(phi) * np.cos(lam), (n + h) * np.cos(phi) * np.sin(lam),
                         (n * (1 - e2) + h) * np.sin(phi)], axis=-1)  # fmt: skip

    rng = np.random.default_rng(7)
    lat0, lon0, alt0 = 49.0112, 8.4, 110.0
    lat = lat0 + rng.uniform(-0.1, 0.1, 100)
    lon = lon0 + rng.uniform(-0.1, 0.1, 100)
    alt = alt0 + rng.uniform(-50.0, 50.0, 100)
    sp, cp = math.sin(math.radians(lat0)), math.cos(math.radians(lat0))
    sl, cl = math.sin(math.radians(lon0)), math.cos(math.radians(lon0))
    rot = np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])
    origin = ecef(np.float64(lat0), np.float64(lon0), np.float64(alt0))
    want = (ecef(lat, lon, alt) - origin) @ rot.T
    got = geodetic_to_enu(lat, lon, alt, lat0, lon0, alt0)
    assert got.shape == (100, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, want, atol=1e-6)
    back = enu_to_geodetic(got, lat0, lon0, alt0)
    np.testing.assert_allclose(back[0], lat, atol=1e-11)
    np.testing.assert_allclose(back[1], lon, atol=1e-11)
    np.testing.assert_allclose(back[2], alt, atol=1e-6)
    point = geodetic_to_enu(lat0, lon0, alt0 + 1.0, lat0, lon0, alt0)
    assert point.shape == (3,)
    one = enu_to_geodetic(np.array([1.0, 2.0, 3.0]), lat0, lon0, alt0)
    assert all(np.ndim(v) == 0 for v in one)
