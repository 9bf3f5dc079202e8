"""The nearest database rows of a batch of queries, within row ranges: one FAISS call per
range (and block), never one per query. Queries and rows are the search index's keys
(:attr:`FleetIndex.keys`: the descriptors themselves, or a re-ranked method's first-stage key).

Both ways end alike: the candidates' distances are computed again with FAISS's own squared-L2
kernel (``fvec_L2sqr_by_idx``, what a flat index computes for one query) and sorted by
distance, then row, so exact search returns the very matches, distances included, of a flat
FAISS index searched query by query. ``limit`` bounds each query's rows (``row < limit[q]``:
loop closure's window); candidates are fetched with room for what it removes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.retrieval.fleet_index import FleetIndex

__all__ = ["Found", "compressed", "exact"]

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
Ranges = Sequence[tuple[int, int]]

BLOCK_ROWS = 1 << 16  # rows per exact call (200 MB of CVTNet descriptors), long enough for BLAS
SLACK = 8  # extra candidates per call, so float rounding at the cut cannot drop a match


def _faiss() -> Any:
    """The faiss module, untyped: its bundled stubs miss the search parameters' fields."""
    import importlib

    return importlib.import_module("faiss")


@dataclass
class Found:
    """[Q, k] squared-L2 distances (inf where none) and row ids (-1 where none)."""

    distance: F32
    ids: I64


def _room(limit: I64 | None) -> int:
    """How many rows of a call ``limit`` may remove for some query."""
    return 0 if limit is None or not len(limit) else int(limit.max() - limit.min())


def exact(
    fleet: FleetIndex, queries: F32, k: int, ranges: Ranges, limit: I64 | None = None
) -> Found:
    """Exact top-k over ``ranges`` (and under ``limit``)."""
    faiss = _faiss()
    want = k + SLACK + _room(limit)
    pieces = [np.full((len(queries), 0), -1, dtype=np.int64)]
    for lo, hi in ranges:
        for start in range(lo, hi, BLOCK_ROWS):
            stop = min(start + BLOCK_ROWS, hi)
            _, ids = faiss.knn(queries, fleet.keys[start:stop], min(want, stop - start))
            pieces.append(np.where(ids >= 0, ids + start, -1))
            fleet.release()  # resident memory: one block of the database at a time
    return _finish(fleet, queries, np.hstack(pieces), k, limit)


def compressed(
    fleet: FleetIndex,
    index: Any,
    queries: F32,
    k: int,
    ranges: Ranges,
    *,
    nprobe: int,
    candidates: int,
    limit: I64 | None = None,
) -> Found:
    """Top-k from the compressed index over ``ranges``: ``candidates`` codes, re-ranked."""
    faiss = _faiss()
    keep: Any = None  # the bitmap a selector reads must live as long as the search
    if len(ranges) == 1:
        selector = faiss.IDSelectorRange(*ranges[0])
    else:
        mask = np.zeros(fleet.size, dtype=bool)
        for lo, hi in ranges:
            mask[lo:hi] = True
        keep = np.packbits(mask, bitorder="little")
        selector = faiss.IDSelectorBitmap(fleet.size, faiss.swig_ptr(keep))
    params = faiss.SearchParametersIVF(sel=selector, nprobe=nprobe)
    want = max(candidates, k) + _room(limit)
    _, ids = index.search(queries, want, params=params)
    del keep
    return _finish(fleet, queries, ids.astype(np.int64, copy=False), k, limit)


def _finish(fleet: FleetIndex, queries: F32, ids: I64, k: int, limit: I64 | None) -> Found:
    """Exact distances of the candidates, sorted by (distance, row); the first ``k``."""
    faiss = _faiss()
    valid = ids >= 0
    if limit is not None:
        valid &= ids < limit[:, None]
    safe = np.ascontiguousarray(np.where(valid, ids, 0), dtype=np.int64)
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    dist = np.empty(safe.shape, dtype=np.float32)
    if safe.size:
        faiss.fvec_L2sqr_by_idx(
            faiss.swig_ptr(dist), faiss.swig_ptr(queries), faiss.swig_ptr(fleet.keys),
            faiss.swig_ptr(safe), fleet.key_dim, len(queries), safe.shape[1],
        )  # fmt: skip
    dist[~valid] = np.inf
    # Sort by (distance, row) in one integer sort: a non-negative float's bits order as it
    # does, and rows stay below 2**32.
    key = (dist.view(np.int32).astype(np.int64) << 32) | np.where(valid, safe, 0)
    order = np.argsort(key, axis=-1)[:, :k]
    out_ids = np.take_along_axis(np.where(valid, safe, -1), order, axis=1)
    out_dist = np.take_along_axis(dist, order, axis=1)
    if out_ids.shape[1] < k:  # fewer rows than k in reach
        pad = k - out_ids.shape[1]
        out_ids = np.pad(out_ids, ((0, 0), (0, pad)), constant_values=-1)
        out_dist = np.pad(out_dist, ((0, 0), (0, pad)), constant_values=np.inf)
    return Found(distance=out_dist, ids=out_ids)
