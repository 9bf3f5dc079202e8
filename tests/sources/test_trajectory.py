"""Pose trajectories with stamps: sorting, lookups inside and outside the span, duplicates."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.errors import CvtstreamError
from cvtstream.sources.trajectory import StampedTrajectory
from tests.pose_helpers import rot_z


def test_trajectory_at_inside_outside_and_sorting() -> None:
    stamps = np.array([30, 10, 20], dtype=np.int64)
    mats = np.stack([rot_z(0.3, (3, 0, 0)), rot_z(0.1, (1, 0, 0)), rot_z(0.2, (2, 0, 0))])
    traj = StampedTrajectory(stamps, mats)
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
    traj = StampedTrajectory([5, 5, 10], np.stack([rot_z(0.0), rot_z(0.0, (1, 0, 0)), rot_z(0.0)]))
    got = traj.at(5)
    assert got is not None and got[0, 3] == 1.0  # the last of equal stamps
    with pytest.raises(CvtstreamError):
        StampedTrajectory(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)))
    with pytest.raises(CvtstreamError):
        StampedTrajectory([1, 2], np.zeros((3, 4, 4)))
