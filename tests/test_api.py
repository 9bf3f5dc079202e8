"""The Python query API on the real KITTI revisit: frame 4501 of session B finds frame 52."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import cvtstream
from cvtstream import Index, read_scans
from cvtstream.errors import ConfigError, InvalidArgumentError, SourceError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from tests.conftest import copy_index, shared_path

A, B = "kitti00_sessionA_first_pass", "kitti00_sessionB_revisit"
FRAME_52 = 3  # session A holds frames 0, 5, 15, 52, ...: frame 52 is its fourth scan


@pytest.fixture(scope="module")
def kitti(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Session A indexed with Scan Context (B is added by the API)."""
    out = tmp_path_factory.mktemp("api") / "idx"
    log = shared_path("data", "real", f"{A}.mcap")
    assert index_logs([log], out, IndexSpec(descriptor="scancontext")).exit_code == 0
    return out


def test_the_readme_example_finds_frame_52(kitti: Path) -> None:
    index = Index.open(kitti)
    assert index.sessions == [A] and cvtstream.Index is Index
    (scan,) = read_scans(shared_path("data", "real", f"{B}.mcap"))
    hits = index.search(scan, top_k=3)
    assert hits.num_rows == 3 and hits.column("rank").to_pylist() == [0, 1, 2]
    top = hits.to_pylist()[0]
    assert (top["session"], top["topic"], top["seq"]) == (A, "/velodyne_points", FRAME_52)
    assert top["query"] == 0 and top["distance"] >= 0 and math.isfinite(top["yaw_deg"])
    assert top["x"] is not None and top["qw"] is not None  # frame 52's pose, from the table
    assert hits.column("distance").to_pylist() == sorted(hits.column("distance").to_pylist())
    # The same scan as a bare point cloud is the same query.
    again = index.search(scan.points, top_k=3)
    assert again.equals(hits)


def test_descriptors_search_as_rows_and_table_reads_columns(kitti: Path) -> None:
    index = Index.open(kitti)
    table = index.table(columns=["session", "seq", "descriptor"])
    assert table.column_names == ["session", "seq", "descriptor"] and table.num_rows == 10
    own = np.asarray(table.column("descriptor").to_pylist()[FRAME_52], dtype=np.float32)
    hits = index.search(own, top_k=1)
    assert hits.column("seq").to_pylist() == [FRAME_52]
    # Scan Context's own distance, by its column shifts: its own image at no shift
    assert hits.column("distance").to_pylist()[0] == pytest.approx(0.0, abs=1e-6)
    assert hits.column("yaw_deg").to_pylist() == [0.0]


def test_add_indexes_new_logs_once_with_the_index_s_own_model(kitti: Path, tmp_path: Path) -> None:
    index = Index.open(copy_index(kitti, tmp_path / "idx"))
    revisit = shared_path("data", "real", f"{B}.mcap")
    first = index.add([revisit])
    assert first.exit_code == 0 and first.indexed == 1
    assert index.add([revisit]).already_done == 1  # exactly once
    assert index.sessions == [A, B]
    (row,) = index.search(next(iter(read_scans(revisit))), top_k=1, exclude=[B]).to_pylist()
    assert (row["session"], row["seq"]) == (A, FRAME_52)
    mine = index.search(next(iter(read_scans(revisit))), top_k=1, sessions=[B]).to_pylist()
    assert mine[0]["session"] == B and mine[0]["distance"] == pytest.approx(0.0, abs=1e-6)


def test_bad_queries_and_folders_are_clear_errors(kitti: Path, tmp_path: Path) -> None:
    index = Index.open(kitti)
    with pytest.raises(SourceError, match="not a descriptor index"):
        Index.open(tmp_path)
    with pytest.raises(InvalidArgumentError, match="dimension 700 given"):
        index.search(np.ones((1, 700)))
    with pytest.raises(ConfigError, match="no session x"):
        index.search(np.ones(1200, dtype=np.float32), sessions=["x"])
    with pytest.raises(ConfigError, match="no session left"):
        index.search(np.ones(1200, dtype=np.float32), exclude=["*"])
    with pytest.raises(InvalidArgumentError, match="k must be a positive integer"):
        index.search(np.ones(1200, dtype=np.float32), top_k=0)
    every = index.search(np.ones(1200, dtype=np.float32), top_k=20)  # more than the 10 rows
    assert isinstance(every, pa.Table) and every.num_rows == 10


def test_a_cvtnet_index_embeds_point_queries_with_its_own_model(
    cvtnet_index: Path, small_fleet: Path, tmp_path: Path
) -> None:
    # searching writes the search index beside the table
    index = Index.open(copy_index(cvtnet_index, tmp_path / "idx"))
    scans = list(read_scans(small_fleet / "01-reverse.mcap"))[:3]
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):  # as the index was made
        hits = index.search(scans, top_k=1, sessions=["01-reverse"])
    assert hits.column("seq").to_pylist() == [s.seq for s in scans]  # each finds itself
    assert max(hits.column("distance").to_pylist()) < 1e-6
    assert [abs(v) for v in hits.column("yaw_deg").to_pylist()] == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("page", "heading"), [("README.md", "## Python"), ("docs/python.md", "## Searching an index")]
)
def test_the_documented_api_examples_run_as_written(
    cvtnet_index: Path,
    small_fleet: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    page: str,
    heading: str,
) -> None:
    import re
    import shutil

    text = (Path(__file__).resolve().parents[1] / page).read_text()
    section = text.split(f"\n{heading}\n", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S)
    assert code is not None
    copy_index(cvtnet_index, tmp_path / "index" / "cvtnet")
    shutil.copytree(small_fleet, tmp_path / "fleet")
    shutil.copy(small_fleet / "02-lane.mcap", tmp_path / "fleet" / "05-new.mcap")
    monkeypatch.chdir(tmp_path)
    scope: dict[str, object] = {}
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        exec(compile(code.group(1), page, "exec"), scope)
    hits = scope["hits"]
    assert isinstance(hits, pa.Table) and hits.num_rows == 5
    assert "01-reverse" not in hits.column("session").to_pylist()
    if page == "docs/python.md":
        assert "05-new" in scope["index"].sessions  # type: ignore[attr-defined]


def _descriptor_table(session: str, vectors: np.ndarray) -> pa.Table:
    n = len(vectors)
    return pa.table({
        "session": [session] * n, "seq": np.arange(n), "stamp_ns": np.arange(n) * 10**8,
        "x": np.arange(n, dtype=float), "y": np.zeros(n), "z": np.zeros(n),
        "descriptor": pa.FixedSizeListArray.from_arrays(
            pa.array(vectors.astype(np.float32).reshape(-1)), vectors.shape[1]),
    })  # fmt: skip


def test_create_and_add_descriptors_make_an_index_that_searches_by_cosine(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    db = rng.normal(size=(30, 8))
    index = Index.create(tmp_path / "mine")
    added = index.add_descriptors(_descriptor_table("db", db), model="ours", distance="cosine")
    assert added.sessions == {"db": 30} and added.distance == "cosine"
    opened = Index.open(tmp_path / "mine")
    assert opened.sessions == ["db"] and opened.identity["descriptor"]["model"] == "ours"
    # A query scaled up is the same direction: cosine finds its row at distance 0.
    query = 7.5 * db[[4, 11]]
    hits = opened.search(query, top_k=3)
    top = hits.filter(pa.compute.equal(hits.column("rank"), 0))
    assert top.column("seq").to_pylist() == [4, 11]
    np.testing.assert_allclose(top.column("distance").to_numpy(), 0, atol=1e-5)
    unit = db / np.linalg.norm(db, axis=1, keepdims=True)
    q = unit[4]
    expected = np.argsort(-(unit @ q), kind="stable")[:3]
    assert hits.filter(pa.compute.equal(hits.column("query"), 0)).column("seq").to_pylist() == (
        expected.tolist()
    )
    assert hits.column("yaw_deg").null_count == hits.num_rows
    with pytest.raises(InvalidArgumentError, match="all zeros"):
        opened.search(np.zeros(8), top_k=1)


def test_an_imported_index_refuses_to_embed_scans_and_another_model(tmp_path: Path) -> None:
    index = Index.create(tmp_path / "mine")
    index.add_descriptors(_descriptor_table("db", np.eye(4)), model="ours")
    (scan,) = read_scans(shared_path("data", "real", f"{B}.mcap"))
    with pytest.raises(ConfigError, match=r"imported from outside .* cannot embed scans"):
        index.search(scan, top_k=1)
    with pytest.raises(InvalidArgumentError, match=r"dimension 3 given; .* holds 4"):
        index.search(scan.points[:5, :3], top_k=1)  # an array: descriptors, here of the wrong size
    with pytest.raises(ConfigError, match="imported from outside"):
        index.add([tmp_path / "drive.mcap"])
    with pytest.raises(ConfigError, match=r"holds descriptors of model 'ours' \(imported\)"):
        index.add_descriptors(_descriptor_table("db", np.eye(4)), model="theirs")
    (tmp_path / "file").write_text("")
    with pytest.raises(SourceError, match="not a folder"):
        Index.create(tmp_path / "file")


def test_an_index_s_repr_says_which_and_how_big_without_reading_the_table(
    kitti: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pyarrow.dataset

    def no_table(*_: object, **__: object) -> None:
        raise AssertionError("repr read the table")

    monkeypatch.setattr(pyarrow.dataset, "dataset", no_table)
    assert repr(Index.open(kitti)) == (
        f"Index({str(kitti)!r}, model='scancontext', dim=1200, sessions=1, scans=10)"
    )
    assert repr(Index.create(tmp_path / "new")) == (
        f"Index({str(tmp_path / 'new')!r}, model='no model yet', sessions=0, scans=0)"
    )
