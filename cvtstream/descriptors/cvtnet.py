"""CVTNet: a network over the multi-layer range and bird's-eye images of a projection preset,
compared by squared L2; its yaw signature is its own bird's-eye view."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from cvtstream.descriptors.base import SIGNATURE_ROWS, Descriptor, Embedding, quantize
from cvtstream.errors import ConfigError

if TYPE_CHECKING:
    from cvtstream.descriptors.settings import DescriptorSettings

__all__ = ["NO_WEIGHTS", "CVTNetDescriptor"]

NO_WEIGHTS: Final = (
    "CVTNet needs weights: train them (cvtstream train LOGS --out model.pth.tar), keep a file "
    "under a name (cvtstream weights add NAME FILE), or pass --weights random (weights: random) "
    "for an untrained baseline"
)


class CVTNetDescriptor(Descriptor):
    name = "cvtnet"

    def check(self, spec: DescriptorSettings) -> None:
        """A random network's descriptors mean nothing, so it runs only when asked for
        (``weights: random``), never because weights were left out."""
        if spec.weights is None:
            raise ConfigError(NO_WEIGHTS)

    def load(self, spec: DescriptorSettings) -> Embedding:
        from cvtstream.models.embedder import load_model  # torch: only to embed
        from cvtstream.projection import project_batch

        self.check(spec)
        config = spec.projection()
        model = load_model(
            spec.checkpoint, precision=spec.precision, threads=spec.threads, bev_head=spec.bev_head,
            backend=spec.backend,
        )  # fmt: skip
        if model.input_shape != config.shape:
            raise ConfigError(
                f"preset {spec.preset!r} makes {config.shape} images; the model takes "
                f"{model.input_shape}"
            )

        def riv_bev(clouds: list[np.ndarray]) -> np.ndarray:
            return project_batch(clouds, config)

        def from_bev(_: list[np.ndarray], images: np.ndarray) -> np.ndarray:
            # The bird's-eye view is a max-height grid already (rows: range, columns:
            # azimuth clockwise); pool its rows, turn its columns counter-clockwise.
            first = config.riv_channels
            bev = images[:, first] if config.include_all_layers else images[:, first:].max(1)
            rows = bev.shape[1] // SIGNATURE_ROWS * SIGNATURE_ROWS
            pooled = bev[:, :rows].reshape(len(bev), SIGNATURE_ROWS, -1, bev.shape[2]).max(2)
            return quantize(pooled[:, :, ::-1]).reshape(len(bev), -1)

        return Embedding(
            model, riv_bev, from_bev, {"preset": spec.preset, **config.model_dump()},
            signature_columns=config.width, columns_start_deg=-180.0,
        )  # fmt: skip

    def settings_of(self, metadata: Mapping[str, Any], backend: str) -> dict[str, Any]:
        """Its own preset, even one forced over the weights', and random if it was made so."""
        from cvtstream.models.registry import RANDOM_WEIGHTS

        descriptor = metadata["descriptor"]
        weights = descriptor.get("weights")
        return {
            "descriptor": self.name,
            "weights": Path(weights) if weights else RANDOM_WEIGHTS,
            "preset": metadata["projection"]["preset"],
            "force_preset": True,
            "precision": descriptor.get("precision_requested", "auto"),
            "bev_head": descriptor.get("bev_head"),
            "backend": backend,
        }
