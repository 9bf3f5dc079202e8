"""The Parquet store: table schemas (loaded from ``schemas/``), crash-safe part files, the
index folder's identity, lock and manifest of finished work."""

from cvtstream.store.index_dir import IndexDir, IndexLockedError
from cvtstream.store.parquet import PartWriter, read_table
from cvtstream.store.schema import SCHEMA_VERSION, table_schema

__all__ = [
    "SCHEMA_VERSION",
    "IndexDir",
    "IndexLockedError",
    "PartWriter",
    "read_table",
    "table_schema",
]
