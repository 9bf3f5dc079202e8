"""Importing another method's descriptors: bad tables are refused in one line naming the file,
good ones become an index folder as ``cvtstream index`` lays it out."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cvtstream.errors import ConfigError, SourceError
from cvtstream.retrieval import load_sessions, search
from cvtstream.store import IndexDir
from cvtstream.store.importer import import_descriptors, imported
from cvtstream.store.parquet import part_metadata
from cvtstream.store.schema import table_schema


def _table(session: str = "a", n: int = 6, dim: int = 4, seed: int = 0, **extra: Any) -> pa.Table:
    rng = np.random.default_rng(seed)
    columns: dict[str, Any] = {
        "session": [session] * n,
        "seq": np.arange(n, dtype=np.int64),
        "stamp_ns": np.arange(n, dtype=np.int64) * 100_000_000,
        "x": np.arange(n, dtype=np.float64),
        "y": np.zeros(n),
        "z": np.zeros(n),
        "descriptor": pa.FixedSizeListArray.from_arrays(
            pa.array(rng.normal(size=n * dim).astype(np.float32)), dim
        ),
    }
    columns.update(extra)
    return pa.table(columns)


def _file(tmp_path: Path, table: pa.Table, name: str = "in.parquet") -> Path:
    path = tmp_path / name
    pq.write_table(table, path)
    return path


def _with(table: pa.Table, name: str, values: Any) -> pa.Table:
    at = table.schema.get_field_index(name)
    return table.set_column(at, name, values) if at >= 0 else table.append_column(name, values)


def _refused(tmp_path: Path, table: pa.Table, match: str, **options: Any) -> None:
    path = _file(tmp_path, table)
    with pytest.raises(SourceError, match=match) as caught:
        import_descriptors(path, tmp_path / "idx", model="mine", **options)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert not (tmp_path / "idx").exists()  # nothing written before the table is checked


def test_an_import_writes_the_layout_an_index_run_writes(tmp_path: Path) -> None:
    path = _file(tmp_path, _table())
    result = import_descriptors(path, tmp_path / "idx", model="mine")
    assert (result.sessions, result.replaced, result.dim) == ({"a": 6}, [], 4)
    store = IndexDir(tmp_path / "idx")
    (part,) = store.sessions()["a"]
    assert part == store.part_path("a", "import")
    identity = store.identity()
    assert identity is not None and identity["descriptor"] == {
        "model": "mine", "dim": 4, "distance": "l2", "imported": True,
    }  # fmt: skip
    meta = part_metadata(part)
    assert meta["descriptor"]["model"] == "mine" and meta["projection"] is None
    assert "yaw_signature" not in meta  # no signatures: matches have no yaw
    record = imported(part)
    assert record is not None and record["source"] == str(path) and record["rows"] == 6
    assert record["logs"] is False and record["orientation"] is False
    assert len(record["source_sha256"]) == 64
    written = pq.read_table(part)
    expected = table_schema("descriptors", dim=4, signature=1)
    assert written.schema.names == [n for n in expected.names if n != "yaw_signature"]
    assert written.column("log").null_count == 6 and written.column("qw").null_count == 6
    entry = json.loads((store.manifest / "import-a.json").read_text())
    assert entry["rows"] == 6 and entry["part"] == "descriptors/a/part-import.parquet"
    assert not list(store.root.rglob(".*.tmp"))


def test_descriptors_read_back_as_they_were_given_and_search_without_yaw(tmp_path: Path) -> None:
    table = _table(n=8, dim=5)
    import_descriptors(table, tmp_path / "idx", model="mine")
    (got,) = load_sessions(tmp_path / "idx")
    given = np.asarray(table.column("descriptor").to_pylist(), dtype=np.float32)
    np.testing.assert_array_equal(got.descriptors, given)
    assert got.signatures is None
    found = search(tmp_path / "idx", queries=["a"], loop=True, exclude_frames=1, top_k=2)["a"]
    assert found.table.num_rows and found.table.column("yaw_deg").null_count == found.table.num_rows


def test_cosine_descriptors_are_normalised_so_squared_l2_ranks_by_cosine(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    raw = rng.normal(size=(20, 8)) * rng.uniform(0.1, 50, size=(20, 1))  # lengths all differ
    table = _with(_table(n=20, dim=8), "descriptor", pa.array(raw.tolist()))  # list<double>
    import_descriptors(table, tmp_path / "idx", model="mine", distance="cosine")
    (got,) = load_sessions(tmp_path / "idx")
    np.testing.assert_allclose(np.linalg.norm(got.descriptors, axis=1), 1, atol=1e-6)
    unit = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    cos = unit @ unit.T
    l2 = ((got.descriptors[:, None] - got.descriptors[None]) ** 2).sum(-1)
    np.testing.assert_allclose(l2, 2 - 2 * cos, atol=1e-5)
    meta = part_metadata(IndexDir(tmp_path / "idx").sessions()["a"][0])
    assert meta["descriptor"]["distance"] == "cosine" and meta["descriptor"]["normalised"]


def test_importing_a_session_again_replaces_it_and_another_session_is_added(
    tmp_path: Path,
) -> None:
    out = tmp_path / "idx"
    import_descriptors(_table("a", n=6), out, model="mine")
    import_descriptors(_table("b", n=3, seed=1), out, model="mine")
    again = import_descriptors(_table("a", n=4, seed=2), out, model="mine")
    assert again.sessions == {"a": 4} and again.replaced == ["a"]
    sessions = {s.session: s for s in load_sessions(out)}
    assert {name: len(s) for name, s in sessions.items()} == {"a": 4, "b": 3}
    fresh = np.asarray(_table("a", n=4, seed=2).column("descriptor").to_pylist(), np.float32)
    np.testing.assert_array_equal(sessions["a"].descriptors, fresh)
    assert len(IndexDir(out).sessions()["a"]) == 1


def test_one_table_of_several_sessions_makes_a_part_each_in_time_order(tmp_path: Path) -> None:
    table = pa.concat_tables([_table("b", n=3), _table("a", n=4, seed=1)])
    table = table.take(pa.array(np.random.default_rng(0).permutation(7)))
    result = import_descriptors(table, tmp_path / "idx", model="mine")
    assert result.sessions == {"a": 4, "b": 3}
    part = pq.read_table(IndexDir(tmp_path / "idx").sessions()["a"][0])
    assert part.column("seq").to_pylist() == [0, 1, 2, 3]


def test_an_index_of_another_model_or_dimension_or_distance_is_refused(tmp_path: Path) -> None:
    made = tmp_path / "made"
    with IndexDir(made) as index:  # as cvtstream index claims a Scan Context index
        index.claim({"descriptor": {"model": "scancontext", "dim": 1200}, "projection": {}})
    out = tmp_path / "idx"
    import_descriptors(_table(), out, model="mine")
    with pytest.raises(ConfigError, match=r"holds descriptors of model 'mine' \(imported\), "
                       "not 'theirs'"):  # fmt: skip
        import_descriptors(_table(), out, model="theirs")
    with pytest.raises(ConfigError, match=r"descriptor\.dim: index has 4, this run 5"):
        import_descriptors(_table(dim=5), out, model="mine")
    with pytest.raises(ConfigError, match=r'descriptor\.distance: index has "l2", this run "cos'):
        import_descriptors(_table(), out, model="mine", distance="cosine")
    with pytest.raises(ConfigError, match=r"model 'scancontext' \(made by cvtstream index\)"):
        import_descriptors(_table(), made, model="mine")
    with pytest.raises(ConfigError, match="a model cvtstream runs itself"):
        import_descriptors(_table(), tmp_path / "other", model="cvtnet")
    assert [s.session for s in load_sessions(out)] == ["a"]


def test_missing_columns_are_named(tmp_path: Path) -> None:
    _refused(tmp_path, _table().drop(["x", "descriptor"]), r"missing column\(s\) x, descriptor")
    partial = _table(qx=np.zeros(6), qy=np.zeros(6))
    _refused(tmp_path, partial, r"missing column\(s\) qz, qw: a quaternion needs all of")
    _refused(tmp_path, _table(log=["/l.mcap"] * 6), "log and topic come together")
    _refused(tmp_path, _table().slice(0, 0), "no rows")


def test_descriptors_of_varying_length_are_refused(tmp_path: Path) -> None:
    rows = np.random.default_rng(0).normal(size=(6, 4)).tolist()
    rows[2] = rows[2][:3]
    _refused(tmp_path, _with(_table(), "descriptor", pa.array(rows)),
             r"descriptors of varying length \(3 to 4 values; not 4 in 1 row\(s\), the first at "
             r"row 2 \(session a, seq 2\)\)")  # fmt: skip


def test_non_finite_values_are_refused(tmp_path: Path) -> None:
    rows = np.ones((6, 4))
    rows[4, 1] = np.nan
    _refused(tmp_path, _with(_table(), "descriptor", pa.array(rows.tolist())),
             r"non-finite descriptor values in 1 row\(s\), the first at row 4")  # fmt: skip
    x = np.arange(6, dtype=np.float64)
    x[1] = np.inf
    _refused(tmp_path, _with(_table(), "x", pa.array(x)), "x y z: non-finite values in")
    _refused(tmp_path, _with(_table(), "descriptor", pa.array(np.full((6, 2), 1e39).tolist())),
             "descriptor values beyond float32")  # fmt: skip


def test_duplicate_session_seq_is_refused(tmp_path: Path) -> None:
    seq = pa.array([0, 1, 2, 1, 4, 5], pa.int64())
    _refused(tmp_path, _with(_table(), "seq", seq),
             r"duplicate \(session, seq\): 1 row\(s\), the first at row 3 "
             r"\(session a, seq 1\)")  # fmt: skip
    # The same seq in two sessions is two scans.
    both = pa.concat_tables([_table("a"), _table("b")])
    assert import_descriptors(both, tmp_path / "ok", model="mine").sessions == {"a": 6, "b": 6}


def test_other_bad_tables_are_refused_in_one_line(tmp_path: Path) -> None:
    _refused(tmp_path, _with(_table(), "descriptor", pa.array([[1, 2]] * 6)),
             r"column descriptor is list<\w+: int64>, not a list of floats")  # fmt: skip
    _refused(tmp_path, _with(_table(), "descriptor", pa.array([[1.0, 2.0]] * 5 + [None])),
             r"column descriptor is null in 1 row\(s\), the first at row 5")  # fmt: skip
    _refused(tmp_path, _with(_table(), "seq", pa.array([0.5] * 6)), "column seq is double, not")
    slash = _with(_table(), "session", pa.array(["a/b"] * 6))
    _refused(tmp_path, slash, "cannot name a partition folder")
    y = pa.array([0.0, None, 0.0, 0.0, 0.0, 0.0])
    _refused(tmp_path, _with(_table(), "y", y), "x y z: some null and some not in 1 row")
    quaternion = {c: np.zeros(6) for c in ("qx", "qy", "qz", "qw")}
    _refused(tmp_path, _table(**quaternion), "qx qy qz qw: a zero quaternion in 6 row")
    zero = _with(_table(), "descriptor", pa.array([[0.0, 0.0]] * 6))
    _refused(tmp_path, zero, "a descriptor of all zeros", distance="cosine")
    path = tmp_path / "not.parquet"
    path.write_text("hello")
    with pytest.raises(SourceError, match=f"{path}: not a readable Parquet table"):
        import_descriptors(path, tmp_path / "idx", model="mine")
    with pytest.raises(SourceError, match=r"missing\.parquet: no such file"):
        import_descriptors(tmp_path / "missing.parquet", tmp_path / "idx", model="mine")


def test_logs_quaternions_and_pandas_tables_are_kept(tmp_path: Path) -> None:
    pd = pytest.importorskip("pandas")
    frame = pd.DataFrame({
        "session": ["a"] * 3, "seq": [0, 1, 2], "stamp_ns": [10, 20, 30],
        "x": [0.0, 1.0, None], "y": [0.0, 0.0, None], "z": [0.0, 0.0, None],
        "qx": [0.0] * 3, "qy": [0.0] * 3, "qz": [0.0] * 3, "qw": [2.0, 1.0, 1.0],
        "log": ["/d.mcap"] * 3, "topic": ["/points"] * 3, "note": ["x"] * 3,
        "descriptor": [np.ones(3) * i for i in (1.0, 2.0, 3.0)],
    })  # fmt: skip
    result = import_descriptors(pa.Table.from_pandas(frame), tmp_path / "idx", model="mine")
    assert result.ignored_columns == ["note"]
    (part,) = IndexDir(tmp_path / "idx").sessions()["a"]
    rows = pq.read_table(part)
    assert rows.column("log_time_ns").to_pylist() == [10, 20, 30]  # the stamps, by default
    assert rows.column("x").to_pylist() == [0.0, 1.0, None]  # NaN in pandas: no pose
    assert rows.column("qw").to_pylist() == [2.0, 1.0, 1.0]
    record = imported(part)
    assert record is not None and record["logs"] and record["orientation"]
