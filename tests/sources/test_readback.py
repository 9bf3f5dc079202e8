"""Scans read back out of their logs by the index's refs: the same points a full read gives, in
the order asked, and a one-line reason naming the file (never an exception) when the log moved,
changed or was damaged since it was indexed."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from cvtstream.sources.readback import ScanRef, Unreadable, read_back
from cvtstream.sources.scans import read_scans
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_log
from tests.conftest import shared_path

REF_COLUMNS = ["seq", "log", "topic", "stamp_ns", "log_time_ns"]


@pytest.fixture(scope="module")
def fleet_refs(context_index: Path) -> dict[str, list[ScanRef]]:
    """Each session's scan refs, in seq order, as the Scan Context index recorded them (each
    log as the index resolves it)."""
    out: dict[str, list[ScanRef]] = {}
    for name, parts in IndexDir(context_index).sessions().items():
        rows = read_session(parts, REF_COLUMNS).sort_by("seq").to_pylist()
        out[name] = [
            ScanRef(str(resolve_log(r["log"], context_index)), r["topic"], r["seq"],
                    r["stamp_ns"], r["log_time_ns"])
            for r in rows
        ]  # fmt: skip
    return out


@pytest.fixture(scope="module")
def fleet_points(small_fleet: Path) -> dict[tuple[str, int], np.ndarray]:
    """Every scan of the small fleet as a full read gives it, by (log, seq)."""
    return {(scan.log, scan.seq): scan.points for scan in read_scans(small_fleet)}


def test_read_back_by_the_index_refs_gives_exactly_the_points_a_full_read_gives(
    fleet_refs: dict[str, list[ScanRef]], fleet_points: dict[tuple[str, int], np.ndarray]
) -> None:
    refs = fleet_refs["00-base"]
    assert len(refs) == 30
    got = read_back(refs)
    assert len(got) == len(refs)
    for ref, points in zip(refs, got, strict=True):
        assert isinstance(points, np.ndarray), points
        expected = fleet_points[(ref.log, ref.seq)]
        assert points.dtype == expected.dtype and np.array_equal(points, expected), ref


def test_refs_from_several_logs_in_one_call_come_back_in_the_order_asked(
    fleet_refs: dict[str, list[ScanRef]], fleet_points: dict[tuple[str, int], np.ndarray]
) -> None:
    everything = [ref for refs in fleet_refs.values() for ref in refs]
    assert len({ref.log for ref in everything}) == 3
    order = np.random.default_rng(7).permutation(len(everything))
    asked = [everything[i] for i in order[:40]]
    asked += asked[:3]  # a scan asked for twice comes back twice
    got = read_back(asked)
    assert len(got) == len(asked)
    for ref, points in zip(asked, got, strict=True):
        assert isinstance(points, np.ndarray), points
        assert np.array_equal(points, fleet_points[(ref.log, ref.seq)]), ref


def test_nothing_asked_gives_nothing() -> None:
    assert read_back([]) == []


def _unreadable(got: object, path: str | Path) -> str:
    assert isinstance(got, Unreadable), got
    assert str(path) in got.reason, got.reason
    assert "\n" not in got.reason
    return got.reason


def test_a_missing_log_gives_unreadable_naming_it_and_other_logs_still_read(
    fleet_refs: dict[str, list[ScanRef]], tmp_path: Path
) -> None:
    gone = str(tmp_path / "moved-away.mcap")
    missing = [dataclasses.replace(ref, log=gone) for ref in fleet_refs["01-reverse"][:3]]
    good = fleet_refs["02-lane"][0]
    got = read_back([missing[0], good, *missing[1:]])
    for i in (0, 2, 3):
        assert "log not found" in _unreadable(got[i], gone)
    assert isinstance(got[1], np.ndarray)


def test_a_log_time_with_no_scan_gives_unreadable_naming_the_log(
    fleet_refs: dict[str, list[ScanRef]],
) -> None:
    ref = fleet_refs["00-base"][5]
    shifted = dataclasses.replace(ref, log_time_ns=ref.log_time_ns + 1)
    got = read_back([shifted, ref])
    reason = _unreadable(got[0], ref.log)
    assert f"no {ref.topic} scan at log time {shifted.log_time_ns}" in reason
    assert isinstance(got[1], np.ndarray)  # the real one, just beside it, still reads


def test_a_stamp_mismatch_gives_unreadable_naming_the_log_and_both_stamps(
    fleet_refs: dict[str, list[ScanRef]],
) -> None:
    ref = fleet_refs["00-base"][5]
    wrong = dataclasses.replace(ref, stamp_ns=ref.stamp_ns + 1)
    (got,) = read_back([wrong])
    reason = _unreadable(got, ref.log)
    assert f"stamp {ref.stamp_ns}, but the index says {wrong.stamp_ns}" in reason


def test_a_log_truncated_in_the_middle_gives_its_first_scans_and_unreadable_for_the_rest(
    fleet_refs: dict[str, list[ScanRef]],
    fleet_points: dict[tuple[str, int], np.ndarray],
    tmp_path: Path,
) -> None:
    refs = fleet_refs["00-base"]
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(refs[0].log, cut)
    os.truncate(cut, cut.stat().st_size // 2)
    got = read_back([dataclasses.replace(ref, log=str(cut)) for ref in refs])
    kinds = [isinstance(g, np.ndarray) for g in got]
    assert kinds[0] and not kinds[-1]
    first_lost = kinds.index(False)
    assert not any(kinds[first_lost:])  # what lay past the cut is lost, nothing before it
    for ref, g in zip(refs[:first_lost], got[:first_lost], strict=True):
        assert np.array_equal(g, fleet_points[(ref.log, ref.seq)])  # type: ignore[arg-type]
    for g in got[first_lost:]:
        _unreadable(g, cut)


def test_a_log_overwritten_in_the_middle_or_at_its_head_gives_unreadable_not_an_exception(
    fleet_refs: dict[str, list[ScanRef]], tmp_path: Path
) -> None:
    refs = fleet_refs["00-base"]
    size = Path(refs[0].log).stat().st_size
    damaged = tmp_path / "damaged.mcap"
    shutil.copyfile(refs[0].log, damaged)
    with damaged.open("r+b") as f:
        f.seek(size // 2)
        f.write(b"\xff" * 4096)
    got = read_back([dataclasses.replace(ref, log=str(damaged)) for ref in refs])
    lost = [g for g in got if not isinstance(g, np.ndarray)]
    assert 0 < len(lost) < len(refs)
    for g in lost:
        _unreadable(g, damaged)

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap log " * 64)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (junk, empty):
        (got_one,) = read_back([dataclasses.replace(refs[0], log=str(path))])
        _unreadable(got_one, path)


def test_the_real_kitti_log_reads_back_its_one_scan() -> None:
    path = shared_path("data", "real", "kitti08_sessionA.mcap")
    (scan,) = list(read_scans(path))
    ref = ScanRef(scan.log, scan.topic, scan.seq, scan.stamp_ns, scan.log_time_ns)
    (points,) = read_back([ref])
    assert isinstance(points, np.ndarray), points
    assert points.shape[0] == 126_661 and points.dtype == np.float32
    assert np.array_equal(points, scan.points)
