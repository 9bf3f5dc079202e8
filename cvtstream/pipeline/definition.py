"""Pipelines declared in YAML (``pipelines/*.yaml``): a whole job's stages, validated first.

``run_pipeline`` runs them in order: an optional simulated fleet, optional training, one index
per model (``OUT/<model name>/``, so CVTNet and Scan Context are indexed side by side), then
matches per model and one report of the models side by side. Every stage is the same
function and the same typed settings the command line uses.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from pydantic import Field, field_validator, model_validator

from cvtstream.config import Settings, load_yaml_file
from cvtstream.errors import ConfigError
from cvtstream.evaluation.types import Report
from cvtstream.indexing.plan import DEFAULT_SPLIT_BYTES
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline.index import (
    EngineSettings,
    IndexEvents,
    IndexResult,
    check_session,
    index_logs,
)
from cvtstream.pipeline.match import MatchResult, MatchStage, match_index
from cvtstream.pipeline.report import ReportStage, report_models
from cvtstream.pipeline.synth import SynthStage, run_synth
from cvtstream.pipeline.train import TrainEvents, TrainStage, run_train
from cvtstream.sources.discovery import is_glob

__all__ = ["PipelineConfig", "PipelineEvents", "PipelineResult", "load_pipeline", "run_pipeline"]


class IndexStage(Settings):
    """Which logs, how to name their sessions, which models, where, on what engine."""

    what: ClassVar[str] = "index stage"

    sources: list[str] = Field(min_length=1)
    out: Path
    session: str | None = None
    topic: str | None = None
    start_ns: int | None = Field(default=None, description="log time, inclusive")
    end_ns: int | None = Field(default=None, description="log time, exclusive")
    split_mb: int = Field(default=DEFAULT_SPLIT_BYTES // 2**20, ge=1)
    engine: EngineSettings = EngineSettings()
    models: dict[str, IndexSpec] = Field(default_factory=lambda: {"cvtnet": IndexSpec()})

    @field_validator("models")
    @classmethod
    def _names(cls, models: dict[str, IndexSpec]) -> dict[str, IndexSpec]:
        for name in models:
            check_session(name)  # a folder name, same rules
        if not models:
            raise ValueError("at least one model")
        return models


class PipelineConfig(Settings):
    """A whole job, as ``pipelines/*.yaml`` declare it."""

    what: ClassVar[str] = "pipeline"

    synth: SynthStage | None = None
    train: TrainStage | None = None
    index: IndexStage
    match: MatchStage | None = None
    report: ReportStage | None = None

    @model_validator(mode="after")
    def _report_needs_matches(self) -> PipelineConfig:
        if self.report is not None and self.match is None:
            raise ValueError("report: a report judges matches; add a match stage")
        return self

    @model_validator(mode="after")
    def _inputs_exist(self) -> PipelineConfig:
        """Inputs are there before anything runs, unless the synth stage makes them."""
        made = self.synth.out if self.synth is not None else None
        inputs = [("index.sources", Path(s)) for s in self.index.sources if not is_glob(s)]
        if self.train is not None:
            inputs += [("train.sessions", p) for p in self.train.sessions]
            inputs += [("train.val", p) for p in self.train.val]
            if self.train.weights is not None:
                inputs.append(("train.weights", self.train.weights))
        for where, path in inputs:
            if made is not None and (path == made or made in path.parents):
                continue
            if not path.exists():
                raise ValueError(f"{where}: {path} does not exist")
        return self

    @model_validator(mode="after")
    def _models_have_weights(self) -> PipelineConfig:
        """Refused before the synth and train stages run: a CVTNet model the train stage does
        not train needs its weights (or ``weights: random``)."""
        trained = set(self.train.for_models) if self.train is not None else set()
        for name, spec in self.index.models.items():
            if name not in trained:
                try:
                    spec.check_weights()
                except ConfigError as exc:
                    raise ValueError(f"index.models.{name}: {exc}") from exc
        return self


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Parse and validate a pipeline file; every problem is a ConfigError naming the file."""
    file = Path(path)
    data = load_yaml_file(file)
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: a pipeline is a mapping with an 'index' section")
    try:
        return PipelineConfig(**data)
    except ConfigError as exc:
        raise ConfigError(f"{file}: {exc}") from exc


@dataclass
class PipelineResult:
    """What each stage did, by model."""

    index: dict[str, IndexResult] = field(default_factory=dict)
    matches: dict[str, MatchResult] = field(default_factory=dict)
    reports: dict[str, Report] = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineEvents:
    """Progress: ``synth(stage)``, ``train(stage)`` and ``match(model)`` as those stages start;
    ``index(model)`` gives each index its own events and ``training`` the train stage's."""

    synth: Callable[[SynthStage], None] | None = None
    train: Callable[[TrainStage], None] | None = None
    index: Callable[[str], IndexEvents] | None = None
    match: Callable[[str], None] | None = None
    training: TrainEvents | None = None


def run_pipeline(
    config: PipelineConfig,
    events: PipelineEvents | None = None,
    *,
    command: str | None = None,
) -> PipelineResult:
    """Run the stages in order; ``command`` (what ran the pipeline) goes into the reports'
    provenance."""
    events = events or PipelineEvents()
    if config.synth is not None and not config.synth.written():
        if events.synth is not None:
            events.synth(config.synth)
        run_synth(config.synth)
    stage_i = config.index
    models = dict(stage_i.models)
    if config.train is not None:
        stage_t = config.train
        unknown = [m for m in stage_t.for_models if m not in models]
        if unknown:
            raise ConfigError(f"train.for_models names no index model: {', '.join(unknown)}")
        if events.train is not None:
            events.train(stage_t)
        run_train(stage_t, events.training)
        for name in stage_t.for_models:  # validated anew: the checkpoint gives the preset
            given = models[name].model_dump(exclude_unset=True)
            models[name] = IndexSpec(**{**given, "weights": stage_t.out})
    results = PipelineResult()
    for name, spec in models.items():
        results.index[name] = index_logs(
            stage_i.sources,
            stage_i.out / name,
            spec,
            topic=stage_i.topic,
            session=stage_i.session,
            engine=stage_i.engine,
            split_bytes=stage_i.split_mb * 2**20,
            start_ns=stage_i.start_ns,
            end_ns=stage_i.end_ns,
            events=events.index(name) if events.index is not None else None,
        )
    if config.match is None:
        return results
    for name in models:
        if events.match is not None:
            events.match(name)
        matching = config.match.model_copy(update={"out": config.match.out / name})
        results.matches[name] = match_index(stage_i.out / name, matching)
    if config.report is not None:
        pairs = {name: (stage_i.out / name, config.match.out / name) for name in models}
        results.reports = report_models(pairs, config.report, command=command).reports
    return results
