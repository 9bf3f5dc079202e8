"""The posegraph, foxglove and convert jobs as the command line and pipelines call them: typed
stages validated first, results whose summaries say what was written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cvtstream.errors import ConfigError
from cvtstream.pipeline.convert import ConvertStage, run_convert
from cvtstream.pipeline.foxglove import FoxgloveStage, run_foxglove
from cvtstream.pipeline.posegraph import PosegraphStage, run_posegraph
from cvtstream.posegraph.gnss import GnssSettings
from tests.posegraph.scenario import (
    Session,
    _loop_route,
    _odometry,
    _revisits,
    _write_index,
    _write_matches,
)


@pytest.fixture(scope="module")
def verified(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An index of two sessions and verified loops within and between them."""
    root = tmp_path_factory.mktemp("jobs")
    truth = _loop_route(120, 2.0, 15.0)
    drive = Session("drive", truth, _odometry(truth, seed=5))
    other = Session("other", truth[:50], _odometry(truth[:50], seed=9))
    index = _write_index(root / "idx", [drive, other])
    loops = _revisits(drive, drive) + _revisits(other, drive, every=5)
    return index, _write_matches(root / "m", loops)


def test_the_posegraph_job_writes_the_graph_and_its_summary_counts_it(
    verified: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = verified
    plain = run_posegraph(PosegraphStage(index=index, matches=matches, out=tmp_path / "g.g2o"))
    facts = plain.summary()
    assert facts["sessions"] == ["drive", "other"] and facts["vertices"] == 170
    assert facts["odometry_edges"] == 168 and facts["loop_edges"] >= 10
    assert "optimized" not in facts and plain.solved is None and plain.tum == []
    edges = [line for line in (tmp_path / "g.g2o").read_text().splitlines()
             if line.startswith("EDGE_SE3:QUAT")]  # fmt: skip
    assert len(edges) == facts["odometry_edges"] + facts["loop_edges"]


def test_the_posegraph_job_solves_into_tum_files_beside_the_graph(
    verified: tuple[Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip("gtsam")
    index, matches = verified
    stage = PosegraphStage(index=index, matches=matches, out=tmp_path / "g.g2o", optimize=True,
                           anchor="drive")  # fmt: skip
    solved = run_posegraph(stage)
    facts = solved.summary()
    assert facts["optimized"] and facts["final_error"] < facts["initial_error"]
    assert stage.tum_folder == tmp_path / "g-tum"
    assert sorted(Path(p).name for p in facts["tum"]) == ["drive.tum", "other.tum"]
    assert all(Path(p).parent == tmp_path / "g-tum" and Path(p).is_file() for p in facts["tum"])
    assert facts["unconnected"] == []  # the loops between the sessions joined them
    # The graph as built keeps the index's poses (the initial guess); the solution goes beside
    # it, with the same edges; the vertex map names each vertex's scan.
    from cvtstream.posegraph import read_trajectories
    from cvtstream.posegraph.g2o import read_g2o_vertices

    built, optimised = read_g2o_vertices(stage.out), read_g2o_vertices(stage.optimized_out)
    assert facts["optimized_out"] == str(tmp_path / "g-optimized.g2o")
    index_poses = np.concatenate([t.poses for t in read_trajectories(index).values()])
    np.testing.assert_allclose(np.array(list(built.values())), index_poses, atol=1e-12)
    moved = np.array(list(optimised.values()))[:, :3, 3] - index_poses[:, :3, 3]
    assert np.linalg.norm(moved, axis=1).max() > 0.01  # the solution, not a copy
    # The same edges (ends and measurements); the solved graph's odometry information is what
    # the solver used, measured from the loops.
    edges = [[x.split()[:10] for x in f.read_text().splitlines() if x.startswith("EDGE")]
             for f in (stage.out, stage.optimized_out)]  # fmt: skip
    assert edges[0] == edges[1] and len(edges[0]) == facts["odometry_edges"] + facts["loop_edges"]
    assert set(facts["odometry_noise"]) == {"xy_m", "z_m", "yaw_deg", "tilt_deg"}
    rows = stage.vertex_map.read_text().splitlines()
    assert rows[0] == "vertex,session,topic,seq,stamp_ns" and len(rows) == 1 + len(built)
    assert rows[1].startswith("0,drive,/points,") and rows[-1].startswith(
        f"{len(built) - 1},other,"
    )


def test_a_posegraph_stage_with_gnss_but_no_solve_is_refused() -> None:
    with pytest.raises(ConfigError, match="gnss needs optimize"):
        PosegraphStage(index=Path("i"), matches=Path("m"), out=Path("g.g2o"),
                       gnss=GnssSettings())  # fmt: skip


def test_the_foxglove_job_draws_the_trajectories_and_the_loops(
    verified: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = verified
    view = run_foxglove(FoxgloveStage(index=index, matches=matches, out=tmp_path / "v.mcap"))
    facts = view.summary()
    assert facts["out"] == str(tmp_path / "v.mcap") and facts["sessions"] == ["drive", "other"]
    assert facts["lines"] > 0 and facts["clouds"] == 0
    with (tmp_path / "v.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 0


def test_the_convert_job_passes_only_the_layout_s_own_options(tmp_path: Path) -> None:
    velo = tmp_path / "velo"
    velo.mkdir()
    rng = np.random.default_rng(0)
    for frame in range(3):
        (velo / f"{frame:06d}.bin").write_bytes(rng.normal(0, 10, (40, 4)).astype("<f4").tobytes())
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(3)))
    stage = ConvertStage(kind="kitti", src=velo, out=tmp_path / "s.mcap", poses=poses,
                         start_ns=1000)  # fmt: skip
    assert stage.options() == {"start_ns": 1000, "calib": None, "times": None}
    done = run_convert(stage)
    assert (done.out, done.scans, done.with_pose, done.without_pose) == (stage.out, 3, 3, 0)
    with pytest.raises(ConfigError, match="calib and times are KITTI's files"):
        ConvertStage(kind="pcd", src=velo, out=tmp_path / "p.mcap", calib=poses)
    with pytest.raises(ConfigError, match="NCLT's times are in its file names"):
        ConvertStage(kind="nclt", src=velo, out=tmp_path / "n.mcap", start_ns=5)
    assert ConvertStage(kind="nclt", src=velo, out=tmp_path / "n.mcap").options() == {"axes": "flu"}
