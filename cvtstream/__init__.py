"""cvtstream: LiDAR place recognition (CVTNet) over MCAP fleet logs, streaming.

The public API is re-exported here; modules load on first use so that importing the package
(and the CLI's ``--help``) stays fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS = {
    "Index": "cvtstream.api",
    "read_scans": "cvtstream.sources.scans",
    "Scan": "cvtstream.sources.scans",
    "ScanReader": "cvtstream.sources.scans",
    "inspect_log": "cvtstream.sources.inspection",
    "McapLog": "cvtstream.sources.mcap_log",
    "read_pose_file": "cvtstream.sources.pose_files",
    "ProjectionConfig": "cvtstream.projection",
    "preset": "cvtstream.projection",
    "project": "cvtstream.projection",
    "project_batch": "cvtstream.projection",
    "scan_context": "cvtstream.projection",
    "load_model": "cvtstream.models.embedder",
    "ScanContextModel": "cvtstream.models.scancontext",
    "CvtstreamError": "cvtstream.errors",
    "SourceError": "cvtstream.errors",
    "ConfigError": "cvtstream.errors",
}

if TYPE_CHECKING:
    from cvtstream.api import Index
    from cvtstream.errors import ConfigError, CvtstreamError, SourceError
    from cvtstream.models.embedder import load_model
    from cvtstream.models.scancontext import ScanContextModel
    from cvtstream.projection import ProjectionConfig, preset, project, project_batch, scan_context
    from cvtstream.sources.inspection import inspect_log
    from cvtstream.sources.mcap_log import McapLog
    from cvtstream.sources.pose_files import read_pose_file
    from cvtstream.sources.scans import Scan, ScanReader, read_scans


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cvtstream' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "ConfigError",
    "CvtstreamError",
    "Index",
    "McapLog",
    "ProjectionConfig",
    "Scan",
    "ScanContextModel",
    "ScanReader",
    "SourceError",
    "inspect_log",
    "load_model",
    "preset",
    "project",
    "project_batch",
    "read_pose_file",
    "read_scans",
    "scan_context",
]
