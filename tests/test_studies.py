"""The yaw study: queries turned, re-embedded with the index's own model, matched again."""

from __future__ import annotations

from pathlib import Path

import pytest

from cvtstream.errors import ConfigError
from cvtstream.evaluation.report import build_report
from cvtstream.retrieval import search, write_matches
from cvtstream.studies import parse_angles, rotation_study
from tests.conftest import copy_index


def test_angles_parse_as_ranges_or_lists() -> None:
    assert parse_angles("0:360:90") == [0.0, 90.0, 180.0, 270.0]
    assert parse_angles("0,45,90") == [0.0, 45.0, 90.0]
    with pytest.raises(ConfigError, match="start:stop:step"):
        parse_angles("0:360:-30")


def test_scan_context_is_yaw_invariant_for_whole_sectors_and_agrees_with_the_report(
    tmp_path: Path, context_index: Path
) -> None:
    """The study ranks as match ranks (ring-key candidates, column-shift distance): unturned it
    is the report's AR@1, and turns by whole sectors (6 degrees) roll the image alone."""
    write_matches(tmp_path / "m", search(context_index, queries=["01-reverse"], db=["00-base"],
                                         top_k=5), {})  # fmt: skip
    ar1 = build_report(context_index, tmp_path / "m").pairs[0].ar1
    study = rotation_study(context_index, db="00-base", query="01-reverse", angles=[0, 90, 180],
                           radius=15.0)  # fmt: skip
    assert study.recall_at_1[0] == pytest.approx(ar1)  # unturned: the matches' own AR@1
    assert study.recall_at_1 == pytest.approx([ar1] * 3)


def test_cvtnet_is_yaw_invariant_for_whole_columns(cvtnet_index: Path, tmp_path: Path) -> None:
    index = copy_index(cvtnet_index, tmp_path / "cvt")  # random-weight CVTNet, fp32
    # 90 and 270 degrees are whole columns of the 900-column views: the same descriptors.
    study = rotation_study(index, db="00-base", query="02-lane", angles=[0, 90, 270],
                           radius=15.0)  # fmt: skip
    first = study.recall_at_1[0]
    assert first is not None and all(v == pytest.approx(first) for v in study.recall_at_1)


def test_the_study_reads_logs_moved_since_indexing_under_logs(
    tmp_path: Path, small_fleet: Path
) -> None:
    import shutil

    from cvtstream.errors import LogNotFoundError
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs

    shutil.copytree(small_fleet, tmp_path / "fleet")
    index = tmp_path / "idx"
    assert (
        index_logs([tmp_path / "fleet"], index, IndexSpec(descriptor="scancontext")).exit_code == 0
    )

    def study(**logs: Path) -> list[float | None]:
        return rotation_study(index, db="00-base", query="01-reverse", angles=[0, 90],
                              radius=15.0, **logs).recall_at_1  # fmt: skip

    before = study()
    assert before[0]  # the scans read are matched to their rows
    (tmp_path / "fleet").rename(tmp_path / "moved")
    assert study(logs=tmp_path / "moved") == before
    with pytest.raises(LogNotFoundError, match=r"^\.\./fleet/01-reverse\.mcap: log not found"):
        study()
