"""Place retrieval with FAISS: for each query scan, the nearest database scans by descriptor.

Distances are squared L2 on the descriptors, as the released code thresholds them. One FAISS
index per descriptor index folder holds every session (each session's scans contiguous, in
time order); it is saved beside the table (``faiss/<method>.faiss``) and grows when new
sessions appear. Which scans a query may match is chosen per search by an ID selector (other
sessions for cross-session matching; the same session's scans older than an exclusion window
for loop closure), never by rebuilding the index.

Methods: ``exact`` (``IndexFlatL2``), ``ivf`` (``IndexIVFFlat``, nlist ~ 4 sqrt(N), nprobe
16), ``hnsw`` (``IndexHNSWFlat``, M 32, efSearch 128); ``auto`` is exact up to
``EXACT_LIMIT`` scans, HNSW above. For approximate methods the recall of their top-k against
exact search is measured on a sample of queries and returned with the matches.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cvtstream.atomic import AtomicFile, write_text_atomic
from cvtstream.errors import ConfigError, OutputError, SourceError
from cvtstream.store.parquet import part_metadata, read_table

__all__ = [
    "EXACT_LIMIT",
    "Matches",
    "Method",
    "SessionScans",
    "estimate_yaw",
    "load_sessions",
    "loop_candidates",
    "read_matches",
    "search",
    "write_matches",
]

Method = Literal["auto", "exact", "ivf", "hnsw"]
EXACT_LIMIT = 200_000
RECALL_SAMPLE = 500


@dataclass
class SessionScans:
    """One session's scans in time order: keys, positions (NaN without a pose), descriptors."""

    session: str
    seq: npt.NDArray[np.int64]
    stamp_ns: npt.NDArray[np.int64]
    position: npt.NDArray[np.float64]
    descriptors: npt.NDArray[np.float32]
    signatures: npt.NDArray[np.uint8] | None = None  # [N, rows, columns] yaw signatures

    def __len__(self) -> int:
        return int(self.seq.shape[0])


def _faiss() -> Any:
    """The faiss module, untyped: its bundled stubs miss the search parameters' fields."""
    import importlib

    return importlib.import_module("faiss")


def _session_parts(index_dir: Path) -> dict[str, list[Path]]:
    root = index_dir / "descriptors"
    if not root.is_dir():
        raise SourceError(index_dir, "not a descriptor index (no descriptors/ folder)")
    out: dict[str, list[Path]] = {}
    for folder in sorted(root.glob("session=*")):
        parts = sorted(p for p in folder.glob("*.parquet") if not p.name.startswith((".", "_")))
        if parts:
            out[folder.name.removeprefix("session=")] = parts
    return out


def load_sessions(
    index_dir: str | Path, sessions: Sequence[str] | None = None
) -> list[SessionScans]:
    """The named sessions of a descriptor index (all, in name order, when None)."""
    root = Path(index_dir)
    parts = _session_parts(root)
    names = list(parts) if sessions is None else list(sessions)
    missing = [s for s in names if s not in parts]
    if missing:
        known = ", ".join(parts) or "none"
        raise ConfigError(f"{root}: no session {', '.join(missing)} (sessions: {known})")
    out = []
    for name in names:
        table = read_table(root / "descriptors" / f"session={name}")
        table = table.sort_by([("stamp_ns", "ascending"), ("log", "ascending"),
                               ("topic", "ascending"), ("seq", "ascending")])  # fmt: skip
        dim = table.schema.field("descriptor").type.list_size
        flat = table.column("descriptor").combine_chunks().flatten().to_numpy()
        position = np.stack(
            [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in "xyz"],
            axis=1,
        )
        signatures = None
        if "yaw_signature" in table.column_names:
            shape = part_metadata(parts[name][0]).get("yaw_signature", {})
            rows = int(shape.get("rows", 0))
            sig = table.column("yaw_signature").combine_chunks().flatten().to_numpy()
            if rows and sig.size:
                signatures = sig.reshape(len(table), rows, -1)
        out.append(
            SessionScans(
                session=name,
                seq=table.column("seq").to_numpy().astype(np.int64),
                stamp_ns=table.column("stamp_ns").to_numpy().astype(np.int64),
                position=position,
                descriptors=np.ascontiguousarray(flat.reshape(-1, dim), dtype=np.float32),
                signatures=signatures,
            )
        )
    return out


def _fingerprint(parts: list[Path]) -> list[list[Any]]:
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in parts]


def _resolve(method: Method, total: int) -> Literal["exact", "ivf", "hnsw"]:
    if method == "auto":
        return "exact" if total <= EXACT_LIMIT else "hnsw"
    if method not in ("exact", "ivf", "hnsw"):
        raise ConfigError(f"search method must be auto, exact, ivf or hnsw, not {method!r}")
    return method


def _new_index(method: str, dim: int, train: npt.NDArray[np.float32]) -> Any:
    faiss = _faiss()

    if method == "exact":
        return faiss.IndexFlatL2(dim)
    if method == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32)
        index.hnsw.efConstruction = 80
        return index
    nlist = max(1, min(4 * int(np.sqrt(len(train))), len(train) // 39 or 1))
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(dim), dim, nlist)
    index.train(train)
    return index


@dataclass
class _Catalog:
    """Where each session's scans sit in the FAISS index (contiguous ranges, time order)."""

    method: str
    dim: int
    sessions: list[dict[str, Any]] = field(default_factory=list)  # name, start, count, parts

    def range(self, name: str) -> tuple[int, int]:
        for s in self.sessions:
            if s["session"] == name:
                return int(s["start"]), int(s["count"])
        raise KeyError(name)


def _open_index(index_dir: Path, sessions: list[SessionScans], method: str) -> tuple[Any, _Catalog]:
    """The folder's FAISS index for ``method``, grown by sessions it lacks, rebuilt when a
    session it holds has changed; saved (written beside, then renamed) when it changed."""
    faiss = _faiss()

    folder = index_dir / "faiss"
    path, meta_path = folder / f"{method}.faiss", folder / f"{method}.json"
    parts = _session_parts(index_dir)
    dim = sessions[0].descriptors.shape[1]
    index, catalog = None, _Catalog(method, dim)
    if path.exists() and meta_path.exists():
        try:
            known = json.loads(meta_path.read_text())
            same = all(
                s["session"] in parts and _fingerprint(parts[s["session"]]) == s["parts"]
                for s in known["sessions"]
            )
            if same and known["dim"] == dim:
                index = faiss.read_index(str(path))
                catalog = _Catalog(method, dim, known["sessions"])
        except (OSError, ValueError, KeyError, RuntimeError):
            index = None  # unreadable or stale: rebuild
    have = {s["session"] for s in catalog.sessions}
    new = [s for s in sessions if s.session not in have]
    if index is None:
        train = np.concatenate([s.descriptors for s in sessions])
        index = _new_index(method, dim, train)
        catalog = _Catalog(method, dim)
        new = list(sessions)
    if new:
        for s in new:
            catalog.sessions.append(
                {"session": s.session, "start": int(index.ntotal), "count": len(s),
                 "parts": _fingerprint(parts[s.session])}
            )  # fmt: skip
            index.add(s.descriptors)
        out = AtomicFile(path)  # faiss writes the temporary by name; commit fsyncs, renames
        try:
            faiss.write_index(index, str(out.temp_path))
        except Exception as exc:  # faiss reports a full disk as a RuntimeError
            out.abort()
            raise OutputError(path, f"cannot write the search index: {exc}") from exc
        out.commit()
        write_text_atomic(
            meta_path, json.dumps({"method": method, "dim": dim, "sessions": catalog.sessions})
        )
    if method == "hnsw":
        index.hnsw.efSearch = 128
    elif method == "ivf":
        index.nprobe = min(16, index.nlist)
    return index, catalog


@dataclass
class Matches:
    """Top-k per query, one row per (query, rank), and how they were searched."""

    table: pa.Table
    metadata: dict[str, Any]


def _search_one(index: Any, query: npt.NDArray[np.float32], k: int, selector: Any) -> Any:
    faiss = _faiss()

    params = (
        faiss.SearchParametersHNSW(sel=selector, efSearch=128)
        if hasattr(index, "hnsw")
        else faiss.SearchParametersIVF(sel=selector, nprobe=index.nprobe)
        if hasattr(index, "nprobe")
        else faiss.SearchParameters(sel=selector)
    )
    return index.search(query, k, params=params)


def search(
    index_dir: str | Path,
    *,
    queries: Sequence[str],
    db: Sequence[str] = (),
    k: int = 20,
    method: Method = "auto",
    loop: bool = False,
    exclude_frames: int | None = 100,
    exclude_seconds: float | None = None,
    radius_m: float = 15.0,
) -> dict[str, Matches]:
    """Match every scan of each query session; returns matches per query session.

    Cross-session (``loop=False``): against the scans of ``db`` sessions. Loop closure
    (``loop=True``, ``db`` ignored): against the same session's scans older than the
    exclusion window (``exclude_frames`` scans and/or ``exclude_seconds``, both when both).
    """
    faiss = _faiss()

    if k < 1:
        raise ConfigError(f"top-k must be at least 1, got {k}")
    if not loop and not db:
        raise ConfigError("cross-session matching needs --db sessions (or --loop)")
    root = Path(index_dir)
    wanted = list(dict.fromkeys([*queries, *([] if loop else db)]))
    every = load_sessions(root)  # the FAISS index holds every session of the folder
    loaded = {s.session: s for s in every}
    missing = [name for name in wanted if name not in loaded]
    if missing:
        raise ConfigError(
            f"{root}: no session {', '.join(missing)} (sessions: {', '.join(loaded) or 'none'})"
        )
    total = sum(len(s) for s in every)
    chosen = _resolve(method, total)
    index, catalog = _open_index(root, every, chosen)
    exact_index, exact_catalog = (
        (index, catalog) if chosen == "exact" else _open_index(root, every, "exact")
    )
    out: dict[str, Matches] = {}
    for qname in queries:
        q = loaded[qname]
        pairs = [qname] if loop else [d for d in db if d != qname]  # a session never its own db
        tables, recall_hits, recall_total = [], 0, 0
        sample = set(np.linspace(0, len(q) - 1, min(RECALL_SAMPLE, len(q))).astype(int).tolist())
        start, _ = catalog.range(qname)
        estart, _ = exact_catalog.range(qname)
        for dname in pairs:
            found: list[tuple[int, npt.NDArray[np.int64], npt.NDArray[np.float32]]] = []
            d0, dn = catalog.range(dname)
            e0, en = exact_catalog.range(dname)
            for i in range(len(q)):
                if loop:
                    n_ok = loop_candidates(q, i, exclude_frames, exclude_seconds)
                    if n_ok == 0:
                        continue
                    selector = faiss.IDSelectorRange(start, start + n_ok)
                    exact_sel = faiss.IDSelectorRange(estart, estart + n_ok)
                else:
                    selector = faiss.IDSelectorRange(d0, d0 + dn)
                    exact_sel = faiss.IDSelectorRange(e0, e0 + en)
                vec = q.descriptors[i : i + 1]
                dist, ids = _search_one(index, vec, k, selector)
                if chosen != "exact" and i in sample:
                    _, exact_ids = _search_one(exact_index, vec, k, exact_sel)
                    truth = {_key(exact_catalog, x) for x in exact_ids[0].tolist() if x >= 0}
                    got = {_key(catalog, x) for x in ids[0].tolist() if x >= 0}
                    recall_hits += len(truth & got)
                    recall_total += len(truth)
                found.append((i, ids[0], dist[0]))
            tables.append(_rows(q, found, catalog, loaded, radius_m))
        meta = {
            "search": {
                "method": chosen,
                "requested": method,
                "k": k,
                "recall_vs_exact": (
                    None
                    if chosen == "exact"
                    else (recall_hits / recall_total if recall_total else None)
                ),
                "recall_sample": None if chosen == "exact" else len(sample),
            },
            "mode": "loop" if loop else "cross",
            "exclude_frames": exclude_frames if loop else None,
            "exclude_seconds": exclude_seconds if loop else None,
            "db_sessions": pairs,
            "query_session": qname,
            "radius_m": radius_m,
        }
        out[qname] = Matches(pa.concat_tables(tables), meta)
    return out


def loop_candidates(q: SessionScans, i: int, frames: int | None, seconds: float | None) -> int:
    """How many of the session's first scans query ``i`` may match in loop closure: those
    more than ``frames`` scans and/or ``seconds`` older (both when both are given)."""
    n = i if frames is None else max(i - frames, 0)
    if seconds is not None:
        cutoff = q.stamp_ns[i] - int(seconds * 1e9)
        n = min(n, int(np.searchsorted(q.stamp_ns[:i], cutoff, side="left")))
    return n


def _key(catalog: _Catalog, faiss_id: int) -> tuple[str, int]:
    for s in catalog.sessions:
        if s["start"] <= faiss_id < s["start"] + s["count"]:
            return s["session"], faiss_id - int(s["start"])
    raise KeyError(faiss_id)


def estimate_yaw(query: npt.ArrayLike, candidates: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Yaw of the query relative to each candidate, degrees in (-180, 180].

    Both are polar max-height grids (rows: range bins, columns: azimuth bins
    counter-clockwise). A sensor turned by +theta sees at column a what it saw at a + theta,
    so the shift maximising the circular cross-correlation (summed over rows, each row
    centred) is the relative yaw; computed with an FFT along the columns. This is Scan
    Context's column-shift alignment, applied to whichever grid the index keeps.
    """
    q = np.asarray(query, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    q = q - q.mean(axis=-1, keepdims=True)
    c = c - c.mean(axis=-1, keepdims=True)
    columns = q.shape[-1]
    corr = np.fft.irfft(np.conj(np.fft.rfft(q))[None] * np.fft.rfft(c), n=columns).sum(axis=-2)
    shift = np.argmax(corr, axis=-1).astype(np.float64)
    yaw = shift * 360.0 / columns
    out: npt.NDArray[np.float64] = np.where(yaw > 180.0, yaw - 360.0, yaw)
    return out


def _rows(
    q: SessionScans,
    found: list[tuple[int, npt.NDArray[np.int64], npt.NDArray[np.float32]]],
    catalog: _Catalog,
    by_name: dict[str, SessionScans],
    radius_m: float,
) -> pa.Table:
    from cvtstream.store.schema import table_schema

    cols: dict[str, list[Any]] = {f.name: [] for f in table_schema("matches")}
    for i, ids, dists in found:
        rank = 0
        hits = [_key(catalog, x) for x in ids.tolist() if x >= 0]
        yaws: list[float | None] = [None] * len(hits)
        if q.signatures is not None and hits:
            sigs = [by_name[n].signatures for n, _ in hits]
            if all(s is not None and s.shape[1:] == q.signatures.shape[1:] for s in sigs):
                stack = np.stack([s[r] for s, (_, r) in zip(sigs, hits, strict=True)])  # type: ignore[index]
                yaws = [float(v) for v in estimate_yaw(q.signatures[i], stack)]
        for faiss_id, d in zip(ids.tolist(), dists.tolist(), strict=True):
            if faiss_id < 0:
                continue
            name, row = _key(catalog, faiss_id)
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
    return pa.Table.from_pydict(cols, schema=table_schema("matches"))


def write_matches(
    out: str | Path, matches: dict[str, Matches], extra: dict[str, Any]
) -> list[Path]:
    """Each query session's matches as ``out/matches/query_session=NAME/part-0.parquet``."""
    from cvtstream.store.parquet import PartWriter
    from cvtstream.store.schema import SCHEMA_VERSION, table_schema

    paths = []
    for name, m in matches.items():
        path = Path(out) / "matches" / f"query_session={name}" / "part-0.parquet"
        meta = {"schema": {"table": "matches", "version": SCHEMA_VERSION}, **extra, **m.metadata}
        with PartWriter(path, table_schema("matches"), meta) as writer:
            writer.write(m.table)
        paths.append(path)
    return paths


def read_matches(folder: str | Path) -> pa.Table:
    from cvtstream.store.schema import table_schema

    return read_table(Path(folder) / "matches", table_schema("matches"))
