"""Matching: FAISS results equal brute force, loop closure respects its window, indexes grow."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from cvtstream.errors import ConfigError
from cvtstream.indexing.worker import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.retrieval import (
    estimate_yaw,
    load_sessions,
    read_matches,
    search,
    write_matches,
)
from tests.conftest import shared_path

CONTEXT = IndexSpec(descriptor="scancontext")


@pytest.fixture(scope="module")
def context_index(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> Path:
    out = tmp_path_factory.mktemp("ctx") / "idx"
    assert index_logs([small_fleet], out, CONTEXT).exit_code == 0
    return out


def _copy_index(index: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "idx"
    shutil.copytree(index, dst, ignore=shutil.ignore_patterns("faiss", ".lock"))
    return dst


def test_exact_matches_are_the_brute_force_nearest(context_index: Path, tmp_path: Path) -> None:
    index = _copy_index(context_index, tmp_path)
    found = search(index, queries=["01-reverse"], db=["00-base"], k=5, method="exact")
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
    index = _copy_index(context_index, tmp_path)
    found = search(index, queries=["00-base"], loop=True, k=3, exclude_frames=10)
    table = found["00-base"].table
    assert set(table.column("db_session").to_pylist()) == {"00-base"}
    q = table.column("query_seq").to_numpy()
    d = table.column("db_seq").to_numpy()
    # As the KITTI protocol: query i searches frames 0 .. i - window - 1.
    assert (d <= q - 11).all() and q.min() == 11
    by_seconds = search(index, queries=["00-base"], loop=True, k=3, exclude_frames=None,
                        exclude_seconds=2.0)["00-base"].table  # fmt: skip
    qs = by_seconds.column("query_stamp_ns").to_numpy()
    ds = by_seconds.column("db_stamp_ns").to_numpy()
    assert (ds < qs - 2_000_000_000).all()


@pytest.mark.parametrize("method", ["hnsw", "ivf"])
def test_approximate_search_reports_its_recall_against_exact(
    context_index: Path, tmp_path: Path, method: str
) -> None:
    index = _copy_index(context_index, tmp_path)
    found = search(index, queries=["02-lane"], db=["00-base"], k=5, method=method)
    meta = found["02-lane"].metadata["search"]
    assert meta["method"] == method and 0.8 <= meta["recall_vs_exact"] <= 1.0
    assert meta["recall_sample"] == 30


def test_the_faiss_index_persists_and_grows(context_index: Path, tmp_path: Path) -> None:
    index = tmp_path / "idx"
    shutil.copytree(context_index, index, ignore=shutil.ignore_patterns("faiss", ".lock"))
    lane = index / "descriptors" / "session=02-lane"
    held = tmp_path / "held"
    shutil.move(lane, held)
    search(index, queries=["01-reverse"], db=["00-base"], k=2, method="exact")
    catalog = json.loads((index / "faiss" / "exact.json").read_text())
    assert [s["session"] for s in catalog["sessions"]] == ["00-base", "01-reverse"]
    shutil.move(held, lane)  # a session indexed later joins the same FAISS index
    search(index, queries=["02-lane"], db=["00-base"], k=2, method="exact")
    catalog = json.loads((index / "faiss" / "exact.json").read_text())
    assert [(s["session"], s["start"]) for s in catalog["sessions"]] == [
        ("00-base", 0), ("01-reverse", 30), ("02-lane", 60)
    ]  # fmt: skip


def test_matches_round_trip_through_parquet(context_index: Path, tmp_path: Path) -> None:
    index = _copy_index(context_index, tmp_path)
    found = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], k=4)
    write_matches(tmp_path / "m", found, {"index": {"path": str(index)}})
    table = read_matches(tmp_path / "m")
    assert table.num_rows == 2 * 30 * 4
    assert sorted(set(table.column("query_session").to_pylist())) == ["01-reverse", "02-lane"]
    assert table.column("yaw_deg").null_count == 0  # every match has its relative yaw


def test_usage_errors_are_config_errors(context_index: Path, tmp_path: Path) -> None:
    index = _copy_index(context_index, tmp_path)
    with pytest.raises(ConfigError, match="needs --db"):
        search(index, queries=["00-base"])
    with pytest.raises(ConfigError, match="no session nope"):
        search(index, queries=["nope"], db=["00-base"])
    with pytest.raises(ConfigError, match="top-k"):
        search(index, queries=["00-base"], db=["02-lane"], k=0)


def test_kitti_frame_4501_finds_frame_52_and_the_08_reverse_pair_matches(tmp_path: Path) -> None:
    real = shared_path("data", "real")
    out = tmp_path / "kitti"
    names = ["kitti00_sessionA_first_pass", "kitti00_sessionB_revisit", "kitti08_sessionA",
             "kitti08_sessionB_reverse_revisit"]  # fmt: skip
    logs = [real / f"{n}.mcap" for n in names]
    assert index_logs(logs, out, CONTEXT).exit_code == 0
    found = search(out, queries=["kitti00_sessionB_revisit"], db=["kitti00_sessionA_first_pass"],
                   k=1)["kitti00_sessionB_revisit"].table.to_pylist()  # fmt: skip
    (top,) = found
    assert top["db_seq"] == 3  # session A's fourth scan is KITTI 00 frame 52
    assert top["is_true"] and top["geo_distance_m"] == pytest.approx(3.0, abs=0.2)
    pair = search(out, queries=["kitti08_sessionB_reverse_revisit"], db=["kitti08_sessionA"],
                  k=1)["kitti08_sessionB_reverse_revisit"].table  # fmt: skip
    top1 = pair.filter(pc.equal(pair.column("rank"), 0))
    assert top1.num_rows >= 1 and all(top1.column("is_true").to_pylist())
    assert math.isfinite(top1.column("distance").to_pylist()[0])


@pytest.mark.parametrize("columns", [360, 900])
def test_yaw_is_the_column_shift_that_aligns_two_grids(columns: int) -> None:
    rng = np.random.default_rng(columns)
    grid = rng.integers(0, 255, (8, columns)).astype(np.uint8)
    shifts = [0, 1, 37, columns // 2, columns - 5]
    # A sensor turned by +theta sees at column a what it saw at a + theta.
    turned = np.stack([np.roll(grid, -s, axis=1) for s in shifts])
    got = [estimate_yaw(t, grid[None])[0] for t in turned]
    want = [((s * 360 / columns + 180) % 360) - 180 for s in shifts]
    np.testing.assert_allclose(got, [w if w != -180 else 180 for w in want], atol=1e-9)


@pytest.mark.parametrize("descriptor", ["scancontext", "cvtnet"])
def test_a_turned_real_scan_gives_its_turn_back(descriptor: str) -> None:
    from cvtstream.indexing.worker import DescriptorJob
    from cvtstream.sources.scans import read_scans

    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    scan = next(iter(read_scans(kitti)))
    job = DescriptorJob.load(IndexSpec(descriptor=descriptor, preset="hdl64e", precision="fp32"))
    for degrees in (37.0, -120.0, 179.0):
        a = np.radians(degrees)
        turn = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
        turned = scan.points.copy()  # the sensor turned by +a: points turn by -a
        turned[:, :3] = scan.points[:, :3] @ turn.T
        clouds = [scan.points, turned]
        sigs = job.signatures(clouds, job.images(clouds)).reshape(2, 8, -1)
        yaw = estimate_yaw(sigs[1], sigs[:1])[0]
        step = 360 / sigs.shape[-1]
        assert abs(((yaw - degrees) + 180) % 360 - 180) <= step + 0.01, (degrees, yaw)


def test_the_reverse_session_s_yaw_is_half_a_turn_within_a_few_degrees(
    context_index: Path, small_fleet: Path
) -> None:
    """Scans of the reverse session against the base scan nearest to them (the same place,
    driven the other way, one lane over, cars moved): the signatures the index keeps give
    their relative yaw to a few degrees."""
    from cvtstream.sources.scans import read_scans

    heading = {
        (scan.session, scan.seq): math.degrees(math.atan2(scan.pose[1, 0], scan.pose[0, 0]))
        for scan in read_scans(small_fleet)
        if scan.pose is not None
    }
    base, rev = load_sessions(context_index, ["00-base", "01-reverse"])
    assert base.signatures is not None and rev.signatures is not None
    errors = []
    for i in range(len(rev)):
        j = int(np.argmin(np.linalg.norm(base.position - rev.position[i], axis=1)))
        yaw = estimate_yaw(rev.signatures[i], base.signatures[j][None])[0]
        truth = heading[("01-reverse", int(rev.seq[i]))] - heading[("00-base", int(base.seq[j]))]
        errors.append(abs(((yaw - truth) + 180) % 360 - 180))
    assert np.median(errors) <= 3.0 and np.mean(np.array(errors) <= 5.0) >= 0.9
