"""Projection: LiDAR points to the images the descriptors take.

- :mod:`~cvtstream.projection.config`: :class:`ProjectionConfig`, CVTNet's image settings;
- :mod:`~cvtstream.projection.presets`: the shipped presets, by name or by measured FOV;
- :mod:`~cvtstream.projection.riv_bev`: CVTNet's multi-layer range and bird's-eye views;
- :mod:`~cvtstream.projection.scan_context`: the Scan Context image.
"""

from __future__ import annotations

from cvtstream.projection.config import ProjectionConfig
from cvtstream.projection.presets import (
    PresetGuess,
    guess_log_preset,
    guess_preset,
    load_presets,
    preset,
)
from cvtstream.projection.riv_bev import CHUNK_POINTS, project, project_batch
from cvtstream.projection.scan_context import scan_context

__all__ = [
    "CHUNK_POINTS",
    "PresetGuess",
    "ProjectionConfig",
    "guess_log_preset",
    "guess_preset",
    "load_presets",
    "preset",
    "project",
    "project_batch",
    "scan_context",
]
