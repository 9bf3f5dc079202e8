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
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.atomic import atomic_file
from cvtstream.errors import InvalidArgumentError
from cvtstream.geometry import matrix_to_quat
from cvtstream.posegraph.graph import Edges, PoseGraph

__all__ = ["pose_fields", "write_g2o"]

_UPPER = np.triu_indices(6)
_LINES_PER_WRITE = 4096


def _number(value: float) -> str:
    return repr(float(value))


def pose_fields(pose: npt.NDArray[np.float64]) -> str:
    """``x y z qx qy qz qw`` of a 4x4 pose."""
    q, t = matrix_to_quat(pose)
    return " ".join(_number(v) for v in (*t, *q))


def _edge_lines(edges: Edges) -> Iterator[str]:
    for k in range(len(edges)):
        info = " ".join(_number(v) for v in edges.information[k][_UPPER])
        yield (
            f"EDGE_SE3:QUAT {int(edges.source[k])} {int(edges.target[k])} "
            f"{pose_fields(edges.measurement[k])} {info}\n"
        )


def _lines(graph: PoseGraph, values: npt.NDArray[np.float64]) -> Iterator[str]:
    for vertex in range(len(values)):
        yield f"VERTEX_SE3:QUAT {vertex} {pose_fields(values[vertex])}\n"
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
    with atomic_file(path) as f:
        batch: list[str] = []
        for line in _lines(graph, poses):
            batch.append(line)
            if len(batch) >= _LINES_PER_WRITE:
                f.write("".join(batch).encode("ascii"))
                batch.clear()
        f.write("".join(batch).encode("ascii"))
    return path
