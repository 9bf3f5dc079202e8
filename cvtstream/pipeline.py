"""Whole jobs: index logs into a descriptor table (resumably), and pipelines declared in YAML.

``index_logs`` is what ``cvtstream index`` runs: plan units, skip what the manifest says is
done, run the rest on an engine, write each unit's part file and then its manifest entry.
``run_pipeline`` runs a ``pipelines/*.yaml`` job: an optional simulated fleet, then one index
per model (``OUT/<model name>/``), so CVTNet and Scan Context can be indexed side by side.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar, Literal

import pyarrow as pa
import yaml
from pydantic import Field, field_validator, model_validator

from cvtstream.config import Settings, load_yaml
from cvtstream.errors import ConfigError
from cvtstream.indexing.plan import DEFAULT_SPLIT_BYTES, Unit, plan_units
from cvtstream.indexing.worker import DescriptorJob, IndexSpec, UnitOutput
from cvtstream.sources.discovery import is_glob
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import PartWriter
from cvtstream.synth.fleet import FleetConfig
from cvtstream.training.trainer import TrainConfig

__all__ = [
    "EngineSettings",
    "IndexEvents",
    "IndexResult",
    "PipelineConfig",
    "index_logs",
    "load_pipeline",
    "run_pipeline",
]

ROW_GROUP = 4096


class EngineSettings(Settings):
    """Where the work runs."""

    what: ClassVar[str] = "engine settings"

    kind: Literal["local", "ray"] = "local"
    workers: int | None = Field(default=None, ge=1, le=1024, description="default: local 1")
    address: str | None = Field(default=None, description="ray: an existing cluster")
    num_cpus: int | None = Field(default=None, ge=1, description="ray: a local cluster's CPUs")


@dataclass
class IndexEvents:
    """What a caller (the CLI's progress bar) hears of a run; every hook is optional."""

    planned: Callable[[int, int, int], None] | None = None  # units to do, done, scans to do
    advance: Callable[[int], None] | None = None  # scans embedded
    unit_done: Callable[[Unit, dict[str, Any]], None] | None = None


@dataclass
class LogSummary:
    log: str
    session: str
    scans: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    without_pose: int = 0
    damage: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # messages skipped, the first few


@dataclass
class IndexResult:
    """What a run did and what it found; ``exit_code`` is 0 only when every input indexed."""

    out: Path
    units: int = 0
    already_done: int = 0
    indexed: int = 0
    rows_written: int = 0
    seconds: float = 0.0
    failed: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)
    logs: dict[str, LogSummary] = field(default_factory=dict)

    @property
    def damaged(self) -> list[str]:
        return [f"{s.log}: {d}" for s in self.logs.values() for d in s.damage]

    @property
    def scans(self) -> int:
        return sum(s.scans for s in self.logs.values())

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.damaged else 0


def _threads(spec: IndexSpec, engine: EngineSettings) -> IndexSpec:
    if spec.threads is not None or engine.kind != "local":
        return spec
    workers = engine.workers or 1
    return spec.model_copy(update={"threads": max(1, (os.cpu_count() or 1) // workers)})


def _is_done(index: IndexDir, unit: Unit) -> bool:
    entry = index.done(unit.id)
    if entry is None or entry.get("unit", {}).get("fingerprint") != unit.fingerprint:
        return False
    part = entry.get("part")
    return part is None or (index.root / part).exists()


def _reconcile(index: IndexDir, units: list[Unit]) -> None:
    """Drop parts of logs that changed, or were cut into other units, since they were indexed:
    otherwise their old rows would sit beside the new ones."""
    planned: dict[str, dict[str, str]] = {}
    for unit in units:
        planned.setdefault(unit.log, {})[unit.id] = unit.fingerprint
    for entry in index.entries():
        meta = entry.get("unit", {})
        ids = planned.get(meta.get("log"))
        if ids is None or ids.get(meta.get("id")) == meta.get("fingerprint"):
            continue
        if entry.get("part"):
            (index.root / entry["part"]).unlink(missing_ok=True)  # the part first, then entry
        (index.manifest / f"{meta.get('id')}.json").unlink(missing_ok=True)


def _check_session(name: str) -> None:
    if not name or "/" in name or "\\" in name or name.startswith(".") or "\0" in name:
        raise ConfigError(f"session name {name!r} cannot name a partition folder")


def index_logs(
    sources: Iterable[str | Path],
    out: str | Path,
    spec: IndexSpec | None = None,
    *,
    topic: str | None = None,
    session: str | None = None,
    engine: EngineSettings | None = None,
    split_bytes: int = DEFAULT_SPLIT_BYTES,
    events: IndexEvents | None = None,
) -> IndexResult:
    """Index every point cloud of ``sources`` into the descriptor table at ``out``.

    Re-runs skip what is done (same unit, same input fingerprint); a run killed at any moment
    and run again ends with exactly the rows of a clean run. Logs that cannot be read, or are
    damaged, are listed in the result and the rest is indexed.
    """
    clock = time.perf_counter()
    engine = engine or EngineSettings()
    spec = _threads(spec or IndexSpec(), engine)
    events = events or IndexEvents()
    if session is not None:
        _check_session(session)
    plan = plan_units(sources, topic=topic, session=session, split_bytes=split_bytes)
    for unit in plan.units:
        _check_session(unit.session)
    result = IndexResult(out=Path(out), failed=list(plan.failed), empty=list(plan.empty))
    result.units = len(plan.units)
    with IndexDir(out) as index:
        job = DescriptorJob.load(spec)  # the identity needs the model (weights hash, ...)
        index.claim(job.identity())
        _reconcile(index, plan.units)
        todo = [u for u in plan.units if not _is_done(index, u)]
        result.already_done = len(plan.units) - len(todo)
        metadata = job.metadata()
        schema = job.schema
        in_process = engine.kind == "local" and (engine.workers or 1) == 1
        local_job = job if in_process else None  # workers load their own; free this one
        del job
        if events.planned is not None:
            events.planned(len(todo), result.already_done, sum(u.expected_scans or 0 for u in todo))

        def write(output: UnitOutput) -> None:
            unit = output.unit
            part = None
            if output.table.num_rows:
                path = index.part_path(unit.session, unit.id)
                with PartWriter(path, schema, {**metadata, "unit": unit.as_dict()}) as writer:
                    for batch in output.table.to_batches(max_chunksize=ROW_GROUP):
                        writer.write(pa.Table.from_batches([batch]))
                part = str(path.relative_to(index.root))
            entry = {
                "unit": unit.as_dict(),
                "rows": output.table.num_rows,
                "part": part,
                "report": output.report,
                "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            }
            index.finish(unit.id, entry)
            result.indexed += 1
            result.rows_written += output.table.num_rows
            if events.unit_done is not None:
                events.unit_done(unit, entry)

        def fail(unit: Unit, reason: str) -> None:
            result.failed.append(reason)

        if engine.kind == "ray":
            from cvtstream.engine.ray import run_ray

            run_ray(
                todo,
                spec,
                workers=engine.workers,
                on_output=write,
                on_failure=fail,
                progress=events.advance,
                address=engine.address,
                num_cpus=engine.num_cpus,
            )
        else:
            from cvtstream.engine.local import run_local

            run_local(
                todo,
                spec,
                workers=engine.workers or 1,
                on_output=write,
                on_failure=fail,
                progress=events.advance,
                job=local_job,
            )
        planned = {u.id for u in plan.units}
        for entry in index.entries():
            meta = entry.get("unit", {})
            if meta.get("id") not in planned:
                continue
            summary = result.logs.setdefault(
                meta["log"], LogSummary(log=meta["log"], session=meta["session"])
            )
            report = entry.get("report", {})
            summary.scans += int(entry.get("rows", 0))
            summary.skipped.update(report.get("skipped", {}))
            summary.without_pose += sum(report.get("without_pose", {}).values())
            summary.damage.extend(d for d in report.get("damage", []) if d not in summary.damage)
            summary.problems.extend(report.get("problems", []))
            if report.get("error"):
                result.failed.append(f"{meta['log']}: {report['error']}")
    result.seconds = time.perf_counter() - clock
    return result


# ------------------------------------------------------------------------------ pipelines


class SynthStage(FleetConfig):
    """A simulated fleet to write first (skipped when its logs are already there)."""

    what: ClassVar[str] = "synth stage"

    out: Path


class IndexStage(Settings):
    """Which logs, how to name their sessions, which models, where, on what engine."""

    what: ClassVar[str] = "index stage"

    sources: list[str] = Field(min_length=1)
    out: Path
    session: str | None = None
    topic: str | None = None
    split_mb: int = Field(default=DEFAULT_SPLIT_BYTES // 2**20, ge=1)
    engine: EngineSettings = EngineSettings()
    models: dict[str, IndexSpec] = Field(default_factory=lambda: {"cvtnet": IndexSpec()})

    @field_validator("models")
    @classmethod
    def _names(cls, models: dict[str, IndexSpec]) -> dict[str, IndexSpec]:
        for name in models:
            _check_session(name)  # a folder name, same rules
        if not models:
            raise ValueError("at least one model")
        return models


class MatchStage(Settings):
    """Which sessions to match against which, per model (``out/<model>/matches/``)."""

    what: ClassVar[str] = "match stage"

    out: Path
    db: list[str] = Field(min_length=1)
    queries: list[str] = Field(min_length=1)
    top_k: int = Field(default=25, ge=1, le=1000)
    method: Literal["auto", "exact", "ivf", "hnsw"] = "auto"
    radius: float = Field(default=15.0, gt=0)


class ReportStage(Settings):
    """Where the reports go: ``out/<model>/report.{json,md}`` and ``out/report.md`` side by side."""

    what: ClassVar[str] = "report stage"

    out: Path
    radius: float | None = Field(default=None, gt=0)
    protocol: Literal["nclt", "oxford", "kitti"] = "nclt"


class TrainStage(TrainConfig):
    """Train CVTNet first (skipped when its checkpoint has all its epochs) and index with it."""

    what: ClassVar[str] = "train stage"

    for_models: list[str] = Field(default_factory=lambda: ["cvtnet"], min_length=1)


class PipelineConfig(Settings):
    """A whole job, as ``pipelines/*.yaml`` declare it."""

    what: ClassVar[str] = "pipeline"

    synth: SynthStage | None = None
    train: TrainStage | None = None
    index: IndexStage
    match: MatchStage | None = None
    report: ReportStage | None = None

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


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Parse and validate a pipeline file; every problem is a ConfigError naming the file."""
    file = Path(path)
    try:
        data = load_yaml(file.read_text("utf-8"))
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{file}: not valid YAML: {exc}".replace("\n", " ")) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: a pipeline is a mapping with an 'index' section")
    try:
        return PipelineConfig(**data)
    except ConfigError as exc:
        raise ConfigError(f"{file}: {exc}") from exc


def run_pipeline(
    config: PipelineConfig,
    *,
    events: Callable[[str], IndexEvents] | None = None,
    on_synth: Callable[[SynthStage], None] | None = None,
    on_train: Callable[[TrainStage], None] | None = None,
    train_hooks: dict[str, Any] | None = None,
) -> dict[str, IndexResult]:
    """Run the stages in order; ``events(model name)`` gives each index its progress hooks."""
    if config.synth is not None:
        stage = config.synth
        have = sorted(stage.out.glob("*.mcap")) if stage.out.is_dir() else []
        if len(have) < stage.sessions:
            if on_synth is not None:
                on_synth(stage)
            from cvtstream.synth.fleet import write_fleet

            fleet = FleetConfig(**stage.model_dump(exclude={"out"}))
            write_fleet(stage.out, fleet)
    stage_i = config.index
    models = dict(stage_i.models)
    if config.train is not None:
        from cvtstream.training.trainer import train

        stage_t = config.train
        unknown = [m for m in stage_t.for_models if m not in models]
        if unknown:
            raise ConfigError(f"train.for_models names no index model: {', '.join(unknown)}")
        if on_train is not None:
            on_train(stage_t)
        train(TrainConfig(**stage_t.model_dump(exclude={"for_models"})), **(train_hooks or {}))
        for name in stage_t.for_models:
            models[name] = models[name].model_copy(update={"weights": stage_t.out})
    results = {}
    for name, spec in models.items():
        results[name] = index_logs(
            stage_i.sources,
            stage_i.out / name,
            spec,
            topic=stage_i.topic,
            session=stage_i.session,
            engine=stage_i.engine,
            split_bytes=stage_i.split_mb * 2**20,
            events=events(name) if events is not None else None,
        )
    if config.match is not None:
        _match_and_report(config, list(models))
    return results


def _match_and_report(config: PipelineConfig, models: list[str]) -> None:
    """Match (and report) with every model's index, then one report of all models side by side."""
    from cvtstream.evaluation.report import build_report, side_by_side, write_report
    from cvtstream.retrieval import search, write_matches

    match = config.match
    assert match is not None
    reports = {}
    for name in models:
        index_dir = config.index.out / name
        found = search(
            index_dir, queries=match.queries, db=match.db, k=match.top_k, method=match.method,
            radius_m=match.radius,
        )  # fmt: skip
        write_matches(match.out / name, found, {"index": {"path": str(index_dir)}})
        if config.report is not None:
            rep = config.report
            reports[name] = build_report(
                index_dir, match.out / name, radius=rep.radius, protocol=rep.protocol
            )
            write_report(reports[name], rep.out / name, name)
    if config.report is not None:
        from cvtstream.atomic import write_text_atomic
        from cvtstream.evaluation.html import write_html

        config.report.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(config.report.out / "report.md", side_by_side(reports))
        write_html(reports, config.report.out / "report.html")
