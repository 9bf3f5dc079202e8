"""The read report in a manifest entry: the format indexes on disk already hold, read back."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.indexing.worker import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.sources.mcap_log import Damage
from cvtstream.sources.read_report import LogReport
from cvtstream.store.logs import resolve_log

#: A unit's report as manifests hold it, every key of the format.
RECORD: dict[str, Any] = {
    "mode": "indexed",
    "scans": 28,
    "skipped": {"bad point cloud": 2},
    "problems": ["a.mcap /velodyne_points #3: truncated", "a.mcap /velodyne_points #9: truncated"],
    "damage": ["byte 4096: Chunk CRC mismatch (corrupt data) (skipped)"],
    "without_pose": {"no pose": 1},
    "pose_sources": {"tf:world->velodyne": 27},
    "nonfinite_points": 5,
    "no_return_points": 0,
    "error": None,
}


def test_a_record_reads_back_to_the_report_and_writes_the_same() -> None:
    report = LogReport.from_record(RECORD, path="a.mcap", session="a")
    assert report.damage == [Damage(4096, "Chunk CRC mismatch (corrupt data)", stopped=False)]
    assert report.skipped["bad point cloud"] == 2 and report.without_pose["other"] == 0
    assert report.record() == RECORD
    assert report.summary() == {"path": "a.mcap", "session": "a", **RECORD}


def test_the_entry_of_a_log_that_was_not_read_holds_only_its_error() -> None:
    report = LogReport.from_record({"error": "log was not read"}, path="a.mcap", session="a")
    assert (report.error, report.scans, report.ok) == ("log was not read", 0, False)


@pytest.mark.parametrize(
    "record", [{"scans": "many"}, {"rows": 3}, {"damage": ["crc mismatch"]}, {"damage": [7]}]
)
def test_a_record_that_is_not_a_report_is_refused(record: dict[str, Any]) -> None:
    with pytest.raises(InvalidArgumentError, match=r"a\.mcap: invalid read report"):
        LogReport.from_record(record, path="a.mcap", session="a")


def test_an_index_on_disk_reopens_with_the_reports_its_manifest_holds(
    tmp_path: Path, context_index: Path, small_fleet: Path
) -> None:
    out = tmp_path / "idx"
    shutil.copytree(context_index, out)
    entries = sorted((out / "manifest").glob("*.json"))
    assert entries and all(set(json.loads(p.read_text())["report"]) == set(RECORD) for p in entries)
    first = json.loads(entries[0].read_text())
    log = str(resolve_log(first["unit"]["log"], out))  # the run names each log where it is
    first["report"] |= {"skipped": {"bad point cloud": 2}, "damage": RECORD["damage"]}
    entries[0].write_text(json.dumps(first))

    again = index_logs([small_fleet], out, IndexSpec(descriptor="scancontext"))
    assert (again.indexed, again.already_done, again.scans) == (0, len(entries), 3 * 30)
    assert again.logs[log].skipped == {"bad point cloud": 2}
    assert again.damaged == [f"{log}: {RECORD['damage'][0]}"] and again.exit_code == 1
