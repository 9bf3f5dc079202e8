"""Scan Context (Kim & Kim, IROS 2018) as published: its polar max-height image kept whole,
found by its ring key and re-scored by its column-shift distance, whose best shift is the
relative yaw (the method itself: :mod:`cvtstream.models.scancontext`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, ClassVar

import numpy as np
from annotated_types import Ge, Gt

from cvtstream.descriptors.base import (
    F32,
    I64,
    Descriptor,
    Embedding,
    Reranker,
    Tables,
    polar_signatures,
)

if TYPE_CHECKING:
    from cvtstream.descriptors.settings import DescriptorSettings, RerankSettings
    from cvtstream.models.scancontext import QueryForms

__all__ = ["ScanContextDescriptor", "ScanContextOptions", "ScanContextReranker"]


@dataclasses.dataclass(frozen=True)
class ScanContextOptions:
    """The image: ``rings`` x ``sectors`` polar bins out to ``max_range`` metres, each holding
    its highest point raised by ``z_offset`` (the sensor's height, so the ground is about 0).
    The defaults are the release's."""

    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid", "allow_inf_nan": False}

    rings: Annotated[int, Ge(1)] = 20
    sectors: Annotated[int, Ge(1)] = 60
    max_range: Annotated[float, Gt(0)] = 80.0
    z_offset: float = 2.0


class ScanContextDescriptor(Descriptor):
    name = "scancontext"
    options_type = ScanContextOptions

    def load(self, spec: DescriptorSettings) -> Embedding:
        from cvtstream.models.scancontext import ScanContextModel
        from cvtstream.projection import scan_context

        o = ScanContextOptions(**spec.options)

        def contexts(clouds: list[np.ndarray]) -> np.ndarray:
            return np.stack([
                scan_context(p, rings=o.rings, sectors=o.sectors, max_range=o.max_range,
                             z_offset=o.z_offset)
                for p in clouds
            ])  # fmt: skip

        model = ScanContextModel(o.rings, o.sectors)
        return Embedding(model, contexts, polar_signatures, {"scan_context": dataclasses.asdict(o)})

    def settings_of(self, metadata: Mapping[str, Any], backend: str) -> dict[str, Any]:
        return {"descriptor": self.name, "options": metadata["projection"]["scan_context"]}

    def reranker(self, retrieval: Mapping[str, Any], settings: RerankSettings) -> Reranker:
        return ScanContextReranker(retrieval, settings)


class ScanContextReranker:
    """Ring-key candidates, column-shift distance."""

    def __init__(self, spec: Mapping[str, Any], settings: RerankSettings) -> None:
        self.sectors = int(spec.get("sectors", ScanContextOptions.sectors))
        self.rings = int(spec.get("rings", ScanContextOptions.rings))
        self.settings = settings

    def keys(self, descriptors: F32) -> F32:
        from cvtstream.models.scancontext import ring_key

        return np.ascontiguousarray(ring_key(descriptors, self.sectors))

    def tables(self, descriptors: F32) -> dict[str, np.ndarray]:
        from cvtstream.models.scancontext import Spectra

        return Spectra.of(descriptors, self.sectors).tables()

    def layout(self) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
        empty = self.tables(np.zeros((0, self.rings * self.sectors), dtype=np.float32))
        return {name: (a.dtype, a.shape[1:]) for name, a in empty.items()}

    def prepare(self, queries: F32) -> QueryForms:
        from cvtstream.models.scancontext import QueryForms, Spectra

        return QueryForms.of(Spectra.of(queries, self.sectors), self.sectors)

    def rescore(
        self, queries: QueryForms, rows: slice, tables: Tables, ids: I64
    ) -> tuple[F32, F32]:
        from cvtstream.models.scancontext import Spectra, shift_distance, shift_to_yaw

        s = self.settings
        candidates = Spectra(tables["columns"], tables["filled"], tables["sector_key"])
        distance, shift = shift_distance(
            queries.take(rows), candidates, ids, sectors=self.sectors,
            shifts=s.shift_search, search_ratio=s.search_ratio,
        )  # fmt: skip
        return distance, shift_to_yaw(shift, self.sectors)
