"""Small pose builders and measures shared by the geometry, trajectory and tracker tests."""

from __future__ import annotations

import math

import numpy as np

from cvtstream.geometry import quat_to_matrix


def rot_z(angle: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A pose turned ``angle`` about z and moved by ``t``, built from its quaternion."""
    return quat_to_matrix([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], t)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle of a^-1 b, accurate near zero (atan2 of the skew part, not acos)."""
    r = a[:3, :3].T @ b[:3, :3]
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return math.atan2(float(np.linalg.norm(skew)) / 2, (float(np.trace(r)) - 1) / 2)
