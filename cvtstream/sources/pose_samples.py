"""Pose samples: the small immutable values pose messages become, whatever their schema.

A tf edge, one message of a pose topic, or one GNSS fix, each at its stamp (integer
nanoseconds). Matrices follow :mod:`cvtstream.geometry` (4x4 float64 ``parent_from_child``).
Frame ids are compared without a leading ``/`` (ROS 1 tf spelled ``/map``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cvtstream.errors import CvtstreamError
from cvtstream.geometry import Matrix

__all__ = ["FixSample", "PoseSample", "Sample", "TransformSample", "clean_frame_id"]


def clean_frame_id(value: Any) -> str:
    """Frame id without the leading slash ROS 1 tf allowed, as tf2 compares them."""
    return str(value).strip().lstrip("/")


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
