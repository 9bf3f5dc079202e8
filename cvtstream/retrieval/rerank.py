"""The re-ranking stage: FAISS finds candidates on a first-stage key, and a descriptor's own
distance re-scores them.

Most descriptors are compared by squared L2 and need neither: their key is the descriptor and
FAISS's order is final. A method whose distance FAISS cannot compute names a
:class:`Reranker` in its index's metadata (``descriptor.retrieval.method``): Scan Context keeps
its ring key in the search index, takes ``candidates`` nearest keys per query, and ranks them
by its column-shift distance, whose best shift is the relative yaw. What that distance needs of
each scan (Scan Context: the spectra of its unit columns) is computed once, when the search
index is built, and kept there as the reranker's tables: a search reads its candidates' rows in
place, without gathering or transforming them again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import Field

from cvtstream.config import Settings
from cvtstream.errors import ConfigError
from cvtstream.models import scancontext

__all__ = ["RERANKERS", "RerankSettings", "Reranker", "ScanContextReranker", "reranker_for"]

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
_RESCORE_QUERIES = 256  # queries re-scored and sorted at once
Tables = Mapping[str, np.ndarray]


class RerankSettings(Settings):
    """How a re-ranked method searches: ``candidates`` first-stage keys per query, and for Scan
    Context which column shifts its distance is minimised over."""

    what: ClassVar[str] = "re-ranking settings"

    candidates: int = Field(default=10, ge=1, le=1000, description="keys re-scored per query")
    shift_search: scancontext.ShiftSearch = Field(
        default="all", description="all: every column shift; sector-key: the release's fast "
        "alignment by sector key, then shifts within search_ratio of a turn"
    )  # fmt: skip
    search_ratio: float = Field(default=scancontext.SEARCH_RATIO, gt=0, le=1)


class Reranker(Protocol):
    """A descriptor's first-stage key and its own distance."""

    name: str
    key_dim: int

    def keys(self, descriptors: F32) -> F32:
        """[N, key_dim] float32: what FAISS searches."""
        ...

    def tables(self, descriptors: F32) -> dict[str, np.ndarray]:
        """Per-row arrays [N, ...] by name: what rescoring reads of a candidate, made once per
        scan and kept in the search index."""
        ...

    def layout(self) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
        """Each table's dtype and per-row shape (the search index's files)."""
        ...

    def prepare(self, queries: F32) -> Any:
        """What rescoring needs of the queries [Q, D], made once for all their searches."""
        ...

    def rescore(self, queries: Any, rows: slice, tables: Tables, ids: I64) -> tuple[F32, F32]:
        """Distance and relative yaw in degrees of the ``rows`` of the prepared ``queries`` to
        their candidates ``ids`` [Q, M] (rows of ``tables``): ([Q, M], [Q, M])."""
        ...


class ScanContextReranker:
    """Ring-key candidates, column-shift distance (Kim & Kim, IROS 2018)."""

    name = "scancontext"

    def __init__(self, spec: dict[str, Any], settings: RerankSettings) -> None:
        self.sectors = int(spec.get("sectors", scancontext.SECTORS))
        self.key_dim = int(spec.get("rings", scancontext.RINGS))
        self.settings = settings

    def keys(self, descriptors: F32) -> F32:
        return np.ascontiguousarray(scancontext.ring_key(descriptors, self.sectors))

    def tables(self, descriptors: F32) -> dict[str, np.ndarray]:
        return scancontext.Spectra.of(descriptors, self.sectors).tables()

    def layout(self) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
        empty = self.tables(np.zeros((0, self.key_dim * self.sectors), dtype=np.float32))
        return {name: (a.dtype, a.shape[1:]) for name, a in empty.items()}

    def prepare(self, queries: F32) -> scancontext.QueryForms:
        return scancontext.QueryForms.of(scancontext.Spectra.of(queries, self.sectors),
                                         self.sectors)  # fmt: skip

    def rescore(
        self, queries: scancontext.QueryForms, rows: slice, tables: Tables, ids: I64
    ) -> tuple[F32, F32]:
        s = self.settings
        candidates = scancontext.Spectra(tables["columns"], tables["filled"], tables["sector_key"])
        distance, shift = scancontext.shift_distance(
            queries.take(rows), candidates, ids, sectors=self.sectors,
            shifts=s.shift_search, search_ratio=s.search_ratio,
        )  # fmt: skip
        return distance, scancontext.shift_to_yaw(shift, self.sectors)


RERANKERS: dict[str, type[ScanContextReranker]] = {"scancontext": ScanContextReranker}


def reranker_for(
    spec: dict[str, Any] | None, settings: RerankSettings | None = None
) -> ScanContextReranker | None:
    """The reranker an index's retrieval spec names, or None for plain squared-L2 search."""
    if not spec:
        return None
    method = spec.get("method")
    if method not in RERANKERS:
        raise ConfigError(f"descriptors name the retrieval method {method!r}, which this "
                          f"cvtstream does not know (known: {', '.join(RERANKERS)})")  # fmt: skip
    return RERANKERS[method](spec, settings or RerankSettings())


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
