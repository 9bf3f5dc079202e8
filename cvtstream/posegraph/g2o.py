"""A pose graph as g2o text: what g2o, GTSAM (``readG2o``), Ceres' examples and most SLAM tools
read, so a graph built here can be optimised or inspected anywhere.

Lines (3-D, quaternions ``qx qy qz qw``, metres)::

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I16 I22 ... I66
    FIX id

An edge measures ``inv(P_i) @ P_j``; its information's upper triangle (21 numbers, row by
row) is in g2o's order, translation first, then rotation, with the rotation block on the
rotation vector (rad) as GTSAM's reader takes it. Vertices hold the index's poses, each
session in its own pose frame, unless other values (an optimised graph's) are given; ``FIX``
names the first vertex, the gauge g2o's optimiser keeps. Numbers are written in Python's
shortest round-tripping form, so reading the file back gives the same floats.

g2o has no place for what a vertex is, so a vertex map (CSV, :data:`VERTEX_MAP_COLUMNS`, a
row per vertex in id order) says which scan each one is: a file any tool reads, where g2o
comments are dropped or refused by some readers.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.atomic import atomic_file, write_lines_atomic
from cvtstream.errors import InvalidArgumentError, SourceError
from cvtstream.geometry import pose_from_quat
from cvtstream.posegraph.graph import Edges, PoseGraph
from cvtstream.sources.pose_files import tum_fields

__all__ = ["VERTEX_MAP_COLUMNS", "read_g2o_vertices", "write_g2o", "write_vertex_map"]

VERTEX_MAP_COLUMNS = ("vertex", "session", "topic", "seq", "stamp_ns")
_UPPER = np.triu_indices(6)


def _number(value: float) -> str:
    return repr(float(value))


def _edge_lines(edges: Edges) -> Iterator[str]:
    for k in range(len(edges)):
        info = " ".join(_number(v) for v in edges.information[k][_UPPER])
        yield (
            f"EDGE_SE3:QUAT {int(edges.source[k])} {int(edges.target[k])} "
            f"{tum_fields(edges.measurement[k])} {info}\n"
        )


def _lines(graph: PoseGraph, values: npt.NDArray[np.float64]) -> Iterator[str]:
    for vertex in range(len(values)):
        yield f"VERTEX_SE3:QUAT {vertex} {tum_fields(values[vertex])}\n"
    if len(values):
        yield "FIX 0\n"
    yield from _edge_lines(graph.odometry)
    yield from _edge_lines(graph.loops)


def write_g2o(
    graph: PoseGraph,
    out: str | Path,
    *,
    values: Mapping[str, npt.NDArray[np.float64]] | None = None,
) -> Path:
    """Write ``graph`` to ``out`` (whole or not at all: written beside it, fsynced, renamed).

    ``values`` (session -> [N, 4, 4], e.g. :attr:`OptimizedGraph.poses`) replaces the vertex
    poses; the edges are the graph's either way.
    """
    path = Path(out)
    if values is None:
        poses = graph.pose_array()
    else:
        missing = [s for s in graph.sessions if s not in values]
        if missing:
            raise InvalidArgumentError(f"values lack session {', '.join(missing)}")
        poses = np.concatenate([np.asarray(values[s], np.float64) for s in graph.sessions])
        if poses.shape != (graph.num_vertices, 4, 4):
            raise InvalidArgumentError(
                f"values hold {poses.shape[0]} poses, the graph {graph.num_vertices} vertices"
            )
    return write_lines_atomic(path, _lines(graph, poses))


def write_vertex_map(graph: PoseGraph, out: str | Path) -> Path:
    """The scan behind each vertex, as CSV (whole or not at all)."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(VERTEX_MAP_COLUMNS)
    vertex = 0
    for name, trajectory in graph.vertices.items():
        for seq, stamp in zip(trajectory.seq.tolist(), trajectory.stamp_ns.tolist(), strict=True):
            writer.writerow((vertex, name, trajectory.topic or "", seq, stamp))
            vertex += 1
    path = Path(out)
    with atomic_file(path) as f:
        f.write(text.getvalue().encode("utf-8"))
    return path


def read_g2o_vertices(path: str | Path) -> dict[int, npt.NDArray[np.float64]]:
    """The ``VERTEX_SE3:QUAT`` poses of a g2o file by id (edges and other lines are passed
    over), for exporting a graph's values as trajectories."""
    out: dict[int, npt.NDArray[np.float64]] = {}
    try:
        with open(path, encoding="ascii") as f:
            for number, line in enumerate(f, 1):
                if not line.startswith("VERTEX_SE3:QUAT"):
                    continue
                fields = line.split()
                if len(fields) != 9:
                    raise SourceError(path, f"line {number}: VERTEX_SE3:QUAT needs 8 numbers")
                try:
                    x, y, z, qx, qy, qz, qw = (float(v) for v in fields[2:])
                    vertex = int(fields[1])
                except ValueError:
                    raise SourceError(path, f"line {number}: not a number") from None
                pose = pose_from_quat(qx, qy, qz, qw, x, y, z)
                if pose is None:
                    raise SourceError(path, f"line {number}: not a pose (zero quaternion)")
                out[vertex] = pose
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(path, f"cannot read the g2o file: {exc}") from exc
    if not out:
        raise SourceError(path, "no VERTEX_SE3:QUAT line: not a 3-D g2o pose graph")
    return out
