"""Matches schema v2 on disk: a verified run resumes like any other, other verify settings are
refused (or replace the parts when asked), and parts written before verification existed (v1)
read with the new columns null, through cvtstream and through DuckDB."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cvtstream.errors import ConfigError
from cvtstream.pipeline import EngineSettings, MatchEvents, MatchStage, match_index
from cvtstream.retrieval.matches import iter_parts, part_path, read_matches, upgrade
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import METADATA_KEY, PartWriter, part_metadata
from cvtstream.store.schema import table_schema
from cvtstream.verification import VerifySettings
from tests.conftest import copy_index

REPO = Path(__file__).resolve().parents[2]
V1 = table_schema("matches", version=1)
V2 = table_schema("matches")
NEW = [name for name in V2.names if name not in V1.names]
LOCAL = EngineSettings(kind="local", workers=1)
KEEP = 8  # query scans per session: a few candidates to register


@pytest.fixture(scope="module")
def small_index(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> Path:
    """The small fleet's Scan Context index with 01-reverse and 02-lane cut to 8 scans."""
    dst = copy_index(context_index, tmp_path_factory.mktemp("v2") / "idx")
    for session in ("01-reverse", "02-lane"):
        (part,) = IndexDir(dst).sessions()[session]
        table = read_session([part]).sort_by("seq").slice(0, KEEP)
        with PartWriter(part, table.schema, part_metadata(part)) as writer:
            writer.write(table)
    return dst


def _stage(out: Path, query: str = "02-lane", **verify: Any) -> MatchStage:
    return MatchStage(queries=[query], db=["00-base"], out=out, top_k=5, engine=LOCAL,
                      verify=VerifySettings(**verify))  # fmt: skip


def _as_v1(path: Path) -> pa.Table:
    """Rewrite a written part as one from before verification existed: v1 columns only, its
    metadata saying version 1 and nothing of verification. The v1 rows."""
    meta = part_metadata(path)
    meta["schema"]["version"] = 1
    meta.pop("verify", None)
    meta["task_settings"].pop("verify", None)
    rows = pq.read_table(path).select(V1.names).cast(V1)
    schema = V1.with_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True)})
    pq.write_table(rows.cast(schema), path, compression="zstd")
    return rows


def test_the_v2_schema_keeps_v1_s_columns_unchanged_and_adds_the_nullable_verify_columns() -> None:
    v1 = json.loads((REPO / "schemas" / "matches-v1.json").read_text())["fields"]
    v2 = json.loads((REPO / "schemas" / "matches-v2.json").read_text())["fields"]
    assert [(f["name"], f["type"], f["nullable"]) for f in v2[: len(v1)]] == [
        (f["name"], f["type"], f["nullable"]) for f in v1
    ]
    assert all(f["nullable"] for f in v2[len(v1) :])
    assert V2.names[: len(V1)] == V1.names and len(NEW) == 16
    assert NEW[:3] == ["verify_status", "verify_reason", "verified"]


def test_a_rerun_with_the_same_verify_settings_does_no_work(
    small_index: Path, tmp_path: Path
) -> None:
    first = match_index(small_index, _stage(tmp_path / "m"))
    assert (first.searched, first.already_done) == (1, 0)
    part = part_path(tmp_path / "m", "02-lane")
    before = part.read_bytes()
    heard: list[int] = []
    again = match_index(small_index, _stage(tmp_path / "m"), MatchEvents(verified=heard.append))
    assert (again.searched, again.already_done) == (0, len(again.queries)) == (0, 1)
    assert heard == [] and part.read_bytes() == before


def test_other_verify_settings_are_refused_naming_the_change_unless_overwrite(
    small_index: Path, tmp_path: Path
) -> None:
    out = tmp_path / "m"
    match_index(small_index, _stage(out))
    part = part_path(out, "02-lane")
    before = part.read_bytes()
    with pytest.raises(ConfigError, match=r"other settings \(verify\.min_inlier_ratio: 0\.7 "
                       r"then, 0\.9 now\)") as refused:  # fmt: skip
        match_index(small_index, _stage(out, min_inlier_ratio=0.9))
    message = str(refused.value)
    assert "--overwrite" in message and part.read_bytes() == before
    strict = _stage(out, min_inlier_ratio=0.9).model_copy(update={"overwrite": True})
    replaced = match_index(small_index, strict)
    assert replaced.searched == 1
    assert part_metadata(part)["verify"]["min_inlier_ratio"] == 0.9
    for row in read_matches(out).to_pylist():
        if row["verify_status"] == "verified":
            assert row["inlier_ratio"] >= 0.9
    # and a run without verification does not silently replace verified parts either
    plain = _stage(out).model_copy(update={"verify": None})
    with pytest.raises(ConfigError, match=r"other settings \(verify: \{.*\} then, None now\)"):
        match_index(small_index, plain)


@pytest.fixture
def mixed(small_index: Path, tmp_path: Path) -> tuple[Path, pa.Table]:
    """An out folder holding a v1 part (01-reverse, unverified, rewritten as v1) and a
    verified v2 part (02-lane); the v1 part's rows."""
    out = tmp_path / "m"
    plain = _stage(out, query="01-reverse").model_copy(update={"verify": None})
    match_index(small_index, plain)
    v1_rows = _as_v1(part_path(out, "01-reverse"))
    match_index(small_index, _stage(out))
    return out, v1_rows


def test_a_v1_part_reads_with_the_new_columns_null_through_read_matches_and_iter_parts(
    mixed: tuple[Path, pa.Table],
) -> None:
    out, v1_rows = mixed
    assert pq.read_schema(part_path(out, "01-reverse")).names == V1.names
    table = read_matches(out)
    assert table.schema.names == V2.names
    old = table.filter(pa.compute.equal(table["query_session"], "01-reverse"))
    new = table.filter(pa.compute.equal(table["query_session"], "02-lane"))
    assert old.num_rows == new.num_rows == KEEP * 5
    assert old.select(V1.names).equals(v1_rows)
    assert all(old.column(name).null_count == old.num_rows for name in NEW)
    assert new.column("verify_status").null_count == new.num_rows - KEEP  # rank 0 verified
    parts = {meta["query_session"]: (meta, rows) for meta, rows in iter_parts(out)}
    meta, rows = parts["01-reverse"]
    assert meta["schema"]["version"] == 1 and "verify" not in meta
    assert rows.schema == upgrade(v1_rows).schema and rows.equals(upgrade(v1_rows))
    assert parts["02-lane"][0]["schema"]["version"] == 2 and parts["02-lane"][0]["verify"]
    (only,) = [t for m, t in iter_parts(out, only={"01-reverse"}, columns=["rank", "verified"])]
    assert only.schema.names == ["rank", "verified"] and only["verified"].null_count == KEEP * 5


def test_a_v1_part_is_resumed_by_a_run_without_verification(
    mixed: tuple[Path, pa.Table], small_index: Path
) -> None:
    out, _ = mixed
    plain = _stage(out, query="01-reverse").model_copy(update={"verify": None})
    again = match_index(small_index, plain)
    assert (again.searched, again.already_done) == (0, 1)
    assert pq.read_schema(part_path(out, "01-reverse")).names == V1.names  # left as it was


def _sql(query: str) -> duckdb.DuckDBPyRelation:
    relation = duckdb.sql(query)
    assert relation is not None
    return relation


def test_duckdb_reads_v1_parts_and_v1_mixed_with_v2_parts_by_name(
    mixed: tuple[Path, pa.Table],
) -> None:
    out, _ = mixed
    v1_only = _sql(f"select * from '{out}/matches/01-reverse/*.parquet'")
    assert v1_only.columns == V1.names and len(v1_only.fetchall()) == KEEP * 5
    both = _sql(
        f"select query_session, count(*) as n, count(verify_status) as with_status, "
        f"count(*) filter (where verified) as verified "
        f"from read_parquet('{out}/matches/*/*.parquet', union_by_name=true) "
        f"group by query_session order by query_session"
    ).fetchall()
    lane_verified = read_matches(out).to_pandas().query("query_session == '02-lane'")
    expected_verified = int(lane_verified["verified"].fillna(False).astype(bool).sum())
    assert both == [("01-reverse", KEEP * 5, 0, 0), ("02-lane", KEEP * 5, KEEP, expected_verified)]
    columns = _sql(
        f"select * from read_parquet('{out}/matches/*/*.parquet', union_by_name=true)"
    ).columns
    assert set(columns) == set(V2.names)


def test_upgrade_gives_a_v1_table_the_v2_schema_with_null_new_columns() -> None:
    v1 = pa.table(
        {"query_session": ["a"], "query_seq": [3], "query_stamp_ns": [10], "db_session": ["b"],
         "db_seq": [4], "db_stamp_ns": [11], "rank": pa.array([0], pa.int32()),
         "distance": pa.array([0.5], pa.float32()), "yaw_deg": pa.array([None], pa.float32()),
         "geo_distance_m": [1.5], "is_true": [True]},
        schema=V1,
    )  # fmt: skip
    up = upgrade(v1)
    assert up.schema == V2 and up.num_rows == 1
    assert up.select(V1.names).equals(v1)
    assert all(up.column(name).null_count == 1 for name in NEW)
