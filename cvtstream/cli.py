"""The ``cvtstream`` command line. The only place that prints for people and exits.

Heavy modules are imported inside commands so ``cvtstream --help`` answers at once.
Exit codes: 0 everything read, 1 some input failed or was damaged, 2 usage errors.
"""

from __future__ import annotations

import json
import logging
import sys
import warnings
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from rich.console import Console
from rich.table import Table

from cvtstream.descriptors import DESCRIPTORS
from cvtstream.errors import ConfigError, CvtstreamError, InvalidArgumentError

app = typer.Typer(
    name="cvtstream",
    help="LiDAR place recognition (CVTNet) over MCAP fleet logs.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
# Piped output (CI logs, `| less`) gets wide tables instead of rich's 80-column default.
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, soft_wrap=True)


class _OneLine(logging.Formatter):
    """``warning: FILE: what is wrong`` on one line: greppable, never wrapped."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {record.getMessage()}"


def _setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_OneLine())
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, handlers=[handler], force=True
    )

    def show(message: Warning | str, *_: object, **__: object) -> None:
        logging.getLogger("cvtstream").warning(str(message))

    warnings.showwarning = show  # library warnings print as the same one-liners


def _version(value: bool) -> None:
    if value:
        from cvtstream import __version__

        console.print(f"cvtstream {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Say more.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    _setup_logging(verbose)


# ------------------------------------------------------------ machine-readable output
#: ``--json`` on a command: one JSON object per line on stdout, each with an ``event``.
JsonFlag = Annotated[
    bool,
    typer.Option("--json", help="JSON lines on stdout: an object per event, then a summary; "
                 "errors too."),
]  # fmt: skip


def _plain(value: Any) -> Any:
    """``value`` as JSON can hold it, all the way down: NaN (a metric with nothing to judge
    by) becomes null, paths text, tuples and sets lists, numpy scalars numbers."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str | bytes):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and value != value:
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def emit(event: str, **fields: Any) -> None:
    """One JSON object on one line of stdout, flushed (a reader sees it as it happens)."""
    line = json.dumps(_plain({"event": event, **fields}), allow_nan=False)
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _wants_json() -> bool:
    """Whether the command line asked for JSON (read before parsing, for usage errors)."""
    return "--json" in sys.argv[1:]


# ---------------------------------------------------------------- known choices
class Precision(str, Enum):
    auto = "auto"
    fp32 = "fp32"
    bf16 = "bf16"


class Labels(str, Enum):
    distance = "distance"
    overlap = "overlap"


class Mining(str, Enum):
    random = "random"
    hard = "hard"


class BevHead(str, Enum):
    released = "released"
    corrected = "corrected"


def _names_in(data_file: str) -> list[str]:
    """The entries of one of the package's preset files, read without importing numpy."""
    from importlib.resources import files

    import yaml

    loaded = yaml.safe_load((files("cvtstream") / "presets" / data_file).read_text())
    return sorted(loaded)


_PRESETS = {n.replace("-", "_"): n for n in _names_in("projection.yaml")}
Preset = Enum("Preset", {**_PRESETS, "auto": "auto"}, type=str)  # type: ignore[misc]
Sensor = Enum("Sensor", {n.replace("-", "_"): n for n in _names_in("sensors.yaml")}, type=str)  # type: ignore[misc]
OFFICIAL_NCLT = Preset("official-nclt")
HDL32E = Sensor("hdl32e")


class DatasetKind(str, Enum):
    kitti = "kitti"
    nclt = "nclt"
    pcd = "pcd"


class Engine(str, Enum):
    local = "local"
    ray = "ray"


class Backend(str, Enum):
    auto = "auto"
    torch = "torch"
    openvino = "openvino"


class SearchMethod(str, Enum):
    auto = "auto"
    exact = "exact"
    ivfpq = "ivfpq"


class ShiftSearch(str, Enum):
    all = "all"
    sector_key = "sector-key"


class Against(str, Enum):
    each = "each"
    all_others = "all-others"


class VerifyInit(str, Enum):
    yaw = "yaw"
    prior = "prior"


class EvalProtocol(str, Enum):
    nclt = "nclt"
    oxford = "oxford"
    kitti = "kitti"


class ExportFormat(str, Enum):
    torchscript = "torchscript"
    onnx = "onnx"


class DistanceKind(str, Enum):
    l2 = "l2"
    cosine = "cosine"


Descriptor = Enum("Descriptor", {name: name for name in DESCRIPTORS}, type=str)  # type: ignore[misc]
CVTNET = Descriptor("cvtnet")


def _ns_to_s(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def _print_inspection(info: Any) -> None:
    console.rule(f"[bold]{info.path}")
    if info.error:
        console.print(f"[red]error:[/] {info.error}")
        return
    span = (
        f"{_ns_to_s(info.start_ns)} .. {_ns_to_s(info.end_ns)} s "
        f"({((info.end_ns or 0) - (info.start_ns or 0)) / 1e9:.2f} s)"
        if info.start_ns is not None
        else "no messages"
    )
    summary = "yes" if info.summary else "no"
    note = f" ({info.summary_note})" if info.summary_note else ""
    console.print(
        f"{info.size_bytes / 1e6:.1f} MB, summary: {summary}{note}, read: {info.read_mode}, "
        f"{info.messages} messages, time {span}"
    )
    topics = Table("topic", "schema", "encoding", "messages", box=None, pad_edge=False)
    for t in info.topics:
        topics.add_row(t.topic, t.schema or "-", t.encoding, str(t.count))
    console.print(topics)
    if info.point_cloud_topics:
        clouds = Table(
            "point cloud topic",
            "frame",
            "fields",
            "scans",
            "points/scan",
            "rate",
            "NaN pts",
            "no-return pts",
            box=None,
            pad_edge=False,
        )
        for c in info.point_cloud_topics:
            per_scan = (
                f"{c.points_min}..{c.points_max} (mean {c.points_mean:g})" if c.scans else "-"
            )
            rate = f"{c.rate_hz:g} Hz" if c.rate_hz else "-"
            bad = f" [red]{c.bad_scans} bad[/]" if c.bad_scans else ""
            clouds.add_row(
                c.topic,
                c.frame_id,
                ",".join(c.fields),
                f"{c.scans}{bad}",
                per_scan,
                rate,
                str(c.nonfinite_points),
                str(c.no_return_points),
            )
        console.print(clouds)
        for c in info.point_cloud_topics:
            if c.first_error:
                console.print(f"[red]bad cloud on {c.topic}:[/] {c.first_error}")
    else:
        console.print("no point cloud topics")
    if info.pose_topics:
        poses = Table("pose topic", "schema", "messages", "frames", box=None, pad_edge=False)
        for p in info.pose_topics:
            frames = ", ".join(p.frames[:8])
            if len(p.frames) > 8:
                frames += f", ... (+{len(p.frames) - 8} more; --json lists all)"
            poses.add_row(p.topic, p.schema, str(p.count), frames)
        console.print(poses)
    else:
        console.print("no pose sources")
    if info.damage:
        console.print(f"[red]damage:[/] {info.damage}")


@app.command()
def inspect(
    files: Annotated[list[Path], typer.Argument(help="MCAP files, folders or globs.")],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per file.")] = False,
) -> None:
    """Say what a log holds: topics, point clouds, pose sources, time span, damage.

    With --json every argument gets its objects, in the order given: a path that names no log
    gets one with ``error`` set, so a script reading stdout misses nothing stderr reports.
    """
    from cvtstream.sources.discovery import expand_paths
    from cvtstream.sources.inspection import LogInspection, inspect_log

    failed = False
    seen: set[Path] = set()
    for argument in files:
        logs, missing = expand_paths([argument])
        for problem in missing:
            err_console.print(f"[red]error:[/] {problem}")
            failed = True
            if as_json:
                gone = LogInspection(path=problem.path, error=problem.reason)
                sys.stdout.write(json.dumps(gone.to_dict()) + "\n")
        for logfile in logs:
            if logfile.path in seen:  # named twice (a file and its folder): described once
                continue
            seen.add(logfile.path)
            info: LogInspection = inspect_log(logfile.path)
            failed |= bool(info.error or info.damage)
            if as_json:
                sys.stdout.write(json.dumps(info.to_dict()) + "\n")
            else:
                _print_inspection(info)
    raise typer.Exit(1 if failed else 0)


@app.command()
def scans(
    paths: Annotated[list[Path], typer.Argument(help="MCAP files, folders or globs.")],
    topic: Annotated[str | None, typer.Option(help="Point cloud topic (default: all).")] = None,
    poses: Annotated[
        str,
        typer.Option(help="auto | tf | topic:/name | navsatfix:/name | none | a pose file."),
    ] = "auto",
    pose_time_offset: Annotated[
        int, typer.Option(help="ns added to a pose file's times (KITTI's start at 0).")
    ] = 0,
    limit: Annotated[int, typer.Option(help="Scans to read and print (0: all).")] = 20,
    as_json: JsonFlag = False,
) -> None:
    """Decode scans and print one line per scan with its pose."""
    from cvtstream.sources.scans import read_scans

    reader = read_scans(paths, topic=topic, poses=poses, pose_time_offset_ns=pose_time_offset,
                        quiet=as_json)  # fmt: skip
    table = Table("session", "topic", "seq", "stamp s", "points", "x", "y", "z", box=None)
    stopped = False
    for i, scan in enumerate(reader):
        xyz = scan.pose[:3, 3] if scan.pose is not None else None
        if as_json:
            emit("scan", session=scan.session, log=scan.log, topic=scan.topic, seq=scan.seq,
                 stamp_ns=scan.stamp_ns, points=scan.num_points,
                 xyz=None if xyz is None else [float(v) for v in xyz])  # fmt: skip
        else:
            table.add_row(
                scan.session,
                scan.topic,
                str(scan.seq),
                _ns_to_s(scan.stamp_ns),
                str(scan.num_points),
                *(f"{v:.2f}" for v in xyz) if xyz is not None else ("-", "-", "-"),
            )
        if limit and i + 1 >= limit:
            stopped = True  # the rest is not decoded: --limit is for a quick look
            break
    code = 1 if reader.report.failed or any(r.damage for r in reader.report.logs) else 0
    if as_json:
        from cvtstream.indexing.worker import UnitReport

        logs = [{"path": r.path, "session": r.session, **UnitReport.of(r).model_dump()}
                for r in reader.report.logs]  # fmt: skip
        emit("summary", logs=logs,
             failed=reader.report.failed, stopped_at_limit=stopped, exit_code=code)  # fmt: skip
        raise typer.Exit(code)
    console.print(table)
    _print_read_report(reader.report)
    if stopped:
        console.print(f"stopped after {limit} scans (--limit 0 reads every scan)")
    raise typer.Exit(code)


def _print_read_report(report: Any) -> None:
    summary = Table(
        "log",
        "read",
        "scans",
        "skipped",
        "no pose",
        "NaN pts",
        "no-return pts",
        "damage",
        box=None,
        pad_edge=False,
    )
    for r in report.logs:
        skipped = ", ".join(f"{n} {why}" for why, n in r.skipped.items()) or "0"
        no_pose = ", ".join(f"{n} ({why})" for why, n in r.without_pose.items()) or "0"
        damage = r.error or ("; ".join(str(d) for d in r.damage) if r.damage else "-")
        summary.add_row(
            Path(r.path).name,
            r.mode or "-",
            str(r.scans),
            skipped,
            no_pose,
            str(r.nonfinite_points),
            str(r.no_return_points),
            damage,
        )
    console.print(summary)  # missing paths were already logged, one line each


@app.command()
def convert(
    kind: Annotated[DatasetKind, typer.Argument(help="Dataset layout of SRC.")],
    src: Annotated[Path, typer.Argument(help="Folder of .bin or .pcd scans.")],
    out: Annotated[Path, typer.Option("--out", help="Session log to write (.mcap).")],
    poses: Annotated[Path | None, typer.Option(help="Pose file (KITTI, NCLT, TUM, CSV).")] = None,
    calib: Annotated[Path | None, typer.Option(help="KITTI calib.txt (Tr: velo->cam).")] = None,
    times: Annotated[Path | None, typer.Option(help="KITTI times.txt.")] = None,
    start_ns: Annotated[
        int | None, typer.Option(help="Time of the first scan, ns (KITTI, PCD; default 0).")
    ] = None,
    axes: Annotated[str, typer.Option(help="NCLT axes: flu | released.")] = "flu",
) -> None:
    """Turn a KITTI, NCLT or PCD folder into a ROS 2 MCAP session."""
    from cvtstream.sources.datasets import convert as convert_dataset

    # Only what was asked for: NCLT's times are in its file names, so it takes no start_ns.
    options: dict[str, Any] = {} if start_ns is None else {"start_ns": start_ns}
    if kind is DatasetKind.kitti:
        options.update(calib=calib, times=times)
    elif kind is DatasetKind.nclt:
        options.update(axes=axes)
    result = convert_dataset(kind.value, src, out, poses=poses, **options)
    console.print(
        f"wrote {result.out}: {result.scans} scans ({result.with_pose} with pose, "
        f"{result.without_pose} without, {result.skipped} skipped)"
    )
    raise typer.Exit(1 if result.skipped else 0)


@app.command()
def synth(
    out: Annotated[Path, typer.Option("--out", help="Folder to write the session logs into.")],
    sessions: Annotated[int, typer.Option(help="Sessions (logs) to drive.")] = 3,
    scans_per_session: Annotated[int, typer.Option(help="Sweeps per session (10 Hz).")] = 100,
    sensor: Annotated[Sensor, typer.Option(help="LiDAR to simulate.")] = HDL32E,
    seed: Annotated[int, typer.Option(help="Same seed, same town, same logs.")] = 0,
    gnss: Annotated[bool, typer.Option(help="Also record a NavSatFix topic.")] = False,
    blocks: Annotated[
        int | None, typer.Option(help="Town size in blocks a side (default: by route length).")
    ] = None,
    world: Annotated[
        Literal["classic", "realistic"],
        typer.Option(
            help="classic: the clean town; realistic: traffic, people, irregular facades, "
            "gardens, road works, a sensor mount per vehicle."
        ),
    ] = "classic",
) -> None:
    """Simulate a fleet: sessions driving one procedural town, written as ROS 2 MCAP logs.

    Session 0 drives a route; the others revisit it (reverse, other lane, partly, again), with
    parked cars, trees and a few buildings changed between days.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from cvtstream.synth import FleetConfig, write_fleet

    config = FleetConfig(
        sessions=sessions,
        scans_per_session=scans_per_session,
        sensor=sensor.value,
        seed=seed,
        gnss=gnss,
        blocks=blocks,
        world=world,
    )
    columns = (*Progress.get_default_columns()[:1], BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TimeRemainingColumn(), console=err_console) as bar:
        task = bar.add_task(f"synth {sensor.value}", total=sessions * scans_per_session)
        logs = write_fleet(out, config, progress=lambda n: bar.advance(task, n))
    table = Table("log", "kind", "scans", "route m", "lane", "start (UTC)", box=None)
    from datetime import datetime, timezone

    for log in logs:
        start = datetime.fromtimestamp(log.start_ns / 1e9, tz=timezone.utc)
        table.add_row(
            str(log.path),
            log.kind,
            str(log.scans),
            f"{log.route_m:.0f}",
            "inner" if log.lane == 0 else "outer",
            start.strftime("%Y-%m-%d %H:%M:%S"),
        )
    console.print(table)


def _index_events(label: str, bar: Any) -> Any:
    """Progress hooks drawing one rich task per index: scans, scans/s, units done, ETA."""
    from cvtstream.pipeline import IndexEvents

    state: dict[str, Any] = {}

    def planned(todo: int, done: int, scans: int) -> None:
        state["task"] = bar.add_task(
            f"{label}: {todo} units ({done} already done)", total=scans or None
        )

    def advance(n: int) -> None:
        if "task" in state:
            task = next(t for t in bar.tasks if t.id == state["task"])
            if task.total is not None and task.completed + n > task.total:
                bar.update(state["task"], total=task.completed + n)  # logs without a summary
            bar.advance(state["task"], n)

    return IndexEvents(planned=planned, advance=advance,
                       preset_chosen=lambda note: err_console.print(note))  # fmt: skip


def _progress_bar() -> Any:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TaskProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )

    class _Rate(TextColumn):
        def render(self, task: Any) -> Any:
            from rich.text import Text

            speed = task.finished_speed or task.speed
            return Text(f"{speed:.1f} scans/s" if speed else "", style="cyan")

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        _Rate(""),
        TimeRemainingColumn(),
        console=err_console,
    )


def _print_index_result(name: str, result: Any) -> None:
    table = Table(
        "log", "session", "scans", "skipped", "no pose", "problems", title=f"{name}: {result.out}",
        box=None, pad_edge=False,
    )  # fmt: skip
    for summary in sorted(result.logs.values(), key=lambda s: (s.sessions, s.log)):
        skipped = ", ".join(f"{n} {why}" for why, n in summary.skipped.items()) or "0"
        table.add_row(
            Path(summary.log).name,
            "\n".join(summary.sessions),
            str(summary.scans),
            skipped,
            str(summary.without_pose),
            str(len(summary.damage)) if summary.damage else "-",  # each is listed below
        )
    console.print(table)
    rate = result.rows_written / result.seconds if result.seconds else 0.0
    console.print(
        f"{result.units} units: {result.indexed} indexed now ({result.rows_written} scans, "
        f"{rate:.1f} scans/s), {result.already_done} already done; {result.scans} scans in "
        f"the table; {result.seconds:.1f} s"
    )
    console.print(f"descriptors: {result.out / 'descriptors'}/*/part-*.parquet")
    for line in result.empty:
        console.print(f"[yellow]nothing to index:[/] {line}")
    messages = [p for s in result.logs.values() for p in s.problems]
    if messages:
        console.print("[yellow]messages skipped (the first of each log):[/]")
        for line in messages:
            console.print(f"  {line}", markup=False, highlight=False, soft_wrap=True)
    if result.failed or result.damaged:
        console.print("[red]inputs that failed or are damaged:[/]")
        for line in [*result.failed, *result.damaged]:  # one line each, never wrapped
            console.print(f"  {line}", markup=False, highlight=False, soft_wrap=True)


def _index_summary(result: Any) -> dict[str, Any]:
    """What ``index --json`` ends with: the run's counts and every log's."""
    return {
        "out": result.out, "units": result.units, "indexed": result.indexed,
        "already_done": result.already_done, "rows_written": result.rows_written,
        "scans": result.scans, "seconds": round(result.seconds, 3), "failed": result.failed,
        "damaged": result.damaged, "empty": result.empty, "exit_code": result.exit_code,
        "logs": [{"log": s.log, "sessions": s.sessions, "scans": s.scans,
                  "skipped": dict(s.skipped), "without_pose": s.without_pose,
                  "damage": s.damage} for s in result.logs.values()],
    }  # fmt: skip


@app.command()
def index(
    sources: Annotated[list[Path], typer.Argument(help="MCAP logs, folders or globs.")],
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
    precision: Annotated[Precision, typer.Option(help="Model precision.")] = Precision.auto,
    backend: Annotated[
        Backend,
        typer.Option(
            help="Model runtime: auto = OpenVINO where bf16 is native.", envvar="CVTSTREAM_BACKEND"
        ),
    ] = Backend.auto,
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
    engine: Annotated[Engine, typer.Option(help="local | ray")] = Engine.local,
    ray_address: Annotated[str | None, typer.Option(help="Existing Ray cluster.")] = None,
    split_mb: Annotated[int, typer.Option(help="Split logs into parts of this many MB.")] = 256,
    start_ns: Annotated[
        int | None, typer.Option(help="Scans from this log time (ns, inclusive).")
    ] = None,
    end_ns: Annotated[int | None, typer.Option(help="Scans before this log time (ns).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Index every scan of the logs into Parquet descriptors; re-runs resume where they stopped."""
    import contextlib

    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import EngineSettings, IndexEvents, index_logs

    spec = IndexSpec.model_validate({
        "descriptor": descriptor.value, "weights": weights, "precision": precision.value,
        "backend": backend.value, "preset": None if preset is None else preset.value,
        "force_preset": force_preset, "threads": threads, "batch_size": batch_size, "poses": poses,
    })  # fmt: skip
    settings = EngineSettings(kind=engine.value, workers=workers, address=ray_address)
    with contextlib.nullcontext() if as_json else _progress_bar() as bar:
        events = (
            IndexEvents(unit_done=lambda unit, entry: emit(
                "unit", log=unit.log, session=unit.session, topic=unit.topic, part=unit.part,
                rows=entry["rows"], error=entry.get("report", {}).get("error"),
            ), preset_chosen=lambda note: emit("preset", note=note))
            if as_json else _index_events(descriptor.value, bar)
        )  # fmt: skip
        result = index_logs(
            sources,
            out,
            spec,
            topic=topic,
            session=session,
            engine=settings,
            split_bytes=split_mb * 2**20,
            events=events,
            start_ns=start_ns,
            end_ns=end_ns,
        )
    if as_json:
        emit("summary", **_index_summary(result))
    else:
        _print_index_result(descriptor.value, result)
    raise typer.Exit(result.exit_code)


@app.command("import")
def import_(
    table: Annotated[
        Path,
        typer.Argument(
            help="Parquet table: session, seq, stamp_ns, x, y, z, descriptor (floats, one "
            "length); optional qx qy qz qw, and log topic (log_time_ns) for --verify."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Index folder (created, or grown).")],
    model: Annotated[str, typer.Option(help="The method's name, as reports will show it.")],
    distance: Annotated[
        DistanceKind,
        typer.Option(help="How the method compares: l2, or cosine (L2-normalised on import)."),
    ] = DistanceKind.l2,
    as_json: JsonFlag = False,
) -> None:
    """Import another method's descriptors as an index: match, report and the API then use it
    as any index. A session imported again replaces its rows; an index of another model is
    refused."""
    from cvtstream.store.importer import import_descriptors

    result = import_descriptors(table, out, model=model, distance=distance.value)  # type: ignore[arg-type]
    if as_json:
        emit("summary", out=result.index, model=result.model, distance=result.distance,
             dim=result.dim, sessions=result.sessions, replaced=result.replaced,
             ignored_columns=result.ignored_columns, exit_code=0)  # fmt: skip
        return
    sessions = ", ".join(
        f"{name} ({rows} row{'' if rows == 1 else 's'}"
        f"{', replaced' if name in result.replaced else ''})"
        for name, rows in result.sessions.items()
    )
    console.print(f"{result.index}: {result.rows} descriptors of {result.model} (dimension "
                  f"{result.dim}, {result.distance}) in {sessions}")  # fmt: skip
    if result.ignored_columns:
        err_console.print(f"[yellow]columns not used: {', '.join(result.ignored_columns)}")


@app.command()
def run(
    pipeline: Annotated[Path, typer.Argument(help="Pipeline file (pipelines/*.yaml).")],
) -> None:
    """Run a whole job declared in YAML: simulate (optional), then index with each model."""
    from cvtstream.pipeline import load_pipeline, run_pipeline

    config = load_pipeline(pipeline)
    with _progress_bar() as bar:
        results = run_pipeline(
            config,
            events=lambda name: _index_events(name, bar),
            on_synth=lambda stage: console.print(f"writing the simulated fleet to {stage.out} ..."),
            on_train=lambda stage: console.print(
                f"training CVTNet for {stage.epochs} epoch(s) "
                + ("from random weights " if stage.weights is None else "")
                + f"into {stage.out} (resumes, or skips when done) ..."
            ),
            on_match=lambda name: console.print(f"matching with {name} ..."),
            train_hooks={"on_epoch": _print_epoch},
            command=_command_line(),
        )
    for name, result in results.index.items():
        _print_index_result(name, result)
    for name, matched in results.matches.items():
        console.print(f"[bold]{name}[/]")
        _print_match_result(matched)
    if config.report is not None:
        out = config.report.out
        console.print((out / "report.md").read_text())
        several = f" (each model's: {out}/<model>/)" if len(results.reports) > 1 else ""
        console.print(
            f"[bold green]report:[/] {out / 'report.html'} and {out / 'report.md'}{several}"
        )
    raise typer.Exit(max((r.exit_code for r in results.index.values()), default=0))


def _part_printer() -> Any:
    """One line per query session searched, for the first few."""
    shown = [0]

    def show(done: Any) -> None:
        shown[0] += 1
        dbs = done.task.dbs
        named = ", ".join(dbs) if len(dbs) <= 5 else f"{len(dbs)} sessions"
        if shown[0] <= 20:
            console.print(f"{done.task.query}: {done.table.num_rows} matches against {named} "
                          f"({done.method}){_verified_note(done.table)}")  # fmt: skip

    return show


def _verify_counts(table: Any) -> dict[str, int]:
    """How many candidates of a matches table verification verified, rejected or could not
    check (empty when it was not verified)."""
    status = [s for s in table.column("verify_status").to_pylist() if s is not None]
    return {k: status.count(k) for k in ("verified", "rejected", "unverifiable")} if status else {}


def _verified_note(table: Any) -> str:
    counts = _verify_counts(table)
    if not counts:
        return ""
    return "; " + ", ".join(f"{n} {k}" for k, n in counts.items())


def _print_match_result(result: Any) -> None:
    recall = result.recall
    note = ""
    if recall.get("recall_sample"):
        note = (f"; against exact search on {recall['recall_sample']} sampled queries: "
                f"Recall@1 {recall['recall_at_1_vs_exact']:.3f}, top-k overlap "
                f"{recall['recall_vs_exact']:.3f}")  # fmt: skip
    nodes = f" on {len(result.nodes)} Ray nodes" if result.nodes else ""
    console.print(
        f"{len(result.queries)} query sessions: {result.searched} searched now{nodes} "
        f"({result.rows} matches), {result.already_done} already done; {result.method}{note}; "
        f"{result.seconds:.1f} s"
    )
    console.print(f"matches: {result.out / 'matches'}/*/part-0.parquet")


@app.command()
def match(
    index_dir: Annotated[Path, typer.Option("--index", help="Descriptor index folder.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for matches/ and match.json.")],
    query: Annotated[list[str], typer.Option(help="Query sessions: names or globs (repeat).")],
    db: Annotated[
        list[str] | None,
        typer.Option(help="Database sessions: names or globs (repeat; all-others: default all)."),
    ] = None,
    against: Annotated[
        Against,
        typer.Option(help="each: every database on its own; all-others: all of them together."),
    ] = Against.each,
    top_k: Annotated[int, typer.Option(help="Results per query (per database with each).")] = 20,
    method: Annotated[SearchMethod, typer.Option(help="FAISS search.")] = SearchMethod.auto,
    loop: Annotated[bool, typer.Option(help="Loop closure inside each query session.")] = False,
    exclude_frames: Annotated[
        int | None, typer.Option(help="Loop closure: skip the last N scans (default 100).")
    ] = None,
    exclude_seconds: Annotated[
        float | None, typer.Option(help="Loop closure: skip the last S seconds.")
    ] = None,
    radius: Annotated[float, typer.Option(help="is_true: within this many metres.")] = 15.0,
    yaw_top: Annotated[int, typer.Option(help="Ranks given a relative yaw estimate.")] = 1,
    exact_limit_gb: Annotated[
        float, typer.Option(help="Refuse exact search holding more descriptors than this.")
    ] = 2.0,
    nprobe: Annotated[
        int | None,
        typer.Option(help="ivfpq: cells visited per query (default 8; Scan Context's keys 32)."),
    ] = None,
    candidates: Annotated[
        int | None,
        typer.Option(help="ivfpq: codes re-ranked exactly (default 400; 100 for Scan Context's)."),
    ] = None,
    rerank_candidates: Annotated[
        int, typer.Option(help="Scan Context: ring-key candidates re-scored per query.")
    ] = 10,
    shift_search: Annotated[
        ShiftSearch,
        typer.Option(
            help="Scan Context: every column shift, or the release's sector-key "
            "alignment then shifts within --search-ratio of a turn."
        ),
    ] = ShiftSearch.all,
    search_ratio: Annotated[
        float, typer.Option(help="Scan Context, sector-key: share of a turn searched.")
    ] = 0.1,
    engine: Annotated[Engine, typer.Option(help="local | ray")] = Engine.local,
    workers: Annotated[
        int | None,
        typer.Option(
            help="Ray actors (default: one a node); local: verifying processes "
            "(default: one a CPU)."
        ),
    ] = None,
    ray_address: Annotated[str | None, typer.Option(help="Existing Ray cluster.")] = None,
    overwrite: Annotated[
        bool, typer.Option(help="Replace matches that other settings wrote into OUT.")
    ] = False,
    verify: Annotated[
        bool, typer.Option(help="Register each query's best candidates against their scans.")
    ] = False,
    verify_top: Annotated[int, typer.Option(help="Verify: ranks registered per search.")] = 1,
    verify_init: Annotated[
        VerifyInit, typer.Option(help="Verify: start from the estimated yaw, or the poses.")
    ] = VerifyInit.yaw,
    voxel: Annotated[float, typer.Option(help="Verify: downsampling voxel (m).")] = 0.5,
    min_inlier_ratio: Annotated[
        float, typer.Option(help="Verify: share of points within 1 m after registration.")
    ] = 0.7,
    max_fitness: Annotated[
        float, typer.Option(help="Verify: RMS distance of those points (m) at most.")
    ] = 0.6,
    as_json: JsonFlag = False,
) -> None:
    """Find each query scan's nearest database scans (FAISS) into Parquet.

    Descriptors are compared by squared L2; Scan Context as published: ring-key candidates,
    re-scored by its column-shift distance, whose best shift gives the yaw.

    With --verify, each query's best candidates are registered (small_gicp GICP) against the
    database scans, read back from their logs, starting from the estimated yaw: the matches
    then say which are verified and give the relative pose (matches schema v2).

    Resumable: a re-run with the same settings skips the query sessions already written; one
    with other settings (another --db, say) is refused rather than mixed, unless --overwrite.
    """
    from rich.progress import Progress

    from cvtstream.pipeline import EngineSettings, MatchStage, match_index
    from cvtstream.retrieval import IvfPqSettings
    from cvtstream.retrieval.rerank import RerankSettings
    from cvtstream.verification import VerifySettings

    checks = VerifySettings(
        top=verify_top, init=verify_init.value, voxel_m=voxel,
        min_inlier_ratio=min_inlier_ratio, max_fitness_m=max_fitness,
    )  # fmt: skip
    stage = MatchStage(
        out=out, queries=query, db=db or [], against=against.value, top_k=top_k,
        method=method.value, loop=loop, exclude_frames=exclude_frames,
        exclude_seconds=exclude_seconds, radius=radius, yaw_top=yaw_top,
        exact_limit_gb=exact_limit_gb, ivfpq=IvfPqSettings(nprobe=nprobe, candidates=candidates),
        rerank=RerankSettings(candidates=rerank_candidates, shift_search=shift_search.value,
                              search_ratio=search_ratio),
        engine=EngineSettings(kind=engine.value, workers=workers, address=ray_address),
        overwrite=overwrite, verify=checks if verify else None,
    )  # fmt: skip
    if as_json:
        result = match_index(index_dir, stage, on_part=lambda part: emit(
            "part", query=part.task.query, db=list(part.task.dbs), rows=part.table.num_rows,
            method=part.method, **_verify_counts(part.table),
        ))  # fmt: skip
        emit("summary", out=result.out, method=result.method, queries=len(result.queries),
             searched=result.searched, already_done=result.already_done, rows=result.rows,
             recall=result.recall, nodes=sorted(result.nodes), seconds=round(result.seconds, 3),
             exit_code=0)  # fmt: skip
        return
    show = _part_printer()

    def done(part: Any) -> None:
        show(part)
        bar.advance(task, 1)

    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("matching", total=None)
        result = match_index(index_dir, stage, on_part=done)
    _print_match_result(result)


@app.command()
def posegraph(
    index_dir: Annotated[Path, typer.Option("--index", help="Descriptor index folder.")],
    matches_dir: Annotated[
        Path, typer.Option("--matches", help="Matches folder made with match --verify.")
    ],
    out: Annotated[Path, typer.Option("--out", help="The g2o file to write.")],
    session: Annotated[
        list[str] | None, typer.Option(help="Sessions in the graph (names or globs; repeat).")
    ] = None,
    optimize: Annotated[
        bool, typer.Option(help="Solve it with GTSAM; write a TUM file per session.")
    ] = False,
    anchor: Annotated[
        str | None, typer.Option(help="--optimize: the session whose frame is kept.")
    ] = None,
    tum_dir: Annotated[
        Path | None, typer.Option(help="--optimize: folder for SESSION.tum (default OUT's).")
    ] = None,
    gnss: Annotated[
        str | None,
        typer.Option(help="--optimize: anchor the graph to this NavSatFix topic's fixes."),
    ] = None,
    gnss_every: Annotated[
        float, typer.Option(help="--gnss: one prior per this many seconds of a session.")
    ] = 1.0,
    gnss_sigma: Annotated[
        float | None, typer.Option(help="--gnss: sigma (m) instead of the fixes' covariance.")
    ] = None,
    datum: Annotated[
        str | None,
        typer.Option(help="--gnss: the ENU origin LAT,LON,ALT (default: the first prior)."),
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Write the pose graph of an index and its verified loop closures as g2o.

    A vertex per posed scan (VERTEX_SE3:QUAT), odometry edges between a session's consecutive
    scans and a loop edge per verified match (EDGE_SE3:QUAT, information from the fitness).
    With --optimize (pip install 'cvtstream[optimize]'), the sessions are merged into the
    anchor's frame through their loop edges and solved; the optimised poses are written as
    g2o values and a TUM file per session. With --gnss, fixes read from the logs hold the
    graph instead of the anchor, and the poses are east-north-up metres from the datum.
    """
    from cvtstream.posegraph import GnssSettings, build_graph, gnss_priors, write_g2o, write_tum
    from cvtstream.posegraph import optimize as solve

    if gnss is None and (datum is not None or gnss_sigma is not None):
        raise ConfigError("--datum and --gnss-sigma need --gnss TOPIC")
    if gnss is not None and not optimize:
        raise ConfigError("--gnss needs --optimize: the g2o file holds no GNSS priors")
    graph = build_graph(index_dir, matches_dir, sessions=session)
    facts: dict[str, Any] = {
        "out": str(out), "sessions": graph.sessions, "vertices": graph.num_vertices,
        "odometry_edges": len(graph.odometry), "loop_edges": len(graph.loops),
        "skipped": graph.skipped,
    }  # fmt: skip
    priors = None
    if gnss is not None:
        settings = GnssSettings(topic=gnss, every_s=gnss_every, sigma_m=gnss_sigma,
                                datum=_datum(datum) if datum else None)  # fmt: skip
        priors = gnss_priors(graph, index_dir, settings)
        facts.update(gnss_priors=len(priors), gnss_sessions=priors.sessions,
                     gnss_problems=priors.problems)  # fmt: skip
    if optimize:
        solved = solve(graph, anchor=anchor, gnss=priors)
        folder = tum_dir or out.parent / f"{out.stem}-tum"
        write_g2o(graph, out, values=solved.poses)
        tums = write_tum(solved, folder)
        facts.update(optimized=True, merged=solved.merged, unconnected=solved.unconnected,
                     iterations=solved.iterations, initial_error=solved.initial_error,
                     final_error=solved.final_error, tum=[str(p) for p in tums],
                     outlier_loops=len(solved.rejected), datum=solved.datum,
                     gnss_priors_used=solved.gnss_priors)  # fmt: skip
    else:
        write_g2o(graph, out)
    if as_json:
        emit("summary", **facts, exit_code=0)
        return
    edges = f"{facts['odometry_edges']} odometry and {facts['loop_edges']} loop edges"
    console.print(f"{out}: {facts['vertices']} vertices in {len(graph.sessions)} sessions, {edges}")
    for reason, n in graph.skipped.items():
        console.print(f"  skipped {n}: {reason}")
    for name, problem in facts.get("gnss_problems", {}).items():
        console.print(f"[yellow]{name}: {problem}")
    if optimize:
        frame = (f"east-north-up from {', '.join(f'{v:.7g}' for v in facts['datum'])} "
                 f"({facts['gnss_priors_used']} GNSS priors)" if facts["datum"]
                 else f"{facts['merged'][0]}'s frame")  # fmt: skip
        console.print(f"optimised in {facts['iterations']} iterations (error "
                      f"{facts['initial_error']:.4g} -> {facts['final_error']:.4g}; "
                      f"{facts['outlier_loops']} loop edges dropped as outliers); merged into "
                      f"{frame}: {', '.join(facts['merged'])}; TUM files in "
                      f"{folder}")  # fmt: skip
        if facts["unconnected"]:
            alone = ", ".join(facts["unconnected"])
            console.print("[yellow]not linked to the anchor by any verified loop closure "
                          f"(left in their own frames): {alone}")  # fmt: skip


def _datum(text: str) -> tuple[float, float, float]:
    """LAT,LON,ALT (degrees, degrees, m) from the command line."""
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(
            f"--datum {text!r}: expected LAT,LON,ALT, e.g. 48.137,11.575,520"
        ) from None
    return lat, lon, alt


@app.command()
def foxglove(
    index_dir: Annotated[Path, typer.Option("--index", help="Descriptor index folder.")],
    matches_dir: Annotated[Path, typer.Option("--matches", help="Its matches folder.")],
    out: Annotated[Path, typer.Option("--out", help="The MCAP file to write.")],
    clouds: Annotated[
        bool, typer.Option(help="Add the matched scans' point clouds, read from the logs.")
    ] = False,
    max_clouds: Annotated[int, typer.Option(help="--clouds: at most this many.")] = 200,
    session: Annotated[
        list[str] | None, typer.Option(help="Sessions shown (names or globs; repeat).")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Write a Foxglove view of an index and its matches: one MCAP to open in Foxglove.

    Each session's trajectory, and a line per match coloured by what it is (verified, true,
    false, unknown), as foxglove.SceneUpdate; with --clouds the matched scans as
    foxglove.PointCloud in the map frame.
    """
    from cvtstream.visualization import write_view

    view = write_view(index_dir, matches_dir, out, clouds=clouds, max_clouds=max_clouds,
                      sessions=session)  # fmt: skip
    if as_json:
        emit("summary", out=str(view.out), sessions=view.sessions, lines=view.lines,
             clouds=view.clouds, skipped_clouds=view.skipped_clouds,
             skipped_sessions=view.skipped_sessions,
             lines_without_pose=view.lines_without_pose, exit_code=0)  # fmt: skip
        return
    console.print(f"{view.out}: {len(view.sessions)} trajectories, {view.lines} match lines, "
                  f"{view.clouds} clouds")  # fmt: skip
    for reason in [*view.skipped_sessions, *view.skipped_clouds][:20]:
        err_console.print(f"[yellow]skipped: {reason}")


@app.command()
def report(
    index_dir: Annotated[
        list[Path], typer.Option("--index", help="Descriptor index (repeat: side by side).")
    ],
    matches_dir: Annotated[
        list[Path], typer.Option("--matches", help="Its matches folder (one per --index).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for report.json, .md and .html.")],
    radius: Annotated[float | None, typer.Option(help="True match within (m).")] = None,
    protocol: Annotated[EvalProtocol, typer.Option(help="Default radius.")] = EvalProtocol.nclt,
    logg3d: Annotated[
        bool, typer.Option(help="Loop closure by LoGG3D-Net's 3 m / 20 m rule.")
    ] = False,
    rotate_queries: Annotated[
        str | None,
        typer.Option(help="Yaw study: Recall@1 with queries turned by start:stop:step degrees."),
    ] = None,
    backend: Annotated[
        Backend, typer.Option(help="The yaw study's model runtime.", envvar="CVTSTREAM_BACKEND")
    ] = Backend.auto,
    as_json: JsonFlag = False,
) -> None:
    """Recall@N, Recall@1%, PR, F1max and AUC per session pair, per session and pooled.

    Several ``--index``/``--matches`` pairs (CVTNet, Scan Context, other weights) make one
    report with the models side by side, and each model's own beside it.
    """
    from cvtstream.evaluation.direction import pair_label
    from cvtstream.evaluation.report import render_markdown, side_by_side
    from cvtstream.pipeline import ReportStage, report_models

    if len(index_dir) != len(matches_dir):
        raise InvalidArgumentError("give one --matches folder for each --index")
    names = [p.name for p in index_dir]
    if len(set(names)) != len(names):
        names = [f"{p.name}-{i}" for i, p in enumerate(index_dir)]
    stage = ReportStage(out=out, radius=radius, protocol=protocol.value, logg3d=logg3d,
                        rotate_queries=rotate_queries, backend=backend.value)  # fmt: skip
    models = dict(zip(names, zip(index_dir, matches_dir, strict=True), strict=True))

    def study(name: str, pair: dict[str, Any]) -> None:
        if as_json:
            emit("yaw_study", model=name, query=pair["query"], db=pair["db"])
        else:
            console.print(f"yaw study ({name}): {pair_label(pair['query'], pair['db'])}")

    reports = report_models(models, stage, on_study=study, command=_command_line())
    if as_json:
        files = ["report.html", "report.md", "report.json"]
        emit("summary", out=out, files=[str(out / f) for f in files], models={
            name: {"pairs": len(rep["pairs"]), "ar1": rep["total"].get("ar1"),
                   "f1_max": (rep["total"].get("pr") or {}).get("f1_max"),
                   "auc": (rep["total"].get("pr") or {}).get("auc")}
            for name, rep in reports.items()
        }, exit_code=0)  # fmt: skip
        return
    if len(reports) == 1:
        ((name, only),) = reports.items()
        console.print(render_markdown(only, name))
        console.print(f"report: {out / 'report.html'}, {out / 'report.md'}, {out / 'report.json'}")
        return
    console.print(side_by_side(reports))
    console.print(f"report: {out / 'report.html'}, {out / 'report.md'} (each model's in {out}/)")


def _command_line() -> str:
    """The command as run, for a report's provenance."""
    import shlex

    return shlex.join(["cvtstream", *sys.argv[1:]])


def _print_epoch(record: dict[str, Any]) -> None:
    recall = record["recall_at_1"]
    shown = "-" if recall is None else f"{100 * recall:.1f} %"
    if record["epoch"] == 0:  # validation of the starting weights, before any step
        console.print(f"start: Recall@1 {shown}, {record['seconds']:.0f} s")
        return
    console.print(
        f"epoch {record['epoch']}: loss {record['loss']:.4f}, Recall@1 {shown}, "
        f"lr {record['lr']:.2e}, {record['seconds']:.0f} s"
    )


@app.command()
def train(
    logs: Annotated[
        list[Path] | None, typer.Argument(help="Training logs (files or folders).")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Checkpoint (*.pth.tar).")] = None,
    sessions: Annotated[
        list[Path] | None, typer.Option("--sessions", help="Training logs (older spelling).")
    ] = None,
    val: Annotated[
        list[Path] | None, typer.Option(help="Validation logs (Recall@1 picks the best).")
    ] = None,
    epochs: Annotated[int, typer.Option(help="Epochs (a run resumes from OUT.last).")] = 10,
    preset: Annotated[Preset, typer.Option(help="Projection preset.")] = OFFICIAL_NCLT,
    weights: Annotated[
        str | None, typer.Option(help="Start from these weights: a file, or a name.")
    ] = None,
    labels: Annotated[Labels, typer.Option(help="Positives by distance or overlap.")] = (
        Labels.distance
    ),
    mining: Annotated[
        Mining, typer.Option(help="Negatives: random, or half the hardest (each epoch).")
    ] = Mining.random,
    augment: Annotated[
        bool,
        typer.Option(help="Range noise, dropout, mount height/pitch, occlusion, per image."),
    ] = False,
    anchors_every: Annotated[int, typer.Option(help="Every N-th scan is an anchor.")] = 5,
    max_steps: Annotated[int | None, typer.Option(help="Tuples per epoch at most.")] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 5e-6,
    precision: Annotated[Precision, typer.Option(help="bf16: autocast.")] = Precision.auto,
    bev_head: Annotated[BevHead, typer.Option(help="BEV branch's NetVLAD.")] = BevHead.released,
    backend: Annotated[
        Backend, typer.Option(help="Runtime of the validation embedding (auto: torch).")
    ] = Backend.auto,
    patience: Annotated[
        int | None, typer.Option(help="Stop after N epochs without a better --val Recall@1.")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Train CVTNet on your logs: labels from their poses, the paper's loss, released format."""
    from rich.progress import Progress

    from cvtstream.training.trainer import TrainConfig, check_inputs
    from cvtstream.training.trainer import train as run_training

    if out is None:
        raise InvalidArgumentError("train needs --out, the checkpoint to write")
    training = [*(logs or []), *(sessions or [])]
    if not training:
        raise InvalidArgumentError("train needs training logs: cvtstream train LOGS... --out M")
    options: dict[str, Any] = {
        "sessions": training, "out": out, "val": val or [], "epochs": epochs,
        "preset": preset.value, "weights": weights, "labels": labels.value,
        "anchors_every": anchors_every, "max_steps": max_steps, "lr": lr,
        "precision": precision.value, "bev_head": bev_head.value, "backend": backend.value,
        "patience": patience, "mining": mining.value, "augment": {} if augment else None,
    }  # fmt: skip
    config = TrainConfig(**options)  # checked there, with one-line errors
    check_inputs(config)
    if as_json:
        done = run_training(config, on_epoch=lambda record: emit("epoch", **record))
        emit("summary", out=out, last=f"{out}.last", best_epoch=done.best_epoch,
             best_recall_at_1=done.best_recall, epochs_run=done.epochs_run,
             stopped_early=done.stopped_early, without_positives=done.without_positives,
             device=done.device, exit_code=0)  # fmt: skip
        return
    with Progress(console=err_console) as bar:
        task = bar.add_task("training", total=None)

        def step(done: int, total: int, loss: float) -> None:
            bar.update(task, completed=done, total=total, description=f"loss {loss:.3f}")

        result = run_training(config, on_step=step, on_epoch=_print_epoch)
    if result.without_positives:
        console.print("[yellow]no scan of these sessions has a positive within "
                      f"{config.positive_m} m (they gave negatives only): "
                      f"{', '.join(result.without_positives)}")  # fmt: skip
    best = "-" if result.best_recall is None else f"{100 * result.best_recall:.1f} %"
    stopped = (
        f"; stopped: {patience} epochs without a better Recall@1" if result.stopped_early else ""
    )
    which = f"epoch {result.best_epoch}"
    if result.best_epoch == 0:
        which = "the start: no epoch beat it"
    console.print(f"best: {which} (Recall@1 {best}) -> {out}; latest -> {out}.last{stopped}")


weights_app = typer.Typer(help="Named CVTNet weights: --weights NAME, checked by sha256.",
                          no_args_is_help=True)  # fmt: skip
app.add_typer(weights_app, name="weights")


@weights_app.command("list")
def weights_list(as_json: JsonFlag = False) -> None:
    """The known names: where each comes from, its preset, and whether it is here."""
    from cvtstream.models.registry import known_weights, weights_dir

    folder = weights_dir()
    table = Table("name", "preset", "here", "sha256", "source", box=None, pad_edge=False)
    for entry in known_weights().values():
        here = (folder / entry.file).is_file()
        if as_json:
            emit("weights", name=entry.name, preset=entry.preset, here=here, sha256=entry.sha256,
                 source=entry.source, file=str(folder / entry.file))  # fmt: skip
        else:
            table.add_row(entry.name, entry.preset, "yes" if here else "no",
                          (entry.sha256 or "-")[:16], entry.source)  # fmt: skip
    if not as_json:
        console.print(table)
        console.print(f"weights folder: {folder}")


@weights_app.command("add")
def weights_add(
    name: Annotated[str, typer.Argument(help="The name to give (or a known one).")],
    file: Annotated[Path, typer.Argument(help="The checkpoint (*.pth.tar).")],
    preset: Annotated[
        Preset | None,
        typer.Option(help="Projection preset it was trained with (default: the file's own)."),
    ] = None,
    source: Annotated[str, typer.Option(help="Where the file comes from.")] = "",
    as_json: JsonFlag = False,
) -> None:
    """Keep a checkpoint under a name: copied into the weights folder, its sha256 recorded."""
    from cvtstream.models.checkpoints import read_checkpoint
    from cvtstream.models.registry import add_weights

    read_checkpoint(file)  # a CVTNet checkpoint, or a one-line error now rather than at use
    entry = add_weights(name, file, preset=None if preset is None else preset.value,
                        source=source)  # fmt: skip
    if as_json:
        emit("summary", name=entry.name, sha256=entry.sha256, preset=entry.preset, exit_code=0)
        return
    console.print(f"weights {entry.name}: sha256 {entry.sha256}, preset {entry.preset}")


@app.command()
def export(
    out: Annotated[
        Path | None, typer.Option("--out", help="File to write (.pt for TorchScript, .onnx).")
    ] = None,
    target: Annotated[
        Path | None, typer.Argument(help="The same as --out (the older spelling).")
    ] = None,
    weights: Annotated[
        str | None,
        typer.Option(help="CVTNet checkpoint: a file or a name; none: random weights."),
    ] = None,
    fmt: Annotated[ExportFormat, typer.Option("--format", help="Output format.")] = (
        ExportFormat.torchscript
    ),
    batch: Annotated[
        int | None, typer.Option(help="Fixed batch size (ONNX); default: dynamic.")
    ] = None,
) -> None:
    """Export CVTNet for C++ / ROS deployment, checked against the eager model."""
    from cvtstream.models.export import export_model
    from cvtstream.models.registry import resolve_named

    if (out is None) == (target is None):
        raise InvalidArgumentError("give the file to write once: --out FILE")
    named = resolve_named(weights) if weights is not None else None
    path = export_model(named[0] if named else weights, fmt.value, out or target, batch=batch)  # type: ignore[arg-type]
    console.print(f"wrote {path} ({fmt.value}, {path.stat().st_size / 1e6:.1f} MB)")


def _error(message: str, code: int) -> None:
    """One line on stderr, and with --json the same as an ``error`` object on stdout."""
    from rich.markup import escape

    err_console.print(f"[red]error:[/] {escape(message)}", highlight=False)
    if _wants_json():
        emit("error", message=message, exit_code=code)
    sys.exit(code)


def main() -> None:
    """Console entry point: library errors become one line; exit 2 for usage, 1 for inputs."""
    try:
        code = app(prog_name="cvtstream", standalone_mode=False)
    except typer.Abort:  # ^C at a prompt
        sys.exit(130)
    except typer.TyperException as exc:  # usage errors: click's boxed report as one line
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "cvtstream"
        if exc.format_message():  # empty when the help was shown instead (no arguments)
            _error(f"{exc.format_message()} (see {where} --help)", getattr(exc, "exit_code", 2))
        sys.exit(getattr(exc, "exit_code", 2))
    except (ConfigError, InvalidArgumentError) as exc:
        _error(str(exc), 2)
    except CvtstreamError as exc:
        _error(str(exc), 1)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
