"""A pose graph built from an index (the scans' poses) and a matches folder (verified loops).

Why: the index's poses are odometry, which drifts, and every session's odometry starts at its
own origin; verified matches say where two scans really were relative to each other. The
graph holds both, for g2o files (:mod:`.g2o`) and for GTSAM (:mod:`.optimize`).

Conventions (those of :mod:`cvtstream.geometry`): poses are 4x4 float64
``world_from_sensor`` in metres, each in the world frame of its own session's pose source;
quaternions are ``(x, y, z, w)``. An edge from vertex ``i`` to vertex ``j`` measures
``T_ij = inv(P_i) @ P_j`` (j's pose in i's frame), as g2o's EDGE_SE3:QUAT does. Information
matrices are 6x6 in g2o's order: translation (x, y, z, m) first, then rotation (a rotation
vector, rad), which is how GTSAM's g2o reader takes them.

Vertex ids are consecutive integers over the sessions (in the index's order, or the order
asked for), each session's scans in ``seq`` order.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from pydantic import Field

from cvtstream.config import Settings
from cvtstream.errors import ConfigError, SourceError
from cvtstream.geometry import inverse
from cvtstream.retrieval.matches import iter_parts
from cvtstream.retrieval.matching import select
from cvtstream.store.descriptors import pose_matrices, read_session
from cvtstream.store.importer import imported
from cvtstream.store.index_dir import IndexDir

__all__ = [
    "Edges",
    "NoiseModel",
    "PoseGraph",
    "SessionTrajectory",
    "build_graph",
    "loop_information",
    "odometry_information",
    "read_trajectories",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

POSE_COLUMNS = ["seq", "stamp_ns", "x", "y", "z", "qx", "qy", "qz", "qw"]
MATCH_COLUMNS = [
    "query_session",
    "query_seq",
    "db_session",
    "db_seq",
    "verify_status",
    "verified",
    "fitness",
    "rel_x",
    "rel_y",
    "rel_z",
    "rel_qx",
    "rel_qy",
    "rel_qz",
    "rel_qw",
]


class NoiseModel(Settings):
    """How sure each edge is (standard deviations, per axis).

    Odometry, per step between consecutive scans and in the sensor's frame: a sigma along x and
    y, along z, in yaw, and in roll and pitch. How good odometry is depends on where the
    index's poses came from (wheel odometry drifts by metres, a SLAM result or the ground truth
    hardly at all), so by default (``odometry="from_loops"``) :func:`~cvtstream.posegraph.
    optimize` measures it: with the sessions merged rigidly over their loops, what is left of
    each loop (the median over all of them, per axis group) is the drift the odometry
    gathered, which over a session of N steps is a random walk of N steps, so each step's
    sigma is that over sqrt(N) (never below ``odometry_floor_m`` and ``odometry_floor_deg``).
    Fewer than ``min_loops_to_measure`` loops, GNSS priors (which correct drift that loops
    between sessions cannot see), or ``odometry="fixed"`` give the fixed sigmas:
    ``odometry_sigma_m`` along x and y, ``odometry_vertical_sigma_m`` along z,
    ``odometry_sigma_deg`` in yaw and ``odometry_tilt_sigma_deg`` in roll and pitch (5 cm,
    1 cm, 0.2 and 0.02 degrees: wheel odometry a few per cent off in scale, a vehicle whose
    height and tilt barely change between two scans). The g2o file of the graph as built
    holds the fixed sigmas; the solved one holds those used.

    Why: odometry looser than it is lets the solution bend each trajectory to fit the loops'
    own errors (registration leaves centimetres along the street and tenths of a degree of
    roll and pitch, which need not average out), and a bend of a few hundredths of a degree a
    step costs nothing under a sigma of 0.2 degrees while it lifts a street's far end by
    decimetres. With 5 cm and 0.2 degrees on every axis, ground-truth poses came out of the
    solver 0.16-0.27 m off (RMSE, up to 0.09 m of it a height bias) on five HDL-32E sessions;
    measured from the loops, 0.02-0.04 m, while drifting wheel odometry is corrected as much
    as before (``benchmarks/bench_posegraph.py``).

    Loops: the registration's fitness (RMS inlier distance, m) sets the translation sigma,
    ``sigma_t = max(fitness, loop_floor_m)``; the rotation sigma is the angle that moves a
    point ``loop_lever_m`` away by that much, ``sigma_r = sigma_t / loop_lever_m`` rad. A
    verified row without a fitness gets ``loop_missing_m``.
    """

    what: ClassVar[str] = "noise model"

    odometry: Literal["from_loops", "fixed"] = "from_loops"
    odometry_sigma_m: float = Field(default=0.05, gt=0.0)
    odometry_vertical_sigma_m: float = Field(default=0.01, gt=0.0)
    odometry_sigma_deg: float = Field(default=0.2, gt=0.0)
    odometry_tilt_sigma_deg: float = Field(default=0.02, gt=0.0)
    loop_floor_m: float = Field(default=0.05, gt=0.0)
    loop_lever_m: float = Field(default=10.0, gt=0.0)
    loop_missing_m: float = Field(default=0.5, gt=0.0)
    odometry_floor_m: float = Field(default=0.001, gt=0.0)
    odometry_floor_deg: float = Field(default=0.001, gt=0.0)
    min_loops_to_measure: int = Field(default=10, ge=1)

    def odometry_sigmas(self) -> dict[str, float]:
        """The fixed odometry sigmas (m and degrees a step), for summaries."""
        return {"xy_m": self.odometry_sigma_m, "z_m": self.odometry_vertical_sigma_m,
                "yaw_deg": self.odometry_sigma_deg,
                "tilt_deg": self.odometry_tilt_sigma_deg}  # fmt: skip


def odometry_information(noise: NoiseModel) -> F64:
    """The 6x6 information (g2o order) of every odometry edge."""
    tilt, yaw = math.radians(noise.odometry_tilt_sigma_deg), math.radians(noise.odometry_sigma_deg)
    sigmas = [noise.odometry_sigma_m] * 2 + [noise.odometry_vertical_sigma_m, tilt, tilt, yaw]
    return np.diag(1.0 / np.square(sigmas))


def loop_information(fitness: npt.ArrayLike, noise: NoiseModel) -> F64:
    """[E, 6, 6] information (g2o order) of loop edges from their fitness (m; NaN: none)."""
    f = np.asarray(fitness, dtype=np.float64).reshape(-1)
    sigma_t = np.where(np.isfinite(f), np.maximum(f, noise.loop_floor_m), noise.loop_missing_m)
    sigma_r = sigma_t / noise.loop_lever_m
    sigmas = np.concatenate(
        [np.repeat(sigma_t[:, None], 3, 1), np.repeat(sigma_r[:, None], 3, 1)], axis=1
    )
    out = np.zeros((len(f), 6, 6))
    out[:, range(6), range(6)] = 1.0 / np.square(sigmas)
    return out


@dataclass(frozen=True)
class SessionTrajectory:
    """One session's posed scans in ``seq`` order: ``poses`` [N, 4, 4] world_from_sensor;
    ``topic`` the point cloud topic they came from (None for an import without one)."""

    session: str
    seq: I64
    stamp_ns: I64
    poses: F64
    topic: str | None = None

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    @property
    def positions(self) -> F64:
        """[N, 3] sensor positions, m."""
        return self.poses[:, :3, 3]

    def with_poses(self, poses: F64) -> SessionTrajectory:
        return SessionTrajectory(self.session, self.seq, self.stamp_ns, poses, self.topic)


_EDGE_FIELDS = ("source", "target", "measurement", "information", "fitness")


@dataclass(frozen=True)
class Edges:
    """Edges as arrays: ``measurement`` [E, 4, 4] is T_source_target, ``information``
    [E, 6, 6] in g2o order, ``fitness`` [E] the registration's (NaN for odometry)."""

    source: I64
    target: I64
    measurement: F64
    information: F64
    fitness: F64

    def __len__(self) -> int:
        return int(self.source.shape[0])

    def subset(self, which: npt.ArrayLike) -> Edges:
        """The edges ``which`` (a boolean mask or indices) selects."""
        keep = np.asarray(which)
        return Edges(*(getattr(self, name)[keep] for name in _EDGE_FIELDS))

    @staticmethod
    def empty() -> Edges:
        return Edges(
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 4, 4)),
            np.zeros((0, 6, 6)),
            np.zeros(0),
        )

    @staticmethod
    def concat(parts: Sequence[Edges]) -> Edges:
        if not parts:
            return Edges.empty()
        return Edges(*(np.concatenate([getattr(p, n) for p in parts]) for n in _EDGE_FIELDS))


@dataclass
class PoseGraph:
    """Vertices (each session's posed scans), odometry edges and loop edges.

    ``skipped`` counts what did not become part of the graph, by reason (scans without a pose,
    verified matches naming a scan or session outside the graph, or without a relative pose).
    """

    vertices: dict[str, SessionTrajectory]
    odometry: Edges
    loops: Edges
    noise: NoiseModel = field(default_factory=NoiseModel)
    skipped: dict[str, int] = field(default_factory=dict)

    @property
    def sessions(self) -> list[str]:
        return list(self.vertices)

    @property
    def first_id(self) -> dict[str, int]:
        """Each session's first vertex id."""
        out, at = {}, 0
        for name, trajectory in self.vertices.items():
            out[name] = at
            at += len(trajectory)
        return out

    @property
    def num_vertices(self) -> int:
        return sum(len(t) for t in self.vertices.values())

    def owner(self) -> I64:
        """[V] the index (in :attr:`sessions`) of each vertex's session."""
        counts = [len(t) for t in self.vertices.values()]
        return np.repeat(np.arange(len(counts), dtype=np.int64), counts)

    def pose_array(self) -> F64:
        """[V, 4, 4] every vertex's pose from the index, each in its own session's frame."""
        if not self.vertices:
            return np.zeros((0, 4, 4))
        return np.concatenate([t.poses for t in self.vertices.values()])

    def vertex_ids(self, session: str, seq: npt.ArrayLike) -> I64:
        """The vertex id of each of ``session``'s ``seq`` (-1 where the graph has none)."""
        wanted = np.asarray(seq, dtype=np.int64).reshape(-1)
        trajectory = self.vertices.get(session)
        if trajectory is None or not len(trajectory):
            return np.full(wanted.shape, -1, dtype=np.int64)
        at = np.clip(np.searchsorted(trajectory.seq, wanted), 0, len(trajectory) - 1)
        found = trajectory.seq[at] == wanted
        ids: I64 = np.where(found, at + self.first_id[session], -1).astype(np.int64)
        return ids


def read_trajectories(
    index_dir: str | Path,
    sessions: Sequence[str] | None = None,
    *,
    skipped: dict[str, int] | None = None,
) -> dict[str, SessionTrajectory]:
    """Each session's posed scans from an index, in seq order (the descriptors are never read);
    ``sessions`` takes names or globs, kept in the index's order.

    Scans without a pose are left out (and counted in ``skipped`` when given); a session with
    no posed scan at all is a :class:`ConfigError`: it was indexed without a pose source.
    """
    root = Path(index_dir)
    parts = IndexDir(root).sessions()
    out: dict[str, SessionTrajectory] = {}
    chosen = list(parts) if sessions is None else select(list(parts), sessions, str(root))
    for name in chosen:
        has_topic = "topic" in pq.read_schema(parts[name][0]).names
        table = read_session(parts[name], columns=POSE_COLUMNS + ["topic"] * has_topic)
        poses, ok = pose_matrices(table)
        if not ok.any():
            how = "index it with a pose source (--poses)"
            if imported(parts[name][0]) is not None:
                how = "import it with each scan's orientation (qx, qy, qz, qw) beside x, y, z"
            raise ConfigError(
                f"session {name} of {root} has no scan poses: {how} to build a pose graph"
            )
        seq = table.column("seq").to_numpy().astype(np.int64)[ok]
        stamp = table.column("stamp_ns").to_numpy().astype(np.int64)[ok]
        order = np.argsort(seq, kind="stable")
        if len(order) > 1 and (np.diff(seq[order]) == 0).any():
            raise SourceError(
                root,
                f"session {name} holds one seq twice; a pose graph needs "
                "each scan once (one topic per session)",
            )
        if skipped is not None and not ok.all():
            skipped["scan without a pose"] = skipped.get("scan without a pose", 0) + int(
                (~ok).sum()
            )
        topic = table.column("topic")[0].as_py() if has_topic and table.num_rows else None
        out[name] = SessionTrajectory(name, seq[order], stamp[order], poses[ok][order], topic)
    return out


def _odometry(vertices: Mapping[str, SessionTrajectory], noise: NoiseModel) -> Edges:
    """inv(P_i) @ P_{i+1} between consecutive scans of each session."""
    info = odometry_information(noise)
    parts, at = [], 0
    for trajectory in vertices.values():
        n = len(trajectory)
        if n > 1:
            p = trajectory.poses
            ids = np.arange(at, at + n - 1, dtype=np.int64)
            parts.append(
                Edges(
                    ids,
                    ids + 1,
                    inverse(p[:-1]) @ p[1:],
                    np.repeat(info[None], n - 1, 0),
                    np.full(n - 1, np.nan),
                )
            )
        at += n
    return Edges.concat(parts)


def _count(skipped: dict[str, int], reason: str, n: int) -> None:
    if n:
        skipped[reason] = skipped.get(reason, 0) + n


def _loops(
    graph: PoseGraph, matches_dir: str | Path, noise: NoiseModel, unverified_ok: bool
) -> Edges:
    """Verified matches as edges from the database scan to the query scan (T_db_query)."""
    only = set(graph.sessions)
    parts = []
    rows = judged = 0
    for _, table in iter_parts(matches_dir, only=only, columns=MATCH_COLUMNS):
        rows += table.num_rows
        judged += table.num_rows - table.column("verify_status").null_count
        table = table.filter(pc.fill_null(table.column("verified"), False))
        if not table.num_rows:
            continue
        relative, has = pose_matrices(table, "rel_")
        _count(graph.skipped, "verified match without a relative pose", int((~has).sum()))
        queries, dbs = table.column("query_session"), table.column("db_session")
        q_seq = table.column("query_seq").to_numpy().astype(np.int64)
        d_seq = table.column("db_seq").to_numpy().astype(np.int64)
        source = np.full(table.num_rows, -1, dtype=np.int64)
        target = np.full(table.num_rows, -1, dtype=np.int64)
        for name in set(pc.unique(queries).to_pylist()) | set(pc.unique(dbs).to_pylist()):
            is_query = pc.equal(queries, name).to_numpy(zero_copy_only=False)
            is_db = pc.equal(dbs, name).to_numpy(zero_copy_only=False)
            target[is_query] = graph.vertex_ids(name, q_seq[is_query])
            source[is_db] = graph.vertex_ids(name, d_seq[is_db])
        known = (source >= 0) & (target >= 0)
        _count(graph.skipped, "verified match outside the graph", int((has & ~known).sum()))
        same = known & (source == target)
        _count(graph.skipped, "verified match of a scan with itself", int((has & same).sum()))
        keep = has & known & ~same
        fitness = pc.fill_null(table.column("fitness").cast(pa.float64()), math.nan)
        f = fitness.to_numpy(zero_copy_only=False)[keep]
        parts.append(
            Edges(source[keep], target[keep], relative[keep], loop_information(f, noise), f)
        )
    if rows and not judged and not unverified_ok:
        raise ConfigError(
            f"{matches_dir}: none of its {rows} matches was verified, so there is no loop "
            "closure to build a pose graph from: make them with cvtstream match --verify"
        )
    return Edges.concat(parts)


def build_graph(
    index_dir: str | Path,
    matches_dir: str | Path,
    *,
    sessions: Sequence[str] | None = None,
    noise: NoiseModel | None = None,
    unverified_ok: bool = False,
) -> PoseGraph:
    """The pose graph of ``sessions`` (all the index's by default): a vertex per posed scan,
    odometry edges between consecutive scans, a loop edge per verified match.

    Matches of other sessions are ignored (counted in ``skipped``); ``matches_dir`` is the
    folder ``cvtstream match --verify --out`` wrote (holding ``matches/``). Matches that were
    never verified are a :class:`ConfigError` unless ``unverified_ok`` (GNSS priors hold the
    graph then): a graph from them would hold no loop at all, which looks like a fleet that
    never revisited a place.
    """
    noise = noise or NoiseModel()
    skipped: dict[str, int] = {}
    vertices = read_trajectories(index_dir, sessions, skipped=skipped)
    graph = PoseGraph(vertices, _odometry(vertices, noise), Edges.empty(), noise, skipped)
    graph.loops = _loops(graph, matches_dir, noise, unverified_ok)
    return graph
