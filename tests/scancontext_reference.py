"""Scan Context written from the paper's definitions, loop by loop, to check the batched method.

Kim & Kim, "Scan Context: Egocentric Spatial Descriptor for Place Recognition within 3D Point
Cloud Map", IROS 2018:
- eq. (5): d(I_q, I_c) = 1 / N_s * sum_j (1 - (c_j^q . c_j^c) / (|c_j^q| |c_j^c|)), taken (as
  the authors' release does) over the columns both images fill;
- eq. (6): D(I_q, I_c) = min_n d(I_q, I_c^n), I_c^n the candidate with its columns shifted by
  n, and n* the shift that gives it (the relative yaw, 360 / N_s degrees a column);
- Section III-D: a rotation-invariant ring key whose nearest neighbours are the candidates. The
  paper's key is each ring's occupancy, psi(r_i) = |r_i|_0 / N_s; the authors' release (and so
  cvtstream) takes each ring's mean, and so does this file.
Nothing here is shared with cvtstream's implementation: one shift at a time, no FFT.
"""

from __future__ import annotations

import math

import numpy as np


def column_distance(query: np.ndarray, candidate: np.ndarray) -> float:
    """eq. (5) over the columns both [R, S] images fill; 1 when they share none."""
    a, b = query.astype(np.float64), candidate.astype(np.float64)
    na, nb = np.sqrt((a * a).sum(axis=0)), np.sqrt((b * b).sum(axis=0))  # per column
    both = (na > 0) & (nb > 0)
    if not both.any():
        return 1.0
    cosines = (a * b).sum(axis=0)[both] / (na[both] * nb[both])
    return float(1.0 - cosines.mean())


def shift_distance(
    query: np.ndarray, candidate: np.ndarray, shifts: list[int] | None = None
) -> tuple[float, int]:
    """eq. (6): the least distance over column shifts and the shift ``n`` that gives it, with
    candidate column ``j`` set against query column ``j - n``."""
    sectors = query.shape[1]
    best, best_n = math.inf, 0
    for n in range(sectors) if shifts is None else shifts:
        turned = np.roll(query, n, axis=1)  # column j holds the query's column j - n
        d = column_distance(turned, candidate)
        if d < best:
            best, best_n = d, n
    return best, best_n


def sector_key_shifts(query: np.ndarray, candidate: np.ndarray, ratio: float = 0.1) -> list[int]:
    """The release's fast alignment: the shift that best aligns the sector keys (column means),
    and those within ``round(ratio * S / 2)`` of it (rounded as the release's C++ does)."""
    sectors = query.shape[1]
    qk, ck = query.mean(axis=0), candidate.mean(axis=0)
    gaps = [float(np.linalg.norm(np.roll(qk, n) - ck)) for n in range(sectors)]
    start = int(np.argmin(gaps))
    radius = math.floor(0.5 * ratio * sectors + 0.5)  # C++ round: halves away from zero
    return [(start + i) % sectors for i in range(-radius, radius + 1)]


def ring_key(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64).mean(axis=1)


def retrieve(
    query: np.ndarray, database: list[np.ndarray], candidates: int = 10
) -> tuple[int, float, int]:
    """(row, distance, shift) of the query's best match: its ``candidates`` nearest ring keys,
    each scored by eq. (6)."""
    keys = np.stack([ring_key(d) for d in database])
    gaps = ((keys - ring_key(query)) ** 2).sum(axis=1)
    order = np.argsort(gaps, kind="stable")[:candidates]
    scored = [(*shift_distance(query, database[i]), int(i)) for i in order]
    d, n, i = min(scored, key=lambda t: (t[0], t[2]))
    return i, d, n


def yaw_of_shift(n: int, sectors: int = 60) -> float:
    yaw = n * 360.0 / sectors
    return yaw - 360.0 if yaw > 180.0 else yaw
