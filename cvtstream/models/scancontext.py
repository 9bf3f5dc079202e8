"""Scan Context (Kim & Kim, IROS 2018) as published: a ring key for candidates, then the
column-shift distance.

Scan Context is a method, not one vector. Its image (rings x sectors of the highest point, from
the projection stage) is kept whole as the descriptor; retrieval finds candidates on the ring
key (each ring's mean, which a yaw turn does not change) and re-scores them with the method's
own distance: one minus the mean cosine similarity of the sector columns both images fill,
minimised over the column shifts. The best shift is the relative yaw. A flattened image
compared by L2 is not yaw-invariant and finds a fraction of the reverse revisits.

Shifts follow :mod:`cvtstream.retrieval.yaw`: shift ``s`` compares column ``j`` of the
candidate with column ``j - s`` of the query, so a query turned by ``+theta`` against the
candidate is best at ``s = theta / (360 / sectors)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import scipy.fft

from cvtstream.choices import ShiftSearch
from cvtstream.errors import InvalidArgumentError
from cvtstream.models.base import check_images

__all__ = [
    "RINGS",
    "SEARCH_RATIO",
    "SECTORS",
    "QueryForms",
    "ScanContextModel",
    "ShiftSearch",
    "Spectra",
    "column_shift_distance",
    "ring_key",
    "search_radius",
    "sector_key",
    "shift_distance",
    "shift_to_yaw",
]

RINGS: Final = 20
SECTORS: Final = 60
SEARCH_RATIO: Final = 0.1  # the release's fast alignment: shifts within 10 % of a turn
_QUERY_BLOCK = 256  # queries per step: their candidates' products stay in cache

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
U64 = npt.NDArray[np.uint64]
C64 = npt.NDArray[np.complex64]


class ScanContextModel:
    """float32 [B, 1, 20, 60] -> float32 [B, 1200]: the image itself, row-major, which
    retrieval compares by :func:`column_shift_distance` after ring-key candidates."""

    name = "scancontext"

    def __init__(self, rings: int = RINGS, sectors: int = SECTORS) -> None:
        self._shape = (1, rings, sectors)

    @property
    def dim(self) -> int:
        return self._shape[1] * self._shape[2]

    @property
    def input_shape(self) -> tuple[int, ...]:
        return self._shape

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            "model": self.name,
            "dim": self.dim,
            "input_shape": list(self._shape),
            "retrieval": {
                "method": "scancontext",
                "key": "ring",
                "distance": "column-shift cosine",
                "rings": self._shape[1],
                "sectors": self._shape[2],
            },
            "weights": None,
            "weights_sha256": None,
        }

    def embed(self, images: np.ndarray) -> np.ndarray:
        arr = check_images(images, self._shape, "Scan Context")
        return arr.reshape(arr.shape[0], self.dim)


def _images(descriptors: npt.ArrayLike, sectors: int) -> F32:
    arr = np.asarray(descriptors, dtype=np.float32)
    if arr.shape[-1] % sectors:
        raise InvalidArgumentError(f"Scan Context descriptors of {arr.shape[-1]} values do not "
                                   f"split into {sectors} sectors")  # fmt: skip
    return arr.reshape(*arr.shape[:-1], arr.shape[-1] // sectors, sectors)


def ring_key(descriptors: npt.ArrayLike, sectors: int = SECTORS) -> F32:
    """[..., rings]: each ring's mean over its sectors (empty bins count as 0, as published)."""
    out: F32 = _images(descriptors, sectors).mean(axis=-1, dtype=np.float32)
    return out


def sector_key(descriptors: npt.ArrayLike, sectors: int = SECTORS) -> F32:
    """[..., sectors]: each sector's mean over its rings (the release's fast alignment key)."""
    out: F32 = _images(descriptors, sectors).mean(axis=-2, dtype=np.float32)
    return out


def shift_to_yaw(shift: npt.ArrayLike, sectors: int = SECTORS) -> npt.NDArray[np.float32]:
    """Degrees in (-180, 180] of a column shift."""
    yaw = np.asarray(shift, dtype=np.float64) * 360.0 / sectors
    return np.where(yaw > 180.0, yaw - 360.0, yaw).astype(np.float32)


def search_radius(search_ratio: float, sectors: int = SECTORS) -> int:
    """The fast alignment's half window in columns: ``round(0.5 * SEARCH_RATIO * sectors)`` as
    the release's C++ rounds it, halves away from zero (Python's ``round`` takes halves to the
    even neighbour: 4 columns for a ratio of 0.15 where the release searches 5)."""
    return math.floor(0.5 * search_ratio * sectors + 0.5)


def _bits(filled: npt.NDArray[np.bool_]) -> U64:
    """[..., words] the filled columns as bits (column ``j`` is bit ``j % 64`` of word
    ``j // 64``): what the overlap counts per shift are popcounts of."""
    words = -(-filled.shape[-1] // 64)
    padded = np.zeros((*filled.shape[:-1], words * 64), dtype=np.uint64)
    padded[..., : filled.shape[-1]] = filled
    weights = np.left_shift(np.uint64(1), np.arange(64, dtype=np.uint64))
    out: U64 = (padded.reshape(*filled.shape[:-1], words, 64) * weights).sum(-1, dtype=np.uint64)
    return out


@dataclass(frozen=True)
class Spectra:
    """What the column-shift distance needs of a set of images, computed once per image (the
    search index stores it beside the ring keys): the spectra along the sectors of the unit
    columns [N, F, R] (complex64, F = sectors // 2 + 1), which columns are filled as bits
    [N, words] (uint64) and the spectrum of the sector key [N, F] (the fast alignment's)."""

    columns: C64
    filled: U64
    sector_key: C64

    @classmethod
    def of(cls, descriptors: npt.ArrayLike, sectors: int = SECTORS) -> Spectra:
        images = _images(descriptors, sectors)
        if images.ndim != 3:
            raise InvalidArgumentError(
                f"descriptors [N, D] expected, got {list(images.shape)[:-1]}"
            )
        by_sector = images.transpose(0, 2, 1)  # [N, S, R]
        norms = np.sqrt(np.einsum("nsr,nsr->ns", by_sector, by_sector))
        filled = norms > 0
        scale = np.divide(1.0, norms, out=np.zeros_like(norms), where=filled)
        unit = np.empty(by_sector.shape, dtype=np.float32)
        np.multiply(by_sector, scale[..., None], out=unit)  # unit columns, sectors first
        return cls(
            np.ascontiguousarray(scipy.fft.rfft(unit, axis=1), dtype=np.complex64),  # [N, F, R]
            _bits(filled),
            np.ascontiguousarray(scipy.fft.rfft(images.mean(axis=-2), axis=-1), np.complex64),
        )

    def tables(self) -> dict[str, np.ndarray]:
        """The per-row arrays, by name (the search index's files)."""
        return {"columns": self.columns, "filled": self.filled, "sector_key": self.sector_key}

    def __len__(self) -> int:
        return int(self.columns.shape[0])


@dataclass(frozen=True)
class QueryForms:
    """The queries' side of :func:`shift_distance`, made once per query: for each frequency,
    the two real vectors whose dot products with a candidate's column spectrum (re, im
    interleaved) are the real and imaginary parts of the cross spectrum [Q, F, 2, 2R]; the
    filled columns rolled by every shift [Q, shift, words]; the sector key's spectrum."""

    rows: F32
    rolled: U64
    sector_key: C64

    @classmethod
    def of(cls, spectra: Spectra, sectors: int = SECTORS) -> QueryForms:
        q = spectra.columns  # conj(q) * c = (qr cr + qi ci) + i (qr ci - qi cr)
        real = np.stack([q.real, q.imag], axis=-1)
        imag = np.stack([-q.imag, q.real], axis=-1)
        rows = np.stack([real, imag], axis=2).reshape(*q.shape[:2], 2, 2 * q.shape[2])
        words = spectra.filled.shape[-1]
        bits = np.unpackbits(spectra.filled.view(np.uint8), axis=-1, bitorder="little")
        filled = bits.reshape(len(spectra), words * 64)[:, :sectors].astype(bool)
        # shift s compares candidate column j with query column j - s: the query rolled by s
        cols = np.arange(sectors)
        rolled = _bits(filled[:, (cols[None, :] - cols[:, None]) % sectors])  # [Q, shift, words]
        return cls(np.ascontiguousarray(rows, dtype=np.float32), rolled, spectra.sector_key)

    def take(self, rows: slice) -> QueryForms:
        return QueryForms(self.rows[rows], self.rolled[rows], self.sector_key[rows])


def shift_distance(
    queries: QueryForms,
    candidates: Spectra,
    which: I64,
    *,
    sectors: int = SECTORS,
    shifts: ShiftSearch = "all",
    search_ratio: float = SEARCH_RATIO,
) -> tuple[F32, I64]:
    """:func:`column_shift_distance` of query ``q`` to candidates ``which[q]`` [Q, M] (rows of
    ``candidates``, which may be the search index's memory-mapped tables: nothing is gathered).

    Per pair the cost is one cross spectrum (F x 2 dot products of 2R values, FAISS's
    gathered inner products), one small matrix product for every shift's sum and popcounts
    for the columns both fill.
    """
    import faiss  # here: the model's other uses (the descriptor, its keys) need none of it

    count, m = which.shape
    freqs = candidates.columns.shape[1]
    width = 2 * candidates.columns.shape[2]
    table = candidates.columns.view(np.float32).reshape(-1, width)  # row (candidate, frequency)
    radius = search_radius(search_ratio, sectors)
    distance = np.empty((count, m), dtype=np.float32)
    best = np.empty((count, m), dtype=np.int64)
    freq = np.arange(freqs, dtype=np.int64)[None, :, None, None]
    for lo in range(0, count, _QUERY_BLOCK):
        hi = min(lo + _QUERY_BLOCK, count)
        rows = which[lo:hi]
        n = hi - lo
        ids = np.ascontiguousarray(
            np.broadcast_to(rows[:, None, None, :] * freqs + freq, (n, freqs, 2, m))
        )
        x = np.ascontiguousarray(queries.rows[lo:hi])
        cross = np.empty((n, freqs, 2, m), dtype=np.float32)
        faiss.fvec_inner_products_by_idx(  # type: ignore[attr-defined]  # not in its stubs
            faiss.swig_ptr(cross), faiss.swig_ptr(x), faiss.swig_ptr(table),
            faiss.swig_ptr(ids), width, n * freqs * 2, m,
        )  # fmt: skip
        spectrum = np.ascontiguousarray(cross.transpose(0, 3, 1, 2)).view(np.complex64)
        # every shift's sum of column cosines (pocketfft: no BLAS threads to contend with FAISS's)
        dots = scipy.fft.irfft(spectrum[..., 0], n=sectors, axis=-1).reshape(n * m, sectors)
        both = np.bitwise_count(queries.rolled[lo:hi, None] & candidates.filled[rows][:, :, None])
        both = both[..., 0] if both.shape[-1] == 1 else both.sum(axis=-1, dtype=np.int32)
        # no column filled in both: no product either, so the distance is 1 - 0
        dist = (1.0 - dots / np.maximum(both.reshape(n * m, sectors), 1)).reshape(n, m, sectors)
        if shifts == "sector-key":
            keys = scipy.fft.irfft(np.conj(queries.sector_key[lo:hi])[:, None]
                                   * candidates.sector_key[rows], n=sectors, axis=-1)  # fmt: skip
            # |q - roll(c)|^2 = |q|^2 + |c|^2 - 2 corr: the best key alignment maximises corr
            start = np.argmax(keys, axis=-1)
            offset = (np.arange(sectors) - start[..., None] + sectors // 2) % sectors - sectors // 2
            dist = np.where(np.abs(offset) <= radius, dist, np.inf)
        pick = np.argmin(dist, axis=-1)
        distance[lo:hi] = np.take_along_axis(dist, pick[..., None], -1)[..., 0]
        best[lo:hi] = pick
    return distance, best


def column_shift_distance(
    queries: npt.ArrayLike,
    candidates: npt.ArrayLike,
    *,
    sectors: int = SECTORS,
    shifts: ShiftSearch = "all",
    search_ratio: float = SEARCH_RATIO,
) -> tuple[F32, I64]:
    """Scan Context's distance of each query [Q, D] to its candidates [Q, M, D], with the shift
    that gives it: ([Q, M] distance in [0, 2], [Q, M] shift).

    ``shifts="all"`` minimises over every column shift (the paper); ``"sector-key"`` only over
    the shifts within ``search_ratio`` of a turn around the one that best aligns the sector keys
    (the release's fast alignment). Images with no column filled in common are at distance 1.
    Batched in the frequency domain: a pair's every shift costs one cross spectrum and one
    inverse transform, not one image product per shift.
    """
    q = np.asarray(queries, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    if q.ndim != 2 or c.ndim != 3 or c.shape[0] != q.shape[0] or c.shape[2] != q.shape[1]:
        raise InvalidArgumentError(f"queries [Q, D] and candidates [Q, M, D] expected, got "
                                   f"{list(q.shape)} and {list(c.shape)}")  # fmt: skip
    which = np.arange(c.shape[0] * c.shape[1], dtype=np.int64).reshape(c.shape[:2])
    return shift_distance(QueryForms.of(Spectra.of(q, sectors), sectors),
                          Spectra.of(c.reshape(-1, c.shape[2]), sectors), which,
                          sectors=sectors, shifts=shifts, search_ratio=search_ratio)  # fmt: skip
