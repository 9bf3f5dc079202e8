"""match --verify on the small simulated fleet: each query's best candidates registered against
their scans read back from the logs, the matches v2 columns filled, verified relative poses
near the simulated ground truth, a moved log reported per candidate without stopping the run,
and the same answer from one process, a pool of two and a Ray cluster."""

from __future__ import annotations

import importlib.metadata
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import EngineSettings, MatchEvents, MatchStage, index_logs, match_index
from cvtstream.pipeline.match import MatchResult
from cvtstream.retrieval import read_matches
from cvtstream.retrieval.matches import upgrade
from cvtstream.sources.scans import read_scans
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import PartWriter, part_metadata
from cvtstream.store.schema import table_schema
from cvtstream.verification import VerifySettings
from cvtstream.verification.registration import yaw_transform
from cvtstream.verification.verify import ScanBook, Verifier, candidates, pose_error, verify_table
from tests.conftest import copy_index

V1_COLUMNS = ["query_session", "query_seq", "query_stamp_ns", "db_session", "db_seq",
              "db_stamp_ns", "rank", "distance", "yaw_deg", "geo_distance_m",
              "is_true"]  # fmt: skip
V2_COLUMNS = ["verify_status", "verify_reason", "verified", "converged", "iterations",
              "fitness", "inlier_ratio", "rel_x", "rel_y", "rel_z", "rel_qx", "rel_qy",
              "rel_qz", "rel_qw", "pose_error_m", "pose_error_deg"]  # fmt: skip
REL = ["rel_x", "rel_y", "rel_z", "rel_qx", "rel_qy", "rel_qz", "rel_qw"]
ORDER = [("query_session", "ascending"), ("query_seq", "ascending"), ("rank", "ascending")]
STATUSES = {"verified", "rejected", "unverifiable"}
SETTINGS = VerifySettings()


def _trimmed_index(index: Path, dst: Path, session: str, keep: int) -> Path:
    """A copy of ``index`` whose ``session`` keeps only its first ``keep`` scans."""
    copy_index(index, dst)
    (part,) = IndexDir(dst).sessions()[session]
    table = read_session([part]).sort_by("seq").slice(0, keep)
    with PartWriter(part, table.schema, part_metadata(part)) as writer:
        writer.write(table)
    return dst


def _rows(out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = read_matches(out).sort_by(ORDER).to_pylist()
    return rows


def _null(value: object) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


@dataclass(frozen=True)
class Run:
    index: Path
    out: Path
    result: MatchResult
    rows: list[dict[str, Any]]
    heard: list[int]


@pytest.fixture(scope="module")
def verified(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> Run:
    """01-reverse and 02-lane matched against 00-base and verified (default settings)."""
    tmp = tmp_path_factory.mktemp("verified")
    index = copy_index(context_index, tmp / "idx")
    heard: list[int] = []
    stage = MatchStage(queries=["01-reverse", "02-lane"], db=["00-base"], out=tmp / "m",
                       verify=SETTINGS)  # fmt: skip
    result = match_index(index, stage, MatchEvents(verified=heard.append))
    return Run(index, tmp / "m", result, _rows(tmp / "m"), heard)


def test_rank_0_rows_have_a_status_and_rows_past_top_have_no_verification_columns(
    verified: Run,
) -> None:
    # Scan Context ranks its 10 ring-key candidates: 10 rows a query, not top_k's 20
    assert verified.result.searched == 2 and len(verified.rows) == 2 * 30 * 10
    for row in verified.rows:
        if row["rank"] == 0:
            assert row["verify_status"] in STATUSES, row
        else:
            assert all(row[c] is None for c in V2_COLUMNS), row


def test_every_candidate_is_heard_once_by_on_verified(verified: Run) -> None:
    assert sum(verified.heard) == 2 * 30  # one candidate per query scan at top 1


def test_every_verified_row_passed_the_thresholds_with_a_unit_quaternion_and_a_pose_error(
    verified: Run,
) -> None:
    rows = [r for r in verified.rows if r["verify_status"] == "verified"]
    by_session = {s: sum(r["query_session"] == s for r in rows) for s in ("01-reverse", "02-lane")}
    assert by_session["02-lane"] == 30 and by_session["01-reverse"] >= 10, by_session
    for r in rows:
        assert r["verified"] is True and r["converged"] is True and r["verify_reason"] is None
        assert r["iterations"] >= 1
        assert r["inlier_ratio"] >= SETTINGS.min_inlier_ratio
        assert r["fitness"] <= SETTINGS.max_fitness_m
        rel = np.array([r[c] for c in REL], dtype=np.float64)
        assert np.isfinite(rel).all()
        assert np.linalg.norm(rel[3:]) == pytest.approx(1.0, abs=1e-6)
        # max_offset_m bounds the mid-sweep pose; moved to the stamps it shifts by up to a sweep
        assert np.linalg.norm(rel[:3]) <= SETTINGS.max_offset_m + 1.0
        # the simulated poses are ground truth: every verified row has an error against them
        assert math.isfinite(r["pose_error_m"]) and math.isfinite(r["pose_error_deg"])


def test_verified_true_matches_have_a_median_error_under_20_cm_and_no_false_match_verifies(
    verified: Run,
) -> None:
    rows = [r for r in verified.rows if r["verify_status"] == "verified"]
    assert rows and not [r for r in rows if r["is_true"] is False]
    errors = [r["pose_error_m"] for r in rows if r["is_true"]]
    assert float(np.median(errors)) <= 0.2
    # rank-0 false matches are there to be turned down, and they are
    false = [r for r in verified.rows if r["rank"] == 0 and r["is_true"] is False]
    assert false and all(r["verify_status"] == "rejected" for r in false)


def test_every_verified_relative_pose_is_within_2_degrees_of_the_truth(verified: Run) -> None:
    # 01-reverse seq 0 against 00-base seq 19 once verified tilted 12 deg in pitch (GICP
    # trading pitch for fit in a street canyon): the up-axis bound turns it down
    rows = [r for r in verified.rows if r["verify_status"] == "verified"]
    worst = max(rows, key=lambda r: r["pose_error_deg"])
    assert worst["pose_error_deg"] <= 2.0, worst


def test_rejected_rows_say_why_and_keep_what_registration_found(verified: Run) -> None:
    rows = [r for r in verified.rows if r["verify_status"] == "rejected"]
    assert rows
    for r in rows:
        assert r["verified"] is False and r["verify_reason"], r
        assert r["converged"] is not None and r["iterations"] is not None
        assert all(r[c] is not None for c in REL)


def test_the_part_metadata_records_the_verify_settings_and_the_small_gicp_version(
    verified: Run,
) -> None:
    for query in ("01-reverse", "02-lane"):
        path = verified.out / "matches" / query / "part-0.parquet"
        meta = part_metadata(path)
        assert meta["schema"] == {"table": "matches", "version": 2}
        recorded = meta["verify"]
        assert recorded["library"] == "small_gicp"
        assert recorded["library_version"] == importlib.metadata.version("small_gicp")
        for name, value in SETTINGS.model_dump(mode="json", exclude={"logs"}).items():
            assert recorded[name] == value, name
        assert "logs" not in recorded  # where the logs were read from is no setting of the result
        schema = read_matches(verified.out).schema
        assert schema.names == table_schema("matches").names == V1_COLUMNS + V2_COLUMNS


def test_verify_table_turns_too_few_points_into_rejected_candidates(verified: Run) -> None:
    table = read_matches(verified.out)
    lane = upgrade(table.filter(pc.equal(table["query_session"], "02-lane")).select(V1_COLUMNS))
    lane = lane.filter(pc.less(lane["rank"], 1)).slice(0, 4)
    tiny = VerifySettings(max_range_m=0.5)  # nothing that close: no points left to register
    done = verify_table(lane, ScanBook(verified.index), tiny).to_pylist()
    assert len(done) == 4
    for r in done:
        assert r["verify_status"] == "rejected" and r["verified"] is False
        assert r["verify_reason"].startswith("registration failed: too few points")


def test_weighing_the_start_turned_verifies_reverse_revisits_whose_yaw_came_out_forward(
    verified: Run,
) -> None:
    table = read_matches(verified.out).sort_by(ORDER)
    forward = [
        i for i, r in enumerate(table.to_pylist())
        if r["query_session"] == "01-reverse" and r["rank"] == 0 and abs(r["yaw_deg"]) < 5
        and r["verify_status"] == "verified"
    ][:3]  # fmt: skip
    assert len(forward) == 3  # Scan Context gave these reverse revisits a forward yaw
    bare = upgrade(table.take(pa.array(forward)).select(V1_COLUMNS))
    book = ScanBook(verified.index)
    without = verify_table(bare, book, VerifySettings(flip=False)).to_pylist()
    assert [r["verify_status"] for r in without] == ["rejected"] * 3
    again = verify_table(bare, book, SETTINGS).to_pylist()
    assert [r["verify_status"] for r in again] == ["verified"] * 3
    for r in again:
        assert r["pose_error_m"] <= 0.5


def test_candidates_are_the_rows_ranked_below_top(verified: Run) -> None:
    table = read_matches(verified.out).slice(0, 60)
    ranks = table.column("rank").to_numpy()
    for top in (1, 2, 5):
        picked = candidates(table, VerifySettings(top=top))
        assert picked.tolist() == np.flatnonzero(ranks < top).tolist()


def test_the_scan_book_locates_scans_and_poses_as_the_log_gives_them(
    verified: Run, small_fleet: Path
) -> None:
    scans = list(read_scans(small_fleet / "00-base.mcap"))
    seqs = [0, 7, 29, 7]
    refs, poses, motion = ScanBook(verified.index).locate("00-base", seqs)
    np.testing.assert_array_equal(motion, np.broadcast_to(np.eye(4), (4, 4, 4)))
    for seq, ref, pose in zip(seqs, refs, poses, strict=True):
        scan = scans[seq]
        assert (ref.log, ref.topic, ref.seq) == (scan.log, scan.topic, scan.seq)
        assert (ref.stamp_ns, ref.log_time_ns) == (scan.stamp_ns, scan.log_time_ns)
        assert scan.pose is not None
        np.testing.assert_allclose(pose, scan.pose, atol=1e-5)


def test_pose_error_is_zero_for_the_truth_and_the_offset_for_a_moved_pose() -> None:
    truth = yaw_transform(40.0)
    truth[:3, 3] = (5.0, -1.0, 0.2)
    assert pose_error(truth, truth) == pytest.approx((0.0, 0.0), abs=1e-6)
    off = truth @ yaw_transform(3.0)
    off[:3, 3] += truth[:3, :3] @ [0.3, 0.4, 0.0]
    error_m, error_deg = pose_error(truth, off)
    assert error_m == pytest.approx(0.5) and error_deg == pytest.approx(3.0)


def test_two_worker_processes_give_the_same_statuses_and_poses_as_one(verified: Run) -> None:
    table = read_matches(verified.out).sort_by(ORDER)
    first = pc.equal(table["rank"], 0)
    lane = table.filter(pc.and_(first, pc.equal(table["query_session"], "02-lane")))
    reverse = table.filter(pc.and_(first, pc.equal(table["query_session"], "01-reverse")))
    one = pa.concat_tables([lane, reverse.slice(0, 20)])  # 50 candidates: pool and batches
    bare = upgrade(one.select(V1_COLUMNS))
    with Verifier(verified.index, SETTINGS, workers=2) as pool:
        two = pool(bare)
        assert pool._pool is not None  # it did go through the process pool
    assert two.column("verify_status").to_pylist() == one.column("verify_status").to_pylist()
    assert two.column("verify_reason").to_pylist() == one.column("verify_reason").to_pylist()
    for name in [*REL, "fitness", "inlier_ratio", "pose_error_m", "pose_error_deg"]:
        a = two.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        b = one.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        np.testing.assert_allclose(a, b, atol=1e-6, err_msg=name)


def test_a_moved_log_makes_its_candidates_unverifiable_and_the_others_still_verify(
    small_fleet: Path, tmp_path: Path
) -> None:
    fleet = tmp_path / "fleet"
    shutil.copytree(small_fleet, fleet)
    spec = IndexSpec(descriptor="scancontext")
    assert index_logs(sorted(fleet.glob("*.mcap")), tmp_path / "idx", spec).exit_code == 0
    moved = fleet / "01-reverse.mcap"
    moved.rename(tmp_path / "elsewhere.mcap")
    stage = MatchStage(queries=["01-reverse", "02-lane"], db=["00-base"], out=tmp_path / "m",
                       verify=SETTINGS, engine=EngineSettings(kind="local", workers=1))  # fmt: skip
    result = match_index(tmp_path / "idx", stage)
    assert result.searched == 2 and (tmp_path / "m" / "match.json").is_file()
    rows = [r for r in _rows(tmp_path / "m") if r["rank"] == 0]
    gone = [r for r in rows if r["query_session"] == "01-reverse"]
    kept = [r for r in rows if r["query_session"] == "02-lane"]
    assert len(gone) == len(kept) == 30
    for r in gone:
        assert r["verify_status"] == "unverifiable" and r["verified"] is None, r
        assert str(moved) in r["verify_reason"] and "not found" in r["verify_reason"]
        assert all(_null(r[c]) for c in ["converged", "iterations", "fitness", *REL])
    assert all(r["verify_status"] == "verified" for r in kept)


@dataclass(frozen=True)
class Small:
    index: Path
    out: Path
    stage: MatchStage


@pytest.fixture(scope="module")
def top_two(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> Small:
    """10 scans of 02-lane matched against 00-base with verify.top 2, in this process."""
    tmp = tmp_path_factory.mktemp("top2")
    index = _trimmed_index(context_index, tmp / "idx", "02-lane", 10)
    stage = MatchStage(queries=["02-lane"], db=["00-base"], out=tmp / "local",
                       verify=VerifySettings(top=2),
                       engine=EngineSettings(kind="local", workers=1))  # fmt: skip
    assert match_index(index, stage).searched == 1
    return Small(index, tmp / "local", stage)


def test_verify_top_2_verifies_ranks_0_and_1_and_no_others(top_two: Small) -> None:
    rows = _rows(top_two.out)
    assert len(rows) == 10 * 10  # Scan Context's 10 candidates a query
    for r in rows:
        if r["rank"] in (0, 1):
            assert r["verify_status"] in STATUSES and r["yaw_deg"] is not None, r
        else:
            assert all(r[c] is None for c in V2_COLUMNS), r
    assert sum(r["verify_status"] == "verified" for r in rows) >= 15
    meta = part_metadata(top_two.out / "matches" / "02-lane" / "part-0.parquet")
    assert meta["verify"]["top"] == 2


@pytest.mark.slow
def test_verify_on_the_ray_engine_gives_the_local_verify_status(
    top_two: Small, tmp_path: Path
) -> None:
    pytest.importorskip("ray")
    engine = EngineSettings(kind="ray", workers=1, num_cpus=2)
    stage = top_two.stage.model_copy(update={"out": tmp_path / "ray", "engine": engine})
    result = match_index(top_two.index, stage)
    assert result.searched == 1 and len(result.nodes) == 1
    local, remote = read_matches(top_two.out), read_matches(tmp_path / "ray")
    assert remote.column("verify_status").equals(local.column("verify_status"))
    assert remote.select(V1_COLUMNS).equals(local.select(V1_COLUMNS))
    a = remote.select(REL).to_pandas().to_numpy(dtype=np.float64)
    b = local.select(REL).to_pandas().to_numpy(dtype=np.float64)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert part_metadata(tmp_path / "ray" / "matches" / "02-lane" / "part-0.parquet")["verify"]


def test_matches_naming_scans_the_index_does_not_hold_are_refused_in_one_line(
    verified: Run,
) -> None:
    book = ScanBook(verified.index)
    with pytest.raises(ConfigError, match=r"no session 99-nowhere \(the matches name it"):
        book.locate("99-nowhere", [0])
    with pytest.raises(ConfigError, match=r"session 00-base holds no scan #100000 "):
        book.locate("00-base", [0, 100000])
