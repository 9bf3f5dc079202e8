"""The fleet's search index: every session's descriptors in one row space, beside the table.

Layout (``OUT/search/``)::

    catalog.json          the commit: sessions (name, first row, rows, the parts they came
                          from), rows, dimension, this generation's files, the compressed index
    rows-G.bin            per row: seq, stamp_ns, x, y, z (NaN without a pose)
    descriptors-G.f32     per row: the descriptor, float32 [dim]
    keys-G.f32            per row: the first-stage key, float32 [key_dim], for descriptors
                          whose own distance re-ranks FAISS's candidates (:mod:`.rerank`)
    rescore-NAME-G.bin    per row: that distance's tables, made once per scan (Scan Context:
                          the spectra of its unit columns, its filled columns as bits)
    signatures-G.u8       per row: the yaw signature, uint8 [rows, columns] (when the table has it)
    ivfpq-H.faiss         the compressed index, when a search needed one (:mod:`.ivfpq`)

Rows are sessions one after another, each in time order; a row number is the FAISS id.
Searches memory-map the files, so a process holds only the pages it touches, and the index
is read once per process however many sessions it matches.

Crash safety: the catalog is the commit. New sessions are appended to the row files, which
are fsynced before a new catalog names the larger row count; rows past the catalog's count are
what a killed update left, and the next update cuts them off. A session that changed or
vanished makes a new generation of every file, written beside the old ones; the catalog
switches in one rename and the old files are removed after. Updates hold the index folder's
lock, so they never race an index run.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.atomic import output_error, write_text_atomic
from cvtstream.errors import ConfigError, SourceError
from cvtstream.retrieval.rerank import reranker_for
from cvtstream.store.descriptors import (
    KEY_COLUMNS,
    descriptor_matrix,
    read_session,
    retrieval_spec,
    session_rows,
    signature_array,
    signature_shape,
)
from cvtstream.store.index_dir import IndexDir

__all__ = ["ROW_DTYPE", "FleetIndex", "SessionRange"]

# 2: first-stage keys and the retrieval method; 3: rescoring tables (older ones are rebuilt)
CATALOG_VERSION = 3
ROW_DTYPE = np.dtype([("seq", "<i8"), ("stamp_ns", "<i8"), ("xyz", "<f8", (3,))])


@dataclass(frozen=True)
class SessionRange:
    """Where one session's scans sit in the row space: rows ``start`` to ``stop``."""

    name: str
    start: int
    count: int

    @property
    def stop(self) -> int:
        return self.start + self.count


def _fingerprint(parts: list[Path]) -> list[list[Any]]:
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in parts]


def _read_catalog(path: Path) -> dict[str, Any] | None:
    try:
        catalog: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # missing or unreadable: rebuilt from the table
    return catalog if catalog.get("version") == CATALOG_VERSION else None


def _plan(catalog: dict[str, Any] | None, parts: dict[str, list[Path]]) -> list[str] | None:
    """Sessions to append to ``catalog``, or None when it must be rebuilt (a session it holds
    changed or vanished)."""
    if catalog is None:
        return None
    for s in catalog["sessions"]:
        if s["session"] not in parts or _fingerprint(parts[s["session"]]) != s["parts"]:
            return None
    held = {s["session"] for s in catalog["sessions"]}
    return [name for name in parts if name not in held]


class FleetIndex:
    """The search index of one descriptor index folder, opened for searching."""

    def __init__(self, index_dir: Path, catalog: dict[str, Any]) -> None:
        self.index_dir = index_dir
        self.folder = IndexDir(index_dir).search
        self.catalog = catalog
        self.sessions = [SessionRange(s["session"], s["start"], s["count"])
                         for s in catalog["sessions"]]  # fmt: skip
        self._by_name = {s.name: s for s in self.sessions}
        self._starts = np.array([s.start for s in self.sessions], dtype=np.int64)
        self.size = int(catalog["rows"])
        self.dim = int(catalog["dim"])
        shape = catalog.get("signature")
        self.signature_shape: tuple[int, int] | None = tuple(shape) if shape else None  # type: ignore[assignment]
        files = catalog["files"]
        self._maps: list[mmap.mmap] = []
        self.rows = self._map(files["rows"], ROW_DTYPE, ())
        self.descriptors = self._map(files["descriptors"], np.dtype("<f4"), (self.dim,))
        self.signatures = (
            self._map(files["signatures"], np.dtype("u1"), self.signature_shape)
            if self.signature_shape
            else None
        )
        #: the descriptors' retrieval method (None: squared L2 on the descriptors)
        self.retrieval: dict[str, Any] | None = catalog.get("retrieval")
        #: what FAISS searches: the first-stage keys where the method has them
        self.keys = self.descriptors
        self.key_dim = self.dim
        if self.retrieval:
            self.key_dim = int(catalog["key_dim"])
            self.keys = self._map(files["keys"], np.dtype("<f4"), (self.key_dim,))
        #: the re-ranked method's per-row tables (:meth:`.rerank.Reranker.tables`), by name
        self.rescore: dict[str, Any] = {
            name: self._map(
                files[f"rescore-{name}"],
                np.dtype(entry["dtype"]),
                tuple(entry["shape"]),
                scattered=True,
            )
            for name, entry in (catalog.get("rescore") or {}).items()
        }
        self._ivfpq: Any = None

    def _map(
        self, name: str, dtype: np.dtype[Any], shape: tuple[int, ...], *, scattered: bool = False
    ) -> Any:
        """``scattered``: read a few rows at a time anywhere (candidates), so the kernel is
        told not to read ahead of each row it faults in."""
        path = self.folder / name
        need = self.size * dtype.itemsize * int(np.prod(shape, dtype=np.int64))
        if not path.is_file() or path.stat().st_size < need:
            raise SourceError(path, "search index file is missing or short; delete search/")
        if need == 0:
            return np.zeros((0, *shape), dtype=dtype)
        with path.open("rb") as f:
            mapped = mmap.mmap(f.fileno(), need, access=mmap.ACCESS_READ)
        if scattered and hasattr(mapped, "madvise"):
            mapped.madvise(mmap.MADV_RANDOM)
        self._maps.append(mapped)
        return np.frombuffer(mapped, dtype=dtype).reshape(self.size, *shape)

    def release(self) -> None:
        """Drop the pages this process touched from its memory (the page cache keeps them,
        so reading them again is cheap): resident memory stays one batch's worth."""
        for mapped in self._maps:
            if hasattr(mapped, "madvise"):
                mapped.madvise(mmap.MADV_DONTNEED)

    @classmethod
    def open(cls, index_dir: str | Path, *, update: bool = True) -> FleetIndex:
        """The folder's search index, brought up to date with its table first (``update``);
        without ``update`` (workers), the index as its catalog last committed it."""
        root = Path(index_dir)
        store = IndexDir(root)
        catalog_path = store.search / "catalog.json"
        if update:
            parts = store.sessions()
            if not parts:
                raise SourceError(root, "the descriptor index holds no sessions yet")
            if _plan(_read_catalog(catalog_path), parts) != []:
                with store:  # refuses while an index run writes the table
                    _update(store, store.sessions())
        catalog = _read_catalog(catalog_path)
        if catalog is None:
            raise SourceError(catalog_path, "no search index (run cvtstream match first)")
        return cls(root, catalog)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.sessions]

    def session(self, name: str) -> SessionRange:
        try:
            return self._by_name[name]
        except KeyError:
            known = ", ".join(self.names) or "none"
            raise ConfigError(f"{self.index_dir}: no session {name} (sessions: {known})") from None

    def session_of(self, ids: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """The position in :attr:`sessions` of each row id."""
        out: npt.NDArray[np.int64] = (
            np.searchsorted(self._starts, np.asarray(ids), side="right").astype(np.int64) - 1
        )
        return out

    def ranges(self, names: Iterable[str]) -> list[tuple[int, int]]:
        """Row ranges covering ``names``, adjacent ones merged (fewer, longer searches)."""
        spans = sorted((s.start, s.stop) for s in (self.session(n) for n in names))
        out: list[tuple[int, int]] = []
        for start, stop in spans:
            if out and out[-1][1] == start:
                out[-1] = (out[-1][0], stop)
            elif stop > start:
                out.append((start, stop))
        return out

    def ivfpq(self, settings: Any) -> Any:
        """The compressed index (memory-mapped), built first when there is none or it was made
        with other settings (see :mod:`cvtstream.retrieval.ivfpq`)."""
        from cvtstream.retrieval import ivfpq

        if self._ivfpq is None:
            entry: dict[str, Any] = self.catalog.get("ivfpq") or {}
            if not ivfpq.fits(entry or None, settings, self.size, self.folder):
                with IndexDir(self.index_dir):
                    if _read_catalog(self.folder / "catalog.json") != self.catalog:
                        raise ConfigError(f"{self.index_dir}: the index changed while it was "
                                          "being searched; run again")  # fmt: skip
                    serial = int(entry.get("serial", 0)) + 1
                    entry = ivfpq.build(self, settings, serial)
                    catalog = {**self.catalog, "ivfpq": entry}
                    _commit(self.folder, catalog)
                    self.catalog = catalog
            self._ivfpq = ivfpq.load(self.folder / entry["file"])
        return self._ivfpq


def _commit(folder: Path, catalog: dict[str, Any]) -> None:
    """Write the catalog (the commit point), then remove what it no longer names."""
    write_text_atomic(folder / "catalog.json", json.dumps(catalog, indent=1))
    named = {*catalog["files"].values(), "catalog.json"}
    if catalog.get("ivfpq"):
        named.add(catalog["ivfpq"]["file"])
    for path in folder.iterdir():
        if path.name not in named and not path.name.startswith("."):
            path.unlink(missing_ok=True)


def _update(store: IndexDir, parts: dict[str, list[Path]]) -> None:
    """Append new sessions, or rebuild when one it holds changed (the lock is held)."""
    folder = store.search
    folder.mkdir(parents=True, exist_ok=True)
    catalog = _read_catalog(folder / "catalog.json")
    new = _plan(catalog, parts)
    if new == []:
        return
    first = next(iter(parts.values()))[0]
    rebuilt = new is None or catalog is None
    if new is None or catalog is None:  # a new generation of every file
        generation = (catalog or {}).get("generation", 0) + 1
        old_ivfpq = (catalog or {}).get("ivfpq")
        retrieval = retrieval_spec(first)
        reranker = reranker_for(retrieval)
        layout = reranker.layout() if reranker is not None else {}
        catalog = {
            "version": CATALOG_VERSION,
            "generation": generation,
            "rows": 0,
            "dim": None,
            "signature": signature_shape(first),
            "retrieval": retrieval,
            "key_dim": None,
            "files": {
                "rows": f"rows-{generation}.bin",
                "descriptors": f"descriptors-{generation}.f32",
                "signatures": f"signatures-{generation}.u8",
                **({"keys": f"keys-{generation}.f32"} if retrieval else {}),
                **{f"rescore-{name}": f"rescore-{name}-{generation}.bin" for name in layout},
            },
            "rescore": {
                name: {"dtype": dtype.str, "shape": list(shape)}
                for name, (dtype, shape) in layout.items()
            },
            "sessions": [],
            "ivfpq": None,
        }
        new = list(parts)
        for name in catalog["files"].values():
            (folder / name).unlink(missing_ok=True)
    else:
        old_ivfpq = catalog.get("ivfpq")
    writers = _Appender(folder, catalog)
    try:
        for name in new:
            writers.append(name, parts[name])
        writers.sync()
    except OSError as exc:
        raise output_error(writers.current, exc) from exc
    finally:
        writers.close()
    catalog = writers.catalog
    if old_ivfpq is not None:  # grown without retraining (ivfpq.extend decides)
        from cvtstream.retrieval import ivfpq

        index = FleetIndex(store.root, catalog)
        catalog["ivfpq"] = ivfpq.extend(index, old_ivfpq, rebuilt)
    _commit(folder, catalog)


class _Appender:
    """Appends sessions to the row files past the catalog's committed rows."""

    def __init__(self, folder: Path, catalog: dict[str, Any]) -> None:
        self.folder = folder
        self.catalog = json.loads(json.dumps(catalog))
        self.current = folder
        self._files: dict[str, Any] = {}
        self.reranker = reranker_for(catalog.get("retrieval"))
        committed = int(catalog["rows"])
        sizes = {"rows": ROW_DTYPE.itemsize}
        if catalog["dim"]:
            sizes["descriptors"] = 4 * int(catalog["dim"])
        if catalog.get("key_dim"):
            sizes["keys"] = 4 * int(catalog["key_dim"])
        if catalog["signature"]:
            sizes["signatures"] = int(np.prod(catalog["signature"]))
        for name, entry in (catalog.get("rescore") or {}).items():
            sizes[f"rescore-{name}"] = np.dtype(entry["dtype"]).itemsize * int(
                np.prod(entry["shape"], dtype=np.int64)
            )
        for kind, name in catalog["files"].items():
            if kind == "signatures" and not catalog["signature"]:
                continue
            path = folder / name
            f = path.open("r+b" if path.exists() else "w+b")
            f.truncate(committed * sizes[kind] if kind in sizes else 0)  # a killed run's tail
            f.seek(0, os.SEEK_END)
            self._files[kind] = f

    def append(self, session: str, parts: list[Path]) -> None:
        shape = self.catalog["signature"]
        columns = [*KEY_COLUMNS, "descriptor"] + (["yaw_signature"] if shape else [])
        self.current = parts[0]
        table = read_session(parts, columns)
        descriptors = descriptor_matrix(table)
        if self.catalog["dim"] is None:
            self.catalog["dim"] = int(descriptors.shape[1])
        elif descriptors.shape[1] != self.catalog["dim"]:
            raise SourceError(parts[0], f"descriptors of {descriptors.shape[1]} values, the "
                              f"index holds {self.catalog['dim']}")  # fmt: skip
        keys = session_rows(session, table)
        rows = np.zeros(len(table), dtype=ROW_DTYPE)
        rows["seq"], rows["stamp_ns"], rows["xyz"] = keys.seq, keys.stamp_ns, keys.position
        self.current = self.folder / self.catalog["files"]["rows"]
        self._files["rows"].write(rows.tobytes())
        self.current = self.folder / self.catalog["files"]["descriptors"]
        self._files["descriptors"].write(descriptors.tobytes())
        if self.reranker is not None:
            key = self.reranker.keys(descriptors)
            self.catalog["key_dim"] = int(key.shape[1])
            self.current = self.folder / self.catalog["files"]["keys"]
            self._files["keys"].write(key.tobytes())
            for name, values in self.reranker.tables(descriptors).items():
                self.current = self.folder / self.catalog["files"][f"rescore-{name}"]
                self._files[f"rescore-{name}"].write(np.ascontiguousarray(values).tobytes())
        if shape:
            self.current = self.folder / self.catalog["files"]["signatures"]
            self._files["signatures"].write(signature_array(table, tuple(shape)).tobytes())
        start = int(self.catalog["rows"])
        self.catalog["sessions"].append(
            {"session": session, "start": start, "count": len(table), "parts": _fingerprint(parts)}
        )
        self.catalog["rows"] = start + len(table)

    def sync(self) -> None:
        for kind, f in self._files.items():
            self.current = self.folder / self.catalog["files"][kind]
            f.flush()
            os.fsync(f.fileno())

    def close(self) -> None:
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()
