"""Commands that index logs: ``index``, and ``run`` for a whole pipeline declared in YAML."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from cvtstream.choices import Backend, EngineKind, Precision
from cvtstream.cli.choices import CVTNET, Descriptor, Preset
from cvtstream.cli.matching import print_match_result
from cvtstream.cli.output import (
    JsonFlag,
    command_line,
    console,
    count,
    emit,
    err_console,
    progress_bar,
)
from cvtstream.cli.training import print_epoch

if TYPE_CHECKING:
    from rich.progress import Progress

    from cvtstream.pipeline import IndexEvents, IndexResult, PipelineEvents


def _index_events(label: str, bar: Progress) -> IndexEvents:
    """Progress hooks drawing one rich task per index: scans, scans/s, units done, ETA."""
    from cvtstream.pipeline import IndexEvents

    state: dict[str, Any] = {}

    def planned(todo: int, done: int, scans: int) -> None:
        state["task"] = bar.add_task(
            f"{label}: {count(todo, 'unit')} ({done} already done)", total=scans or None
        )

    def advance(n: int) -> None:
        if "task" in state:
            task = next(t for t in bar.tasks if t.id == state["task"])
            if task.total is not None and task.completed + n > task.total:
                bar.update(state["task"], total=task.completed + n)  # logs without a summary
            bar.advance(state["task"], n)

    return IndexEvents(planned=planned, advance=advance,
                       preset_chosen=lambda note: err_console.print(note))  # fmt: skip


def print_index_result(name: str, result: IndexResult) -> None:
    table = Table(
        "log", "session", "scans", "skipped", "no pose", "problems", title=f"{name}: {result.out}",
        box=None, pad_edge=False,
    )  # fmt: skip
    for log, read in sorted(result.logs.items(), key=lambda item: (item[1].sessions, item[0])):
        skipped = ", ".join(f"{n} {why}" for why, n in read.skipped.items()) or "0"
        table.add_row(
            Path(log).name,
            "\n".join(read.sessions),
            str(read.scans),
            skipped,
            str(read.without_pose),
            str(len(read.damage)) if read.damage else "-",  # each is listed below
        )
    console.print(table)
    rate = result.rows_written / result.seconds if result.seconds else 0.0
    console.print(
        f"{count(result.units, 'unit')}: {result.indexed} indexed now "
        f"({count(result.rows_written, 'scan')}, {rate:.1f} scans/s), {result.already_done} "
        f"already done; {count(result.scans, 'scan')} in the table; {result.seconds:.1f} s"
    )
    console.print(f"descriptors: {result.out / 'descriptors'}/*/part-*.parquet")
    for line in result.empty:
        console.print(f"[yellow]nothing to index:[/] {line}")
    messages = [p for read in result.logs.values() for p in read.problems]
    if messages:
        console.print("[yellow]messages skipped (the first of each log):[/]")
        for line in messages:
            console.print(f"  {line}", markup=False, highlight=False, soft_wrap=True)
    if result.failed or result.damaged:
        console.print("[red]inputs that failed or are damaged:[/]")
        for line in [*result.failed, *result.damaged]:  # one line each, never wrapped
            console.print(f"  {line}", markup=False, highlight=False, soft_wrap=True)


def index(
    sources: Annotated[
        list[Path],
        typer.Argument(help="Logs (.mcap, .bag, rosbag2 .db3 folders), folders or globs."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Index folder (created or resumed).")],
    session: Annotated[str | None, typer.Option(help="Session name for every log.")] = None,
    topic: Annotated[str | None, typer.Option(help="Point cloud topic (default: all).")] = None,
    preset: Annotated[
        Preset | None,
        typer.Option(
            help="Projection preset (default: the one the weights were trained with, else "
            "official-nclt); auto: the one that fits the scans."
        ),
    ] = None,
    force_preset: Annotated[
        bool, typer.Option(help="Project with --preset even where the weights record another.")
    ] = False,
    weights: Annotated[
        str | None,
        typer.Option(
            help="CVTNet checkpoint: a file, a name (weights list), or random (untrained)."
        ),
    ] = None,
    descriptor: Annotated[Descriptor, typer.Option(help="Descriptor model.")] = CVTNET,
    precision: Annotated[Precision, typer.Option(help="Model precision.")] = "auto",
    backend: Annotated[
        Backend,
        typer.Option(
            help="Model runtime: auto = OpenVINO where bf16 is native.", envvar="CVTSTREAM_BACKEND"
        ),
    ] = "auto",
    poses: Annotated[
        str,
        typer.Option(help="auto | tf | topic:/name | navsatfix:/name | none | a pose file."),
    ] = "auto",
    workers: Annotated[int | None, typer.Option(help="Worker processes / Ray actors.")] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            help="Model threads per worker (torch or OpenVINO).", envvar="CVTSTREAM_THREADS"
        ),
    ] = None,
    batch_size: Annotated[int, typer.Option(help="Scans per model call.")] = 8,
    engine: Annotated[EngineKind, typer.Option(help="Where the workers run.")] = "local",
    ray_address: Annotated[str | None, typer.Option(help="Existing Ray cluster.")] = None,
    split_mb: Annotated[int, typer.Option(help="Split logs into parts of this many MB.")] = 256,
    start_ns: Annotated[
        int | None, typer.Option(help="Scans from this log time (ns, inclusive).")
    ] = None,
    end_ns: Annotated[int | None, typer.Option(help="Scans before this log time (ns).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Index every scan of the logs into Parquet descriptors; re-runs resume where they stopped."""
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import EngineSettings, IndexEvents, index_logs

    spec = IndexSpec.model_validate({
        "descriptor": descriptor.value, "weights": weights, "precision": precision,
        "backend": backend, "preset": None if preset is None else preset.value,
        "force_preset": force_preset, "threads": threads, "batch_size": batch_size, "poses": poses,
    })  # fmt: skip
    settings = EngineSettings(kind=engine, workers=workers, address=ray_address)

    def run(events: IndexEvents) -> IndexResult:
        return index_logs(sources, out, spec, topic=topic, session=session, engine=settings,
                          split_bytes=split_mb * 2**20, events=events, start_ns=start_ns,
                          end_ns=end_ns)  # fmt: skip

    if as_json:
        result = run(IndexEvents(unit_done=lambda unit, entry: emit(
            "unit", log=unit.path, session=unit.session, topic=unit.topic, part=unit.part,
            rows=entry["rows"], error=entry.get("report", {}).get("error"),
        ), preset_chosen=lambda note: emit("preset", note=note)))  # fmt: skip
    else:
        with progress_bar() as bar:
            result = run(_index_events(descriptor.value, bar))
    if as_json:
        emit("summary", **result.summary())
    else:
        print_index_result(descriptor.value, result)
    raise typer.Exit(result.exit_code)


def run(
    pipeline: Annotated[Path, typer.Argument(help="Pipeline file (pipelines/*.yaml).")],
    as_json: JsonFlag = False,
) -> None:
    """Run a whole job declared in YAML: each of its sections, in this order.

    synth: simulate a fleet of logs (kept once written); train: CVTNet weights on its sessions
    (resumed, or skipped when done), for the index models it names; index: every source with
    each model, an index per model in OUT/<model>/; match: each model's index, as the match
    command; report: the models side by side. Only index: is required.

    Re-runs continue: finished index units and matched query sessions are skipped.
    """
    from cvtstream.pipeline import load_pipeline, run_pipeline

    config = load_pipeline(pipeline)
    if as_json:
        results = run_pipeline(config, _json_pipeline_events(), command=command_line())
    else:
        with progress_bar() as bar:
            results = run_pipeline(config, _pipeline_events(bar), command=command_line())
    code = max((r.exit_code for r in results.index.values()), default=0)
    if as_json:
        report = None
        if config.report is not None:
            report = {"out": str(config.report.out),
                      "models": {n: r.summary() for n, r in results.reports.items()}}  # fmt: skip
        emit("summary", index={n: r.summary() for n, r in results.index.items()},
             matches={n: r.summary() for n, r in results.matches.items()}, report=report,
             exit_code=code)  # fmt: skip
        raise typer.Exit(code)
    for name, result in results.index.items():
        print_index_result(name, result)
    for name, matched in results.matches.items():
        console.print(f"[bold]{name}[/]")
        print_match_result(matched)
    if config.report is not None:
        out = config.report.out
        console.print((out / "report.md").read_text())
        several = f" (each model's: {out}/<model>/)" if len(results.reports) > 1 else ""
        console.print(
            f"[bold green]report:[/] {out / 'report.html'} and {out / 'report.md'}{several}"
        )
    raise typer.Exit(code)


def _pipeline_events(bar: Progress) -> PipelineEvents:
    """What a person sees of a pipeline run: a line as each section starts, bars, epochs."""
    from cvtstream.pipeline import PipelineEvents
    from cvtstream.pipeline.train import TrainEvents

    return PipelineEvents(
        synth=lambda stage: console.print(f"writing the simulated fleet to {stage.out} ..."),
        train=lambda stage: console.print(
            f"training CVTNet for {count(stage.epochs, 'epoch')} "
            + ("from random weights " if stage.weights is None else "")
            + f"into {stage.out} (resumes, or skips when done) ..."
        ),
        index=lambda name: _index_events(name, bar),
        match=lambda name: console.print(f"matching with {name} ..."),
        training=TrainEvents(epoch=print_epoch),
    )


def _json_pipeline_events() -> PipelineEvents:
    """``run --json``: the events index and train --json give, each naming its model, and
    a line as the synth, train and match sections start."""
    from cvtstream.pipeline import IndexEvents, PipelineEvents
    from cvtstream.pipeline.train import TrainEvents

    def index(name: str) -> IndexEvents:
        return IndexEvents(unit_done=lambda unit, entry: emit(
            "unit", model=name, log=unit.path, session=unit.session, topic=unit.topic,
            part=unit.part, rows=entry["rows"], error=entry.get("report", {}).get("error"),
        ), preset_chosen=lambda note: emit("preset", model=name, note=note))  # fmt: skip

    return PipelineEvents(
        synth=lambda stage: emit("synth", out=stage.out),
        train=lambda stage: emit("train", out=stage.out, epochs=stage.epochs),
        index=index,
        match=lambda name: emit("match", model=name),
        training=TrainEvents(epoch=lambda record: emit("epoch", **record)),
    )
