"""What a descriptor is to cvtstream: an entry that loads its model and projection, embeds
batches of scans, says what to record of them and, when FAISS cannot rank it, its re-ranker.

An entry (:class:`Descriptor`) is stateless; :meth:`Descriptor.load` makes the
:class:`Embedding` a worker holds. Entries import their heavy modules (torch, scipy) inside
their methods, so listing the descriptors costs nothing.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import numpy.typing as npt

from cvtstream.models.base import PlaceModel

if TYPE_CHECKING:
    from cvtstream.descriptors.settings import DescriptorSettings, RerankSettings

__all__ = [
    "SIGNATURE_ROWS",
    "SIGNATURE_STEP_M",
    "Descriptor",
    "Embedding",
    "Reranker",
    "polar_signatures",
    "quantize",
]

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]
I64 = npt.NDArray[np.int64]
Tables = Mapping[str, np.ndarray]

SIGNATURE_ROWS = 8
SIGNATURE_STEP_M = 0.05
POLAR_COLUMNS = 360


def quantize(heights: np.ndarray) -> U8:
    """Heights above the ground to uint8 steps of 5 cm (0 to 12.75 m)."""
    steps: U8 = np.clip(np.round(heights / SIGNATURE_STEP_M), 0, 255).astype(np.uint8)
    return steps


def polar_signatures(clouds: list[np.ndarray], _: np.ndarray) -> U8:
    """Yaw signatures from the points: a max-height grid of ``SIGNATURE_ROWS`` range bins by
    one-degree azimuth bins counter-clockwise from +x (``POLAR_COLUMNS`` columns)."""
    from cvtstream.projection import scan_context

    grids = [scan_context(p, rings=SIGNATURE_ROWS, sectors=POLAR_COLUMNS) for p in clouds]
    return quantize(np.stack(grids).reshape(len(clouds), -1))


@dataclass
class Embedding:
    """A loaded descriptor: its model and the projection that feeds it (made once per worker),
    and the yaw signature kept beside each descriptor, a polar max-height grid of
    ``SIGNATURE_ROWS`` range bins by ``signature_columns`` azimuth bins counter-clockwise from
    ``columns_start_deg``, to estimate relative yaw between matched scans (see
    :func:`cvtstream.retrieval.estimate_yaw`)."""

    model: PlaceModel
    #: clouds [N, 3+] -> the model's images [B, *input_shape]
    images: Callable[[list[np.ndarray]], np.ndarray]
    #: (clouds, their images) -> flat uint8 signatures [B, SIGNATURE_ROWS * signature_columns]
    signatures: Callable[[list[np.ndarray], np.ndarray], np.ndarray]
    #: how scans became images, recorded with the descriptors (equal for rows to share a table)
    projection: dict[str, Any]
    signature_columns: int = POLAR_COLUMNS
    columns_start_deg: float = 0.0

    def embed(self, clouds: list[np.ndarray]) -> F32:
        """Descriptors [B, dim] of a batch of clouds."""
        out: F32 = self.model.embed(self.images(clouds))
        return out

    def embed_with_signatures(self, clouds: list[np.ndarray]) -> tuple[F32, U8]:
        """Descriptors [B, dim] and flat yaw signatures [B, rows * columns] of a batch."""
        images = self.images(clouds)
        return self.model.embed(images), self.signatures(clouds, images)

    def yaw_signature(self) -> dict[str, Any]:
        """The signatures' layout, as the descriptor table's metadata records it."""
        return {
            "rows": SIGNATURE_ROWS,
            "columns": self.signature_columns,
            "step_m": SIGNATURE_STEP_M,
            "columns_start_deg": self.columns_start_deg,
        }


class Reranker(Protocol):
    """A descriptor's first-stage key and its own distance, for a method FAISS cannot rank."""

    def keys(self, descriptors: F32) -> F32:
        """[N, key_dim] float32: what FAISS searches."""
        ...

    def tables(self, descriptors: F32) -> dict[str, np.ndarray]:
        """Per-row arrays [N, ...] by name: what rescoring reads of a candidate, made once per
        scan and kept in the search index."""
        ...

    def layout(self) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
        """Each table's dtype and per-row shape (the search index's files)."""
        ...

    def prepare(self, queries: F32) -> Any:
        """What rescoring needs of the queries [Q, D], made once for all their searches."""
        ...

    def rescore(self, queries: Any, rows: slice, tables: Tables, ids: I64) -> tuple[F32, F32]:
        """Distance and relative yaw in degrees of the ``rows`` of the prepared ``queries`` to
        their candidates ``ids`` [Q, M] (rows of ``tables``): ([Q, M], [Q, M])."""
        ...


class Descriptor(abc.ABC):
    """One kind of descriptor, as the registry holds it. A subclass sets ``name`` (the model
    name its descriptors record) and writes :meth:`load`; the other methods default to a
    descriptor compared by squared L2 that takes no settings of its own."""

    name: ClassVar[str]
    #: Its own settings: a dataclass that the index settings' ``options`` fill (validated
    #: there, unknown keys refused); None when it takes none.
    options_type: ClassVar[type[Any] | None] = None

    def check(self, spec: DescriptorSettings) -> None:
        """Refuse, before any work, settings it cannot embed with."""
        return None

    @abc.abstractmethod
    def load(self, spec: DescriptorSettings) -> Embedding:
        """Its model and projection, ready to embed (once per worker)."""

    def settings_of(self, metadata: Mapping[str, Any], backend: str) -> dict[str, Any]:
        """The settings that embed new scans as an index's rows were embedded, from one of its
        parts' metadata (``backend``: where to run a model, which the index does not record)."""
        return {"descriptor": self.name}

    def reranker(self, retrieval: Mapping[str, Any], settings: RerankSettings) -> Reranker | None:
        """Its re-ranker for the retrieval spec its model's metadata records, or None when
        FAISS's squared L2 on the descriptors is final."""
        return None
