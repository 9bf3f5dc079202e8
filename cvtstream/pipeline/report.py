"""The report job: one or several models' matches judged and written, side by side.

What ``cvtstream report`` and a pipeline's ``report:`` stage run. One model's report goes into
``out`` (``report.json``, ``report.md``, ``report.html``); several models' each go into
``out/<model>/`` and ``out/report.md`` and ``out/report.html`` put them side by side.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import ClassVar

from pydantic import Field, field_validator

from cvtstream.atomic import write_text_atomic
from cvtstream.choices import Backend, EvalProtocol
from cvtstream.config import Settings
from cvtstream.evaluation.html import write_html
from cvtstream.evaluation.markdown import side_by_side
from cvtstream.evaluation.report import build_report, write_report
from cvtstream.evaluation.types import Pair, Report

__all__ = ["ReportStage", "report_models"]


class ReportStage(Settings):
    """Where the report goes and how matches are judged."""

    what: ClassVar[str] = "report stage"

    out: Path
    radius: float | None = Field(default=None, gt=0)
    protocol: EvalProtocol = "nclt"
    logg3d: bool = False
    rotate_queries: str | None = Field(default=None, description="yaw study: start:stop:step")
    backend: Backend = Field(default="auto", description="the yaw study's model runtime")

    @field_validator("rotate_queries")
    @classmethod
    def _angles(cls, text: str | None) -> str | None:
        if text is not None:
            from cvtstream.studies import parse_angles

            parse_angles(text)
        return text


def report_models(
    models: dict[str, tuple[Path, Path]],
    stage: ReportStage,
    *,
    on_study: Callable[[str, Pair], None] | None = None,
    command: str | None = None,
) -> dict[str, Report]:
    """Build and write the report of each model's (index folder, matches folder), with the
    yaw study when asked (``on_study(model, pair)`` before each pair's); ``command`` (the
    command line or pipeline run) goes into each report's provenance."""
    reports = {}
    for name, (index_dir, matches_dir) in models.items():
        built = build_report(index_dir, matches_dir, radius=stage.radius,
                             protocol=stage.protocol, logg3d=stage.logg3d,
                             command=command)  # fmt: skip
        if stage.rotate_queries is not None:
            from cvtstream.studies import parse_angles, with_yaw_study

            told = None if on_study is None else partial(on_study, name)
            built = with_yaw_study(built, index_dir, parse_angles(stage.rotate_queries),
                                   backend=stage.backend, on_pair=told)  # fmt: skip
        reports[name] = built
    if len(reports) == 1:
        ((name, built),) = reports.items()
        write_report(built, stage.out, name)
        return reports
    for name, built in reports.items():
        write_report(built, stage.out / name, name)
    stage.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(stage.out / "report.md", side_by_side(reports))
    write_html(reports, stage.out / "report.html")
    return reports
