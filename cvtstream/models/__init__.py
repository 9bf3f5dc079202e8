"""Place-recognition models: CVTNet (as released, faster on CPU) and a Scan Context baseline.

Every model offers :class:`PlaceModel` (name, dim, input_shape, metadata, embed). Names load on
first use, so importing this package (or using Scan Context) does not import torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cvtstream.models.base import PlaceModel

_EXPORTS = {
    "load_model": "cvtstream.models.embedder",
    "CVTNetModel": "cvtstream.models.embedder",
    "CVTNet": "cvtstream.models.cvtnet",
    "NetVLADLoupe": "cvtstream.models.netvlad",
    "read_checkpoint": "cvtstream.models.checkpoints",
    "save_checkpoint": "cvtstream.models.checkpoints",
    "Checkpoint": "cvtstream.models.checkpoints",
    "export_model": "cvtstream.models.export",
    "ScanContextModel": "cvtstream.models.scancontext",
}

if TYPE_CHECKING:
    from cvtstream.models.checkpoints import Checkpoint, read_checkpoint, save_checkpoint
    from cvtstream.models.cvtnet import CVTNet
    from cvtstream.models.embedder import CVTNetModel, load_model
    from cvtstream.models.export import export_model
    from cvtstream.models.netvlad import NetVLADLoupe
    from cvtstream.models.scancontext import ScanContextModel


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cvtstream.models' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "CVTNet",
    "CVTNetModel",
    "Checkpoint",
    "NetVLADLoupe",
    "PlaceModel",
    "ScanContextModel",
    "export_model",
    "load_model",
    "read_checkpoint",
    "save_checkpoint",
]
