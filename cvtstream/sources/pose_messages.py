"""Pose messages decoded into pose samples: tf trees, pose and odometry topics, GNSS fixes.

Duck-typed over the decoded objects of mcap_ros2 / mcap_ros1 (and JSON dicts), ROS 2 and
ROS 1 schema spellings alike. A message lacking what its schema promises is a
MessageDecodeError, not a sample the tracker would silently turn into garbage.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from cvtstream.errors import MessageDecodeError
from cvtstream.geometry import Matrix, pose_from_quat
from cvtstream.sources import rostime
from cvtstream.sources.pose_samples import (
    FixSample,
    PoseSample,
    Sample,
    TransformSample,
    clean_frame_id,
)

__all__ = ["FIX_SCHEMAS", "POSE_SCHEMAS", "is_static_topic", "samples_from_message"]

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


def _field(obj: Any, name: str) -> Any:
    """Attribute of a decoded message, or key of a JSON-decoded one."""
    if isinstance(obj, Mapping):
        return obj[name]
    return getattr(obj, name)


def _has(obj: Any, name: str) -> bool:
    return name in obj if isinstance(obj, Mapping) else hasattr(obj, name)


def _pose_from(topic: str, what: str, position: Any, orientation: Any) -> Matrix:
    t = [float(_field(position, n)) for n in ("x", "y", "z")]
    q = [float(_field(orientation, n)) for n in ("x", "y", "z", "w")]
    m = pose_from_quat(q[0], q[1], q[2], q[3], t[0], t[1], t[2])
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
                parent = clean_frame_id(_field(header, "frame_id"))
                child = clean_frame_id(_field(tf, "child_frame_id"))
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
                body = clean_frame_id(_field(msg, "child_frame_id")) or None
            matrix = _pose_from(
                topic, "pose", _field(pose, "position"), _field(pose, "orientation")
            )
            return [
                PoseSample(
                    topic,
                    clean_frame_id(_field(header, "frame_id")),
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
                    clean_frame_id(_field(header, "frame_id")),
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
