"""Scan Context (Kim & Kim, IROS 2018): a cloud as the highest point per polar bin."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError
from cvtstream.projection.points import check_points

__all__ = ["scan_context"]


def scan_context(
    points: np.ndarray,
    *,
    rings: int = 20,
    sectors: int = 60,
    max_range: float = 80.0,
    z_offset: float = 2.0,
) -> npt.NDArray[np.float32]:
    """Scan Context (Kim & Kim, IROS 2018), the CVTNet paper's handcrafted baseline: ``[1, R, S]``.

    Polar bins around the sensor: ring ``floor(r / max_range * rings)`` with r = hypot(x, y)
    (points with r >= max_range dropped), sector ``floor(theta / 360 * sectors)`` with theta =
    atan2(y, x) in [0, 360) degrees, counter-clockwise from +x (so a yaw turn by a multiple of
    ``360 / sectors`` degrees rolls the sectors). A bin holds the highest point's ``z +
    z_offset``; empty bins are 0. The original adds the sensor height (2 m) so that the ground
    is about 0 and bins with points are positive; a bin whose highest point is more than
    ``z_offset`` below the sensor stays negative, as in the original C++. The Scan Context model
    keeps this image whole; retrieval compares it by the column-shift distance
    (:mod:`cvtstream.models.scancontext`).
    """
    cloud = check_points(points, "points")
    for name, value in (("rings", rings), ("sectors", sectors)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InvalidArgumentError(f"{name} must be a positive whole number, got {value!r}")
    if not math.isfinite(max_range) or max_range <= 0:
        raise InvalidArgumentError(
            f"max_range must be a positive number of metres, got {max_range!r}"
        )
    if not math.isfinite(z_offset):
        raise InvalidArgumentError(f"z_offset must be finite, got {z_offset!r}")
    xyz = np.asarray(cloud[:, :3], dtype=np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    with np.errstate(invalid="ignore"):
        r = np.hypot(x, y)
        keep = (r < max_range) & np.isfinite(z) & np.isfinite(r)
    x, y, z, r = x[keep], y[keep], z[keep], r[keep]
    ring = np.minimum(np.floor(r / max_range * rings), rings - 1).astype(np.intp)
    theta = np.arctan2(y, x)
    theta = np.where(theta < 0, theta + 2.0 * math.pi, theta)
    sector = np.minimum(np.floor(theta / (2.0 * math.pi) * sectors), sectors - 1).astype(np.intp)
    grid = np.full(rings * sectors, -np.inf, dtype=np.float64)
    np.maximum.at(grid, ring * sectors + sector, z + z_offset)
    grid[np.isneginf(grid)] = 0.0
    return grid.astype(np.float32).reshape(1, rings, sectors)
