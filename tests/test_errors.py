"""The error hierarchy: errors that name a file survive pickling (worker processes, Ray)."""

from __future__ import annotations

import pickle

import pytest

from cvtstream.errors import (
    CheckpointError,
    CvtstreamError,
    NotMcapError,
    PoseFileError,
    SourceError,
)


@pytest.mark.parametrize("cls", [SourceError, NotMcapError, PoseFileError, CheckpointError])
def test_errors_that_name_a_file_cross_process_boundaries_whole(cls: type[SourceError]) -> None:
    error = cls("/logs/a.mcap", "empty file (0 bytes)")
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is cls and isinstance(back, CvtstreamError)
    assert (back.path, back.reason, str(back)) == (error.path, error.reason, str(error))
