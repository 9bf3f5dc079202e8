"""The ``report`` command: recall, precision and F1 of one or several models' matches."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cvtstream.choices import Backend, EvalProtocol
from cvtstream.cli.output import JsonFlag, command_line, console, emit
from cvtstream.cli.stage_file import LogsRoot
from cvtstream.errors import InvalidArgumentError


def report(
    index_dir: Annotated[
        list[Path], typer.Option("--index", help="Descriptor index (repeat: side by side).")
    ],
    matches_dir: Annotated[
        list[Path], typer.Option("--matches", help="Its matches folder (one per --index).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for report.json, .md and .html.")],
    radius: Annotated[float | None, typer.Option(help="True match within (m).")] = None,
    protocol: Annotated[EvalProtocol, typer.Option(help="Default radius.")] = "nclt",
    logg3d: Annotated[
        bool, typer.Option(help="Loop closure by LoGG3D-Net's 3 m / 20 m rule.")
    ] = False,
    rotate_queries: Annotated[
        str | None,
        typer.Option(help="Yaw study: Recall@1 with queries turned by start:stop:step degrees."),
    ] = None,
    backend: Annotated[
        Backend, typer.Option(help="The yaw study's model runtime.", envvar="CVTSTREAM_BACKEND")
    ] = "auto",
    logs: LogsRoot = None,
    as_json: JsonFlag = False,
) -> None:
    """Recall@N, Recall@1%, PR, F1max and AUC per session pair, per session and pooled.

    Several ``--index``/``--matches`` pairs (CVTNet, Scan Context, other weights) make one
    report with the models side by side, and each model's own beside it.
    """
    from cvtstream.evaluation.direction import pair_label
    from cvtstream.evaluation.markdown import render_markdown, side_by_side
    from cvtstream.evaluation.types import Pair
    from cvtstream.pipeline import ReportEvents, ReportStage, report_models

    if len(index_dir) != len(matches_dir):
        raise InvalidArgumentError("give one --matches folder for each --index")
    names = [p.name for p in index_dir]
    if len(set(names)) != len(names):
        names = [f"{p.name}-{i}" for i, p in enumerate(index_dir)]
    stage = ReportStage(out=out, radius=radius, protocol=protocol, logg3d=logg3d,
                        rotate_queries=rotate_queries, backend=backend, logs=logs)  # fmt: skip
    models = dict(zip(names, zip(index_dir, matches_dir, strict=True), strict=True))

    def study(name: str, pair: Pair) -> None:
        if as_json:
            emit("yaw_study", model=name, query=pair.query, db=pair.db)
        else:
            console.print(f"yaw study ({name}): {pair_label(pair.query, pair.db)}")

    result = report_models(models, stage, ReportEvents(study=study), command=command_line())
    reports = result.reports
    if as_json:
        emit("summary", **result.summary(), exit_code=0)
        return
    if len(reports) == 1:
        ((name, only),) = reports.items()
        console.print(render_markdown(only, name))
        console.print(f"report: {out / 'report.html'}, {out / 'report.md'}, {out / 'report.json'}")
        return
    console.print(side_by_side(reports))
    console.print(f"report: {out / 'report.html'}, {out / 'report.md'} (each model's in {out}/)")
