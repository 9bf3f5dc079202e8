"""The compressed index for fleets past exact search: IVF-PQ (FAISS), re-ranked exactly.

Each scan is kept as its coarse cell and a product-quantized code of ``m`` bytes; a search
visits ``nprobe`` cells, takes the ``candidates`` nearest codes and re-ranks them by their
exact descriptors (:mod:`.knn`). The index is trained once, on an even sample of the fleet's
rows, and the training is recorded in the catalog; sessions indexed later are added to it
without training again, until the fleet outgrows ``RETRAIN_GROWTH`` times the rows it was
trained for (its cells would then hold too many scans each to search fast). It is opened by
memory map, so every worker shares one copy in the page cache. The defaults are the
measured choice of benchmarks/README.md (`bench_match.py`, "Choosing the parameters").
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import Field

from cvtstream.atomic import AtomicFile
from cvtstream.config import Settings
from cvtstream.errors import ConfigError, OutputError

if TYPE_CHECKING:
    from cvtstream.retrieval.fleet_index import FleetIndex

__all__ = ["RETRAIN_GROWTH", "SEARCH_DEFAULTS", "IvfPqSettings", "build", "extend", "fits", "load"]

RETRAIN_GROWTH = 16
ADD_BLOCK = 1 << 16
GATHER_ROWS = 2048
MIN_ROWS = 32  # fewer scans than this: exact search is the only sensible one
DEFAULT_BYTES = 64
#: (nprobe, candidates), measured in benchmarks/README.md. 8-bit codes of a 768-d CVTNet
#: descriptor (12 values a byte) lose near neighbours, so many codes are re-ranked; a re-ranked
#: method's 20-d key (Scan Context's ring key) keeps them in its codes (a value a byte), and its
#: recall is bounded by the cells visited instead.
SEARCH_DEFAULTS: dict[str, tuple[int, int]] = {"descriptor": (8, 400), "key": (32, 100)}


class IvfPqSettings(Settings):
    """How the compressed index is made (``nlist``, ``m``, ``train_rows``) and searched."""

    what: ClassVar[str] = "compressed index settings"

    nlist: int | None = Field(default=None, ge=1, description="cells; default ~4 sqrt(rows)")
    m: int | None = Field(
        default=None,
        ge=1,
        description="code bytes per scan (divides the descriptor size); "
        f"default: its largest divisor up to {DEFAULT_BYTES}",
    )
    nprobe: int | None = Field(
        default=None, ge=1, description="cells visited per query; default: the keys' own"
    )
    candidates: int | None = Field(
        default=None, ge=1, description="codes re-ranked exactly per query; default: the keys' own"
    )
    train_rows: int = Field(default=65536, ge=256, description="rows sampled for training")

    def search(self, first_stage: bool) -> tuple[int, int]:
        """(nprobe, candidates): those given, else the measured defaults of the keys searched
        (``first_stage``: a re-ranked method's key rather than the descriptor itself)."""
        nprobe, candidates = SEARCH_DEFAULTS["key" if first_stage else "descriptor"]
        return self.nprobe or nprobe, self.candidates or candidates


def _faiss() -> Any:
    import importlib

    return importlib.import_module("faiss")


def _shape(settings: IvfPqSettings, rows: int, dim: int) -> tuple[int, int, int]:
    """(nlist, m, bits) for ``rows`` scans: cells of about 39 training rows at least, and
    4-bit codes where too few rows train 8-bit ones."""
    if rows < MIN_ROWS:
        raise ConfigError(f"a compressed index needs at least {MIN_ROWS} scans, the index "
                          f"holds {rows}: use --method exact")  # fmt: skip
    m = settings.m or max(b for b in range(1, DEFAULT_BYTES + 1) if dim % b == 0)
    if dim % m:
        raise ConfigError(f"ivfpq m = {m} does not divide the descriptor size {dim}")
    train = min(rows, settings.train_rows)
    auto = 2 ** round(math.log2(4 * math.sqrt(rows)))
    nlist = max(1, min(settings.nlist or auto, train // 39))
    bits = 8 if train >= 256 * 39 else 4
    return nlist, m, bits


def fits(entry: dict[str, Any] | None, settings: IvfPqSettings, rows: int, folder: Path) -> bool:
    """Whether the recorded index can serve these settings at this size."""
    if entry is None or not (folder / entry["file"]).is_file():
        return False
    same = (settings.m is None or entry["m"] == settings.m) and (
        settings.nlist is None or entry["nlist"] == settings.nlist
    )
    return bool(same and entry["rows"] == rows and rows <= RETRAIN_GROWTH * entry["trained_for"])


def _write(index: Any, path: Path) -> None:
    out = AtomicFile(path)  # faiss writes the temporary by name; commit fsyncs and renames
    try:
        _faiss().write_index(index, str(out.temp_path))
    except Exception as exc:  # faiss reports a full disk as a RuntimeError
        out.abort()
        raise OutputError(path, f"cannot write the search index: {exc}") from exc
    out.commit()


def _gather(fleet: FleetIndex, rows: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
    """Scattered rows of the descriptors, a few at a time: the kernel maps tens of kilobytes
    around each row it reads, so they are given back as they are copied."""
    out = np.empty((len(rows), fleet.key_dim), dtype=np.float32)
    for lo in range(0, len(rows), GATHER_ROWS):
        out[lo : lo + GATHER_ROWS] = fleet.keys[rows[lo : lo + GATHER_ROWS]]
        fleet.release()
    return out


def _add(index: Any, fleet: FleetIndex, start: int) -> None:
    for lo in range(start, fleet.size, ADD_BLOCK):
        index.add(np.ascontiguousarray(fleet.keys[lo : min(lo + ADD_BLOCK, fleet.size)]))
        fleet.release()  # one block of the rows resident at a time


def build(fleet: FleetIndex, settings: IvfPqSettings, serial: int) -> dict[str, Any]:
    """Train on an even sample of the rows, add every row, write; the catalog entry."""
    nlist, m, bits = _shape(settings, fleet.size, fleet.key_dim)
    factory = f"IVF{nlist},PQ{m}x{bits}"
    faiss = _faiss()
    index = faiss.index_factory(fleet.key_dim, factory)
    for clustering in (index.cp, index.pq.cp):  # small fleets train on what they have, quietly
        clustering.min_points_per_centroid = 1
    index.do_polysemous_training = False  # Hamming filtering is not used; it costs minutes
    sample = np.unique(np.linspace(0, fleet.size - 1, min(fleet.size, settings.train_rows)))
    clock = time.perf_counter()
    index.train(_gather(fleet, sample.astype(np.int64)))
    trained = time.perf_counter()
    _add(index, fleet, 0)
    added = time.perf_counter()
    entry: dict[str, Any] = {
        "file": f"ivfpq-{serial}.faiss",
        "serial": serial,
        "factory": factory,
        "nlist": nlist,
        "m": m,
        "bits": bits,
        "trained_rows": len(sample),
        "trained_for": fleet.size,
        "trained_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "train_seconds": round(trained - clock, 1),
        "add_seconds": round(added - trained, 1),
        "rows": fleet.size,
    }
    _write(index, fleet.folder / entry["file"])
    return entry


def extend(fleet: FleetIndex, entry: dict[str, Any], rebuilt: bool) -> dict[str, Any] | None:
    """The recorded index with the rows it lacks added (all of them, in their new order, when
    the rows were rebuilt), without training; None when the fleet outgrew it."""
    path = fleet.folder / entry["file"]
    if fleet.size > RETRAIN_GROWTH * entry["trained_for"] or not path.is_file():
        return None
    index = _faiss().read_index(str(path))
    if rebuilt:
        index.reset()  # keeps the trained cells and codebooks
    _add(index, fleet, int(index.ntotal))
    serial = int(entry["serial"]) + 1
    new = {**entry, "file": f"ivfpq-{serial}.faiss", "serial": serial, "rows": fleet.size}
    _write(index, fleet.folder / new["file"])
    return new


def load(path: Path) -> Any:
    """The index, its inverted lists memory-mapped (read-only)."""
    faiss = _faiss()
    return faiss.read_index(str(path), faiss.IO_FLAG_MMAP | faiss.IO_FLAG_READ_ONLY)
