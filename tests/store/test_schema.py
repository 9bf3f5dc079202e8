"""The schema files in schemas/ are what the code writes, and real readers read it."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cvtstream.errors import ConfigError
from cvtstream.store.schema import SCHEMA_VERSION, schema_document, table_schema

REPO = Path(__file__).resolve().parents[2]


def test_the_package_loads_the_file_in_schemas() -> None:
    on_disk = json.loads((REPO / "schemas" / f"descriptors-v{SCHEMA_VERSION}.json").read_text())
    assert schema_document("descriptors") == on_disk
    schema = table_schema("descriptors", dim=768, signature=8 * 900)
    assert [f.name for f in schema] == [f["name"] for f in on_disk["fields"]]
    assert [f.nullable for f in schema] == [f["nullable"] for f in on_disk["fields"]]
    descriptor = schema.field("descriptor").type
    assert pa.types.is_fixed_size_list(descriptor) and descriptor.list_size == 768
    assert descriptor.value_type == pa.float32()
    assert schema.field("seq").type == pa.int64() and schema.field("x").type == pa.float64()
    signature = schema.field("yaw_signature").type
    assert signature.list_size == 7200 and signature.value_type == pa.uint8()


def test_dim_is_required_and_checked() -> None:
    with pytest.raises(ConfigError, match="positive dim"):
        table_schema("descriptors", signature=4)
    with pytest.raises(ConfigError, match="positive signature"):
        table_schema("descriptors", dim=4)
    with pytest.raises(ConfigError, match="no schema file"):
        table_schema("descriptors", dim=4, signature=1, version=99)


def test_written_tables_read_in_pyarrow_and_duckdb(tmp_path: Path) -> None:
    schema = table_schema("descriptors", dim=3, signature=2)
    table = pa.Table.from_pydict(
        {
            "session": ["a", "a"], "log": ["/l.mcap"] * 2, "topic": ["/p"] * 2, "seq": [0, 1],
            "stamp_ns": [1, 2], "log_time_ns": [1, 2], "frame_id": ["f"] * 2,
            "num_points": [10, 11], "x": [1.0, None], "y": [2.0, None], "z": [3.0, None],
            "qx": [0.0, None], "qy": [0.0, None], "qz": [0.0, None], "qw": [1.0, None],
            "descriptor": pa.FixedSizeListArray.from_arrays(
                pa.array([1, 0, 0, 0, 1, 0], pa.float32()), 3
            ),
            "yaw_signature": pa.FixedSizeListArray.from_arrays(
                pa.array([0, 1, 2, 3], pa.uint8()), 2
            ),
        },
        schema=schema,
    )  # fmt: skip
    path = tmp_path / "t.parquet"
    pq.write_table(table, path)
    assert pq.read_table(path).schema.equals(schema)
    rows = duckdb.sql(
        f"SELECT seq, array_distance(descriptor::FLOAT[3], [1, 0, 0]::FLOAT[3]) AS d, x "
        f"FROM read_parquet('{path}') ORDER BY seq"
    ).fetchall()
    assert rows == [(0, 0.0, 1.0), (1, pytest.approx(2**0.5), None)]
