"""The Parquet store: table schemas (loaded from ``schemas/``), crash-safe part files, the
index folder's identity, lock and manifest of finished work, and the descriptor table read
back one session at a time, and where its logs are (stored relative to the index)."""

from cvtstream.store.descriptors import SessionRows, read_session, session_rows
from cvtstream.store.index_dir import IndexDir, IndexLockedError
from cvtstream.store.logs import resolve_log, stored_log_path
from cvtstream.store.parquet import PartWriter, read_table
from cvtstream.store.schema import SCHEMA_VERSION, table_schema

__all__ = [
    "SCHEMA_VERSION",
    "IndexDir",
    "IndexLockedError",
    "PartWriter",
    "SessionRows",
    "read_session",
    "read_table",
    "resolve_log",
    "session_rows",
    "stored_log_path",
    "table_schema",
]
