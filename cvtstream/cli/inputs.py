"""Commands that make the logs and tables others read: ``convert``, ``synth`` and ``import``."""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cvtstream.choices import Axes, DatasetKind, Distance, World
from cvtstream.cli.choices import HDL32E, Sensor
from cvtstream.cli.output import JsonFlag, console, count, emit, err_console


def convert(
    kind: Annotated[
        DatasetKind, typer.Argument(help="Dataset layout of SRC, or rosbag for a bag.")
    ],
    src: Annotated[
        Path,
        typer.Argument(help="Folder of .bin or .pcd scans; a .bag or rosbag2 folder (rosbag)."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Session log to write (.mcap).")],
    poses: Annotated[Path | None, typer.Option(help="Pose file (KITTI, NCLT, TUM, CSV).")] = None,
    calib: Annotated[Path | None, typer.Option(help="KITTI calib.txt (Tr: velo->cam).")] = None,
    times: Annotated[Path | None, typer.Option(help="KITTI times.txt.")] = None,
    start_ns: Annotated[
        int | None, typer.Option(help="Time of the first scan, ns (KITTI, PCD; default 0).")
    ] = None,
    axes: Annotated[Axes, typer.Option(help="NCLT axes.")] = "flu",
) -> None:
    """Turn a KITTI, NCLT or PCD folder into a ROS 2 MCAP session; ``rosbag``: copy a ROS 1
    .bag or a rosbag2 .db3 folder into an MCAP log, every topic as it is."""
    from cvtstream.pipeline.convert import ConvertStage, run_convert

    result = run_convert(ConvertStage(kind=kind, src=src, out=out, poses=poses, calib=calib,
                                      times=times, start_ns=start_ns, axes=axes))  # fmt: skip
    if result.messages is not None:
        console.print(f"wrote {result.out}: {result.messages} messages, {result.scans} point "
                      "clouds")  # fmt: skip
        for damage in result.damage:
            err_console.print(f"[red]damage:[/] {src}: {damage}")
        raise typer.Exit(1 if result.damage else 0)
    console.print(
        f"wrote {result.out}: {count(result.scans, 'scan')} ({result.with_pose} with pose, "
        f"{result.without_pose} without, {result.skipped} skipped)"
    )
    raise typer.Exit(1 if result.skipped else 0)


def synth(
    out: Annotated[Path, typer.Option("--out", help="Folder to write the session logs into.")],
    sessions: Annotated[int, typer.Option(help="Sessions (logs) to drive.")] = 3,
    scans_per_session: Annotated[
        int | None,
        typer.Option(
            help="Sweeps per session (10 Hz; default 100, with --route as many as its frames "
            "last: then a cap).",
            show_default=False,
        ),
    ] = None,
    sensor: Annotated[Sensor, typer.Option(help="LiDAR to simulate.")] = HDL32E,
    seed: Annotated[int, typer.Option(help="Same seed, same town, same logs.")] = 0,
    gnss: Annotated[bool, typer.Option(help="Also record a NavSatFix topic.")] = False,
    blocks: Annotated[
        int | None, typer.Option(help="Town size in blocks a side (default: by route length).")
    ] = None,
    world: Annotated[
        World,
        typer.Option(
            help="classic: the clean town; realistic: traffic, people, irregular facades, "
            "gardens, road works, a sensor mount per vehicle."
        ),
    ] = "classic",
    route: Annotated[
        Path | None,
        typer.Option(
            help="Drive a real trajectory (KITTI, TUM or CSV pose file): the town is generated "
            "around it and its own revisits become the fleet's.",
            show_default=False,
        ),
    ] = None,
    frames: Annotated[
        list[str] | None,
        typer.Option(
            help="With --route: one session's frames, FIRST-LAST (repeat it; default: the "
            "route cut into --sessions equal parts).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Simulate a fleet: sessions driving one procedural town, written as ROS 2 MCAP logs.

    Session 0 drives a route; the others revisit it (reverse, other lane, partly, again), with
    parked cars, trees and a few buildings changed between days. With --route the sessions
    drive a real trajectory, cut by --frames (as KITTI's benchmarks cut 00 into 0-2999 and
    3200-4540), and its loops and reverse passes are the revisits.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from cvtstream.pipeline.synth import SynthStage, run_synth

    given = {} if scans_per_session is None else {"scans_per_session": scans_per_session}
    stage = SynthStage(out=out, sessions=sessions, sensor=sensor.value, seed=seed, gnss=gnss,
                       blocks=blocks, world=world, route=route,
                       frames=None if not frames else tuple(frames), **given)  # fmt: skip
    columns = (*Progress.get_default_columns()[:1], BarColumn(), MofNCompleteColumn())
    with Progress(*columns, TimeRemainingColumn(), console=err_console) as bar:
        task = bar.add_task(f"synth {sensor.value}", total=stage.total_scans())
        result = run_synth(stage, progress=lambda n: bar.advance(task, n))
    table = Table("log", "kind", "scans", "route m", "lane", "start (UTC)", box=None)
    for log in result.logs:
        start = datetime.fromtimestamp(log.start_ns / 1e9, tz=timezone.utc)
        table.add_row(str(log.path), log.kind, str(log.scans), f"{log.route_m:.0f}",
                      "-" if log.kind == "route" else "inner" if log.lane == 0 else "outer",
                      start.strftime("%Y-%m-%d %H:%M:%S"))  # fmt: skip
    console.print(table)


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
        Distance,
        typer.Option(help="How the method compares: l2, or cosine (L2-normalised on import)."),
    ] = "l2",
    as_json: JsonFlag = False,
) -> None:
    """Import another method's descriptors as an index: match, report and the API then use it
    as any index. A session imported again replaces its rows; an index of another model is
    refused."""
    from cvtstream.store.importer import import_descriptors

    result = import_descriptors(table, out, model=model, distance=distance)
    if as_json:
        emit("summary", **result.summary(), exit_code=0)
        return
    sessions = ", ".join(
        f"{name} ({rows} row{'' if rows == 1 else 's'}"
        f"{', replaced' if name in result.replaced else ''})"
        for name, rows in result.sessions.items()
    )
    console.print(f"{result.index}: {count(result.rows, 'descriptor')} of {result.model} "
                  f"(dimension {result.dim}, {result.distance}) in {sessions}")  # fmt: skip
    if result.ignored_columns:
        err_console.print(f"[yellow]columns not used: {', '.join(result.ignored_columns)}")
