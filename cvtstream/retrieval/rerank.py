"""The re-ranking stage: FAISS finds candidates on a first-stage key, and a descriptor's own
distance re-scores them.

Most descriptors are compared by squared L2 and need neither: their key is the descriptor and
FAISS's order is final. A method whose distance FAISS cannot compute names itself in its
index's metadata (``descriptor.retrieval.method``), and its entry in the descriptor registry
gives the :class:`Reranker`: Scan Context keeps its ring key in the search index, takes
``candidates`` nearest keys per query, and ranks them by its column-shift distance, whose best
shift is the relative yaw. What that distance needs of each scan (Scan Context: the spectra of
its unit columns) is computed once, when the search index is built, and kept there as the
reranker's tables: a search reads its candidates' rows in place, without gathering or
transforming them again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.descriptors import DESCRIPTORS, Reranker
from cvtstream.descriptors.settings import RerankSettings
from cvtstream.errors import ConfigError

__all__ = ["RerankSettings", "Reranker", "rerank", "reranker_for"]

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
_RESCORE_QUERIES = 256  # queries re-scored and sorted at once
Tables = Mapping[str, np.ndarray]


def reranker_for(
    spec: dict[str, Any] | None, settings: RerankSettings | None = None
) -> Reranker | None:
    """The reranker of the descriptor an index's retrieval spec names, or None for plain
    squared-L2 search."""
    if not spec:
        return None
    method = spec.get("method")
    entry = DESCRIPTORS.get(method) if isinstance(method, str) else None
    reranker = entry.reranker(spec, settings or RerankSettings()) if entry is not None else None
    if reranker is None:
        raise ConfigError(f"descriptors name the retrieval method {method!r}, which no "
                          "descriptor of this cvtstream re-ranks")  # fmt: skip
    return reranker


def rerank(
    reranker: Reranker,
    tables: Tables,
    queries: Any,
    ids: I64,
    k: int,
    release: Callable[[], None] | None = None,
) -> tuple[F32, I64, F32]:
    """The first-stage candidates ``ids`` [Q, M] (rows of ``tables``; -1 where none) of the
    queries (:meth:`Reranker.prepare`: once for all of a query session's searches), re-scored
    and sorted by (distance, row): the best ``k`` as ([Q, k] distance, [Q, k] ids, [Q, k] yaw),
    inf, -1 and NaN where none. ``release`` is called after each block of queries: candidates
    scattered over a large index map hundreds of kilobytes of page cache each (the kernel maps the
    pages around every row it faults in), which it gives back."""
    count, m = ids.shape
    take = min(k, m)
    out_d = np.full((count, take), np.inf, dtype=np.float32)
    out_i = np.full((count, take), -1, dtype=np.int64)
    out_y = np.full((count, take), np.nan, dtype=np.float32)
    for lo in range(0, count, _RESCORE_QUERIES):
        block = ids[lo : lo + _RESCORE_QUERIES]
        valid = block >= 0
        safe = np.ascontiguousarray(np.where(valid, block, 0), dtype=np.int64)
        dist, yaw = reranker.rescore(queries, slice(lo, lo + len(block)), tables, safe)
        dist = np.where(valid, dist, np.inf).astype(np.float32)
        order = np.lexsort((np.where(valid, block, np.iinfo(np.int64).max), dist), axis=-1)
        order = order[:, :take]
        out_d[lo : lo + len(block)] = np.take_along_axis(dist, order, 1)
        out_i[lo : lo + len(block)] = np.take_along_axis(np.where(valid, block, -1), order, 1)
        out_y[lo : lo + len(block)] = np.where(
            np.isfinite(out_d[lo : lo + len(block)]), np.take_along_axis(yaw, order, 1), np.nan
        )
        if release is not None:
            release()
    return out_d, out_i, out_y
