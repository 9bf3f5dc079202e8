"""Whole jobs, each one function with typed settings, used alike by the command line and by
pipelines declared in YAML: index logs (:mod:`.index`), match sessions (:mod:`.match`),
report (:mod:`.report`), and the YAML pipelines that chain them (:mod:`.definition`).

The names are loaded on first use, each from its own module: ``match`` and ``report`` do not
pay for the indexing workers, the trainer and torch that a pipeline definition needs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cvtstream.pipeline.definition import (
        PipelineConfig,
        PipelineEvents,
        PipelineResult,
        load_pipeline,
        run_pipeline,
    )
    from cvtstream.pipeline.index import (
        EngineSettings,
        IndexEvents,
        IndexResult,
        index_logs,
    )
    from cvtstream.pipeline.match import MatchEvents, MatchResult, MatchStage, match_index
    from cvtstream.pipeline.report import ReportEvents, ReportResult, ReportStage, report_models

_HOMES = {
    "definition": (
        "PipelineConfig",
        "PipelineEvents",
        "PipelineResult",
        "load_pipeline",
        "run_pipeline",
    ),
    "index": ("EngineSettings", "IndexEvents", "IndexResult", "index_logs"),
    "match": ("MatchEvents", "MatchResult", "MatchStage", "match_index"),
    "report": ("ReportEvents", "ReportResult", "ReportStage", "report_models"),
}
_WHERE = {name: module for module, names in _HOMES.items() for name in names}

__all__ = [
    "EngineSettings",
    "IndexEvents",
    "IndexResult",
    "MatchEvents",
    "MatchResult",
    "MatchStage",
    "PipelineConfig",
    "PipelineEvents",
    "PipelineResult",
    "ReportEvents",
    "ReportResult",
    "ReportStage",
    "index_logs",
    "load_pipeline",
    "match_index",
    "report_models",
    "run_pipeline",
]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value
