"""``cvtstream poses``: trajectories from logs, an index and a pose graph, read by evo itself
(its Python readers and its ``evo_ape`` command), in TUM and KITTI formats."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvtstream.pipeline.posegraph import PosegraphStage, run_posegraph
from tests.conftest import run_cli
from tests.posegraph.scenario import (
    Session,
    _loop_route,
    _odometry,
    _revisits,
    _write_index,
    _write_matches,
)

file_interface = pytest.importorskip("evo.tools.file_interface")


def _evo_ape(*args: str | Path) -> dict[str, float]:
    """``evo_ape ARGS`` as a user runs it; its statistics, read from the zip it saves."""
    exe = Path(sys.executable).with_name("evo_ape")
    command = [str(exe if exe.exists() else shutil.which("evo_ape") or "evo_ape"), *map(str, args)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr + done.stdout
    stats = {}
    for line in done.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] in ("max", "mean", "rmse", "min"):
            stats[parts[0]] = float(parts[1])
    assert "rmse" in stats, done.stdout
    return stats


def test_ground_truth_and_odometry_from_the_logs_line_up_for_evo_ape(
    tmp_path: Path, training_fleet: Path
) -> None:
    gt, odom = tmp_path / "gt", tmp_path / "odom"
    made = run_cli("poses", training_fleet, "--poses", "topic:/ground_truth/pose", "--out", gt,
                   "--json")  # fmt: skip
    assert made.returncode == 0, made.stderr
    (summary,) = [json.loads(line) for line in made.stdout.splitlines()]
    assert summary["poses"] == {"00-base": 18, "01-reverse": 18, "02-lane": 18}
    assert run_cli("poses", training_fleet, "--poses", "topic:/odom", "--out", odom).returncode == 0
    truth = file_interface.read_tum_trajectory_file(str(gt / "00-base.tum"))
    drift = file_interface.read_tum_trajectory_file(str(odom / "00-base.tum"))
    assert truth.num_poses == drift.num_poses == 18
    np.testing.assert_array_equal(truth.timestamps, drift.timestamps)  # the scans' stamps
    # evo's own command: no error against itself; against the odometry, with the first poses
    # aligned (a straight street leaves a full SE(3) alignment degenerate), the same RMSE as
    # the same alignment computed here.
    assert _evo_ape("tum", gt / "00-base.tum", gt / "00-base.tum")["rmse"] < 1e-9
    ape = _evo_ape("tum", gt / "00-base.tum", odom / "00-base.tum", "--align_origin")
    start = np.array(truth.poses_se3[0]) @ np.linalg.inv(drift.poses_se3[0])
    moved = drift.positions_xyz @ start[:3, :3].T + start[:3, 3]
    ours = float(np.sqrt(np.mean(np.sum((moved - truth.positions_xyz) ** 2, axis=1))))
    assert ours > 1e-3  # the odometry is not the truth
    assert ape["rmse"] == pytest.approx(ours, rel=1e-4, abs=1e-6)


def test_kitti_files_from_an_index_hold_its_poses_one_line_a_scan(
    tmp_path: Path, context_index: Path
) -> None:
    from cvtstream.posegraph import read_trajectories

    out = tmp_path / "kitti"
    made = run_cli("poses", "--index", context_index, "--format", "kitti", "--out", out,
                   "--session", "0[02]-*")  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert sorted(p.name for p in out.iterdir()) == ["00-base.kitti", "02-lane.kitti"]
    read = file_interface.read_kitti_poses_file(str(out / "02-lane.kitti"))
    want = read_trajectories(context_index, ["02-lane"])["02-lane"].poses
    np.testing.assert_array_equal(np.array(read.poses_se3), want)  # shortest round-trip floats
    assert "02-lane.kitti" in made.stdout or "2 KITTI files" in made.stdout


def test_a_solved_graph_exports_what_posegraph_wrote_and_the_graph_as_built(
    tmp_path: Path,
) -> None:
    pytest.importorskip("gtsam")
    truth = _loop_route(300, 2.0, 30.0)  # twice round: the second lap closes loops
    drive = Session("drive", truth, _odometry(truth, seed=4))
    index = _write_index(tmp_path / "idx", [drive])
    matches = _write_matches(tmp_path / "m", _revisits(drive, drive))
    stage = PosegraphStage(index=index, matches=matches, out=tmp_path / "graph.g2o", optimize=True)
    run_posegraph(stage)
    assert stage.optimized_out.name == "graph-optimized.g2o" and stage.vertex_map.is_file()
    for g2o, folder in ((stage.optimized_out, "opt"), (stage.out, "built")):
        made = run_cli("poses", "--graph", g2o, "--out", tmp_path / folder)
        assert made.returncode == 0, made.stderr
    solved = file_interface.read_tum_trajectory_file(str(tmp_path / "opt" / "drive.tum"))
    written = file_interface.read_tum_trajectory_file(str(stage.tum_folder / "drive.tum"))
    np.testing.assert_array_equal(solved.positions_xyz, written.positions_xyz)
    np.testing.assert_array_equal(solved.timestamps, written.timestamps)
    built = file_interface.read_tum_trajectory_file(str(tmp_path / "built" / "drive.tum"))
    np.testing.assert_allclose(built.positions_xyz, drive.odometry[:, :3, 3], atol=1e-12)
    assert (
        _evo_ape("tum", tmp_path / "built" / "drive.tum", tmp_path / "opt" / "drive.tum")["rmse"]
        > 0.1
    )  # the solve moved the drifting odometry


def test_a_source_is_required_once_and_a_missing_vertex_map_is_one_line(tmp_path: Path) -> None:
    none = run_cli("poses", "--out", tmp_path / "x")
    assert none.returncode == 2 and "give the poses' source" in none.stderr
    assert len(none.stderr.strip().splitlines()) == 1
    both = run_cli("poses", tmp_path, "--index", tmp_path, "--out", tmp_path / "x")
    assert both.returncode == 2 and "got index and logs" in both.stderr
    g2o = tmp_path / "g.g2o"
    g2o.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n")
    lost = run_cli("poses", "--graph", g2o, "--out", tmp_path / "x")
    assert lost.returncode != 0 and "g-vertices.csv" in lost.stderr
    assert len(lost.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
