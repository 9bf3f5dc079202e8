"""The one interface every place-recognition model here offers, so stages can swap models.

Stages downstream (the store, retrieval, evaluation) only need a name, a descriptor size, the
image shape to feed and metadata to record; they never see torch.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PlaceModel(Protocol):
    """Images of one fixed shape in, one float32 descriptor per image out."""

    @property
    def name(self) -> str:
        """Short model name recorded with the descriptors ("cvtnet", "scancontext")."""
        ...

    @property
    def dim(self) -> int:
        """Descriptor length."""
        ...

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one image, without the batch axis: (C, H, W)."""
        ...

    @property
    def metadata(self) -> dict[str, Any]:
        """JSON-friendly facts to store beside the descriptors (weights hash, precision...)."""
        ...

    def embed(self, images: np.ndarray) -> np.ndarray:
        """float32 [B, *input_shape] -> float32 [B, dim]."""
        ...


def check_images(images: object, input_shape: tuple[int, ...], model: str) -> np.ndarray:
    """``images`` as a C-contiguous float32 [B, *input_shape] array, or InvalidArgumentError.

    Any real floating dtype is accepted (the released projection stores float64) and cast;
    non-finite values are refused, since one NaN would poison a whole FAISS index.
    """
    from cvtstream.errors import InvalidArgumentError

    expected = "[B, " + ", ".join(map(str, input_shape)) + "]"
    if not isinstance(images, np.ndarray):
        raise InvalidArgumentError(
            f"{model} expects a numpy array {expected}, got {type(images).__name__}"
        )
    if images.ndim != len(input_shape) + 1 or tuple(images.shape[1:]) != input_shape:
        raise InvalidArgumentError(
            f"{model} expects images {expected}, got shape {list(images.shape)}"
        )
    if not np.issubdtype(images.dtype, np.floating):
        raise InvalidArgumentError(f"{model} expects floating-point images, got {images.dtype}")
    arr = np.ascontiguousarray(images, dtype=np.float32)
    if not arr.flags.writeable:  # torch.from_numpy warns on read-only memory (np.load mmaps)
        arr = arr.copy()
    if not np.isfinite(arr).all():
        raise InvalidArgumentError(f"{model} images contain NaN or infinite values")
    return arr
