"""Table schemas as the versioned files in ``schemas/`` describe them, turned into Arrow.

The files are the contract with users (DuckDB, polars, pandas read the tables as they are);
the code builds every table from them, so the two cannot drift apart.
"""

from __future__ import annotations

import functools
import importlib.resources
import json
from typing import Any

import pyarrow as pa

from cvtstream.errors import ConfigError

__all__ = ["SCHEMA_VERSION", "SCHEMA_VERSIONS", "schema_document", "table_schema"]

#: The version each table is written in now; older versions stay readable.
SCHEMA_VERSIONS = {"descriptors": 1, "matches": 2}
SCHEMA_VERSION = SCHEMA_VERSIONS["descriptors"]

_TYPES: dict[str, pa.DataType] = {
    "string": pa.string(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "uint8": pa.uint8(),
}


@functools.cache
def schema_document(table: str, version: int | None = None) -> dict[str, Any]:
    """The parsed ``schemas/<table>-v<version>.json`` (the version written now by default)."""
    version = SCHEMA_VERSIONS.get(table, 1) if version is None else version
    name = f"{table}-v{version}.json"
    try:
        text = importlib.resources.files("cvtstream.schemas").joinpath(name).read_text("utf-8")
    except (FileNotFoundError, ModuleNotFoundError) as exc:
        raise ConfigError(f"no schema file {name} (looked in cvtstream.schemas)") from exc
    doc: dict[str, Any] = json.loads(text)
    if doc.get("table") != table or doc.get("version") != version:
        raise ConfigError(f"schemas/{name} describes {doc.get('table')} v{doc.get('version')}")
    return doc


def table_schema(
    table: str,
    *,
    dim: int | None = None,
    signature: int | None = None,
    version: int | None = None,
) -> pa.Schema:
    """The Arrow schema of ``table``; ``dim`` and ``signature`` size the fixed-size list
    fields whose size the file names so."""
    sizes = {"dim": dim, "signature": signature}
    fields = []
    for spec in schema_document(table, version)["fields"]:
        kind = spec["type"]
        if kind.startswith("fixed_size_list<") and kind.endswith(">"):
            size = spec["size"]
            if size in sizes:
                value_of = sizes[size]
                if value_of is None or value_of < 1:
                    raise ConfigError(
                        f"{table}.{spec['name']} needs a positive {size}, got {value_of}"
                    )
                size = value_of
            value = _TYPES[kind[len("fixed_size_list<") : -1]]
            arrow: pa.DataType = pa.list_(pa.field("item", value, nullable=False), int(size))
        else:
            arrow = _TYPES[kind]
        fields.append(pa.field(spec["name"], arrow, nullable=bool(spec["nullable"])))
    return pa.schema(fields)
