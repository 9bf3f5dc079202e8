"""Relative yaw between matched scans, from the polar max-height grids the index keeps.

Both grids have range bins as rows and azimuth bins counter-clockwise as columns. A sensor
turned by +theta sees at column a what it saw at a + theta, so the column shift that maximises
the circular cross-correlation (summed over rows, each row centred) is the relative yaw: Scan
Context's column-shift alignment, applied to whichever grid the index keeps. The sum over rows
is taken in the frequency domain, so each match costs one inverse FFT, and each distinct
database scan of a batch one forward transform, however many queries matched it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.fft

__all__ = ["estimate_yaw", "match_yaw", "spectra"]

_CHUNK = 2048  # matches per step: bounded memory (a few arrays of 2048 x 8 x 451 complex64)


def spectra(grids: npt.ArrayLike) -> npt.NDArray[np.complex64]:
    """Each row's spectrum, mean removed (centring a row only changes its zero frequency)."""
    g = np.asarray(grids, dtype=np.float32)
    out: npt.NDArray[np.complex64] = scipy.fft.rfft(g, axis=-1, workers=-1)
    out[..., 0] = 0
    return out


def _shift_to_degrees(shift: npt.NDArray[np.int64], columns: int) -> npt.NDArray[np.float64]:
    yaw = shift.astype(np.float64) * 360.0 / columns
    out: npt.NDArray[np.float64] = np.where(yaw > 180.0, yaw - 360.0, yaw)
    return out


def _best_shift(
    query: npt.NDArray[np.complex64], candidate: npt.NDArray[np.complex64], columns: int
) -> npt.NDArray[np.int64]:
    """Argmax of the row-summed circular cross-correlation, query [M, R, F] against
    candidate [M, R, F] (spectra)."""
    cross = (np.conj(query) * candidate).sum(axis=-2)
    corr = scipy.fft.irfft(cross, n=columns, axis=-1, workers=-1)
    out: npt.NDArray[np.int64] = np.argmax(corr, axis=-1).astype(np.int64)
    return out


def estimate_yaw(query: npt.ArrayLike, candidates: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Yaw of the query [R, C] relative to each candidate [M, R, C], degrees in (-180, 180]."""
    columns = np.asarray(query).shape[-1]
    c = spectra(candidates)
    q = np.broadcast_to(spectra(query), c.shape)
    return _shift_to_degrees(_best_shift(q, c, columns), columns)


def match_yaw(
    queries: npt.NDArray[np.complex64],
    signatures: npt.NDArray[np.uint8],
    ids: npt.NDArray[np.int64],
) -> npt.NDArray[np.float32]:
    """[Q, T] yaw of each query (its :func:`spectra` [Q, R, F]) relative to the database rows
    ``ids`` [Q, T] of ``signatures`` [N, R, C] (a memory map is read only at those rows); NaN
    where an id is negative."""
    out = np.full(ids.shape, np.nan, dtype=np.float32)
    rows, cols = np.nonzero(ids >= 0)  # query by query: their spectra are read in order
    found = ids[rows, cols]
    columns = signatures.shape[-1]
    for start in range(0, len(found), _CHUNK):
        r, c, f = (a[start : start + _CHUNK] for a in (rows, cols, found))
        unique, inverse = np.unique(f, return_inverse=True)
        if len(unique) < 0.8 * len(f):  # many queries matched the same scans: one transform each
            candidate = spectra(signatures[unique])[inverse]
        else:
            candidate = spectra(signatures[f])
        contiguous = r[-1] - r[0] + 1 == len(r)
        query = queries[r[0] : r[-1] + 1] if contiguous else queries[r]
        out[r, c] = _shift_to_degrees(_best_shift(query, candidate, columns), columns)
    return out
