"""Training tuples from the poses: one query, its positives, its negatives.

Labels are by distance (a positive within ``positive_m``, a negative beyond ``negative_m``)
or, as released, by overlap of the range images (the share of pixels whose ranges differ by
less than 1.2 m; positive above 0.3) among the scans within ``negative_m``. Candidates come
from a grid of ``negative_m`` cells, so finding an anchor's neighbours looks at nine cells,
never at every pair (the released sampler scans the whole pair index per anchor).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.choices import Labels
from cvtstream.errors import InvalidArgumentError
from cvtstream.training.data import ScanCache

__all__ = ["TupleSampler", "overlap"]

OVERLAP_RANGE_M = 1.2
OVERLAP_POSITIVE = 0.3


def overlap(a: npt.NDArray[np.floating], b: npt.NDArray[np.floating]) -> float:
    """Share of pixels, valid in both range images, whose ranges differ by < 1.2 m."""
    valid = (a > 0) & (b > 0)
    if not valid.any():
        return 0.0
    return float((np.abs(a - b)[valid] < OVERLAP_RANGE_M).mean())


@dataclass
class TupleSampler:
    """Draws (query, positives, negatives) rows of a :class:`ScanCache`.

    Negatives are drawn at random among the scans beyond ``negative_m``, as released. After
    :meth:`refresh` with every scan's current descriptor, half of them (rounded down) are
    instead the hardest: the negatives nearest the query in descriptor space, as LoGG3D-Net
    and MinkLoc mine them; the other half stay random, so that a few confusable places do
    not make up the whole signal.
    """

    cache: ScanCache
    positives: int = 6
    negatives: int = 6
    positive_m: float = 10.0
    negative_m: float = 25.0
    labels: Labels = "distance"
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._descriptors: npt.NDArray[np.float32] | None = None
        xy = self.cache.position[:, :2]
        self._cells: dict[tuple[int, int], list[int]] = defaultdict(list)
        for i, (cx, cy) in enumerate(np.floor(xy / self.negative_m).astype(int).tolist()):
            self._cells[(cx, cy)].append(i)

    def _near(self, i: int) -> npt.NDArray[np.int64]:
        cx, cy = np.floor(self.cache.position[i, :2] / self.negative_m).astype(int).tolist()
        rows = [
            r for dx in (-1, 0, 1) for dy in (-1, 0, 1) for r in self._cells[(cx + dx, cy + dy)]
        ]
        return np.asarray(rows, dtype=np.int64)

    def anchors(self, every: int = 1) -> list[int]:
        """Rows that can be anchors: every ``every``-th scan with at least one positive."""
        return [i for i in range(0, len(self.cache), every) if len(self._positives(i))]

    def _positives(self, i: int) -> npt.NDArray[np.int64]:
        near = self._near(i)
        near = near[near != i]
        gap = np.linalg.norm(self.cache.position[near] - self.cache.position[i], axis=1)
        if self.labels == "distance":
            within: npt.NDArray[np.int64] = near[gap <= self.positive_m]
            return within
        close = near[gap <= self.negative_m]
        ranges = self.cache.images[:, 0]
        mine = np.asarray(ranges[i], dtype=np.float32)
        return np.asarray(
            [
                j
                for j in close
                if overlap(mine, np.asarray(ranges[j], np.float32)) > OVERLAP_POSITIVE
            ],
            dtype=np.int64,
        )

    def refresh(self, descriptors: npt.NDArray[np.float32]) -> None:
        """Every scan's descriptor [N, D] by the current network: hard negatives from now."""
        if descriptors.shape[0] != len(self.cache):
            raise InvalidArgumentError(
                f"{descriptors.shape[0]} descriptors for {len(self.cache)} scans"
            )
        self._descriptors = np.asarray(descriptors, dtype=np.float32)

    def _hardest(self, d: npt.NDArray[np.float32], i: int, count: int) -> list[int]:
        far = np.linalg.norm(self.cache.position - self.cache.position[i], axis=1) > self.negative_m
        rows = np.flatnonzero(far)
        dist = ((d[rows] - d[i]) ** 2).sum(axis=1)
        return [int(j) for j in rows[np.argsort(dist, kind="stable")[:count]]]

    def tuple(self, i: int) -> tuple[int, list[int], list[int]]:
        """Anchor ``i``, up to ``positives`` positives and exactly ``negatives`` negatives."""
        pos = self._positives(i)
        chosen = self._rng.choice(pos, size=min(self.positives, len(pos)), replace=False)
        negs: list[int] = []
        if self._descriptors is not None:
            negs = self._hardest(self._descriptors, i, self.negatives // 2)
        n = len(self.cache)
        for _ in range(100 * self.negatives):
            j = int(self._rng.integers(n))
            gap = float(np.linalg.norm(self.cache.position[j] - self.cache.position[i]))
            if gap > self.negative_m and j not in negs:
                negs.append(j)
                if len(negs) == self.negatives:
                    break
        return i, [int(j) for j in chosen], negs
