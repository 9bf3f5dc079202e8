"""A time-stamped trajectory: one frame's poses, sorted by stamp, looked up at any stamp.

What pose files and dataset importers give the reader: interpolated (linear translation,
slerp rotation) between the poses around a stamp, never extrapolated.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cvtstream.errors import CvtstreamError
from cvtstream.geometry import Matrix, interpolate_pose

__all__ = ["StampedTrajectory"]


class StampedTrajectory:
    """Time-sorted poses of one frame; interpolation at any stamp inside its span.

    Used for pose files and whole-log results. Stamps need not arrive sorted; equal stamps are
    kept (a lookup at such a stamp returns the last of them).
    """

    def __init__(self, stamps_ns: npt.ArrayLike, matrices: npt.ArrayLike) -> None:
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        mats = np.asarray(matrices, dtype=np.float64)
        if mats.ndim != 3 or mats.shape[1:] != (4, 4) or mats.shape[0] != stamps.shape[0]:
            raise CvtstreamError(
                f"trajectory needs [N] stamps and [N,4,4] matrices, got {stamps.shape} and "
                f"{mats.shape}"
            )
        if stamps.shape[0] == 0:
            raise CvtstreamError("trajectory needs at least one pose")
        order = np.argsort(stamps, kind="stable")
        self._stamps = stamps[order]
        self._matrices = mats[order].copy()
        self._stamps.setflags(write=False)
        self._matrices.setflags(write=False)

    def __len__(self) -> int:
        return int(self._stamps.shape[0])

    @property
    def stamps_ns(self) -> npt.NDArray[np.int64]:
        """Sorted stamps (read-only view)."""
        return self._stamps

    @property
    def matrices(self) -> npt.NDArray[np.float64]:
        """Poses in stamp order (read-only view), [N,4,4]."""
        return self._matrices

    @property
    def span(self) -> tuple[int, int]:
        """(first, last) stamp in ns; ``at`` answers inside it, both ends included."""
        return int(self._stamps[0]), int(self._stamps[-1])

    def at(self, stamp_ns: int) -> Matrix | None:
        """Pose at stamp_ns, interpolated between the bracketing poses; None outside the span."""
        stamps = self._stamps
        i = int(np.searchsorted(stamps, stamp_ns, side="right")) - 1
        if i < 0:
            return None
        t0 = int(stamps[i])
        if t0 == stamp_ns:
            return np.array(self._matrices[i], dtype=np.float64)
        if i + 1 >= stamps.shape[0]:
            return None
        return interpolate_pose(
            t0, self._matrices[i], int(stamps[i + 1]), self._matrices[i + 1], stamp_ns
        )
