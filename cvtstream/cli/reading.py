"""Commands that read logs and say what they hold: ``inspect`` and ``scans``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from cvtstream.cli.output import JsonFlag, console, count, emit, err_console, fixed, ns_to_s

if TYPE_CHECKING:
    from cvtstream.sources.inspection import LogInspection
    from cvtstream.sources.read_report import ReadReport


def _print_inspection(info: LogInspection) -> None:
    console.rule(f"[bold]{info.path}")
    if info.error:
        console.print(f"[red]error:[/] {info.error}")
        return
    span = (
        f"{ns_to_s(info.start_ns)} .. {ns_to_s(info.end_ns)} s "
        f"({((info.end_ns or 0) - (info.start_ns or 0)) / 1e9:.2f} s)"
        if info.start_ns is not None
        else "no messages"
    )
    summary = "yes" if info.summary else "no"
    note = f" ({info.summary_note})" if info.summary_note else ""
    console.print(
        f"{(info.size_bytes or 0) / 1e6:.1f} MB, summary: {summary}{note}, read: {info.read_mode}, "
        f"{count(info.messages, 'message')}, time {span}"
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


def inspect(
    files: Annotated[
        list[Path],
        typer.Argument(help="Logs (.mcap, .bag, rosbag2 .db3 folders), folders or globs."),
    ],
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


def scans(
    paths: Annotated[
        list[Path],
        typer.Argument(help="Logs (.mcap, .bag, rosbag2 .db3 folders), folders or globs."),
    ],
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
                ns_to_s(scan.stamp_ns),
                str(scan.num_points),
                *(fixed(float(v)) for v in xyz) if xyz is not None else ("-", "-", "-"),
            )
        if limit and i + 1 >= limit:
            stopped = True  # the rest is not decoded: --limit is for a quick look
            break
    code = 1 if reader.report.failed or reader.report.damage else 0
    if as_json:
        logs = [r.summary() for r in reader.report.logs]
        emit("summary", logs=logs,
             failed=reader.report.failed, stopped_at_limit=stopped, exit_code=code)  # fmt: skip
        raise typer.Exit(code)
    console.print(table)
    _print_read_report(reader.report)
    if stopped:
        console.print(f"stopped after {count(limit, 'scan')} (--limit 0 reads every scan)")
    raise typer.Exit(code)


def _print_read_report(report: ReadReport) -> None:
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
