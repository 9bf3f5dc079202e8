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
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import scipy.fft

from cvtstream.errors import InvalidArgumentError
from cvtstream.models.base import check_images

__all__ = [
    "RINGS",
    "SEARCH_RATIO",
    "SECTORS",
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
ShiftSearch = Literal["all", "sector-key"]
_QUERY_BLOCK = 1024  # queries per step: their candidates' spectra are about 50 MB

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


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


@dataclass(frozen=True)
class Spectra:
    """What the column-shift distance needs of a set of images, computed once per image: the
    spectra along the sectors of the unit columns [N, F, R] (frequency first, so that summing
    over the rings is a matrix product), of which columns are filled [N, F] and, for the fast
    alignment only, of the sector key [N, F] (complex64, F = sectors // 2 + 1)."""

    columns: npt.NDArray[np.complex64]
    filled: npt.NDArray[np.complex64]
    sector_key: npt.NDArray[np.complex64] | None = None

    @classmethod
    def of(cls, descriptors: npt.ArrayLike, sectors: int = SECTORS, *,
           sector_key: bool = False) -> Spectra:  # fmt: skip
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
            scipy.fft.rfft(unit, axis=1).astype(np.complex64, copy=False),  # [N, F, R]
            scipy.fft.rfft(filled.astype(np.float32), axis=-1).astype(np.complex64, copy=False),
            scipy.fft.rfft(images.mean(axis=-2), axis=-1).astype(np.complex64, copy=False)
            if sector_key
            else None,
        )

    def __len__(self) -> int:
        return int(self.columns.shape[0])

    def take(self, rows: slice) -> Spectra:
        """The spectra of some of the images (views, not copies)."""
        key = None if self.sector_key is None else self.sector_key[rows]
        return Spectra(self.columns[rows], self.filled[rows], key)


def _correlate(cross: np.ndarray, sectors: int) -> F32:
    """[..., shift] circular cross-correlation from the cross spectrum [..., F]: at shift ``s``
    the sum of ``candidate[j] * query[j - s]``, one inverse transform for all the shifts."""
    out: F32 = scipy.fft.irfft(cross, n=sectors, axis=-1).astype(np.float32, copy=False)
    return out


def shift_distance(
    queries: Spectra,
    candidates: Spectra,
    which: I64,
    *,
    sectors: int = SECTORS,
    shifts: ShiftSearch = "all",
    search_ratio: float = SEARCH_RATIO,
) -> tuple[F32, I64]:
    """:func:`column_shift_distance` from spectra: query ``q`` against candidates
    ``which[q]`` [Q, M] (rows of ``candidates``), so a candidate shared by many queries is
    transformed once."""
    count, m = which.shape
    radius = search_radius(search_ratio, sectors)
    distance = np.empty((count, m), dtype=np.float32)
    best = np.empty((count, m), dtype=np.int64)
    for lo in range(0, count, _QUERY_BLOCK):
        hi = min(lo + _QUERY_BLOCK, count)
        rows = which[lo:hi]
        q_conj = np.conj(queries.columns[lo:hi])[..., None]  # [Q, F, R, 1]
        cross = np.matmul(candidates.columns[rows].transpose(0, 2, 1, 3), q_conj)[..., 0]
        dots = _correlate(cross.transpose(0, 2, 1), sectors)  # [Q, M, shift]
        filled = np.conj(queries.filled[lo:hi])[:, None] * candidates.filled[rows]
        both = np.rint(_correlate(filled, sectors))
        dist = 1.0 - np.divide(dots, both, out=np.zeros_like(dots), where=both > 0)
        if shifts == "sector-key":
            if queries.sector_key is None or candidates.sector_key is None:
                raise InvalidArgumentError("the sector-key shift search needs Spectra.of(..., "
                                           "sector_key=True)")  # fmt: skip
            keys = _correlate(np.conj(queries.sector_key[lo:hi])[:, None]
                              * candidates.sector_key[rows], sectors)  # fmt: skip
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
    Batched by FFT: every shift of a candidate costs one transform per ring.
    """
    q = np.asarray(queries, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    if q.ndim != 2 or c.ndim != 3 or c.shape[0] != q.shape[0] or c.shape[2] != q.shape[1]:
        raise InvalidArgumentError(f"queries [Q, D] and candidates [Q, M, D] expected, got "
                                   f"{list(q.shape)} and {list(c.shape)}")  # fmt: skip
    which = np.arange(c.shape[0] * c.shape[1], dtype=np.int64).reshape(c.shape[:2])
    keys = shifts == "sector-key"
    return shift_distance(Spectra.of(q, sectors, sector_key=keys),
                          Spectra.of(c.reshape(-1, c.shape[2]), sectors, sector_key=keys),
                          which, sectors=sectors, shifts=shifts,
                          search_ratio=search_ratio)  # fmt: skip
