"""Pose maths, message adapters and the streaming PoseTracker (synthetic and real nav2 data)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cvtstream.errors import ConfigError, CvtstreamError, MessageDecodeError
from cvtstream.sources.poses import (
    POSE_SCHEMAS,
    FixSample,
    LookupStatus,
    PoseSample,
    PoseTracker,
    Sample,
    Trajectory,
    TransformSample,
    enu_to_geodetic,
    geodetic_to_enu,
    interpolate_pose,
    matrix_to_quat,
    quat_to_matrix,
    samples_from_message,
)
from tests.conftest import shared_path

S = 1_000_000_000
MS = 1_000_000

READY, WAIT, NONE = LookupStatus.READY, LookupStatus.WAIT, LookupStatus.NONE


def rot_z(angle: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    return quat_to_matrix([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], t)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle of a^-1 b, accurate near zero (atan2 of the skew part, not acos)."""
    r = a[:3, :3].T @ b[:3, :3]
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return math.atan2(float(np.linalg.norm(skew)) / 2, (float(np.trace(r)) - 1) / 2)


# ------------------------------------------------------------------------------ rotation maths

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


# ------------------------------------------------------------------------------ geodesy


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


# ------------------------------------------------------------------------------ Trajectory


def test_trajectory_at_inside_outside_and_sorting() -> None:
    stamps = np.array([30, 10, 20], dtype=np.int64)
    mats = np.stack([rot_z(0.3, (3, 0, 0)), rot_z(0.1, (1, 0, 0)), rot_z(0.2, (2, 0, 0))])
    traj = Trajectory(stamps, mats)
    assert len(traj) == 3 and traj.span == (10, 30)
    assert list(traj.stamps_ns) == [10, 20, 30]
    assert traj.at(9) is None and traj.at(31) is None
    got = traj.at(10)
    assert got is not None and np.array_equal(got, rot_z(0.1, (1, 0, 0)))
    got = traj.at(25)
    assert got is not None
    np.testing.assert_allclose(got, rot_z(0.25, (2.5, 0, 0)), atol=1e-12)
    got = traj.at(30)
    assert got is not None and got[0, 3] == 3.0


def test_trajectory_duplicates_and_errors() -> None:
    traj = Trajectory([5, 5, 10], np.stack([rot_z(0.0), rot_z(0.0, (1, 0, 0)), rot_z(0.0)]))
    got = traj.at(5)
    assert got is not None and got[0, 3] == 1.0  # the last of equal stamps
    with pytest.raises(CvtstreamError):
        Trajectory(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)))
    with pytest.raises(CvtstreamError):
        Trajectory([1, 2], np.zeros((3, 4, 4)))


# ------------------------------------------------------------------------------ adapters


def ns(**kw: Any) -> SimpleNamespace:
    return SimpleNamespace(**kw)


def ros2_stamp(t_ns: int) -> SimpleNamespace:
    return ns(sec=t_ns // S, nanosec=t_ns % S)


def ros1_stamp(t_ns: int) -> SimpleNamespace:
    return ns(secs=t_ns // S, nsecs=t_ns % S)


def pose_msg(x: float = 1.0, qz: float = 0.0, qw: float = 1.0) -> SimpleNamespace:
    return ns(position=ns(x=x, y=2.0, z=3.0), orientation=ns(x=0.0, y=0.0, z=qz, w=qw))


def tf_msg(*transforms: tuple[str, str, int, float]) -> SimpleNamespace:
    return ns(
        transforms=[
            ns(
                header=ns(stamp=ros2_stamp(t), frame_id=parent),
                child_frame_id=child,
                transform=ns(
                    translation=ns(x=x, y=0.0, z=0.0), rotation=ns(x=0.0, y=0.0, z=0.0, w=2.0)
                ),
            )
            for parent, child, t, x in transforms
        ]
    )


def test_pose_schemas_cover_ros1_and_ros2() -> None:
    for base in (
        "nav_msgs/{}Odometry",
        "geometry_msgs/{}PoseStamped",
        "geometry_msgs/{}PoseWithCovarianceStamped",
        "tf2_msgs/{}TFMessage",
        "sensor_msgs/{}NavSatFix",
    ):
        assert base.format("msg/") in POSE_SCHEMAS and base.format("") in POSE_SCHEMAS


def test_tf_message_samples_static_by_topic() -> None:
    msg = tf_msg(("map", "odom", 5 * S + 7, 1.0), ("/odom", "/base_link", 6 * S, 2.0))
    dynamic = samples_from_message("tf2_msgs/msg/TFMessage", "/tf", msg)
    assert [type(s) for s in dynamic] == [TransformSample, TransformSample]
    a, b = dynamic
    assert isinstance(a, TransformSample) and isinstance(b, TransformSample)
    assert (a.parent, a.child, a.stamp_ns, a.static) == ("map", "odom", 5 * S + 7, False)
    assert (b.parent, b.child) == ("odom", "base_link")  # ROS 1 leading slashes dropped
    np.testing.assert_array_equal(a.matrix, np.eye(4) + _tx(1.0))  # w=2 normalised
    static = samples_from_message("tf2_msgs/TFMessage", "/robot/tf_static", msg)
    assert all(isinstance(s, TransformSample) and s.static for s in static)
    with pytest.raises(ValueError):
        a.matrix[0, 0] = 5.0  # samples are frozen, matrices too


def _tx(x: float) -> np.ndarray:
    m = np.zeros((4, 4))
    m[0, 3] = x
    return m


def test_odometry_and_pose_messages_ros1_and_ros2() -> None:
    odom = ns(
        header=ns(stamp=ros1_stamp(3 * S + 5), frame_id="odom"),
        child_frame_id="base_link",
        pose=ns(pose=pose_msg(qz=math.sin(0.5), qw=math.cos(0.5))),
    )
    (s,) = samples_from_message("nav_msgs/Odometry", "/odom", odom)
    assert isinstance(s, PoseSample)
    assert (s.source, s.frame, s.child, s.stamp_ns) == ("/odom", "odom", "base_link", 3 * S + 5)
    np.testing.assert_allclose(s.matrix, rot_z(1.0, (1.0, 2.0, 3.0)), atol=1e-15)

    odom.child_frame_id = ""
    (s,) = samples_from_message("nav_msgs/msg/Odometry", "/odom", odom)
    assert isinstance(s, PoseSample) and s.child is None

    ps = ns(header=ns(stamp=ros2_stamp(7), frame_id="map"), pose=pose_msg(qw=3.0))
    (s,) = samples_from_message("geometry_msgs/msg/PoseStamped", "/gt", ps)
    assert isinstance(s, PoseSample) and s.child is None and s.stamp_ns == 7
    np.testing.assert_allclose(s.matrix[:3, :3], np.eye(3))  # quaternion normalised

    pwc = ns(header=ns(stamp=ros2_stamp(9), frame_id="map"), pose=ns(pose=pose_msg(x=-4.0)))
    (s,) = samples_from_message("geometry_msgs/PoseWithCovarianceStamped", "/amcl_pose", pwc)
    assert isinstance(s, PoseSample) and s.matrix[0, 3] == -4.0 and s.child is None

    as_json = {
        "header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "map"},
        "pose": {
            "position": {"x": 1, "y": 2, "z": 3},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
        },
    }
    (s,) = samples_from_message("geometry_msgs/msg/PoseStamped", "/gt", as_json)
    assert isinstance(s, PoseSample) and s.stamp_ns == S + 2


def test_navsatfix_and_unknown_schema() -> None:
    fix = ns(
        header=ns(stamp=ros2_stamp(S), frame_id="gps"),
        status=ns(status=-1, service=1),
        latitude=49.0,
        longitude=8.0,
        altitude=math.nan,
    )
    (s,) = samples_from_message("sensor_msgs/msg/NavSatFix", "/fix", fix)
    assert isinstance(s, FixSample) and s.status == -1 and s.latitude == 49.0
    assert math.isnan(s.altitude)  # a no-fix message is data, not a decode error
    assert samples_from_message("sensor_msgs/msg/Imu", "/imu", fix) == []


@pytest.mark.parametrize(
    ("orientation", "position"),
    [
        ((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((math.nan, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
        ((0.0, 0.0, 0.0, 1.0), (math.inf, 0.0, 0.0)),
    ],
)
def test_bad_poses_raise_decode_error(
    orientation: tuple[float, ...], position: tuple[float, ...]
) -> None:
    x, y, z, w = orientation
    msg = ns(
        header=ns(stamp=ros2_stamp(0), frame_id="map"),
        pose=ns(
            position=ns(x=position[0], y=position[1], z=position[2]),
            orientation=ns(x=x, y=y, z=z, w=w),
        ),
    )
    with pytest.raises(MessageDecodeError, match="/gt"):
        samples_from_message("geometry_msgs/msg/PoseStamped", "/gt", msg)


def test_malformed_messages_raise_decode_error() -> None:
    with pytest.raises(MessageDecodeError, match="/odom"):
        samples_from_message("nav_msgs/msg/Odometry", "/odom", ns(header=ns()))
    with pytest.raises(MessageDecodeError, match="empty frame id"):
        samples_from_message("tf2_msgs/msg/TFMessage", "/tf", tf_msg(("", "a", 0, 0.0)))
    with pytest.raises(MessageDecodeError, match="itself"):
        samples_from_message("tf2_msgs/msg/TFMessage", "/tf", tf_msg(("a", "a", 0, 0.0)))


# ------------------------------------------------------------------------------ tracker: tf


def tfs(parent: str, child: str, t: int, m: np.ndarray, static: bool = False) -> TransformSample:
    return TransformSample(parent, child, t, m, static)


LASER = rot_z(math.pi / 2, (0.2, 0.0, 0.3))  # base_link_from_laser


def nav2_like(tracker: PoseTracker, until_s: float = 1.0) -> None:
    """map->odom at 0 s only, odom->base_link at 50 Hz moving +1 m/s in x, static laser."""
    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    tracker.add(tfs("map", "odom", 0, rot_z(0.0, (10.0, 0.0, 0.0))))
    for k in range(int(until_s * 50) + 1):
        tracker.add(tfs("odom", "base_link", k * 20 * MS, rot_z(0.0, (k * 0.02, 0.0, 0.0))))


def test_tf_wait_then_ready_with_sparse_map_odom() -> None:
    tracker = PoseTracker("tf", fixed_frame="map")
    assert tracker.lookup("laser", 0).status is WAIT  # nothing seen yet
    none = tracker.lookup("laser", 0, final=True)
    assert none.status is NONE and "not connected" in (none.reason or "")

    nav2_like(tracker)
    waiting = tracker.lookup("laser", 500 * MS)
    assert waiting.status is WAIT and "map->odom" in (waiting.reason or "")
    final = tracker.lookup("laser", 500 * MS, final=True)
    assert final.status is NONE and "after last pose" in (final.reason or "")
    assert final.matrix is None

    # the next sparse map->odom correction arrives: the lookup in between is now answerable
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.2, (10.0, 2.0, 0.0))))
    got = tracker.lookup("laser", 500 * MS)
    assert got.status is READY and got.source == "tf:map->laser" and got.reason is None
    assert got.matrix is not None
    expected = rot_z(0.1, (10.0, 1.0, 0.0)) @ rot_z(0.0, (0.5, 0.0, 0.0)) @ LASER
    np.testing.assert_allclose(got.matrix, expected, atol=1e-12)
    exact = tracker.lookup("laser", 1 * S)
    assert exact.matrix is not None
    np.testing.assert_allclose(
        exact.matrix, rot_z(0.2, (10.0, 2.0, 0.0)) @ rot_z(0.0, (1.0, 0, 0)) @ LASER, atol=1e-12
    )

    before = tracker.lookup("laser", -1)
    assert before.status is NONE and "before first pose" in (before.reason or "")
    # beyond the newest odom->base_link sample: more may come, so WAIT, not a guess
    assert tracker.lookup("laser", 1 * S + 1).status is WAIT
    assert tracker.lookup("laser", 1 * S + 1, final=True).status is NONE
    # the static edge alone has no time limits
    base = tracker.lookup("map", 123 * S)
    assert base.status is READY and base.matrix is not None
    np.testing.assert_array_equal(base.matrix, np.eye(4))


def test_tf_root_fixed_frame_and_lca() -> None:
    tracker = PoseTracker("tf")
    nav2_like(tracker)
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.0, (10.0, 0.0, 0.0))))
    got = tracker.lookup("laser", 250 * MS)
    assert got.status is READY and got.source == "tf:map->laser"

    in_odom = PoseTracker("tf", fixed_frame="odom")
    nav2_like(in_odom)
    got = in_odom.lookup("laser", 250 * MS)  # map->odom is not on the path: no wait for it
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, rot_z(0.0, (0.25, 0, 0)) @ LASER, atol=1e-12)

    gps = rot_z(0.0, (-0.5, 0.0, 1.0))
    sibling = PoseTracker("tf", fixed_frame="gps")
    nav2_like(sibling)
    sibling.add(tfs("base_link", "gps", 0, gps, static=True))
    got = sibling.lookup("laser", 250 * MS)
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, np.linalg.inv(gps) @ LASER, atol=1e-12)


def test_tf_reparenting_latest_parent_wins_and_cycles() -> None:
    tracker = PoseTracker("tf", fixed_frame="map")
    nav2_like(tracker)
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.0, (10.0, 0.0, 0.0))))
    mount = rot_z(0.0, (0.0, 0.0, 1.0))
    tracker.add(tfs("base_link", "mount", 0, mount, static=True))
    tracker.add(tfs("mount", "laser", 0, np.eye(4), static=True))
    got = tracker.lookup("laser", 0)
    assert got.matrix is not None
    np.testing.assert_allclose(got.matrix[:3, 3], [10.0, 0.0, 1.0], atol=1e-12)

    # a transform that makes map a child of base_link closes a loop: never READY
    tracker.add(tfs("base_link", "map", 0, np.eye(4), static=True))
    assert tracker.lookup("laser", 0).status is WAIT
    cyc = tracker.lookup("laser", 0, final=True)
    assert cyc.status is NONE and "cycle" in (cyc.reason or "")


def test_out_of_order_and_repeated_stamps() -> None:
    tracker = PoseTracker("tf")
    for t, x in [(0, 0.0), (2 * S, 2.0), (1 * S, 5.0), (1 * S, 1.0)]:
        tracker.add(tfs("map", "base", t, rot_z(0.0, (x, 0.0, 0.0))))
    got = tracker.lookup("base", 1 * S)
    assert got.matrix is not None and got.matrix[0, 3] == 1.0  # the re-sent stamp replaced
    got = tracker.lookup("base", 500 * MS)
    assert got.matrix is not None and got.matrix[0, 3] == pytest.approx(0.5)


# ------------------------------------------------------------------------------ tracker: topics


def odom_sample(
    t: int, x: float, child: str | None = "base_link", topic: str = "/odom"
) -> PoseSample:
    return PoseSample(topic, "odom", child, t, rot_z(0.0, (x, 0.0, 0.0)))


def test_topic_composes_child_frame_with_static_tf() -> None:
    tracker = PoseTracker("topic:/odom")
    tracker.add(odom_sample(0, 0.0))
    tracker.add(odom_sample(1 * S, 1.0))
    # frame of the scan is not yet connected to base_link: the static tf may still come
    waiting = tracker.lookup("laser", 500 * MS)
    assert waiting.status is WAIT and "base_link" in (waiting.reason or "")
    assert tracker.lookup("laser", 500 * MS, final=True).status is NONE
    ok = tracker.lookup("base_link", 500 * MS)
    assert ok.status is READY and ok.source == "topic:/odom" and ok.matrix is not None
    assert ok.matrix[0, 3] == pytest.approx(0.5)

    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    got = tracker.lookup("laser", 500 * MS)
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, rot_z(0.0, (0.5, 0, 0)) @ LASER, atol=1e-12)
    assert tracker.lookup("laser", 2 * S).status is WAIT
    assert tracker.lookup("laser", -5).status is NONE


def test_topic_without_child_is_the_sensor_pose() -> None:
    tracker = PoseTracker("topic:/gt")
    assert tracker.lookup("velodyne", 0).status is WAIT
    missing = tracker.lookup("velodyne", 0, final=True)
    assert missing.status is NONE and "/gt" in (missing.reason or "")
    tracker.add(odom_sample(0, 3.0, child=None, topic="/gt"))
    tracker.add(odom_sample(5, 9.0, child=None, topic="/other"))  # not the chosen topic
    got = tracker.lookup("velodyne", 0)
    assert got.status is READY and got.matrix is not None and got.matrix[0, 3] == 3.0
    assert tracker.sample_count == 1


def fix(t: int, lat: float, lon: float, status: int = 0, alt: float = 100.0) -> FixSample:
    return FixSample("/gps/fix", "gps", t, lat, lon, alt, status)


def test_navsatfix_enu_from_first_valid_fix() -> None:
    tracker = PoseTracker("navsatfix:/gps/fix")
    tracker.add(fix(0, 10.0, 10.0, status=-1))  # no fix: neither origin nor sample
    tracker.add(fix(1 * S, 49.0, 8.0, alt=math.nan))  # non-finite: ignored too
    assert tracker.lookup("base", 1 * S).status is WAIT
    tracker.add(fix(2 * S, 49.0, 8.0))
    tracker.add(fix(4 * S, 49.0 + 1e-5, 8.0, alt=102.0))
    got = tracker.lookup("velodyne", 3 * S)
    assert got.status is READY and got.source == "navsatfix:/gps/fix" and got.matrix is not None
    north = geodetic_to_enu(49.0 + 1e-5, 8.0, 102.0, 49.0, 8.0, 100.0)
    np.testing.assert_allclose(got.matrix[:3, 3], north / 2, atol=1e-9)
    np.testing.assert_array_equal(got.matrix[:3, :3], np.eye(3))
    assert tracker.lookup("velodyne", 1 * S).status is NONE  # before the first valid fix


def test_auto_priorities() -> None:
    tracker = PoseTracker()
    assert tracker.lookup("laser", 0).status is WAIT
    nothing = tracker.lookup("laser", 0, final=True)
    assert nothing.status is NONE and nothing.reason == "no pose source"

    tracker.add(fix(0, 49.0, 8.0))
    assert tracker.lookup("laser", 0).source == "navsatfix:/gps/fix"
    tracker.add(odom_sample(0, 1.0))
    assert tracker.lookup("laser", 0).source == "topic:/odom"  # WAIT for tf base_link->laser
    tracker.add(odom_sample(0, 2.0, child=None, topic="/amcl_pose"))
    got = tracker.lookup("laser", 0)
    assert got.source == "topic:/amcl_pose" and got.status is READY  # PoseStamped over Odometry
    tracker.add(tfs("map", "laser", 0, rot_z(0.0, (7.0, 0.0, 0.0))))
    got = tracker.lookup("laser", 0)
    assert got.source == "tf:map->laser" and got.matrix is not None and got.matrix[0, 3] == 7.0


def test_none_source_and_bad_configuration() -> None:
    tracker = PoseTracker("none")
    tracker.add(tfs("map", "laser", 0, np.eye(4)))
    assert tracker.lookup("laser", 0).status is NONE
    assert tracker.sample_count == 0
    for bad in ("", "topic:", "gps:/fix", "TF"):
        with pytest.raises(ConfigError):
            PoseTracker(bad)
    with pytest.raises(ConfigError):
        PoseTracker("tf", horizon_ns=0)


# ------------------------------------------------------------------------------ tracker: memory


def test_pruning_keeps_memory_bounded() -> None:
    horizon = 1 * S
    tracker = PoseTracker("auto", fixed_frame="map", horizon_ns=horizon)
    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    m = rot_z(0.0)
    peak = 0
    n = 100_000
    for k in range(n):  # 100 Hz for 1000 s, plus a pose topic at the same rate
        t = k * 10 * MS
        tracker.add(tfs("map", "base_link", t, m))
        if k % 10 == 0:
            tracker.add(odom_sample(t, 0.0))
        if k % 97 == 0:
            peak = max(peak, tracker.sample_count)
    # 110k samples fed; held: 1 s of 100 Hz tf + 10 Hz topic + 1 static, plus the stale
    # quarter that batch deletion lets accumulate (measured peak 148)
    assert 112 <= peak < 200
    last = (n - 1) * 10 * MS
    assert tracker.lookup("laser", last - horizon // 2).status is READY
    old = tracker.lookup("laser", 5 * S)
    assert old.status is NONE and "pruned" in (old.reason or "")

    # explicit prune: one sample at or before the cut is kept, so the cut stamp still works
    cut = last - 100 * MS - 5 * MS
    tracker.prune(cut)
    assert tracker.lookup("laser", cut).status is READY
    assert tracker.lookup("laser", cut - 10 * MS).status is NONE
    assert tracker.sample_count <= 1 + 12 + 3


# ------------------------------------------------------------------------------ real nav2 log


def _read_samples(path: Path) -> list[tuple[str, str, Sample]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: list[tuple[str, str, Sample]] = []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            if schema is not None and schema.name in POSE_SCHEMAS:
                for s in samples_from_message(schema.name, channel.topic, msg):
                    out.append((schema.name, channel.topic, s))
    return out


@pytest.fixture(scope="module")
def nav2() -> list[Sample]:
    nav2_log = shared_path("data", "poses", "nav2_turtlebot.mcap")
    return [s for _, _, s in _read_samples(nav2_log)]


def _fed(samples: list[Sample], source: str, **kw: Any) -> PoseTracker:
    tracker = PoseTracker(source, horizon_ns=10**15, **kw)
    for s in samples:
        tracker.add(s)
    return tracker


def _poses(samples: list[Sample], topic: str) -> list[PoseSample]:
    return [s for s in samples if isinstance(s, PoseSample) and s.source == topic]


def test_nav2_tf_tree_shape(nav2: list[Sample]) -> None:
    edges = {(s.parent, s.child, s.static) for s in nav2 if isinstance(s, TransformSample)}
    # TurtleBot 4 under nav2: amcl's map->odom and the base's odom->base_link on /tf;
    # base_footprint hangs *below* base_link, the lidar two static steps below it
    for edge in [
        ("map", "odom", False),
        ("odom", "base_link", False),
        ("base_link", "base_footprint", True),
        ("base_link", "shell_link", True),
        ("shell_link", "rplidar_link", True),
    ]:
        assert edge in edges
    assert len({(p, c) for p, c, _ in edges}) == len(edges)  # no edge is both static and not
    counts = {
        (p, c): sum(
            1 for s in nav2 if isinstance(s, TransformSample) and (s.parent, s.child) == (p, c)
        )
        for p, c in [("map", "odom"), ("odom", "base_link")]
    }
    assert counts[("map", "odom")] == 921 and counts[("odom", "base_link")] == 2639


def test_nav2_tf_chain_ready_inside_coverage(nav2: list[Sample]) -> None:
    tracker = _fed(nav2, "auto")
    map_odom = [s.stamp_ns for s in nav2 if isinstance(s, TransformSample) and s.parent == "map"]
    odom = _poses(nav2, "/odom")
    lo, hi = max(map_odom[0], odom[0].stamp_ns), min(map_odom[-1], odom[-1].stamp_ns)
    stamps = np.linspace(lo, hi, 200).astype(np.int64)
    for frame in ("base_link", "rplidar_link"):
        for t in stamps:
            got = tracker.lookup(frame, int(t))
            assert got.status is READY, got.reason
            assert got.source == f"tf:map->{frame}"
    # (d) before the first sample of a needed edge: NONE even while the log goes on
    early = tracker.lookup("base_link", map_odom[0] - 1)
    assert early.status is NONE and "map->odom" in (early.reason or "")
    assert tracker.lookup("base_link", odom[0].stamp_ns - 1).status is NONE


def test_nav2_streaming_lookups_at_amcl_stamps(nav2: list[Sample]) -> None:
    """Fed in log order with the default horizon, as the reader will: no answer is lost."""
    tracker = PoseTracker("auto")
    pending: list[int] = []
    results = {}
    for s in nav2:
        tracker.add(s)
        if isinstance(s, PoseSample) and s.source == "/amcl_pose":
            pending.append(s.stamp_ns)
        still = []
        for t in pending:
            got = tracker.lookup("rplidar_link", t)
            if got.status is WAIT:
                still.append(t)
            else:
                results[t] = got
        pending = still
    for t in pending:
        results[t] = tracker.lookup("rplidar_link", t, final=True)
    statuses = [results[t].status for t in sorted(results)]
    # the first amcl pose (924.1 s) predates all of /tf (928.8 s): the only NONE
    assert statuses[0] is NONE and statuses[1:] == [READY] * (len(statuses) - 1)
    assert len(statuses) == 135
    assert tracker.sample_count < 2000


def test_nav2_odom_topic_equals_tf_odom_chain(nav2: list[Sample]) -> None:
    topic = _fed(nav2, "topic:/odom")
    tf = _fed(nav2, "tf", fixed_frame="odom")
    odom = _poses(nav2, "/odom")
    assert {s.child for s in odom} == {"base_link"} and {s.frame for s in odom} == {"odom"}
    worst = 0.0
    for s in odom[::5]:
        for frame in ("base_link", "base_footprint", "rplidar_link"):
            a = topic.lookup(frame, s.stamp_ns)
            b = tf.lookup(frame, s.stamp_ns)
            assert a.status is READY and b.status is READY
            assert a.matrix is not None and b.matrix is not None
            worst = max(worst, float(np.abs(a.matrix - b.matrix).max()))
    # /odom and /tf odom->base_link are the same numbers at the same stamps
    assert worst < 1e-12
    # between stamps both interpolate the same way
    mid = (odom[10].stamp_ns + odom[11].stamp_ns) // 2
    a, b = topic.lookup("rplidar_link", mid), tf.lookup("rplidar_link", mid)
    assert a.matrix is not None and b.matrix is not None
    np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-12)


def test_nav2_amcl_pose_against_tf(nav2: list[Sample]) -> None:
    """amcl_pose(t) vs tf map->base_link(t): close, but not equal.

    nav2's amcl stamps the map->odom it publishes with the scan stamp + transform_tolerance
    (1.0 s), so tf at t still carries the previous correction. The exact relation is
    amcl_pose(t) = map_from_odom(t + 1 s) @ odom_from_base_link(t).
    """
    amcl = _fed(nav2, "topic:/amcl_pose")
    tf = _fed(nav2, "tf", fixed_frame="map")
    poses = _poses(nav2, "/amcl_pose")
    assert len(poses) == 135 and {s.child for s in poses} == {None}
    map_odom = {
        s.stamp_ns: s.matrix for s in nav2 if isinstance(s, TransformSample) and s.parent == "map"
    }
    dists, angles, exact = [], [], []
    for s in poses:
        a = amcl.lookup("base_link", s.stamp_ns)
        assert a.status is READY and a.matrix is not None
        np.testing.assert_array_equal(a.matrix, s.matrix)
        b = tf.lookup("base_link", s.stamp_ns, final=True)
        if b.status is not READY:
            assert "before first pose" in (b.reason or "")
            continue
        assert b.matrix is not None
        dists.append(float(np.linalg.norm(a.matrix[:3, 3] - b.matrix[:3, 3])))
        angles.append(math.degrees(angle_between(a.matrix, b.matrix)))
        correction = map_odom.get(s.stamp_ns + 1 * S)
        if correction is not None:
            odom_base = tf.lookup("odom", s.stamp_ns)
            assert odom_base.matrix is not None
            composed = correction @ np.linalg.inv(odom_base.matrix) @ b.matrix
            exact.append(float(np.abs(composed - a.matrix).max()))
    assert len(dists) == 134
    # measured: median 3.3 cm / 0.85 deg, worst 15 cm / 3.2 deg
    assert float(np.median(dists)) < 0.05 and max(dists) < 0.2
    assert float(np.median(angles)) < 1.0 and max(angles) < 4.0
    assert len(exact) >= 125 and max(exact) < 1e-9
