"""The descriptors cvtstream embeds scans with, by name: each entry loads its model and
projection, embeds batches of scans, records its metadata and names its re-ranker.

An entry spans the model, the projection and the descriptor's own distance, so the registry sits
above models and projection and below the store and retrieval, which look entries up by the name
an index records. A descriptor is one module with a :class:`Descriptor` plus its line here.
"""

from __future__ import annotations

from cvtstream.descriptors.base import Descriptor, Embedding, Reranker
from cvtstream.descriptors.cvtnet import CVTNetDescriptor
from cvtstream.descriptors.scancontext import ScanContextDescriptor

__all__ = ["DESCRIPTORS", "Descriptor", "Embedding", "Reranker"]

DESCRIPTORS: dict[str, Descriptor] = {d.name: d for d in (
    CVTNetDescriptor(),
    ScanContextDescriptor(),
)}  # fmt: skip
