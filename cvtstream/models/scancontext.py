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
    "column_shift_distance",
    "ring_key",
    "search_radius",
    "sector_key",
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


def _unit_columns(images: F32) -> tuple[F32, F32]:
    """Each column scaled to unit length (empty columns stay 0), and which columns hold any."""
    norms = np.sqrt(np.einsum("...rs,...rs->...s", images, images))
    filled = norms > 0
    unit = np.divide(images, norms[..., None, :], out=np.zeros_like(images),
                     where=filled[..., None, :])  # fmt: skip
    return unit, filled.astype(np.float32)


def _correlation(query: F32, candidates: F32, sectors: int) -> F32:
    """[..., M, shift] circular cross-correlation summed over rows: at shift ``s``, the sum
    of ``candidate[r, j] * query[r, j - s]`` (query [..., R, S], candidates [..., M, R, S]),
    by FFT: one transform per row instead of one product per shift."""
    q = scipy.fft.rfft(query, axis=-1)
    c = scipy.fft.rfft(candidates, axis=-1)
    cross = np.einsum("...rf,...mrf->...mf", np.conj(q), c)
    out: F32 = scipy.fft.irfft(cross, n=sectors, axis=-1).astype(np.float32, copy=False)
    return out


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
    q_img = _images(queries, sectors)
    c_img = _images(candidates, sectors)
    if q_img.ndim != 3 or c_img.ndim != 4 or c_img.shape[0] != q_img.shape[0]:
        raise InvalidArgumentError(f"queries [Q, D] and candidates [Q, M, D] expected, got "
                                   f"{list(q_img.shape)} and {list(c_img.shape)}")  # fmt: skip
    count, m = c_img.shape[:2]
    radius = search_radius(search_ratio, sectors)
    distance = np.empty((count, m), dtype=np.float32)
    best = np.empty((count, m), dtype=np.int64)
    for lo in range(0, count, _QUERY_BLOCK):
        hi = min(lo + _QUERY_BLOCK, count)
        q_unit, q_fill = _unit_columns(q_img[lo:hi])
        c_unit, c_fill = _unit_columns(c_img[lo:hi])
        dots = _correlation(q_unit, c_unit, sectors)  # [Q, M, shift]
        both = np.rint(_correlation(q_fill[:, None], c_fill[:, :, None], sectors))
        dist = 1.0 - np.divide(dots, both, out=np.zeros_like(dots), where=both > 0)
        if shifts == "sector-key":
            keys = _correlation(
                q_img[lo:hi].mean(axis=-2)[:, None], c_img[lo:hi].mean(axis=-2)[:, :, None], sectors
            )
            # |q - roll(c)|^2 = |q|^2 + |c|^2 - 2 corr: the best key alignment maximises corr
            start = np.argmax(keys, axis=-1)
            offset = (np.arange(sectors) - start[..., None] + sectors // 2) % sectors - sectors // 2
            dist = np.where(np.abs(offset) <= radius, dist, np.inf)
        pick = np.argmin(dist, axis=-1)
        distance[lo:hi] = np.take_along_axis(dist, pick[..., None], -1)[..., 0]
        best[lo:hi] = pick
    return distance, best
