"""A toy descriptor, whole in this one module: each scan's histogram of point ranges (how far
from the sensor its points lie), compared by squared L2. A test registers it with one line."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from cvtstream.descriptors import Descriptor, Embedding
from cvtstream.descriptors.base import polar_signatures
from cvtstream.descriptors.settings import DescriptorSettings


@dataclasses.dataclass(frozen=True)
class RangeOptions:
    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid"}

    bins: int = 16
    max_range: float = 80.0


class RangeModel:
    """Histograms [B, 1, 1, bins] in, the same as vectors [B, bins] out."""

    name = "ranges"

    def __init__(self, bins: int) -> None:
        self.dim = bins
        self.input_shape = (1, 1, bins)
        self.metadata = {"model": self.name, "dim": bins, "input_shape": [1, 1, bins],
                         "weights": None, "weights_sha256": None}  # fmt: skip

    def embed(self, images: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(images.reshape(len(images), self.dim), dtype=np.float32)


class RangeHistogram(Descriptor):
    name = "ranges"
    options_type = RangeOptions

    def load(self, spec: DescriptorSettings) -> Embedding:
        o = RangeOptions(**spec.options)

        def histograms(clouds: list[np.ndarray]) -> np.ndarray:
            out = np.zeros((len(clouds), 1, 1, o.bins), dtype=np.float32)
            for i, points in enumerate(clouds):
                ranges = np.hypot(points[:, 0], points[:, 1])
                counts, _ = np.histogram(ranges, bins=o.bins, range=(0.0, o.max_range))
                out[i, 0, 0] = counts / max(counts.sum(), 1)
            return out

        return Embedding(RangeModel(o.bins), histograms, polar_signatures, dataclasses.asdict(o))

    def settings_of(self, metadata: Mapping[str, Any], backend: str) -> dict[str, Any]:
        return {"descriptor": self.name, "options": metadata["projection"]}
