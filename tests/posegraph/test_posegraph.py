"""Pose graphs: built from an index and a matches folder on disk, written as g2o that GTSAM's own
reader loads, solved so that loops halve the odometry's drift (a false verified loop
notwithstanding), sessions from their own odometry frames merged into the anchor's, and every
output whole or absent."""

from __future__ import annotations

import dataclasses
import errno
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cvtstream.errors import ConfigError, OutputError
from cvtstream.posegraph import (
    NoiseModel,
    OptimizedGraph,
    OptimizeSettings,
    PoseGraph,
    SessionTrajectory,
    build_graph,
    optimize,
    rigid_alignment,
    trajectory_error,
    write_g2o,
    write_tum,
)
from tests.posegraph.scenario import (
    Match,
    Session,
    _loop_route,
    _odometry,
    _planar,
    _revisits,
    _truths,
    _write_index,
    _write_matches,
)

gtsam = pytest.importorskip("gtsam")


@pytest.fixture(scope="module")
def loop_session() -> Session:
    truth = _loop_route(400, 2.0, 30.0)  # ~0.94 m a scan, twice round a 30 m circle
    return Session("drive", truth, _odometry(truth, seed=5))


def _false_loop(s: Session) -> Match:
    """A verified loop that is wrong: two scans 60 m apart said to be 1 m apart, fitness
    as good as any."""
    rel = np.eye(4)
    rel[0, 3] = 1.0
    return Match(s, 200, s, 100, relative=rel, fitness=0.08)


# ------------------------------------------------------------------------------------- tests
def test_g2o_is_read_back_by_gtsam_with_the_same_vertices_and_edges(
    tmp_path: Path, loop_session: Session
) -> None:
    other = Session("other", loop_session.truth[:120], _odometry(loop_session.truth[:120], 9))
    index = _write_index(tmp_path / "idx", [loop_session, other])
    loops = _revisits(loop_session, loop_session) + _revisits(other, loop_session, every=10)
    graph = build_graph(index, _write_matches(tmp_path / "m", loops))
    path = write_g2o(graph, tmp_path / "out" / "graph.g2o")
    assert path == tmp_path / "out" / "graph.g2o"
    factors, values = gtsam.readG2o(str(path), True)
    assert factors.size() == len(graph.odometry) + len(graph.loops)
    assert values.size() == graph.num_vertices == 520
    poses = graph.pose_array()
    for v in range(graph.num_vertices):
        np.testing.assert_allclose(values.atPose3(v).matrix(), poses[v], atol=1e-12)
    order = np.array([3, 4, 5, 0, 1, 2])  # GTSAM's tangent: rotation first
    edges = [(graph.odometry, k) for k in range(len(graph.odometry))]
    edges += [(graph.loops, k) for k in range(len(graph.loops))]
    for i, (e, k) in enumerate(edges):
        factor = factors.at(i)
        assert list(factor.keys()) == [int(e.source[k]), int(e.target[k])]
        np.testing.assert_allclose(factor.measured().matrix(), e.measurement[k], atol=1e-12)
        info = factor.noiseModel().information()
        np.testing.assert_allclose(info, e.information[k][np.ix_(order, order)], rtol=1e-9)
    first = path.read_text().splitlines()[0].split()
    assert first[0] == "VERTEX_SE3:QUAT" and len(first) == 9
    edge = next(line for line in path.read_text().splitlines() if line.startswith("EDGE"))
    assert len(edge.split()) == 3 + 7 + 21


def test_vertices_edges_and_information(tmp_path: Path, loop_session: Session) -> None:
    s = loop_session
    odometry = s.odometry.copy()
    odometry[300] = np.nan  # one scan without a pose: no vertex, odometry bridges it
    index = _write_index(tmp_path / "idx", [Session(s.name, s.truth, odometry)])
    loops = _revisits(s, s)[:10]
    assert all(m.q_row < 300 for m in loops)
    other_rows = [
        Match(s, 200, s, 10, status="rejected"),
        Match(s, 201, s, 11, status="unverifiable"),
        Match(s, 202, s, 12, status=None),  # not put to registration
        Match(s, 300, s, 14),  # names the scan without a pose
        Match(s, 203, s, 13, fitness=None),  # verified without a fitness: a wider sigma
    ]
    graph = build_graph(index, _write_matches(tmp_path / "m", loops + other_rows))
    assert graph.sessions == ["drive"] and graph.num_vertices == 399
    assert len(graph.odometry) == 398 and len(graph.loops) == 11
    assert graph.skipped == {"scan without a pose": 1, "verified match outside the graph": 1}
    np.testing.assert_array_equal(graph.odometry.source, np.arange(398))
    np.testing.assert_array_equal(graph.odometry.target, np.arange(1, 399))
    measured = graph.odometry.measurement
    np.testing.assert_allclose(measured[5], np.linalg.inv(odometry[5]) @ odometry[6], atol=1e-12)
    bridge = np.linalg.inv(odometry[299]) @ odometry[301]
    np.testing.assert_allclose(measured[299], bridge, atol=1e-12)
    assert graph.loops.source[0] == graph.vertex_ids("drive", [s.seq[loops[0].db_row]])[0]
    assert graph.loops.target[0] == loops[0].q_row
    assert graph.loops.subset([0, 2]).target.tolist() == graph.loops.target[[0, 2]].tolist()
    assert loops[0].relative is not None
    np.testing.assert_allclose(graph.loops.measurement[0], loops[0].relative, atol=1e-9)
    for info in [*graph.odometry.information, *graph.loops.information]:
        assert np.allclose(info, info.T) and np.linalg.eigvalsh(info).min() > 0
    sigma_t = 1 / np.sqrt(graph.loops.information[:, 0, 0])
    assert sigma_t[-1] == pytest.approx(graph.noise.loop_missing_m)
    np.testing.assert_allclose(sigma_t[:-1], np.maximum(graph.loops.fitness[:-1], 0.05), 1e-6)


def test_a_session_without_poses_is_a_one_line_error_naming_it(
    tmp_path: Path, loop_session: Session
) -> None:
    index = _write_index(tmp_path / "idx", [loop_session])
    blind = Session("no-poses", loop_session.truth[:5], np.full((5, 4, 4), np.nan))
    _write_index(index, [blind])
    matches = _write_matches(tmp_path / "m", _revisits(loop_session, loop_session)[:3])
    with pytest.raises(ConfigError) as err:
        build_graph(index, matches)
    message = str(err.value)
    assert "\n" not in message and "no-poses" in message and "--poses" in message
    assert build_graph(index, matches, sessions=["drive"]).sessions == ["drive"]
    assert build_graph(index, matches, sessions=["dr*"]).sessions == ["drive"]  # globs too
    with pytest.raises(ConfigError, match="no session nowhere"):
        build_graph(index, matches, sessions=["nowhere"])


def _solve(
    tmp_path: Path, sessions: Sequence[Session], matches: Sequence[Match]
) -> tuple[PoseGraph, OptimizedGraph]:
    """Index and matches on disk, the graph built from them, and solved."""
    index = _write_index(tmp_path / "idx", sessions)
    graph = build_graph(index, _write_matches(tmp_path / "m", matches))
    return graph, optimize(graph)


def test_loops_halve_the_drift_and_a_false_loop_does_not_wreck_it(
    tmp_path: Path, loop_session: Session
) -> None:
    s = loop_session
    loops = _revisits(s, s)
    truth = _truths([s])
    graph, _ = _solve(tmp_path / "clean", [s], loops)
    before = trajectory_error(graph.vertices, truth).per_session["drive"]
    assert before > 2.0  # the odometry drifts by metres
    clean = optimize(graph)
    after = trajectory_error(clean.trajectories(), truth).per_session["drive"]
    assert after <= 0.5 * before and after < 0.5
    assert clean.final_error < clean.initial_error and clean.iterations >= 1

    noisy_graph, noisy = _solve(tmp_path / "false", [s], [*loops, _false_loop(s)])
    assert len(noisy_graph.loops) == len(loops) + 1
    robust = trajectory_error(noisy.trajectories(), truth).per_session["drive"]
    assert robust <= 0.5 * before and robust < after + 0.05
    assert noisy.rejected.tolist() == [len(loops)]  # the false loop, found and dropped
    # The kernel alone holds too; without either, the same false loop folds the circle.
    kernel = optimize(noisy_graph, settings=OptimizeSettings(reject_chi2=None))
    assert trajectory_error(kernel.trajectories(), truth).per_session["drive"] < after + 0.05
    plain = optimize(noisy_graph, settings=OptimizeSettings(kernel="none", reject_chi2=None))
    assert trajectory_error(plain.trajectories(), truth).per_session["drive"] > before
    assert len(clean.rejected) == 0


def _registered(matches: Sequence[Match], seed: int = 3) -> list[Match]:
    """The loops as registration measures them: 3 cm of noise on each axis, 0.15 degrees on
    roll and pitch and 0.04 on yaw, and a pitch bias of -0.07 degrees (what verification left
    on a simulated fleet's true loops: ``benchmarks/bench_posegraph.py``)."""
    rng = np.random.default_rng(seed)
    out = []
    for m in matches:
        truth = np.linalg.inv(m.db.truth[m.db_row]) @ m.query.truth[m.q_row]
        turn = np.radians([rng.normal(0, 0.15), rng.normal(-0.07, 0.15), rng.normal(0, 0.04)])
        error = np.eye(4)
        error[:3, :3] = Rotation.from_rotvec(turn).as_matrix()
        error[:3, 3] = rng.normal(0.0, 0.03, 3)
        out.append(dataclasses.replace(m, relative=truth @ error, fitness=0.4))
    return out


#: The noise model before odometry was measured from the loops: 5 cm and 0.2 degrees a step on
#: every axis.
FORMER = NoiseModel(odometry="fixed", odometry_vertical_sigma_m=0.05, odometry_tilt_sigma_deg=0.2)


@pytest.mark.parametrize("noise", [NoiseModel(), FORMER], ids=["defaults", "former"])
def test_exact_odometry_and_true_loops_do_not_move_the_poses(
    tmp_path: Path, loop_session: Session, noise: NoiseModel
) -> None:
    """Poses that are already right (the ground truth as odometry) stay right: the solution
    is no farther from them than the loops' own noise, and gains no height bias."""
    s = Session("drive", loop_session.truth, loop_session.truth.copy())
    # Every fourth scan of the second lap closes a loop with the first, as a fleet revisits.
    loops = _registered(_revisits(s, s, every=4))
    index = _write_index(tmp_path / "idx", [s])
    graph = build_graph(index, _write_matches(tmp_path / "m", loops), noise=noise)
    assert len(graph.loops) == len(loops) > 30
    solved = optimize(graph)
    offset = solved.poses["drive"][:, :3, 3] - s.truth[:, :3, 3]  # no alignment: same frame
    distance = np.linalg.norm(offset, axis=1)
    height = np.abs(offset[:, 2]).max()
    # Measured: 1.2 mm on average, 2.4 mm at worst, 1.6 mm of height at worst (the loops' own
    # noise is 3 cm); the former model gave 4.3, 9.0 and 9.0 cm.
    within = distance.mean() <= 0.01 and distance.max() <= 0.02 and height <= 0.01
    assert within == (noise is not FORMER)  # the former model bends them out of those bounds


def test_odometry_measured_from_the_loops_is_tight_when_it_is_right_and_loose_when_it_drifts(
    tmp_path: Path, loop_session: Session
) -> None:
    exact = Session("drive", loop_session.truth, loop_session.truth.copy())
    sigmas = {}
    for name, s in (("exact", exact), ("drifting", loop_session)):
        index = _write_index(tmp_path / name / "idx", [s])
        loops = _registered(_revisits(s, s, every=4))
        graph = build_graph(index, _write_matches(tmp_path / name / "m", loops))
        solved = optimize(graph)
        sigmas[name] = solved.graph.noise.odometry_sigmas()
        assert solved.graph.noise.odometry == "fixed" and graph.noise.odometry == "from_loops"
        info = solved.graph.odometry.information[0]
        assert info[0, 0] == pytest.approx(1 / sigmas[name]["xy_m"] ** 2)
    # Drifting odometry (1 % scale, a yaw-rate bias) leaves metres on the loops; exact odometry
    # the registration's centimetres.
    assert sigmas["drifting"]["xy_m"] > 10 * sigmas["exact"]["xy_m"]
    assert sigmas["drifting"]["yaw_deg"] > 10 * sigmas["exact"]["yaw_deg"]
    assert sigmas["exact"]["xy_m"] < 0.005
    fixed = build_graph(tmp_path / "exact" / "idx", tmp_path / "exact" / "m",
                        noise=NoiseModel(odometry="fixed"))  # fmt: skip
    assert optimize(fixed).graph.noise.odometry_sigmas() == NoiseModel().odometry_sigmas()


def test_matches_made_without_verify_are_refused_in_one_line(
    tmp_path: Path, loop_session: Session
) -> None:
    s = loop_session
    index = _write_index(tmp_path / "idx", [s])
    unverified = _write_matches(tmp_path / "m", [Match(s, 300, s, 100, status=None)] * 3)
    with pytest.raises(ConfigError, match=r"none of its 3 matches was verified.*--verify"):
        build_graph(index, unverified)
    # Verified ones that registration rejected are a graph without loops, not an error.
    rejected = _write_matches(tmp_path / "r", [Match(s, 300, s, 100, status="rejected")])
    assert len(build_graph(index, rejected).loops) == 0


def test_tum_files_parse_and_hold_one_line_per_scan(tmp_path: Path, loop_session: Session) -> None:
    s = loop_session
    other = Session("b@lidar.top", s.truth[:50], _odometry(s.truth[:50], 3))
    graph, result = _solve(tmp_path, [s, other], _revisits(s, s) + _revisits(other, s))
    paths = write_tum(result, tmp_path / "tum")
    assert [p.name for p in paths] == ["b@lidar.top.tum", "drive.tum"]
    for path, (name, trajectory) in zip(paths, graph.vertices.items(), strict=True):
        rows = np.loadtxt(path)
        assert rows.shape == (len(trajectory), 8)
        stamps = [line.split()[0] for line in path.read_text().splitlines()]
        ns = trajectory.stamp_ns
        assert stamps[0] == f"{ns[0] // 10**9}.{ns[0] % 10**9:09d}"
        np.testing.assert_allclose(rows[:, 1:4], result.poses[name][:, :3, 3], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-9)


def test_sessions_in_their_own_odometry_frames_are_merged_into_the_anchors(
    tmp_path: Path, loop_session: Session
) -> None:
    a = loop_session
    # B drives part of A's circle the other day, starting a quarter turn round it: its
    # odometry starts at its own origin, 30 m and 90 degrees from where it really is.
    truth_b = a.truth[100:260]
    b = Session("later", truth_b, _odometry(truth_b, seed=8, scale=0.98, yaw_bias=-4e-4))
    # A run of false loops as an aliased street gives them: each of B's scans 40-58 said to be
    # where A was 15 scans (14 m) further on, mutually consistent, each registering well.
    aliased = [
        Match(b, q, a, q + 115, relative=np.linalg.inv(a.truth[q + 100]) @ b.truth[q])
        for q in range(40, 59, 3)
    ]
    matches = _revisits(a, a) + _revisits(b, a, every=5) + [_false_loop(a), *aliased]
    graph, result = _solve(tmp_path, [a, b], matches)
    assert result.merged == ["drive", "later"] and result.unconnected == []
    false_pairs = {
        (int(graph.vertex_ids(m.db.name, [m.db.seq[m.db_row]])[0]),
         int(graph.vertex_ids(m.query.name, [m.query.seq[m.q_row]])[0]))
        for m in [_false_loop(a), *aliased]
    }  # fmt: skip
    rejected = result.rejected
    assert set(zip(graph.loops.source[rejected].tolist(), graph.loops.target[rejected].tolist(),
                   strict=True)) == false_pairs  # fmt: skip
    initial = result.initial["later"][:, :3, 3]
    assert np.linalg.norm(graph.vertices["later"].positions - truth_b[:, :3, 3], axis=1).max() > 20
    assert np.linalg.norm(initial - truth_b[:, :3, 3], axis=1).mean() < 5.0
    err = trajectory_error(result.trajectories(), _truths([a, b]))
    before = trajectory_error(graph.vertices, _truths([a, b]))
    assert err.joint <= 0.5 * before.separate and err.joint < 1.0
    # The anchor's frame is A's odometry frame, which starts where A's truth does.
    final_b = result.poses["later"][:, :3, 3]
    assert np.linalg.norm(final_b - truth_b[:, :3, 3], axis=1).mean() < 0.5
    anchored = optimize(graph, anchor="later")
    assert anchored.merged == ["later", "drive"]
    with pytest.raises(ConfigError, match="anchor session nowhere"):
        optimize(graph, anchor="nowhere")


def test_an_unconnected_session_is_reported_not_a_crash(
    tmp_path: Path, loop_session: Session
) -> None:
    a = loop_session
    far = _loop_route(80, 0.5, 20.0, start=_planar(*(np.array([v]) for v in (500.0, 0, 1)))[0])
    lone = Session("lone", far, _odometry(far, seed=4))
    graph, result = _solve(tmp_path, [a, lone], _revisits(a, a))
    assert result.merged == ["drive"] and result.unconnected == ["lone"]
    np.testing.assert_allclose(result.initial["lone"], graph.vertices["lone"].poses)
    # Held by a weak prior only: odometry alone keeps its shape.
    np.testing.assert_allclose(result.poses["lone"], graph.vertices["lone"].poses, atol=1e-3)
    assert len(write_tum(result, tmp_path / "tum")) == 2


@pytest.mark.parametrize("what", ["g2o", "tum"])
def test_a_failed_write_leaves_nothing_under_the_final_name(
    tmp_path: Path, loop_session: Session, monkeypatch: pytest.MonkeyPatch, what: str
) -> None:
    graph, result = _solve(tmp_path, [loop_session], _revisits(loop_session, loop_session))
    out = tmp_path / "out"
    target = out / ("graph.g2o" if what == "g2o" else "drive.tum")
    out.mkdir()
    target.write_text("the previous run's\n")

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match="nothing partial"):
        if what == "g2o":
            write_g2o(graph, target)
        else:
            write_tum(result, out)
    assert target.read_text() == "the previous run's\n"
    assert sorted(p.name for p in out.iterdir()) == [target.name]  # no temporary left


def test_without_gtsam_optimize_says_how_to_install_it(
    tmp_path: Path, loop_session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    index = _write_index(tmp_path / "idx", [loop_session])
    graph = build_graph(
        index, _write_matches(tmp_path / "m", _revisits(loop_session, loop_session))
    )
    monkeypatch.setitem(sys.modules, "gtsam", None)  # what an environment without it imports
    with pytest.raises(ConfigError, match=r"pip install 'cvtstream\[optimize\]'"):
        optimize(graph)


def test_trajectory_error_aligns_rigidly_per_session_and_jointly(loop_session: Session) -> None:
    truth = _truths([loop_session])["drive"]
    turn = _planar(np.array([4.0]), np.array([-2.0]), np.array([0.7]))[0]
    moved = truth.with_poses(turn @ truth.poses)
    np.testing.assert_allclose(
        rigid_alignment(moved.positions, truth.positions), np.linalg.inv(turn), atol=1e-9
    )
    shifted = SessionTrajectory("other", truth.seq, truth.stamp_ns, moved.poses)
    err = trajectory_error({"drive": moved, "other": shifted}, {"drive": truth, "other": truth})
    assert err.per_session == pytest.approx({"drive": 0.0, "other": 0.0}, abs=1e-9)
    assert err.separate == pytest.approx(0.0, abs=1e-9) and err.joint == pytest.approx(
        0.0, abs=1e-9
    )
    apart = SessionTrajectory("other", truth.seq, truth.stamp_ns, truth.poses)
    err = trajectory_error({"drive": moved, "other": apart}, {"drive": truth, "other": truth})
    assert err.separate == pytest.approx(0.0, abs=1e-9) and err.joint > 1.0
    assert err.scans == {"drive": 400, "other": 400}


def test_settings_are_checked_with_one_line_errors() -> None:
    with pytest.raises(ConfigError, match="invalid noise model: odometry_sigma_m"):
        NoiseModel(odometry_sigma_m=0.0)
    with pytest.raises(ConfigError, match="invalid optimize settings: kernel"):
        OptimizeSettings(kernel="tukey")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="reject_rounds"):
        OptimizeSettings(reject_rounds=-1)
    assert OptimizeSettings(reject_chi2=None).reject_chi2 is None
