"""Ground truth from the poses: which queries have a true match in the database they searched.

A database scan is a true match for a query when their sensor positions are within the
radius (3-D, inclusive). A brute-force check costs queries x database; fleets need
better, so a k-d tree (scipy's ``cKDTree``) answers it. Where only some of the scans near a
query count (loop closure's window, every session but the query's own), the tree is asked
for the nearest few and then more, until one of them counts or the radius holds no more:
the answer is exact, and the usual case (another session drove past) costs one query.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

__all__ = ["Allowed", "SpatialIndex"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]
#: ``allowed(query rows [M], candidate rows [M, K]) -> [M, K]``: does the candidate count.
Allowed = Callable[[I64, I64], Bool]

_FIRST_K = 16
_GROWTH = 4
_THREADED = 200_000


class SpatialIndex:
    """The scans of a database by position (rows without a pose are left out)."""

    def __init__(self, xyz: npt.ArrayLike) -> None:
        from scipy.spatial import cKDTree

        points = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        finite = np.isfinite(points).all(axis=1)
        self._rows: I64 = np.flatnonzero(finite).astype(np.int64)  # tree index -> row
        self._points = points
        self._tree = cKDTree(points[finite]) if self._rows.size else None

    def __len__(self) -> int:
        return int(self._rows.size)

    def any_within(
        self, query_xyz: npt.ArrayLike, radius: float, allowed: Allowed | None = None
    ) -> Bool:
        """[Q] whether each query has a database scan within ``radius`` (that ``allowed``
        accepts, when given). Queries without a pose have none."""
        q = np.asarray(query_xyz, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(q), dtype=bool)
        todo = np.flatnonzero(np.isfinite(q).all(axis=1))
        if self._tree is None or not todo.size:
            return out
        # The tree's bound is a hair wide; the exact test (<= radius) is done here.
        bound = radius * (1 + 1e-9) + 1e-12
        k = 1 if allowed is None else min(_FIRST_K, len(self))
        while todo.size:
            workers = -1 if len(todo) * k > _THREADED else 1  # threads cost more than small asks
            dist, idx = self._tree.query(q[todo], k=k, distance_upper_bound=bound, workers=workers)
            dist, idx = dist.reshape(len(todo), -1), idx.reshape(len(todo), -1)
            inside = idx < len(self)
            rows = self._rows[np.where(inside, idx, 0)]
            gap = np.linalg.norm(self._points[rows] - q[todo][:, None, :], axis=2)
            near = inside & (gap <= radius)
            if allowed is not None:
                near &= allowed(todo, rows)
            found = near.any(axis=1)
            out[todo[found]] = True
            # Unsettled: nothing that counts yet, and the radius may hold more than was asked.
            more = ~found & inside[:, -1] & (k < len(self))
            todo = todo[more]
            k = min(k * _GROWTH, len(self))
        return out
