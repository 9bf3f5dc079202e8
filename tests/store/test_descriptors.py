"""Descriptor-table helpers: the pose columns as matrices."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from cvtstream.store.descriptors import pose_matrices


def test_pose_matrices_normalise_and_refuse_missing_or_zero_quaternions() -> None:
    half = float(np.sqrt(0.5))
    table = pa.table({
        "x": [1.0, 2.0, None, 4.0], "y": [0.0, 0.0, 0.0, 0.0], "z": [0.5, 0.0, 0.0, 0.0],
        "qx": [0.0, 0.0, 0.0, 0.0], "qy": [0.0, 0.0, 0.0, 0.0], "qz": [2 * half, 0.0, 0.0, 0.0],
        "qw": [2 * half, 0.0, 1.0, 1.0],
    })  # fmt: skip
    poses, ok = pose_matrices(table)
    assert ok.tolist() == [True, False, False, True]
    np.testing.assert_allclose(poses[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(poses[0, :3, 3], [1.0, 0.0, 0.5])
    np.testing.assert_array_equal(poses[1], np.eye(4))  # no pose: the identity, flagged
