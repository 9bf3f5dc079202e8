"""Scan Context (Kim & Kim, IROS 2018) as a plain descriptor behind the PlaceModel interface.

The 20 x 60 ring/sector image comes from the projection stage; this only flattens it and
L2-normalises it, so retrieval can compare it with CVTNet by squared-L2 like any other
descriptor. The original method's column-shift search (its rotation handling) is not done
here: a flattened image is not yaw-invariant.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cvtstream.models.base import check_images

RINGS = 20
SECTORS = 60


class ScanContextModel:
    """float32 [B, 1, 20, 60] -> float32 [B, 1200], unit L2 norm (all-zero images stay zero)."""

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
            "normalisation": "l2",
            "shift_search": False,
            "weights": None,
            "weights_sha256": None,
        }

    def embed(self, images: np.ndarray) -> np.ndarray:
        arr = check_images(images, self._shape, "Scan Context")
        flat = arr.reshape(arr.shape[0], self.dim)
        norms = np.linalg.norm(flat, axis=1, keepdims=True)
        out = np.zeros_like(flat)
        np.divide(flat, norms, out=out, where=norms > 0)
        return out
