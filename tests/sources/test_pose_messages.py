"""Pose messages into samples: tf, pose and odometry topics, NavSatFix; ROS 1 and ROS 2."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import MessageDecodeError
from cvtstream.sources.pose_messages import POSE_SCHEMAS, samples_from_message
from cvtstream.sources.pose_samples import FixSample, PoseSample, TransformSample
from tests.pose_helpers import rot_z

S = 1_000_000_000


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
