"""Scan Context: bins, values, yaw as a roll of the sectors, argument errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.projection import scan_context


def test_scan_context_shape_bins_and_values() -> None:
    cloud = np.array(
        [
            [1.0, 0.1, 0.5],  # r ~1 -> ring 0; azimuth ~0 -> sector 0
            [1.0, 0.1, -1.0],  # same bin, lower: max z wins
            [0.0, 10.0, 3.0],  # r 10 -> ring 2 (80 m / 20 rings = 4 m); 90 deg -> sector 15
            [-30.0, -0.001, 1.0],  # r 30 -> ring 7; azimuth just past 180 deg -> sector 30
            [0.0, -50.0, -1.0],  # 270 deg -> sector 45, ring 12
            [79.0, -0.5, 0.0],  # ring 19, sector 59 (azimuth just below 360)
            [80.0, 0.0, 5.0],  # r == max_range: dropped
            [0.0, 0.0, 1.0],  # r == 0: ring 0, sector 0 (atan2(0, 0) = 0)
        ]
    )
    sc = scan_context(cloud)
    assert sc.shape == (1, 20, 60) and sc.dtype == np.float32
    expected = {(0, 0): 3.0, (2, 15): 5.0, (7, 30): 3.0, (12, 45): 1.0, (19, 59): 2.0}
    got = {(int(r), int(s)): float(sc[0, r, s]) for r, s in np.argwhere(sc[0])}
    assert got == expected
    assert np.count_nonzero(sc) == len(expected)


def test_scan_context_sectors_follow_yaw_and_empty_is_zero() -> None:
    assert np.all(scan_context(np.zeros((0, 3))) == 0)
    rng = np.random.default_rng(2)
    sector = rng.integers(0, 60, 400)
    ring = rng.integers(0, 20, 400)
    theta = np.radians((sector + 0.5) * 6.0)
    r = (ring + 0.5) * 4.0
    cloud = np.stack([r * np.cos(theta), r * np.sin(theta), rng.uniform(-1.5, 3, 400)], 1)
    sc = scan_context(cloud, z_offset=10.0)
    assert np.count_nonzero(sc) == len(set(zip(ring.tolist(), sector.tolist(), strict=True)))
    turned = np.stack([-cloud[:, 1], cloud[:, 0], cloud[:, 2]], 1)  # +90 deg = +15 sectors
    assert np.array_equal(scan_context(turned, z_offset=10.0), np.roll(sc, 15, axis=-1))
    small = scan_context(cloud, rings=5, sectors=12, max_range=40.0)
    assert small.shape == (1, 5, 12)


def test_scan_context_argument_errors() -> None:
    for kwargs in ({"rings": 0}, {"sectors": -1}, {"max_range": 0.0}, {"z_offset": math.inf}):
        with pytest.raises(InvalidArgumentError):
            scan_context(np.zeros((3, 3)), **kwargs)
    with pytest.raises(InvalidArgumentError):
        scan_context(np.zeros((3, 2)))
