"""The point arrays every projection takes: ``[N, >=3]`` float32 or float64, x, y, z first."""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError

_FLOAT_DTYPES: Final = (np.dtype(np.float32), np.dtype(np.float64))


def check_points(points: object, what: str) -> npt.NDArray[np.floating[Any]]:
    """``points`` itself when it is a projectable cloud; an InvalidArgumentError naming
    ``what`` otherwise."""
    if not isinstance(points, np.ndarray):
        raise InvalidArgumentError(f"{what} must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidArgumentError(
            f"{what} must be [N, >=3] (x, y, z first), got shape {points.shape}"
        )
    if points.dtype not in _FLOAT_DTYPES:
        raise InvalidArgumentError(f"{what} must be float32 or float64, got {points.dtype}")
    return points
