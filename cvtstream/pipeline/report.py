"""The report job: one or several models' matches judged and written, side by side.

What ``cvtstream report`` and a pipeline's ``report:`` stage run. One model's report goes into
``out`` (``report.json``, ``report.md``, ``report.html``); several models' each go into
``out/<model>/`` and ``out/report.md`` and ``out/report.html`` put them side by side.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, field_validator

from cvtstream.atomic import write_text_atomic
from cvtstream.choices import Backend, EvalProtocol
from cvtstream.config import Settings
from cvtstream.evaluation.html import write_html
from cvtstream.evaluation.markdown import side_by_side
from cvtstream.evaluation.report import build_report, write_report
from cvtstream.evaluation.types import Pair, Report

__all__ = ["ReportEvents", "ReportResult", "ReportStage", "report_models"]


class ReportStage(Settings):
    """Where the report goes and how matches are judged."""

    what: ClassVar[str] = "report stage"

    out: Path
    radius: float | None = Field(default=None, gt=0)
    protocol: EvalProtocol = "nclt"
    logg3d: bool = False
    rotate_queries: str | None = Field(default=None, description="yaw study: start:stop:step")
    backend: Backend = Field(default="auto", description="the yaw study's model runtime")
    logs: Path | None = Field(
        default=None, description="the yaw study: the folder that holds the logs now, if they moved"
    )

    @field_validator("rotate_queries")
    @classmethod
    def _angles(cls, text: str | None) -> str | None:
        if text is not None:
            from cvtstream.studies import parse_angles

            parse_angles(text)
        return text


@dataclass(frozen=True)
class ReportEvents:
    """Progress: ``study(model, pair)`` before each pair's yaw study."""

    study: Callable[[str, Pair], None] | None = None


@dataclass(frozen=True)
class ReportResult:
    """Each model's report, and where they were written."""

    out: Path
    reports: dict[str, Report]

    @property
    def files(self) -> list[Path]:
        return [self.out / f for f in ("report.html", "report.md", "report.json")
                if len(self.reports) == 1 or f != "report.json"]  # fmt: skip

    def summary(self) -> dict[str, Any]:
        return {"out": str(self.out), "files": [str(f) for f in self.files],
                "models": {name: rep.summary() for name, rep in self.reports.items()}}  # fmt: skip


def report_models(
    models: dict[str, tuple[Path, Path]],
    stage: ReportStage,
    events: ReportEvents | None = None,
    *,
    command: str | None = None,
) -> ReportResult:
    """Build and write the report of each model's (index folder, matches folder), with the
    yaw study when asked; ``command`` (the command line or pipeline run) goes into each
    report's provenance."""
    events = events or ReportEvents()
    reports = {}
    for name, (index_dir, matches_dir) in models.items():
        built = build_report(index_dir, matches_dir, radius=stage.radius,
                             protocol=stage.protocol, logg3d=stage.logg3d,
                             command=command)  # fmt: skip
        if stage.rotate_queries is not None:
            from cvtstream.studies import parse_angles, with_yaw_study

            told = None if events.study is None else partial(events.study, name)
            built = with_yaw_study(built, index_dir, parse_angles(stage.rotate_queries),
                                   backend=stage.backend, on_pair=told,
                                   logs=stage.logs)  # fmt: skip
        reports[name] = built
    if len(reports) == 1:
        ((name, built),) = reports.items()
        write_report(built, stage.out, name)
        return ReportResult(stage.out, reports)
    for name, built in reports.items():
        write_report(built, stage.out / name, name)
    stage.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(stage.out / "report.md", side_by_side(reports))
    write_html(reports, stage.out / "report.html")
    return ReportResult(stage.out, reports)
