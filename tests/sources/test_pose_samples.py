"""Pose samples: frozen read-only matrices, checked shapes, frame ids as tf2 compares them."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.errors import CvtstreamError
from cvtstream.sources.pose_samples import PoseSample, TransformSample, clean_frame_id


def test_frame_ids_lose_the_ros1_slash_and_spaces() -> None:
    assert clean_frame_id("/map") == "map"
    assert clean_frame_id(" base_link ") == "base_link"
    assert clean_frame_id("robot/laser") == "robot/laser"


def test_samples_hold_a_read_only_copy_of_a_4x4() -> None:
    source = np.eye(4)
    sample = PoseSample("/gt", "map", None, 7, source)
    source[0, 3] = 5.0  # the caller's array changes; the sample does not
    assert sample.matrix[0, 3] == 0.0 and sample.matrix.dtype == np.float64
    with pytest.raises(ValueError):
        sample.matrix[0, 0] = 2.0
    with pytest.raises(CvtstreamError, match="4x4"):
        TransformSample("map", "odom", 0, np.eye(3), False)
