"""The search index beside the table: it grows by appending, rebuilds when a session changes,
cuts off what a killed update left, grows its compressed index without training again, and
never races an index run."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from cvtstream.models.scancontext import Spectra
from cvtstream.retrieval import FleetIndex, IvfPqSettings, load_sessions, search
from cvtstream.store.index_dir import IndexDir, IndexLockedError
from tests.conftest import copy_index


def _index_without(index: Path, tmp_path: Path, *held: str) -> tuple[Path, Path]:
    dst = copy_index(index, tmp_path / "idx")
    away = tmp_path / "held"
    away.mkdir()
    for name in held:
        shutil.move(dst / "descriptors" / name, away / name)
    return dst, away


def _catalog(index: Path) -> dict[str, object]:
    value: dict[str, object] = json.loads((index / "search" / "catalog.json").read_text())
    return value


def test_new_sessions_are_appended_and_rows_hold_the_table(
    context_index: Path, tmp_path: Path
) -> None:
    index, away = _index_without(context_index, tmp_path, "02-lane")
    first = FleetIndex.open(index)
    assert first.names == ["00-base", "01-reverse"] and first.size == 60
    shutil.move(away / "02-lane", index / "descriptors" / "02-lane")
    grown = FleetIndex.open(index)
    assert [(s.name, s.start, s.count) for s in grown.sessions] == [
        ("00-base", 0, 30), ("01-reverse", 30, 30), ("02-lane", 60, 30)
    ]  # fmt: skip
    assert _catalog(index)["generation"] == 1  # appended, not rebuilt
    for scans in load_sessions(index):
        rows = grown.session(scans.session)
        np.testing.assert_array_equal(grown.descriptors[rows.start : rows.stop], scans.descriptors)
        np.testing.assert_array_equal(grown.rows["seq"][rows.start : rows.stop], scans.seq)
        np.testing.assert_array_equal(grown.rows["xyz"][rows.start : rows.stop], scans.position)
        assert grown.signatures is not None and scans.signatures is not None
        np.testing.assert_array_equal(grown.signatures[rows.start : rows.stop], scans.signatures)
        # what Scan Context's distance reads of each candidate, made once when the row is added
        want = Spectra.of(scans.descriptors).tables()
        assert set(grown.rescore) == set(want) == {"columns", "filled", "sector_key"}
        for name, values in want.items():
            np.testing.assert_array_equal(grown.rescore[name][rows.start : rows.stop], values)
    assert not grown.descriptors.flags.writeable  # memory-mapped, read-only


def test_a_catalog_without_rescoring_tables_is_rebuilt(context_index: Path, tmp_path: Path) -> None:
    """A search index of the previous layout (version 2: no rescoring tables) is made again
    rather than searched with the candidates' tables missing."""
    index, _ = _index_without(context_index, tmp_path)
    FleetIndex.open(index)
    path = index / "search" / "catalog.json"
    old = json.loads(path.read_text())
    old["version"] = 2
    for name in [k for k in old["files"] if k.startswith("rescore-")]:
        (index / "search" / old["files"].pop(name)).unlink()
    del old["rescore"]
    path.write_text(json.dumps(old))
    fleet = FleetIndex.open(index)
    assert _catalog(index)["version"] == 3
    assert fleet.rescore["columns"].shape == (90, 31, 20)


def test_a_changed_session_makes_a_new_generation(context_index: Path, tmp_path: Path) -> None:
    index, _ = _index_without(context_index, tmp_path)
    FleetIndex.open(index)
    part = next((index / "descriptors" / "01-reverse").glob("*.parquet"))
    os.utime(part, ns=(1, 1))  # re-indexed, as far as the fingerprint can tell
    rebuilt = FleetIndex.open(index)
    catalog = _catalog(index)
    assert catalog["generation"] == 2 and rebuilt.size == 90
    files = sorted(p.name for p in (index / "search").iterdir())
    assert files == [
        "catalog.json",
        "descriptors-2.f32",
        "keys-2.f32",
        "rescore-columns-2.bin",
        "rescore-filled-2.bin",
        "rescore-sector_key-2.bin",
        "rows-2.bin",
        "signatures-2.u8",
    ]


def test_what_a_killed_update_left_is_cut_off(context_index: Path, tmp_path: Path) -> None:
    index, away = _index_without(context_index, tmp_path, "02-lane")
    FleetIndex.open(index)
    rows = index / "search" / "rows-1.bin"
    with rows.open("ab") as f:
        f.write(b"\xff" * 1000)  # an append that never reached the catalog
    shutil.move(away / "02-lane", index / "descriptors" / "02-lane")
    grown = FleetIndex.open(index)
    assert rows.stat().st_size == 90 * 40
    assert (grown.rows["seq"][60:] == np.arange(30)).all()


def test_the_compressed_index_grows_without_training_again(
    context_index: Path, tmp_path: Path
) -> None:
    index, away = _index_without(context_index, tmp_path, "02-lane")
    first = FleetIndex.open(index)
    assert first.ivfpq(IvfPqSettings()).ntotal == 60
    trained = _catalog(index)["ivfpq"]
    shutil.move(away / "02-lane", index / "descriptors" / "02-lane")
    grown = FleetIndex.open(index)
    entry = grown.catalog["ivfpq"]
    assert entry["rows"] == 90 and entry["serial"] == trained["serial"] + 1
    assert (entry["trained_utc"], entry["trained_rows"]) == (
        trained["trained_utc"], trained["trained_rows"]
    )  # fmt: skip
    assert grown.ivfpq(IvfPqSettings()).ntotal == 90
    assert sorted(p.name for p in (index / "search").glob("ivfpq-*")) == [entry["file"]]
    found = search(index, queries=["02-lane"], db=["00-base"], top_k=3, method="ivfpq")
    assert found["02-lane"].metadata["search"]["recall_vs_exact"] >= 0.8


def test_an_update_waits_for_no_index_run(context_index: Path, tmp_path: Path) -> None:
    index, _ = _index_without(context_index, tmp_path)
    with IndexDir(index), pytest.raises(IndexLockedError, match="another run is writing"):
        FleetIndex.open(index)
    FleetIndex.open(index)  # once the run is over
    with IndexDir(index):
        assert FleetIndex.open(index).size == 90  # up to date: nothing to write, no lock needed


def test_flattened_scan_context_of_an_older_version_is_refused(
    context_index: Path, tmp_path: Path
) -> None:
    """Parts whose Scan Context names no retrieval method (the flattened, L2-normalised
    descriptor of earlier versions) cannot be searched as published: index again."""
    import pyarrow.parquet as pq

    from cvtstream.errors import SourceError
    from cvtstream.store.parquet import METADATA_KEY

    index, _ = _index_without(context_index, tmp_path)
    for part in (index / "descriptors").rglob("*.parquet"):
        table = pq.read_table(part)
        meta = json.loads(table.schema.metadata[METADATA_KEY])
        del meta["descriptor"]["retrieval"]
        meta["descriptor"]["normalisation"] = "l2"
        schema = table.schema.with_metadata({METADATA_KEY: json.dumps(meta)})
        pq.write_table(table.cast(schema), part)
    with pytest.raises(SourceError, match=r"older cvtstream .*index the logs again"):
        FleetIndex.open(index)
