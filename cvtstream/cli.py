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
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from cvtstream.errors import ConfigError, CvtstreamError, InvalidArgumentError

app = typer.Typer(
    name="cvtstream",
    help="LiDAR place recognition (CVTNet) over MCAP fleet logs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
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


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Say more.")] = False,
) -> None:
    _setup_logging(verbose)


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
    """Say what a log holds: topics, point clouds, pose sources, time span, damage."""
    from cvtstream.sources.discovery import expand_paths
    from cvtstream.sources.inspection import LogInspection, inspect_log

    logs, missing = expand_paths(files)
    failed = False
    for problem in missing:
        err_console.print(f"[red]error:[/] {problem}")
        failed = True
    for logfile in logs:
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
    limit: Annotated[int, typer.Option(help="Rows to print (0: all).")] = 20,
) -> None:
    """Decode every scan and print one line per scan with its pose."""
    from cvtstream.sources.scans import read_scans

    reader = read_scans(paths, topic=topic, poses=poses)
    table = Table("session", "topic", "seq", "stamp s", "points", "x", "y", "z", box=None)
    for i, scan in enumerate(reader):
        if limit and i >= limit:
            continue
        xyz = scan.pose[:3, 3] if scan.pose is not None else None
        table.add_row(
            scan.session,
            scan.topic,
            str(scan.seq),
            _ns_to_s(scan.stamp_ns),
            str(scan.num_points),
            *(f"{v:.2f}" for v in xyz) if xyz is not None else ("-", "-", "-"),
        )
    console.print(table)
    _print_read_report(reader.report)
    raise typer.Exit(1 if reader.report.failed or any(r.damage for r in reader.report.logs) else 0)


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


class DatasetKind(str, Enum):
    kitti = "kitti"
    nclt = "nclt"
    pcd = "pcd"


@app.command()
def convert(
    kind: Annotated[DatasetKind, typer.Argument(help="Dataset layout of SRC.")],
    src: Annotated[Path, typer.Argument(help="Folder of .bin or .pcd scans.")],
    out: Annotated[Path, typer.Option("--out", help="Session log to write (.mcap).")],
    poses: Annotated[Path | None, typer.Option(help="Pose file (KITTI, NCLT, TUM, CSV).")] = None,
    calib: Annotated[Path | None, typer.Option(help="KITTI calib.txt (Tr: velo->cam).")] = None,
    times: Annotated[Path | None, typer.Option(help="KITTI times.txt.")] = None,
    start_ns: Annotated[int, typer.Option(help="Time of the first scan, ns.")] = 0,
    axes: Annotated[str, typer.Option(help="NCLT axes: flu | released.")] = "flu",
) -> None:
    """Turn a KITTI, NCLT or PCD folder into a ROS 2 MCAP session."""
    from cvtstream.sources.datasets import convert as convert_dataset

    options: dict[str, Any] = {"start_ns": start_ns}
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
    sensor: Annotated[str, typer.Option(help="hdl32e | hdl64e | vlp16 | os1-128")] = "hdl32e",
    seed: Annotated[int, typer.Option(help="Same seed, same town, same logs.")] = 0,
    gnss: Annotated[bool, typer.Option(help="Also record a NavSatFix topic.")] = False,
    blocks: Annotated[
        int | None, typer.Option(help="Town size in blocks a side (default: by route length).")
    ] = None,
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
        sensor=sensor,
        seed=seed,
        gnss=gnss,
        blocks=blocks,
    )
    columns = (*Progress.get_default_columns()[:1], BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TimeRemainingColumn(), console=err_console) as bar:
        task = bar.add_task(f"synth {sensor}", total=sessions * scans_per_session)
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


class ExportFormat(str, Enum):
    torchscript = "torchscript"
    onnx = "onnx"


@app.command()
def export(
    out: Annotated[Path, typer.Argument(help="File to write (.pt for TorchScript, .onnx).")],
    weights: Annotated[
        Path | None, typer.Option(help="CVTNet checkpoint (*.pth.tar); none: random weights.")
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

    path = export_model(weights, fmt.value, out, batch=batch)
    console.print(f"wrote {path} ({fmt.value}, {path.stat().st_size / 1e6:.1f} MB)")


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the demo fleet and its outputs.")] = Path(
        "demo-output"
    ),
    weights: Annotated[
        Path | None, typer.Option(help="CVTNet checkpoint; none: random weights (labelled).")
    ] = None,
    precision: Annotated[str, typer.Option(help="auto | fp32 | bf16")] = "auto",
) -> None:
    """Simulate the demo fleet, inspect it, decode every scan, project it and embed it."""
    import time

    import numpy as np

    from cvtstream.atomic import atomic_file, write_text_atomic
    from cvtstream.models.embedder import load_model
    from cvtstream.models.scancontext import ScanContextModel
    from cvtstream.projection import project_batch, scan_context
    from cvtstream.sources.inspection import inspect_log
    from cvtstream.sources.scans import read_scans
    from cvtstream.synth import FleetConfig, write_fleet

    config = FleetConfig(sessions=3, scans_per_session=40, sensor="vlp16", seed=7)
    preset_name = config.sensor_model().projection_preset
    fleet = out / "fleet"
    logs = sorted(fleet.glob("*.mcap")) if fleet.is_dir() else []
    if len(logs) != config.sessions:
        console.print(f"writing the demo fleet to {fleet} ...")
        logs = [log.path for log in write_fleet(fleet, config)]
    inspections = [inspect_log(p) for p in logs]
    for info in inspections:
        _print_inspection(info)

    model = load_model(weights, precision=precision)
    context_model = ScanContextModel()
    reader = read_scans(fleet)
    rows: list[dict[str, Any]] = []
    cvtnet_parts, context_parts = [], []
    timings = {"project": 0.0, "embed": 0.0}
    batch: list[Any] = []

    def flush() -> None:
        clock = time.perf_counter()
        images = project_batch([s.points for s in batch], preset_name)
        projected = time.perf_counter()
        cvtnet_parts.append(model.embed(images))
        timings["project"] += projected - clock
        timings["embed"] += time.perf_counter() - projected
        context_parts.append(context_model.embed(np.stack([scan_context(s.points) for s in batch])))
        batch.clear()

    for scan in reader:  # streamed in batches of 16: only descriptors are kept
        rows.append(
            {
                "session": scan.session,
                "topic": scan.topic,
                "seq": scan.seq,
                "stamp_ns": scan.stamp_ns,
                "num_points": scan.num_points,
                "position": scan.pose[:3, 3].tolist() if scan.pose is not None else None,
            }
        )
        batch.append(scan)
        if len(batch) == 16:
            flush()
    if batch:
        flush()
    console.rule("[bold]scans")
    _print_read_report(reader.report)
    cvtnet = np.concatenate(cvtnet_parts)
    context = np.concatenate(context_parts)
    n = len(rows)
    label = "random weights: descriptors are meaningless" if model.random_init else str(weights)
    console.print(
        f"projection ({preset_name}): {1e3 * timings['project'] / n:.1f} ms/scan; "
        f"CVTNet ({model.precision}, {label}): {1e3 * timings['embed'] / n:.1f} ms/scan"
    )
    report_path = out / "inspect.json"
    scans_path = out / "scans.jsonl"
    descriptors_path = out / "descriptors.npz"
    write_text_atomic(report_path, json.dumps([i.to_dict() for i in inspections], indent=1))
    write_text_atomic(scans_path, "".join(json.dumps(r) + "\n" for r in rows))
    with atomic_file(descriptors_path) as f:
        np.savez(
            f,
            session=np.array([r["session"] for r in rows]),
            seq=np.array([r["seq"] for r in rows]),
            cvtnet=cvtnet,
            scancontext=context,
            metadata=json.dumps(model.metadata, default=str),
        )
    console.print(
        f"\n[bold green]demo done:[/] {n} scans from {len(logs)} logs decoded, projected and "
        f"embedded.\n  logs:        {fleet}/\n  inspection:  {report_path}\n"
        f"  scans:       {scans_path}\n  descriptors: {descriptors_path} "
        f"(CVTNet {cvtnet.shape[1]}-d, Scan Context {context.shape[1]}-d)"
    )


def main() -> None:
    """Console entry point: library errors become one line; exit 2 for usage, 1 for inputs."""
    try:
        app()
    except (ConfigError, InvalidArgumentError) as exc:
        err_console.print(f"[red]error:[/] {exc}")
        sys.exit(2)
    except CvtstreamError as exc:
        err_console.print(f"[red]error:[/] {exc}")
        sys.exit(1)


if __name__ == "__main__":
    main()
