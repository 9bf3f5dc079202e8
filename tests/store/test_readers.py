"""The tables as users read them: the one-liners of docs/indexing.md and the README in five real
Parquet readers."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import MatchStage, index_logs, match_index
from cvtstream.store.index_dir import IndexDir
from tests.conftest import copy_index

SESSIONS = {"00-base", "01-reverse", "02-lane"}


def _read_five_ways(folder: Path, tmp_path: Path, column: str) -> dict[str, tuple[int, set[str]]]:
    """Rows and the values of ``column`` as pandas, pyarrow, polars, DuckDB and HF read them."""
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb")
    datasets = pytest.importorskip("datasets")
    glob = f"{folder}/*/*.parquet"
    got: dict[str, tuple[int, set[str]]] = {}
    frame = pd.read_parquet(folder)
    got["pandas"] = (len(frame), set(frame[column].astype(str)))
    table = pq.read_table(folder)
    got["pyarrow"] = (table.num_rows, set(table.column(column).to_pylist()))
    lazy = pl.read_parquet(glob)
    got["polars"] = (lazy.height, set(lazy[column].to_list()))
    rows = duckdb.sql(f"SELECT {column}, count(*) FROM '{glob}' GROUP BY {column}").fetchall()
    got["duckdb"] = (sum(n for _, n in rows), {name for name, _ in rows})
    hf = datasets.load_dataset("parquet", data_files=glob, split="train",
                               cache_dir=str(tmp_path / "hf-cache"))  # fmt: skip
    got["datasets"] = (hf.num_rows, set(hf[column]))
    return got


def test_the_descriptor_table_reads_in_every_reader(context_index: Path, tmp_path: Path) -> None:
    got = _read_five_ways(context_index / "descriptors", tmp_path, "session")
    assert got == {reader: (90, SESSIONS) for reader in got}, got


def test_the_matches_table_reads_in_every_reader(context_index: Path, tmp_path: Path) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    stage = MatchStage(out=tmp_path / "m", queries=["*"], against="all-others", top_k=3)
    match_index(index, stage)
    got = _read_five_ways(tmp_path / "m" / "matches", tmp_path, "query_session")
    assert got == {reader: (90 * 3, SESSIONS) for reader in got}, got


def test_a_part_is_one_row_group_not_one_per_model_batch(context_index: Path) -> None:
    for parts in IndexDir(context_index).sessions().values():
        for part in parts:  # 30 scans, indexed 8 at a time
            meta = pq.ParquetFile(part).metadata
            assert (meta.num_rows, meta.num_row_groups) == (30, 1)


def test_an_index_in_the_hive_layout_is_read_and_renamed_without_indexing_again(
    context_index: Path, small_fleet: Path, tmp_path: Path
) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    descriptors = index / "descriptors"
    for folder in list(descriptors.iterdir()):
        folder.rename(descriptors / f"session={folder.name}")  # as earlier versions wrote it
    for entry in (index / "manifest").glob("*.json"):
        text = entry.read_text()
        entry.write_text(text.replace('"descriptors/', '"descriptors/session='))
    assert set(IndexDir(index).sessions()) == SESSIONS  # read as it is
    again = index_logs([small_fleet], index, IndexSpec(descriptor="scancontext"))
    assert again.exit_code == 0 and again.indexed == 0 and again.already_done == 3
    assert {p.name for p in descriptors.iterdir()} == SESSIONS
    assert pq.read_table(descriptors).num_rows == 90


@pytest.mark.parametrize("name", ["a=b", "_hidden"])
def test_session_names_readers_would_misread_are_refused(
    small_fleet: Path, tmp_path: Path, name: str
) -> None:
    from cvtstream.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot name a partition folder"):
        index_logs([small_fleet / "00-base.mcap"], tmp_path / "i",
                   IndexSpec(descriptor="scancontext"), session=name)  # fmt: skip
