"""Parquet part files that appear whole or not at all, and reading a partitioned table back."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from cvtstream.atomic import AtomicFile, CommitOnExit, output_error
from cvtstream.errors import SourceError

__all__ = ["METADATA_KEY", "PartWriter", "part_metadata", "read_table"]

METADATA_KEY = b"cvtstream"


class PartWriter(CommitOnExit):
    """Writes one part file: row groups as they come, zstd, metadata under ``b"cvtstream"``.

    The file is written beside its final name and renamed on :meth:`close` (after fsync); a
    crash or :meth:`abort` leaves nothing under the final name.
    """

    def __init__(self, path: str | Path, schema: pa.Schema, metadata: dict[str, Any]) -> None:
        self.path = Path(path)
        self.schema = schema.with_metadata({METADATA_KEY: json.dumps(metadata, sort_keys=True)})
        self.rows = 0
        self._out = AtomicFile(self.path)
        try:
            self._writer = pq.ParquetWriter(self._out.file, self.schema, compression="zstd")
        except BaseException:
            self._out.abort()
            raise

    def write(self, table: pa.Table) -> None:
        """Append ``table`` as one row group, cast to the part's schema (engines that move
        tables between processes, Ray's among them, may loosen nullability on the way)."""
        try:
            self._writer.write_table(table.cast(self.schema))
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc) from exc
        self.rows += table.num_rows

    def close(self) -> None:
        try:
            self._writer.close()
        except OSError as exc:
            self._out.abort()
            raise output_error(self.path, exc) from exc
        except BaseException:
            self._out.abort()
            raise
        self._out.commit()

    def abort(self) -> None:
        """Leave nothing; a failing footer write (the disk that is full) does not matter."""
        if self._out.done:
            return
        with contextlib.suppress(OSError):
            self._writer.close()
        self._out.abort()


def part_metadata(path: str | Path) -> dict[str, Any]:
    """The ``cvtstream`` metadata of one part file."""
    raw = pq.read_schema(path).metadata or {}
    if METADATA_KEY not in raw:
        raise SourceError(Path(path), "not a cvtstream part file (no cvtstream metadata)")
    value: dict[str, Any] = json.loads(raw[METADATA_KEY])
    return value


def read_table(folder: str | Path, schema: pa.Schema | None = None) -> pa.Table:
    """Every part under ``folder`` (one folder per session), as one table.

    Files whose names start with ``.`` or ``_`` (parts still being written) are ignored, as
    pyarrow, DuckDB and Spark ignore them.
    """
    root = Path(folder)
    if not root.is_dir():
        raise SourceError(root, "no such table folder")
    files = sorted(p for p in root.rglob("*.parquet") if not p.name.startswith((".", "_")))
    if not files:
        return (schema or pa.schema([])).empty_table()
    dataset = ds.dataset([str(p) for p in files], format="parquet", schema=schema)
    return dataset.to_table()
