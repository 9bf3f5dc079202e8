"""Pose-graph optimisation with GTSAM: loop closures pull drifting odometry straight, and
sessions recorded on other days into one frame, the anchor session's.

Why the merge first: each session's odometry starts at its own origin, so the initial values
of two drives of the same street can be kilometres and half a turn apart, far outside where
Levenberg-Marquardt converges. Walking outward from the anchor over the sessions that
verified loops connect, each newly reached session is moved rigidly into the anchor's frame
by the consensus of its loop edges (a false verified edge disagrees with the others and is
outvoted). Sessions that no loop reaches keep their own frame, are held by a weak prior on
their first vertex and are reported as unconnected.

Factors: a BetweenFactorPose3 per edge (loop edges under a robust kernel, Cauchy by default,
so that one false verified loop cannot bend the map), a PriorFactorPose3 on the anchor's first
vertex. After a solve, loops left far outside their noise are dropped and the rest solved
again (see :class:`OptimizeSettings`). GTSAM's Pose3 tangent is rotation first, then
translation; the graph's information matrices (g2o order, translation first) are permuted on
the way in. Errors are GTSAM's: 0.5 * the sum of each factor's (robust) squared whitened
residual.

TUM output: ``stamp x y z qx qy qz qw`` per line, stamp in seconds (from ``stamp_ns``, exact
to the nanosecond), positions in m, in the anchor's frame (or the session's own for an
unconnected one).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field
from scipy.spatial.transform import Rotation

from cvtstream.config import Settings
from cvtstream.errors import ConfigError, InvalidArgumentError
from cvtstream.geometry import inverse, rotation_z
from cvtstream.posegraph.gnss import GnssPriors
from cvtstream.posegraph.graph import (
    Edges,
    NoiseModel,
    PoseGraph,
    SessionTrajectory,
    odometry_information,
)
from cvtstream.sources.pose_files import write_pose_file

__all__ = [
    "OptimizeSettings",
    "OptimizedGraph",
    "gnss_placement",
    "measured_odometry",
    "merge_sessions",
    "optimize",
    "write_tum",
]

F64 = npt.NDArray[np.float64]

#: g2o order (t, r) -> GTSAM's Pose3 tangent order (r, t).
_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])
_CANDIDATES = 256


class OptimizeSettings(Settings):
    """How the graph is solved.

    ``kernel`` and ``kernel_width`` (in whitened units: sigmas) shape the loop edges' robust
    loss; ``merge_inlier_m`` is how far (m) a loop edge's implied position may be from the
    consensus placement of its session and still vote for it; ``anchor_sigma`` and
    ``free_sigma`` (m and rad alike) are the priors on the anchor's first vertex and on the
    first vertex of each unconnected group of sessions.

    ``reject_chi2``: after a solve, loop edges whose squared Mahalanobis distance (without
    the kernel) exceeds it are dropped and the rest solved again, up to ``reject_rounds``
    times. The kernel alone keeps a few false loops from bending the map, but a run of false
    loops along an aliased street (facades alike tens of metres further on, each registering
    well) still pulls a little each; at the first solution they stand out by tens of sigmas
    (``benchmarks/bench_posegraph.py``: all 177 false loops of three fleets dropped, no true
    one). The default is the chi-square 99.9 % point of 6 degrees of freedom; None keeps
    every loop.
    """

    what: ClassVar[str] = "optimize settings"

    kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    kernel_width: float = Field(default=1.0, gt=0.0)
    max_iterations: int = Field(default=100, ge=1)
    relative_error_tol: float = Field(default=1e-6, gt=0.0)
    merge_inlier_m: float = Field(default=5.0, gt=0.0)
    anchor_sigma: float = Field(default=1e-4, gt=0.0)
    free_sigma: float = Field(default=1e3, gt=0.0)
    reject_chi2: float | None = Field(default=22.458, gt=0.0)
    reject_rounds: int = Field(default=3, ge=0)


@dataclass
class OptimizedGraph:
    """What :func:`optimize` found.

    ``graph`` is the graph as solved: the one given, with its odometry edges' information
    measured from the loops when its noise model says so (then ``graph.noise`` holds the
    sigmas used, ``odometry="fixed"``).

    ``poses`` and ``initial`` (session -> [N, 4, 4] world_from_sensor) are the optimised and
    the merged initial values; ``merged`` lists the sessions in the anchor's frame (the anchor
    first), ``unconnected`` those no verified loop links to it (each still in its own frame,
    or its group's). ``rejected`` holds the indices (into ``graph.loops``) of the loop edges
    dropped as outliers (see :class:`OptimizeSettings`). Errors are GTSAM's (see the module
    docstring): ``initial_error`` of the whole graph at the merged initial values,
    ``final_error`` of the graph without the rejected loops at the solution; ``iterations``
    counts every solve's; ``seconds`` is the whole of :func:`optimize`. With GNSS priors,
    ``datum`` (latitude, longitude, altitude) is the origin of the east-north-up frame the
    merged sessions are in, and ``gnss_priors`` counts the priors used.
    """

    graph: PoseGraph
    anchor: str
    poses: dict[str, F64]
    initial: dict[str, F64]
    merged: list[str]
    unconnected: list[str]
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    settings: OptimizeSettings = field(default_factory=OptimizeSettings)
    rejected: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    datum: tuple[float, float, float] | None = None
    gnss_priors: int = 0

    def trajectories(self, *, initial: bool = False) -> dict[str, SessionTrajectory]:
        """The optimised (or merged initial) poses as trajectories, for ATE and plots."""
        source = self.initial if initial else self.poses
        return {s: t.with_poses(source[s]) for s, t in self.graph.vertices.items()}


def _chordal_mean(rotations: F64) -> F64:
    """The rotation closest (Frobenius) to the mean of ``rotations`` [K, 3, 3]."""
    u, _, vt = np.linalg.svd(rotations.sum(axis=0))
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)) or 1.0)])
    out: F64 = u @ d @ vt
    return out


def _placement(implied: F64, own: F64, fitness: F64, inlier_m: float) -> F64:
    """world_from_own for a session: its loop edges say where some of its vertices are in the
    world (``implied`` [E, 4, 4]) and where they are in its own frame (``own``). The
    candidate (one edge's transform) most other edges agree with, refined over those."""
    per_edge = implied @ inverse(own)
    order = np.argsort(np.where(np.isfinite(fitness), fitness, np.inf), kind="stable")
    candidates = per_edge[order[:_CANDIDATES]]
    p, w = own[:, :3, 3], implied[:, :3, 3]
    moved = np.einsum("cij,ej->cei", candidates[:, :3, :3], p) + candidates[:, None, :3, 3]
    residual = np.linalg.norm(moved - w[None], axis=2)  # [C, E]
    votes = (residual < inlier_m).sum(axis=1)
    best = int(np.lexsort((np.median(residual, axis=1), -votes))[0])
    inliers = residual[best] < inlier_m
    if not inliers.any():
        out: F64 = candidates[best]
        return out
    r = _chordal_mean(per_edge[inliers][:, :3, :3])
    placed = np.eye(4)
    placed[:3, :3] = r
    placed[:3, 3] = (w[inliers] - p[inliers] @ r.T).mean(axis=0)
    return placed


def merge_sessions(
    graph: PoseGraph,
    anchor: str,
    inlier_m: float = 5.0,
    placed: Mapping[str, F64] | None = None,
) -> tuple[dict[str, F64], list[str], list[str], list[str]]:
    """Move sessions rigidly into one frame over their loop edges (breadth first): the
    anchor's, or, when ``placed`` gives some sessions' world_from_own already (from GNSS),
    theirs.

    Returns (world_from_own per session, merged sessions in the order reached, unconnected
    sessions, the first session of each group not reached from the first).
    """
    names = graph.sessions
    owner = graph.owner()
    own = graph.pose_array()
    loops: Edges = graph.loops
    s_src, s_tgt = owner[loops.source], owner[loops.target]
    cross = s_src != s_tgt
    neighbours: dict[int, set[int]] = {i: set() for i in range(len(names))}
    for a, b in zip(s_src[cross].tolist(), s_tgt[cross].tolist(), strict=True):
        neighbours[a].add(b)
        neighbours[b].add(a)
    placement = {names.index(s): p for s, p in (placed or {}).items()}
    roots: list[int] = []
    reached: list[int] = []

    def grow(group: list[int]) -> None:
        roots.append(group[0])
        reached.extend(group)
        queue = deque(group)
        while queue:
            here = queue.popleft()
            for there in sorted(neighbours[here]):
                if there in placement:
                    continue
                placement[there] = _place(graph, own, owner, placement, there, inlier_m)
                reached.append(there)
                queue.append(there)

    if placement:
        grow(sorted(placement))
    for root in [names.index(anchor), *range(len(names))]:
        if root not in placement:
            placement[root] = np.eye(4)
            grow([root])
    anchor_group = _group(reached, roots, 0)
    merged = [names[i] for i in anchor_group]
    unconnected = [names[i] for i in reached if i not in set(anchor_group)]
    return (
        {names[i]: placement[i] for i in range(len(names))},
        merged,
        unconnected,
        [names[r] for r in roots[1:]],
    )


def _group(reached: list[int], roots: list[int], k: int) -> list[int]:
    """The sessions of the ``k``-th group (reached lists groups one after the other)."""
    start = reached.index(roots[k])
    end = reached.index(roots[k + 1]) if k + 1 < len(roots) else len(reached)
    return reached[start:end]


def _place(
    graph: PoseGraph,
    own: F64,
    owner: npt.NDArray[np.int64],
    placement: dict[int, F64],
    session: int,
    inlier_m: float,
) -> F64:
    """world_from_own of ``session`` from its loop edges to sessions placed already."""
    loops = graph.loops
    placed = np.array(sorted(placement))
    s_src, s_tgt = owner[loops.source], owner[loops.target]
    forward = (s_tgt == session) & np.isin(s_src, placed)  # placed db -> this query
    backward = (s_src == session) & np.isin(s_tgt, placed)
    src_f, tgt_b = loops.source[forward], loops.target[backward]

    def world(ids: npt.NDArray[np.int64]) -> F64:
        """Placed vertices' poses in the anchor's (or the group root's) frame."""
        frames = np.array([placement[int(s)] for s in owner[ids]]).reshape(-1, 4, 4)
        out: F64 = frames @ own[ids]
        return out

    implied_f = world(src_f) @ loops.measurement[forward]
    implied_b = world(tgt_b) @ inverse(loops.measurement[backward])
    implied = np.concatenate([implied_f, implied_b])
    mine = np.concatenate([own[loops.target[forward]], own[loops.source[backward]]])
    fitness = np.concatenate([loops.fitness[forward], loops.fitness[backward]])
    return _placement(implied, mine, fitness, inlier_m)


def measured_odometry(
    graph: PoseGraph, initial: Mapping[str, F64], sessions: list[str]
) -> NoiseModel | None:
    """The odometry sigmas the loops imply (see :class:`NoiseModel`), from what is left of
    each loop between ``sessions`` (the merged ones) at the rigidly merged ``initial`` values;
    None when too few loops say."""
    noise = graph.noise
    owner = graph.owner()
    inside = np.isin(owner, [graph.sessions.index(s) for s in sessions])
    loops = graph.loops.subset(inside[graph.loops.source] & inside[graph.loops.target])
    if noise.odometry != "from_loops" or len(loops) < noise.min_loops_to_measure:
        return None
    values = np.concatenate([initial[s] for s in graph.sessions])
    left = inverse(inverse(values[loops.source]) @ values[loops.target]) @ loops.measurement
    turn = Rotation.from_matrix(left[:, :3, :3]).as_rotvec()
    steps = math.sqrt(max(1.0, float(np.mean([len(graph.vertices[s]) for s in sessions]))))

    def per_step(values: F64, floor: float) -> float:
        return max(floor, float(np.median(values)) / steps)

    deg, floor_m = math.degrees(1.0), noise.odometry_floor_m
    return noise.model_copy(update={
        "odometry": "fixed",
        "odometry_sigma_m": per_step(np.linalg.norm(left[:, :2, 3], axis=1), floor_m),
        "odometry_vertical_sigma_m": per_step(np.abs(left[:, 2, 3]), floor_m),
        "odometry_sigma_deg": per_step(np.abs(turn[:, 2]) * deg, noise.odometry_floor_deg),
        "odometry_tilt_sigma_deg": per_step(
            np.linalg.norm(turn[:, :2], axis=1) * deg, noise.odometry_floor_deg
        ),
    })  # fmt: skip


def _gtsam() -> Any:
    try:
        import gtsam
    except ImportError as exc:
        raise ConfigError(
            "pose-graph optimisation needs GTSAM, which is not installed: "
            "pip install 'cvtstream[optimize]'"
        ) from exc
    return gtsam


def _information(info: F64) -> F64:
    out: F64 = info[np.ix_(_TO_GTSAM, _TO_GTSAM)]
    return out


def _robust(gtsam: Any, base: Any, settings: OptimizeSettings) -> Any:
    estimators = gtsam.noiseModel.mEstimator
    if settings.kernel == "none":
        return base
    kernel = (estimators.Cauchy if settings.kernel == "cauchy" else estimators.Huber).Create(
        settings.kernel_width
    )
    return gtsam.noiseModel.Robust.Create(kernel, base)


def optimize(
    graph: PoseGraph,
    *,
    anchor: str | None = None,
    settings: OptimizeSettings | None = None,
    gnss: GnssPriors | None = None,
) -> OptimizedGraph:
    """Merge the sessions into ``anchor``'s frame (the first session by default) and solve the
    graph with Levenberg-Marquardt. Needs GTSAM (``pip install 'cvtstream[optimize]'``).

    With ``gnss`` priors, the sessions they place (and those loops join to them) are solved
    in the priors' east-north-up frame instead, held by the priors rather than the anchor.
    """
    settings = settings or OptimizeSettings()
    if not graph.vertices:
        raise InvalidArgumentError("the pose graph has no vertices")
    anchor = anchor if anchor is not None else graph.sessions[0]
    if anchor not in graph.vertices:
        raise ConfigError(
            f"anchor session {anchor} is not in the pose graph (sessions: "
            f"{', '.join(graph.sessions)})"
        )
    gtsam = _gtsam()
    clock = time.perf_counter()
    placed = gnss_placement(graph, gnss) if gnss is not None else {}
    placement, merged, unconnected, free_roots = merge_sessions(
        graph, anchor, settings.merge_inlier_m, placed
    )
    first = graph.first_id
    initial = {s: placement[s] @ t.poses for s, t in graph.vertices.items()}
    # GNSS priors correct drift the loops between sessions cannot see, so the loops are no
    # measure of the odometry then.
    measured = None if placed else measured_odometry(graph, initial, merged)
    if measured is not None:
        info = np.repeat(odometry_information(measured)[None], len(graph.odometry), 0)
        odometry = Edges(graph.odometry.source, graph.odometry.target,
                         graph.odometry.measurement, info, graph.odometry.fitness)  # fmt: skip
        graph = dataclasses.replace(graph, odometry=odometry, noise=measured)
    values = gtsam.Values()
    for s in graph.sessions:
        for k, pose in enumerate(initial[s]):
            values.insert(first[s] + k, gtsam.Pose3(pose))
    fixed = gtsam.NonlinearFactorGraph()  # priors and odometry: never rejected
    tight = gtsam.noiseModel.Isotropic.Sigma(6, settings.anchor_sigma)
    loose = gtsam.noiseModel.Isotropic.Sigma(6, settings.free_sigma)
    used = 0
    if placed and gnss is not None:
        used = _add_gnss(gtsam, fixed, graph, gnss, merged)
    else:
        fixed.add(gtsam.PriorFactorPose3(first[anchor], gtsam.Pose3(initial[anchor][0]), tight))
    for s in free_roots:
        fixed.add(gtsam.PriorFactorPose3(first[s], gtsam.Pose3(initial[s][0]), loose))
    for factor in _between(gtsam, graph.odometry):
        fixed.add(factor)
    loops = _between(gtsam, graph.loops)
    robust = [f.cloneWithNewNoiseModel(_robust(gtsam, f.noiseModel(), settings)) for f in loops]
    active = np.arange(len(loops))
    rejected: list[int] = []
    iterations, start = 0, values
    initial_error = math.nan
    for _ in range(settings.reject_rounds + 1):
        factors = gtsam.NonlinearFactorGraph(fixed)
        for k in active.tolist():
            factors.add(robust[k])
        if math.isnan(initial_error):
            initial_error = float(factors.error(values))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(settings.max_iterations)
        params.setRelativeErrorTol(settings.relative_error_tol)
        optimizer = gtsam.LevenbergMarquardtOptimizer(factors, start, params)
        result = optimizer.optimize()
        iterations += int(optimizer.iterations())
        if settings.reject_chi2 is None:
            break
        # Squared Mahalanobis distance of each loop at the solution (without the kernel).
        d2 = np.array([2.0 * loops[k].error(result) for k in active.tolist()])
        out = d2 > settings.reject_chi2
        if not out.any():
            break
        rejected += active[out].tolist()
        active, start = active[~out], result
    poses = {
        s: np.array([result.atPose3(first[s] + k).matrix() for k in range(len(t))]).reshape(
            -1, 4, 4
        )
        for s, t in graph.vertices.items()
    }
    return OptimizedGraph(
        graph=graph,
        anchor=anchor,
        poses=poses,
        initial=initial,
        merged=merged,
        unconnected=unconnected,
        iterations=iterations,
        initial_error=initial_error,
        final_error=float(factors.error(result)),
        seconds=time.perf_counter() - clock,
        settings=settings,
        rejected=np.array(sorted(rejected), dtype=np.int64),
        datum=gnss.datum if placed and gnss is not None else None,
        gnss_priors=used,
    )


def gnss_placement(graph: PoseGraph, gnss: GnssPriors, min_extent_m: float = 5.0) -> dict[str, F64]:
    """world_from_own (the datum's ENU frame) of each session whose priors fix it: a yaw and a
    translation fitted (least squares) from its antennas' odometry positions to their fixes.
    A session whose priors span less than ``min_extent_m`` (the diagonal of their box) is not
    placed by them (its heading is not determined) and is merged over its loops instead."""
    owner, own = graph.owner(), graph.pose_array()
    out: dict[str, F64] = {}
    for i, session in enumerate(graph.sessions):
        mine = owner[gnss.vertex] == i
        if mine.sum() < 2:
            continue
        p = own[gnss.vertex[mine]]
        a = np.einsum("kij,kj->ki", p[:, :3, :3], gnss.lever_m[mine]) + p[:, :3, 3]
        b = gnss.enu[mine]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        if np.linalg.norm(np.ptp(b[:, :2], axis=0)) < min_extent_m:
            continue
        h = (a - ca)[:, :2].T @ (b - cb)[:, :2]
        yaw = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        placed = rotation_z(yaw)
        placed[:3, 3] = cb - placed[:3, :3] @ ca
        out[session] = placed
    return out


def _add_gnss(
    gtsam: Any,
    factors: Any,
    graph: PoseGraph,
    gnss: GnssPriors,
    merged: list[str],
) -> int:
    """A GPSFactorArm per prior of the sessions in the priors' frame (Huber kernel)."""
    owner = graph.owner()
    inside = np.isin(owner[gnss.vertex], [graph.sessions.index(s) for s in merged])
    kernel = gtsam.noiseModel.mEstimator.Huber.Create(gnss.settings.kernel_width)
    for k in np.flatnonzero(inside).tolist():
        noise = gtsam.noiseModel.Robust.Create(
            kernel, gtsam.noiseModel.Diagonal.Sigmas(gnss.sigma_m[k])
        )
        factors.add(gtsam.GPSFactorArm(int(gnss.vertex[k]), gnss.enu[k], gnss.lever_m[k], noise))
    return int(inside.sum())


def _between(gtsam: Any, edges: Edges) -> list[Any]:
    """A BetweenFactorPose3 per edge, Gaussian, information permuted to GTSAM's order."""
    out = []
    for k in range(len(edges)):
        noise = gtsam.noiseModel.Gaussian.Information(_information(edges.information[k]))
        z = gtsam.Pose3(edges.measurement[k])
        out.append(gtsam.BetweenFactorPose3(int(edges.source[k]), int(edges.target[k]), z, noise))
    return out


def write_tum(optimized: OptimizedGraph, folder: str | Path) -> list[Path]:
    """One ``SESSION.tum`` per session in ``folder``, each whole or not at all."""
    root = Path(folder)
    return [
        write_pose_file(root / f"{session}.tum", trajectory.stamp_ns, optimized.poses[session])
        for session, trajectory in optimized.graph.vertices.items()
    ]
