"""Matching: batched FAISS search gives the per-query path's very matches, loop closure keeps
its window, all-others is the merge of every database, globs and usage errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.retrieval import (
    IvfPqSettings,
    load_sessions,
    loop_limits,
    read_matches,
    search,
    write_matches,
)
from cvtstream.testing.per_query_search import per_query_search
from tests import scancontext_reference as ref
from tests.conftest import copy_index, shared_path

CONTEXT = IndexSpec(descriptor="scancontext")


MATCH_KEYS = ["query_session", "query_seq", "db_session", "db_seq", "rank", "distance"]


def _same_matches(batched: pa.Table, reference: pa.Table) -> None:
    """The same rows in the same order, distances bit for bit."""
    assert batched.num_rows == reference.num_rows > 0
    for column in MATCH_KEYS:
        assert batched.column(column).to_pylist() == reference.column(column).to_pylist(), column


CASES = [
    {"queries": ["01-reverse", "02-lane"], "db": ["00-base", "02-lane"], "top_k": 20},
    {"queries": ["00-base", "02-lane"], "loop": True, "top_k": 5, "exclude_frames": 3},
    {"queries": ["01-reverse"], "loop": True, "top_k": 4, "exclude_frames": None,
     "exclude_seconds": 0.75},
    {"queries": ["00-base"], "loop": True, "top_k": 3, "exclude_frames": 2, "exclude_seconds": 1.0},
]  # fmt: skip
CASE_IDS = ["cross", "loop-frames", "loop-seconds", "loop-both"]


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_scan_context_ranks_its_ring_key_candidates_as_the_paper_defines(
    case: dict[str, object], context_index: Path, tmp_path: Path
) -> None:
    """Each query's matches: its 10 nearest ring keys in reach, scored by eq. (6) of the paper
    and sorted, the best shift its yaw (tests/scancontext_reference.py, query by query)."""
    index = copy_index(context_index, tmp_path / "idx")
    k = int(case["top_k"])  # type: ignore[call-overload]
    found = search(index, method="exact", **case)  # type: ignore[arg-type]
    sessions = {s.session: s for s in load_sessions(index)}
    images = {n: s.descriptors.reshape(-1, 20, 60) for n, s in sessions.items()}
    for qname, m in found.items():
        table = m.table.to_pylist()
        q = sessions[qname]
        dbs = [qname] if case.get("loop") else [d for d in case["db"] if d != qname]  # type: ignore[attr-defined]
        for dname in dbs:
            d = sessions[dname]
            for i in range(len(q)):
                reach = len(d)
                if case.get("loop"):
                    reach = int(loop_limits(q.stamp_ns, case.get("exclude_frames"),  # type: ignore[arg-type]
                                            case.get("exclude_seconds"))[i])  # type: ignore[arg-type]  # fmt: skip
                got = [r for r in table if r["query_seq"] == q.seq[i] and r["db_session"] == dname]
                if reach == 0:
                    assert not got
                    continue
                keys = np.stack([ref.ring_key(x) for x in images[dname][:reach]])
                gaps = ((keys - ref.ring_key(images[qname][i])) ** 2).sum(axis=1)
                cands = np.argsort(gaps, kind="stable")[:10]
                scored = sorted((*ref.shift_distance(images[qname][i], images[dname][c]), int(c))
                                for c in cands)  # fmt: skip
                want = scored[: min(k, 10)]
                assert [r["rank"] for r in got] == list(range(len(want)))
                assert [r["db_seq"] for r in got] == [int(d.seq[c]) for _, _, c in want]
                for r, (dist, n, _) in zip(got, want, strict=True):
                    assert r["distance"] == pytest.approx(dist, abs=1e-5)
                    assert r["yaw_deg"] == pytest.approx(ref.yaw_of_shift(n))
        assert m.metadata["search"]["rerank"]["candidates"] == 10


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_exact_search_gives_the_per_query_path_s_very_matches(
    case: dict[str, object], cvtnet_index: Path, tmp_path: Path
) -> None:
    index = copy_index(cvtnet_index, tmp_path / "idx")
    reference = per_query_search(index, **case)  # type: ignore[arg-type]
    batched = search(index, method="exact", yaw_top=1000, **case)  # type: ignore[arg-type]
    assert set(batched) == set(reference)
    for name, table in reference.items():
        _same_matches(batched[name].table, table)
        yaw_new = np.array(batched[name].table.column("yaw_deg").to_pylist(), dtype=float)
        yaw_old = np.array(table.column("yaw_deg").to_pylist(), dtype=float)
        np.testing.assert_array_equal(yaw_new, yaw_old)  # float32 FFT, same column shift


def test_all_others_is_the_merge_of_every_database_searched_alone(
    cvtnet_index: Path, tmp_path: Path
) -> None:
    index = copy_index(cvtnet_index, tmp_path / "idx")
    top = 6
    together = search(index, queries=["01-reverse"], against="all-others", top_k=top,
                      method="exact")  # fmt: skip
    alone = search(index, queries=["01-reverse"], db=["00-base", "02-lane"], top_k=top,
                   method="exact")  # fmt: skip
    rows = alone["01-reverse"].table.to_pylist()
    merged = []
    for seq in sorted({r["query_seq"] for r in rows}):
        mine = sorted((r for r in rows if r["query_seq"] == seq),
                      key=lambda r: (r["distance"], r["db_session"], r["db_seq"]))  # fmt: skip
        merged += [(seq, r["db_session"], r["db_seq"], r["distance"]) for r in mine[:top]]
    got = together["01-reverse"].table
    assert set(got.column("db_session").to_pylist()) == {"00-base", "02-lane"}
    ranked = list(
        zip(
            *(got.column(c).to_pylist() for c in ("query_seq", "db_session", "db_seq", "distance")),
            strict=True,
        )
    )
    assert sorted(ranked) == sorted(merged)
    assert together["01-reverse"].metadata["mode"] == "all-others"


def test_globs_name_sessions_and_a_session_is_never_its_own_database(
    context_index: Path, tmp_path: Path
) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    found = search(index, queries=["0*"], db=["0*"], top_k=2)
    assert set(found) == {"00-base", "01-reverse", "02-lane"}
    for name, m in found.items():
        assert name not in m.table.column("db_session").to_pylist()
        assert m.metadata["db_sessions"] == [s for s in found if s != name]
    with pytest.raises(
        ConfigError, match=r"no session x\* \(sessions: 00-base, 01-reverse, 02-lane\)"
    ):
        search(index, queries=["x*"], db=["00-base"])
    with pytest.raises(ConfigError, match="has no database session but itself"):
        search(index, queries=["00-base"], db=["00-base"])


def test_exact_matches_are_the_brute_force_nearest(cvtnet_index: Path, tmp_path: Path) -> None:
    index = copy_index(cvtnet_index, tmp_path / "idx")
    found = search(index, queries=["01-reverse"], db=["00-base"], top_k=5, method="exact")
    table = found["01-reverse"].table
    base, rev = load_sessions(index, ["00-base", "01-reverse"])
    d2 = ((rev.descriptors[:, None, :] - base.descriptors[None]) ** 2).sum(axis=2)
    expected = np.argsort(d2, axis=1, kind="stable")[:, :5]
    got = table.column("db_seq").to_numpy().reshape(len(rev), 5)
    np.testing.assert_array_equal(got, base.seq[expected])
    np.testing.assert_allclose(
        table.column("distance").to_numpy().reshape(len(rev), 5),
        np.take_along_axis(d2, expected, axis=1),
        rtol=1e-4,
    )
    assert table.column("rank").to_pylist()[:5] == [0, 1, 2, 3, 4]
    geo = table.column("geo_distance_m").to_numpy()
    assert np.isfinite(geo).all()
    np.testing.assert_array_equal(table.column("is_true").to_numpy(), geo <= 15.0)
    assert found["01-reverse"].metadata["search"]["recall_vs_exact"] is None


def test_loop_closure_only_looks_at_scans_older_than_the_window(
    context_index: Path, tmp_path: Path
) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    found = search(index, queries=["00-base"], loop=True, top_k=3, exclude_frames=10)
    table = found["00-base"].table
    assert set(table.column("db_session").to_pylist()) == {"00-base"}
    q = table.column("query_seq").to_numpy()
    d = table.column("db_seq").to_numpy()
    # As the KITTI protocol: query i searches frames 0 .. i - window - 1.
    assert (d <= q - 11).all() and q.min() == 11
    by_seconds = search(index, queries=["00-base"], loop=True, top_k=3, exclude_frames=None,
                        exclude_seconds=2.0)["00-base"].table  # fmt: skip
    qs = by_seconds.column("query_stamp_ns").to_numpy()
    ds = by_seconds.column("db_stamp_ns").to_numpy()
    assert (ds < qs - 2_000_000_000).all()


@pytest.mark.parametrize("against", ["each", "all-others"])
def test_the_compressed_index_reports_its_recall_against_exact(
    context_index: Path, tmp_path: Path, against: str
) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    found = search(index, queries=["02-lane"], db=["00-base", "01-reverse"], against=against,
                   top_k=5, method="ivfpq")  # fmt: skip
    meta = found["02-lane"].metadata["search"]
    assert meta["method"] == "ivfpq" and meta["factory"].startswith("IVF")
    assert 0.8 <= meta["recall_vs_exact"] <= 1.0 and 0.8 <= meta["recall_at_1_vs_exact"] <= 1.0
    assert meta["recall_sample"] == 30 * (2 if against == "each" else 1)  # per database searched


@pytest.mark.parametrize(("fixture", "given", "used"), [
    ("cvtnet_index", {}, (8, 400)),  # descriptors: many codes re-ranked
    ("context_index", {}, (32, 100)),  # Scan Context's 20-d ring keys: more cells instead
    ("context_index", {"nprobe": 4, "candidates": 50}, (4, 50)),
])  # fmt: skip
def test_the_compressed_index_searches_with_its_keys_own_defaults(
    request: pytest.FixtureRequest, tmp_path: Path, fixture: str, given: dict[str, int],
    used: tuple[int, int],
) -> None:  # fmt: skip
    index = copy_index(request.getfixturevalue(fixture), tmp_path / "idx")
    found = search(index, queries=["02-lane"], db=["00-base"], top_k=5, method="ivfpq",
                   ivfpq=IvfPqSettings(**given))  # fmt: skip
    meta = found["02-lane"].metadata["search"]
    assert (meta["nprobe"], meta["candidates"]) == used


def test_matches_round_trip_through_parquet(cvtnet_index: Path, tmp_path: Path) -> None:
    index = copy_index(cvtnet_index, tmp_path / "idx")
    found = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], top_k=4, yaw_top=2)
    write_matches(tmp_path / "m", found, {"index": {"path": str(index)}})
    table = read_matches(tmp_path / "m")
    assert table.num_rows == 2 * 30 * 4
    assert sorted(set(table.column("query_session").to_pylist())) == ["01-reverse", "02-lane"]
    ranks = np.array(table.column("rank").to_pylist())
    yaw = table.column("yaw_deg").to_pylist()
    assert all(y is not None for y, r in zip(yaw, ranks, strict=True) if r < 2)  # yaw_top ranks
    assert all(y is None for y, r in zip(yaw, ranks, strict=True) if r >= 2)


def test_usage_errors_are_config_errors(context_index: Path, tmp_path: Path) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    with pytest.raises(ConfigError, match="needs --db"):
        search(index, queries=["00-base"])
    with pytest.raises(ConfigError, match="no session nope"):
        search(index, queries=["nope"], db=["00-base"])
    with pytest.raises(ConfigError, match="top_k"):
        search(index, queries=["00-base"], db=["02-lane"], top_k=0)
    with pytest.raises(ConfigError, match="cannot be combined"):
        search(index, queries=["00-base"], loop=True, against="all-others")
    with pytest.raises(ConfigError, match=r"would hold 0\.0 GiB .* over the exact limit"):
        from cvtstream.retrieval import MatchSettings, prepare

        prepare(index, MatchSettings(queries=["00-base"], against="all-others",
                                     method="exact", exact_limit_gb=1e-6))  # fmt: skip


def test_kitti_frame_4501_finds_frame_52_and_the_08_reverse_pair_matches(tmp_path: Path) -> None:
    real = shared_path("data", "real")
    out = tmp_path / "kitti"
    names = ["kitti00_sessionA_first_pass", "kitti00_sessionB_revisit", "kitti08_sessionA",
             "kitti08_sessionB_reverse_revisit"]  # fmt: skip
    logs = [real / f"{n}.mcap" for n in names]
    assert index_logs(logs, out, CONTEXT).exit_code == 0
    found = search(out, queries=["kitti00_sessionB_revisit"], db=["kitti00_sessionA_first_pass"],
                   top_k=1)["kitti00_sessionB_revisit"].table.to_pylist()  # fmt: skip
    (top,) = found
    assert top["db_seq"] == 3  # session A's fourth scan is KITTI 00 frame 52
    assert top["is_true"] and top["geo_distance_m"] == pytest.approx(3.0, abs=0.2)
    pair = search(out, queries=["kitti08_sessionB_reverse_revisit"], db=["kitti08_sessionA"],
                  top_k=1)["kitti08_sessionB_reverse_revisit"].table  # fmt: skip
    top1 = pair.filter(pc.equal(pair.column("rank"), 0))
    assert top1.num_rows >= 1 and all(top1.column("is_true").to_pylist())
    assert math.isfinite(top1.column("distance").to_pylist()[0])


def test_scan_context_ar1_per_pair_is_the_paper_definition_s(
    context_index: Path, tmp_path: Path
) -> None:
    """Every (query, database) pair of the simulated fleet: the report's AR@1 is what the
    paper-defined retrieval (10 ring-key candidates, eq. (6)) gives query by query."""
    from cvtstream.evaluation.ground_truth import SpatialIndex
    from cvtstream.evaluation.report import build_report

    index = copy_index(context_index, tmp_path / "idx")
    names = ["00-base", "01-reverse", "02-lane"]
    write_matches(tmp_path / "m", search(index, queries=names, db=names, top_k=10), {})
    report = build_report(index, tmp_path / "m", radius=15.0)
    sessions = {s.session: s for s in load_sessions(index)}
    assert len(report.pairs) == 6
    for pair in report.pairs:
        q, d = sessions[pair.query], sessions[pair.db]
        database = list(d.descriptors.reshape(-1, 20, 60))
        has = SpatialIndex(d.position).any_within(q.position, 15.0)
        hits = []
        for i in np.flatnonzero(has):
            row, _, _ = ref.retrieve(q.descriptors[i].reshape(20, 60), database)
            hits.append(np.linalg.norm(d.position[row] - q.position[i]) <= 15.0)
        assert pair.ar1 == pytest.approx(float(np.mean(hits))), (pair.query, pair.db)
