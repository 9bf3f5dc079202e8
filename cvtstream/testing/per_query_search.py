"""The matching path cvtstream had before fleet-scale search, kept as the baseline.

One flat FAISS index over every session; for each query scan and each database session one
``search`` call from Python with an ID selector (loop closure: the scans older than the
window); the relative yaw of every match by its own FFT; the rows built one by one. This is
what ``cvtstream match --method exact`` did up to version 0.1.0. ``bench_match.py`` times it
beside the batched search in the same run, and the tests check that the batched search gives
the very same matches.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cvtstream.choices import DEFAULT_TOP_K
from cvtstream.retrieval import SessionScans, load_sessions
from cvtstream.retrieval.matches import upgrade
from cvtstream.store.schema import table_schema

__all__ = ["per_query_search"]


def _loop_candidates(q: SessionScans, i: int, frames: int | None, seconds: float | None) -> int:
    n = i if frames is None else max(i - frames, 0)
    if seconds is not None:
        cutoff = q.stamp_ns[i] - int(seconds * 1e9)
        n = min(n, int(np.searchsorted(q.stamp_ns[:i], cutoff, side="left")))
    return n


def _yaw(query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    q = np.asarray(query, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    q = q - q.mean(axis=-1, keepdims=True)
    c = c - c.mean(axis=-1, keepdims=True)
    columns = q.shape[-1]
    corr = np.fft.irfft(np.conj(np.fft.rfft(q))[None] * np.fft.rfft(c), n=columns).sum(axis=-2)
    yaw = np.argmax(corr, axis=-1).astype(np.float64) * 360.0 / columns
    out: np.ndarray = np.where(yaw > 180.0, yaw - 360.0, yaw)
    return out


def per_query_search(
    index_dir: str | Path,
    *,
    queries: Sequence[str],
    db: Sequence[str] = (),
    top_k: int = DEFAULT_TOP_K,
    loop: bool = False,
    exclude_frames: int | None = 100,
    exclude_seconds: float | None = None,
    radius_m: float = 15.0,
) -> dict[str, pa.Table]:
    """Each query session's matches table, searched query by query (exact)."""
    import faiss

    every = load_sessions(index_dir)
    by_name = {s.session: s for s in every}
    index = faiss.IndexFlatL2(every[0].descriptors.shape[1])
    starts, owner = {}, []
    for s in every:
        starts[s.session] = int(index.ntotal)
        owner += [(s.session, i) for i in range(len(s))]
        index.add(s.descriptors)
    out = {}
    for qname in queries:
        q = by_name[qname]
        dbs = [qname] if loop else [d for d in db if d != qname]
        tables = []
        for dname in dbs:
            found: list[tuple[int, Any, Any]] = []
            for i in range(len(q)):
                if loop:
                    n = _loop_candidates(q, i, exclude_frames, exclude_seconds)
                    if n == 0:
                        continue
                    lo, hi = starts[qname], starts[qname] + n
                else:
                    lo, hi = starts[dname], starts[dname] + len(by_name[dname])
                sel = faiss.IDSelectorRange(lo, hi)
                params = faiss.SearchParameters(sel=sel)  # type: ignore[call-arg]
                dist, ids = index.search(q.descriptors[i : i + 1], top_k, params=params)
                found.append((i, ids[0], dist[0]))
            tables.append(_rows(q, found, owner, by_name, radius_m))
        out[qname] = pa.concat_tables(tables)
    return out


def _rows(
    q: SessionScans,
    found: list[tuple[int, Any, Any]],
    owner: list[tuple[str, int]],
    by_name: dict[str, SessionScans],
    radius_m: float,
) -> pa.Table:
    cols: dict[str, list[Any]] = {f.name: [] for f in table_schema("matches")}
    for i, ids, dists in found:
        hits = [owner[x] for x in ids.tolist() if x >= 0]
        yaws: list[float | None] = [None] * len(hits)
        if q.signatures is not None and hits:
            stack = np.stack([by_name[n].signatures[r] for n, r in hits])  # type: ignore[index]
            yaws = [float(v) for v in _yaw(q.signatures[i], stack)]
        rank = 0
        for faiss_id, d in zip(ids.tolist(), dists.tolist(), strict=True):
            if faiss_id < 0:
                continue
            name, row = owner[faiss_id]
            dbs = by_name[name]
            gap = float(np.linalg.norm(dbs.position[row] - q.position[i]))
            known = bool(np.isfinite(gap))
            cols["query_session"].append(q.session)
            cols["query_seq"].append(int(q.seq[i]))
            cols["query_stamp_ns"].append(int(q.stamp_ns[i]))
            cols["db_session"].append(name)
            cols["db_seq"].append(int(dbs.seq[row]))
            cols["db_stamp_ns"].append(int(dbs.stamp_ns[row]))
            cols["rank"].append(rank)
            cols["distance"].append(float(d))
            cols["yaw_deg"].append(yaws[rank])
            cols["geo_distance_m"].append(gap if known else None)
            cols["is_true"].append(gap <= radius_m if known else None)
            rank += 1
    return upgrade(pa.Table.from_pydict(cols, schema=table_schema("matches", version=1)))
