"""Where an index's logs are: stored relative to the index, found again by one rule after a
move (with ``logs``: under the folder that holds them now), and indexes that stored absolute
paths still working."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cvtstream.errors import LogNotFoundError, SourceError
from cvtstream.indexing.plan import _unit_id
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.sources.readback import read_back
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import LOGS_FILE, resolve_log, resolve_logs, stored_log_path
from cvtstream.store.parquet import PartWriter, part_metadata
from cvtstream.verification.verify import ScanBook, require_logs

SPEC = IndexSpec(descriptor="scancontext")


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def test_a_log_is_stored_relative_to_the_index_and_found_after_both_move(tmp_path: Path) -> None:
    log = _touch(tmp_path / "a" / "fleet" / "day1" / "x.mcap")
    stored = stored_log_path(log, tmp_path / "a" / "idx")
    assert stored == "../fleet/day1/x.mcap"
    assert stored_log_path(log, tmp_path / "a" / "fleet") == "day1/x.mcap"  # index in the fleet
    (tmp_path / "a").rename(tmp_path / "b")
    assert resolve_log(stored, tmp_path / "b" / "idx") == tmp_path / "b" / "fleet/day1/x.mcap"


def test_an_index_copied_alone_finds_its_logs_where_it_was_written(tmp_path: Path) -> None:
    log = _touch(tmp_path / "fleet" / "x.mcap")
    index = tmp_path / "idx"
    index.mkdir()
    from cvtstream.store.logs import record_location

    record_location(index)
    stored = stored_log_path(log, index)
    shutil.copytree(index, tmp_path / "deeper" / "still" / "idx")
    assert resolve_log(stored, tmp_path / "deeper" / "still" / "idx") == log


def test_with_logs_the_longest_tail_of_the_path_under_the_root_wins(tmp_path: Path) -> None:
    index = tmp_path / "data" / "idx"
    index.mkdir(parents=True)
    one, two = "../fleet/day1/x.mcap", "../fleet/day2/x.mcap"  # the same name on two days
    new = tmp_path / "disk2" / "renamed"
    _touch(new / "day1" / "x.mcap"), _touch(new / "day2" / "x.mcap"), _touch(new / "x.mcap")
    assert resolve_log(one, index, new) == new / "day1" / "x.mcap"
    assert resolve_log(two, index, new) == new / "day2" / "x.mcap"
    kept = _touch(tmp_path / "disk3" / "fleet" / "day2" / "x.mcap")  # moved under its name
    assert resolve_log(two, index, tmp_path / "disk3") == kept  # so a folder above it will do
    old = str(tmp_path / "data" / "fleet" / "day2" / "x.mcap")  # as earlier versions stored it
    assert resolve_log(old, index, new) == new / "day2" / "x.mcap"
    with pytest.raises(LogNotFoundError) as caught:
        resolve_log(one, index)  # the logs are not where the index says
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{one}: log not found (looked at ")
    assert str(tmp_path / "data" / "fleet" / "day1" / "x.mcap") in message and "--logs" in message
    nowhere = tmp_path / "nowhere"
    with pytest.raises(SourceError, match=r"is --logs the folder that holds them now\?") as caught:
        resolve_log(one, index, nowhere)
    assert f"(looked at {nowhere}{index.parent}/fleet/day1/x.mcap down to {nowhere}/x.mcap)" in str(
        caught.value
    )


def test_a_few_missing_logs_are_left_to_their_scans_but_none_found_is_raised(
    tmp_path: Path,
) -> None:
    index = tmp_path / "idx"
    _touch(tmp_path / "fleet" / "a.mcap")
    found = resolve_logs(["../fleet/a.mcap", "../fleet/gone.mcap"], index)
    assert found == {"../fleet/a.mcap": tmp_path / "fleet" / "a.mcap",
                     "../fleet/gone.mcap": tmp_path / "fleet" / "gone.mcap"}  # fmt: skip
    with pytest.raises(LogNotFoundError, match=r"nor any of the other 1 logs the index names"):
        resolve_logs(["../other/a.mcap", "../other/b.mcap"], index)


def _index_of_a_fleet(small_fleet: Path, root: Path) -> tuple[Path, Path]:
    fleet = root / "fleet"
    shutil.copytree(small_fleet, fleet)
    assert index_logs([fleet], root / "idx", SPEC).exit_code == 0
    return fleet, root / "idx"


def test_the_table_and_the_manifest_store_each_log_relative_to_the_index(
    small_fleet: Path, tmp_path: Path
) -> None:
    _, index = _index_of_a_fleet(small_fleet, tmp_path)
    for session, parts in IndexDir(index).sessions().items():
        logs = set(read_session(parts, ["log"]).column("log").to_pylist())
        assert logs == {f"../fleet/{session}.mcap"}
        assert {part_metadata(p)["unit"]["log"] for p in parts} == logs
    entries = IndexDir(index).entries()
    assert sorted(e["unit"]["log"] for e in entries) == [
        f"../fleet/{s}.mcap" for s in ("00-base", "01-reverse", "02-lane")
    ]
    assert all("path" not in e["unit"] for e in entries)  # where it was read stays out
    assert json.loads((index / LOGS_FILE).read_text()) == {"written_in": str(index.resolve())}


def _as_earlier_versions_wrote(index: Path) -> None:
    """Rewrite ``index`` as versions before relative paths did: absolute ``log`` values, unit
    ids hashed from them, no logs.json."""
    root = IndexDir(index)
    for entry in root.entries():
        unit = entry["unit"]
        log = str(resolve_log(unit["log"], index))
        old = _unit_id(log, unit["topic"], unit["start_ns"], unit["end_ns"])
        part = root.recorded_part(entry["part"])
        table = pq.read_table(part)
        table = table.set_column(table.schema.get_field_index("log"), "log",
                                 pa.array([log] * table.num_rows))  # fmt: skip
        meta = part_metadata(part)
        meta["unit"] |= {"log": log, "id": old}
        with PartWriter(root.part_path(unit["session"], old), table.schema, meta) as w:
            w.write(table)
        part.unlink()
        (root.manifest / f"{unit['id']}.json").unlink()
        unit |= {"log": log, "id": old}
        entry["part"] = f"descriptors/{unit['session']}/part-{old}.parquet"
        root.finish(old, entry)
    (index / LOGS_FILE).unlink()


def test_an_index_with_absolute_paths_still_reads_back_and_a_rerun_indexes_nothing_again(
    small_fleet: Path, tmp_path: Path
) -> None:
    fleet, index = _index_of_a_fleet(small_fleet, tmp_path)
    _as_earlier_versions_wrote(index)
    parts = IndexDir(index).sessions()
    assert read_session(parts["00-base"], ["log"]).column("log")[0].as_py() == str(
        fleet / "00-base.mcap"
    )
    require_logs(index, list(parts))
    refs, _, _ = ScanBook(index).locate("01-reverse", [0, 7])
    assert all(isinstance(p, np.ndarray) and len(p) for p in read_back(refs))
    again = index_logs([fleet], index, SPEC)
    assert (again.indexed, again.already_done, again.units) == (0, 3, 3)
    assert sum(read_session(p, ["seq"]).num_rows for p in parts.values()) == 90  # no twice
    assert {e["unit"]["log"] for e in IndexDir(index).entries()} == {
        str(fleet / f"{s}.mcap") for s in ("00-base", "01-reverse", "02-lane")
    }  # kept as they were
    moved = tmp_path / "elsewhere"
    fleet.rename(moved)  # and with its logs moved, --logs finds them by the same rule
    refs, _, _ = ScanBook(index, logs=moved).locate("01-reverse", [0, 7])
    assert all(isinstance(p, np.ndarray) and len(p) for p in read_back(refs))
    with pytest.raises(LogNotFoundError, match=r"log not found.*pass --logs"):
        require_logs(index, list(parts))


def test_a_log_that_changed_in_an_index_with_absolute_paths_is_indexed_again_once(
    small_fleet: Path, tmp_path: Path
) -> None:
    fleet, index = _index_of_a_fleet(small_fleet, tmp_path)
    _as_earlier_versions_wrote(index)
    shutil.copy(fleet / "00-base.mcap", tmp_path / "keep.mcap")
    (fleet / "00-base.mcap").unlink()
    shutil.copy(small_fleet / "01-reverse.mcap", fleet / "00-base.mcap")  # rewritten
    again = index_logs([fleet], index, SPEC)
    assert (again.indexed, again.already_done) == (1, 2)
    parts = IndexDir(index).sessions()
    table = read_session(parts["00-base"], ["log"])
    assert table.num_rows == 30 and set(table.column("log").to_pylist()) == {
        "../fleet/00-base.mcap"
    }  # the old rows are gone, the new ones stored relative


def test_an_index_with_absolute_paths_moved_with_its_fleet_is_indexed_again_once(
    small_fleet: Path, tmp_path: Path
) -> None:
    _index_of_a_fleet(small_fleet, tmp_path / "here")
    _as_earlier_versions_wrote(tmp_path / "here" / "idx")
    (tmp_path / "here").rename(tmp_path / "there")  # its absolute paths lead nowhere now
    index = tmp_path / "there" / "idx"
    again = index_logs([tmp_path / "there" / "fleet"], index, SPEC)
    assert (again.indexed, again.already_done) == (3, 0)  # the old rows cannot be read back
    parts = IndexDir(index).sessions()
    assert sum(read_session(p, ["seq"]).num_rows for p in parts.values()) == 90  # not twice
    assert {e["unit"]["log"] for e in IndexDir(index).entries()} == {
        f"../fleet/{s}.mcap" for s in ("00-base", "01-reverse", "02-lane")
    }
