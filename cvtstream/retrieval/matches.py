"""The matches table on disk: one part per query session, written whole or not at all.

``OUT/matches/NAME/part-0.parquet`` holds the query session's rows (columns of
``schemas/matches-v2.json``; parts of v1, without the verification columns, are read with
those columns null) and, in its metadata, how they were searched. ``OUT/match.json``
says what the last run did as a whole (settings, method, recall against exact search). The
folders are named plainly, as the index's are (see :mod:`cvtstream.store.index_dir`); the
hive-style ``query_session=NAME`` of earlier runs is still read, and renamed by the next run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from cvtstream.errors import SourceError
from cvtstream.store.parquet import PartWriter, part_metadata
from cvtstream.store.schema import SCHEMA_VERSIONS, table_schema

__all__ = ["HIVE_PREFIX", "iter_parts", "part_path", "read_matches", "upgrade", "write_part"]

ROW_GROUP = 1 << 17
#: How query session folders were named before the plain layout.
HIVE_PREFIX = "query_session="


def part_path(out: str | Path, query: str) -> Path:
    return Path(out) / "matches" / query / "part-0.parquet"


def write_part(out: str | Path, query: str, table: pa.Table, metadata: dict[str, Any]) -> Path:
    """One query session's matches (replacing an earlier run's), fsynced and renamed."""
    path = part_path(out, query)
    meta = {"schema": {"table": "matches", "version": SCHEMA_VERSIONS["matches"]}, **metadata}
    with PartWriter(path, table_schema("matches"), meta) as writer:
        for batch in table.combine_chunks().to_batches(max_chunksize=ROW_GROUP):
            writer.write(pa.Table.from_batches([batch], schema=table.schema))
    return path


def iter_parts(
    folder: str | Path, only: set[str] | None = None, columns: list[str] | None = None
) -> Iterator[tuple[dict[str, Any], pa.Table]]:
    """Each query session's (metadata, rows), one at a time (those in ``only`` when given;
    ``columns`` only): readers stay bounded however many sessions there are."""
    root = Path(folder) / "matches"
    parts = sorted(
        (p.parent.name.removeprefix(HIVE_PREFIX), p) for p in root.glob("*/*.parquet")
        if not p.name.startswith((".", "_")) and not p.parent.name.startswith((".", "_"))
    )  # fmt: skip
    if not parts:
        raise SourceError(Path(folder), "no matches found (run cvtstream match first)")
    for query, path in parts:
        if only is not None and query not in only:
            continue
        yield part_metadata(path), _read_part(path, columns)


def upgrade(table: pa.Table) -> pa.Table:
    """A matches table of any version with the current schema's columns (new ones null)."""
    schema = table_schema("matches")
    columns = [
        table.column(f.name).cast(f.type) if f.name in table.column_names
        else pa.nulls(table.num_rows, f.type)
        for f in schema
    ]  # fmt: skip
    return pa.Table.from_arrays(columns, schema=schema)


def _read_part(path: Path, columns: list[str] | None) -> pa.Table:
    have = set(pq.read_schema(path).names)
    wanted = [f.name for f in table_schema("matches")] if columns is None else columns
    table = upgrade(pq.read_table(path, columns=[c for c in wanted if c in have]))
    return table.select(wanted)


def read_matches(folder: str | Path) -> pa.Table:
    """Every query session's matches as one table (small runs; reports stream the parts)."""
    root = Path(folder) / "matches"
    if not root.is_dir():
        raise SourceError(root, "no such table folder")
    parts = [table for _, table in iter_parts(folder)]
    return pa.concat_tables(parts) if parts else table_schema("matches").empty_table()
