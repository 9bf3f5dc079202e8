"""Whole jobs, each one function with typed settings, used alike by the command line and by
pipelines declared in YAML: index logs (:mod:`.index`), match sessions (:mod:`.match`),
report (:mod:`.report`), and the YAML pipelines that chain them (:mod:`.definition`)."""

from cvtstream.pipeline.definition import (
    PipelineConfig,
    PipelineResult,
    load_pipeline,
    run_pipeline,
)
from cvtstream.pipeline.index import (
    EngineSettings,
    IndexEvents,
    IndexResult,
    LogSummary,
    index_logs,
)
from cvtstream.pipeline.match import MatchResult, MatchStage, match_index
from cvtstream.pipeline.report import ReportStage, report_models

__all__ = [
    "EngineSettings",
    "IndexEvents",
    "IndexResult",
    "LogSummary",
    "MatchResult",
    "MatchStage",
    "PipelineConfig",
    "PipelineResult",
    "ReportStage",
    "index_logs",
    "load_pipeline",
    "match_index",
    "report_models",
    "run_pipeline",
]
