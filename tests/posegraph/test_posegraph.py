"""Pose graphs: built from an index and a matches folder on disk, written as g2o that GTSAM's own
reader loads, solved so that loops halve the odometry's drift (a false verified loop
notwithstanding), sessions from their own odometry frames merged into the anchor's, and every
output whole or absent."""

from __future__ import annotations

import errno
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pytest

from cvtstream.errors import ConfigError, OutputError
from cvtstream.posegraph import (
    OptimizedGraph,
    OptimizeSettings,
    PoseGraph,
    Trajectory,
    build_graph,
    optimize,
    rigid_alignment,
    trajectory_error,
    write_g2o,
    write_tum,
)
from cvtstream.retrieval.matches import write_part
from cvtstream.sources.poses import matrix_to_quat
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import PartWriter
from cvtstream.store.schema import table_schema

gtsam = pytest.importorskip("gtsam")

F64 = npt.NDArray[np.float64]
_EPOCH = 1_772_438_400 * 10**9
_HEIGHT = 1.7


# ------------------------------------------------------------------------------ the scenario
def _planar(x: F64, y: F64, yaw: F64) -> F64:
    """[N, 4, 4] sensor poses driving on the plane at the sensor's height."""
    out = np.tile(np.eye(4), (len(x), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = x, y, _HEIGHT
    return out


def _loop_route(n: int, laps: float, radius: float, start: F64 | None = None) -> F64:
    """Ground truth: ``laps`` times round a circle, counter-clockwise, from ``start`` (4x4)."""
    a = np.linspace(0.0, 2 * math.pi * laps, n)
    poses = _planar(radius * np.sin(a), radius * (1 - np.cos(a)), a)
    return poses if start is None else start @ poses


def _odometry(truth: F64, seed: int, scale: float = 1.01, yaw_bias: float = 6e-4) -> F64:
    """Wheel odometry of ``truth``: its steps with a scale error, a yaw-rate bias and noise,
    integrated from the identity (each session's odometry frame is its own)."""
    rng = np.random.default_rng(seed)
    steps = np.linalg.inv(truth[:-1]) @ truth[1:]
    out = [np.eye(4)]
    for step in steps:
        dx, dy = step[0, 3] * scale, step[1, 3] * scale
        dyaw = math.atan2(step[1, 0], step[0, 0]) + yaw_bias + rng.normal(0, 2e-4)
        out.append(out[-1] @ _planar(np.array([dx]), np.array([dy]), np.array([dyaw]))[0])
    odom = np.array(out)
    odom[:, 2, 3] = _HEIGHT
    return odom


@dataclass
class Session:
    name: str
    truth: F64
    odometry: F64

    @property
    def seq(self) -> npt.NDArray[np.int64]:
        return np.arange(len(self.truth), dtype=np.int64) * 2  # not ids: seq need not be dense


def _fixed_lists(values: npt.NDArray[np.generic], size: int) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), size)


def _write_index(root: Path, sessions: Sequence[Session], *, truth: bool = False) -> Path:
    """An index of the sessions (odometry poses, or the ground truth), real part files; a
    pose that is NaN is written as nulls, as the index writes a scan without a pose."""
    schema = table_schema("descriptors", dim=4, signature=8)
    for number, s in enumerate(sessions):
        poses = s.truth if truth else s.odometry
        n = len(poses)
        posed = np.isfinite(poses).all(axis=(1, 2))
        q = np.full((n, 4), np.nan)
        q[posed] = np.array([matrix_to_quat(p)[0] for p in poses[posed]]).reshape(-1, 4)
        fields = np.concatenate([poses[:, :3, 3], q], axis=1)
        stamps = _EPOCH + number * 10**12 + np.arange(n) * 100_000_000
        columns = {
            "session": [s.name] * n,
            "log": [f"/logs/{s.name}.mcap"] * n,
            "topic": ["/points"] * n,
            "seq": s.seq,
            "stamp_ns": stamps + 7,
            "log_time_ns": stamps + 10**8,
            "frame_id": ["velodyne"] * n,
            "num_points": np.full(n, 1000, np.int32),
            "descriptor": _fixed_lists(np.zeros(4 * n, np.float32), 4),
            "yaw_signature": _fixed_lists(np.zeros(8 * n, np.uint8), 8),
        }
        for i, name in enumerate(["x", "y", "z", "qx", "qy", "qz", "qw"]):
            columns[name] = pa.array(fields[:, i], from_pandas=True)  # NaN: null
        table = pa.table({f.name: columns[f.name] for f in schema}, schema=schema)
        with PartWriter(IndexDir(root).part_path(s.name, "u0"), schema, {"test": True}) as w:
            w.write(table)
    return root


@dataclass(frozen=True)
class Match:
    """One matches row: db scan ``db_row`` of ``db``, query scan ``q_row`` of ``query``."""

    query: Session
    q_row: int
    db: Session
    db_row: int
    relative: F64 | None = None  # T_db_query; the ground truth's when None
    status: str | None = "verified"
    fitness: float | None = 0.1


def _write_matches(out: Path, matches: Sequence[Match]) -> Path:
    """Matches v2 parts, one per query session, every column of the schema."""
    schema = table_schema("matches")
    by_query: dict[str, list[Match]] = {}
    for m in matches:
        by_query.setdefault(m.query.name, []).append(m)
    for query, rows in by_query.items():
        cols: dict[str, list[object]] = {f.name: [] for f in schema}
        for rank, m in enumerate(rows):
            truth = np.linalg.inv(m.db.truth[m.db_row]) @ m.query.truth[m.q_row]
            rel = truth if m.relative is None else m.relative
            q, t = matrix_to_quat(rel)
            verified = None if m.status in (None, "unverifiable") else m.status == "verified"
            posed = m.status is not None
            row = {
                "query_session": query, "query_seq": int(m.query.seq[m.q_row]),
                "query_stamp_ns": 0, "db_session": m.db.name,
                "db_seq": int(m.db.seq[m.db_row]), "db_stamp_ns": 0, "rank": rank,
                "distance": 0.1, "yaw_deg": None, "geo_distance_m": None, "is_true": None,
                "verify_status": m.status, "verify_reason": None, "verified": verified,
                "converged": posed, "iterations": 5 if posed else None,
                "fitness": m.fitness if posed else None, "inlier_ratio": 0.9 if posed else None,
                "rel_x": t[0] if posed else None, "rel_y": t[1] if posed else None,
                "rel_z": t[2] if posed else None, "rel_qx": q[0] if posed else None,
                "rel_qy": q[1] if posed else None, "rel_qz": q[2] if posed else None,
                "rel_qw": q[3] if posed else None, "pose_error_m": None, "pose_error_deg": None,
            }  # fmt: skip
            for name, value in row.items():
                cols[name].append(value)
        write_part(out, query, pa.table(cols, schema=schema), {"mode": "test"})
    return out


def _revisits(query: Session, db: Session, *, every: int = 4, within: float = 2.0,
              gap: int = 60, rng: np.random.Generator | None = None) -> list[Match]:  # fmt: skip
    """Exact loops (ground truth relative poses, a little noise) between scans that the ground
    truth puts within ``within`` m of each other (at least ``gap`` scans apart in a session)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for i in range(0, len(query.truth), every):
        d = np.linalg.norm(db.truth[:, :2, 3] - query.truth[i, :2, 3], axis=1)
        if query is db:
            d[max(0, i - gap) :] = np.inf  # its own past only
        j = int(np.argmin(d))
        if d[j] < within:
            rel = np.linalg.inv(db.truth[j]) @ query.truth[i]
            rel[:2, 3] += rng.normal(0.0, 0.02, 2)
            out.append(Match(query, i, db, j, relative=rel, fitness=float(rng.uniform(0.05, 0.2))))
    return out


def _truths(sessions: Sequence[Session]) -> dict[str, Trajectory]:
    return {
        s.name: Trajectory(s.name, s.seq, np.zeros(len(s.seq), np.int64), s.truth) for s in sessions
    }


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
    shifted = Trajectory("other", truth.seq, truth.stamp_ns, moved.poses)
    err = trajectory_error({"drive": moved, "other": shifted}, {"drive": truth, "other": truth})
    assert err.per_session == pytest.approx({"drive": 0.0, "other": 0.0}, abs=1e-9)
    assert err.separate == pytest.approx(0.0, abs=1e-9) and err.joint == pytest.approx(
        0.0, abs=1e-9
    )
    apart = Trajectory("other", truth.seq, truth.stamp_ns, truth.poses)
    err = trajectory_error({"drive": moved, "other": apart}, {"drive": truth, "other": truth})
    assert err.separate == pytest.approx(0.0, abs=1e-9) and err.joint > 1.0
    assert err.scans == {"drive": 400, "other": 400}
