"""Commands that turn matches into maps and views: ``posegraph``, ``poses`` and ``foxglove``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cvtstream.choices import TrajectoryFormat
from cvtstream.cli.output import JsonFlag, console, count, emit, err_console
from cvtstream.cli.stage_file import LogsRoot
from cvtstream.errors import ConfigError


def _datum(text: str) -> tuple[float, float, float]:
    """LAT,LON,ALT (degrees, degrees, m) from the command line."""
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(
            f"--datum {text!r}: expected LAT,LON,ALT, e.g. 48.137,11.575,520"
        ) from None
    return lat, lon, alt


def posegraph(
    index_dir: Annotated[Path, typer.Option("--index", help="Descriptor index folder.")],
    matches_dir: Annotated[
        Path, typer.Option("--matches", help="Matches folder made with match --verify.")
    ],
    out: Annotated[Path, typer.Option("--out", help="The g2o file to write: the graph as built.")],
    session: Annotated[
        list[str] | None, typer.Option(help="Sessions in the graph (names or globs; repeat).")
    ] = None,
    optimize: Annotated[
        bool,
        typer.Option(help="Solve it with GTSAM: OUT-optimized.g2o and a TUM file per session."),
    ] = False,
    anchor: Annotated[
        str | None, typer.Option(help="--optimize: the session whose frame is kept.")
    ] = None,
    tum_dir: Annotated[
        Path | None,
        typer.Option(
            help="--optimize: folder for SESSION.tum (default: OUT's stem + '-tum' "
            "beside it, e.g. graph-tum/ for graph.g2o)."
        ),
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
    logs: LogsRoot = None,
    as_json: JsonFlag = False,
) -> None:
    """Write the pose graph of an index and its verified loop closures as g2o.

    A vertex per posed scan (VERTEX_SE3:QUAT, the index's poses), odometry edges between a
    session's consecutive scans and a loop edge per verified match (EDGE_SE3:QUAT, information
    from the fitness). The matches must come from match --verify. Beside OUT, OUT's stem +
    -vertices.csv names the scan behind each vertex. With --optimize (pip install
    'cvtstream[optimize]') the sessions are merged into the anchor's frame through their loop
    edges and solved: the same graph with the optimised values goes to the stem +
    -optimized.g2o, and a TUM file per session to the stem + -tum/ (for --out graph.g2o:
    graph-vertices.csv, graph-optimized.g2o, graph-tum/). With --gnss, fixes read from the
    logs hold the graph instead of the anchor, and the poses are east-north-up metres from
    the datum.
    """
    from cvtstream.pipeline.posegraph import PosegraphStage, run_posegraph
    from cvtstream.posegraph import GnssSettings

    if gnss is None and (datum is not None or gnss_sigma is not None):
        raise ConfigError("--datum and --gnss-sigma need --gnss TOPIC")
    priors = None if gnss is None else GnssSettings(
        topic=gnss, every_s=gnss_every, sigma_m=gnss_sigma, datum=_datum(datum) if datum else None
    )  # fmt: skip
    stage = PosegraphStage(
        index=index_dir, matches=matches_dir, out=out, sessions=session, optimize=optimize,
        anchor=anchor, tum_dir=tum_dir, gnss=priors, logs=logs,
    )  # fmt: skip
    result = run_posegraph(stage)
    facts = result.summary()
    if as_json:
        emit("summary", **facts, exit_code=0)
        return
    edges = (f"{count(facts['odometry_edges'], 'odometry edge')} and "
             f"{count(facts['loop_edges'], 'loop edge')}")  # fmt: skip
    console.print(f"{out}: {count(facts['vertices'], 'vertex', 'vertices')} in "
                  f"{count(len(facts['sessions']), 'session')}, {edges}; vertex map "
                  f"{facts['vertex_map']}", markup=False)  # fmt: skip
    for reason, n in result.graph.skipped.items():
        console.print(f"  skipped {n}: {reason}", markup=False)
    for name, problem in facts.get("gnss_problems", {}).items():
        err_console.print(f"{name}: {problem}", style="yellow", markup=False)
    if result.solved is None:
        return
    frame = (f"east-north-up from {', '.join(f'{v:.7g}' for v in facts['datum'])} "
             f"({count(facts['gnss_priors_used'], 'GNSS prior')})" if facts["datum"]
             else f"{facts['merged'][0]}'s frame")  # fmt: skip
    sigmas = facts["odometry_noise"]
    console.print(f"optimised in {count(facts['iterations'], 'iteration')} (error "
                  f"{facts['initial_error']:.4g} -> {facts['final_error']:.4g}; "
                  f"{count(facts['outlier_loops'], 'loop edge')} dropped as outliers; odometry "
                  f"sigmas a step {sigmas['xy_m']:.3g} m, {sigmas['z_m']:.3g} m up, "
                  f"{sigmas['yaw_deg']:.3g} deg yaw, {sigmas['tilt_deg']:.3g} deg tilt); merged "
                  f"into {frame}: {', '.join(facts['merged'])}; solved graph "
                  f"{facts['optimized_out']}, TUM files in {stage.tum_folder}",
                  markup=False)  # fmt: skip
    if facts["unconnected"]:
        alone = ", ".join(facts["unconnected"])
        err_console.print("not linked to the anchor by any verified loop closure "
                          f"(left in their own frames): {alone}", style="yellow",
                          markup=False)  # fmt: skip


def poses(
    out: Annotated[Path, typer.Option("--out", help="Folder for one file per session.")],
    logs: Annotated[
        list[str] | None,
        typer.Argument(
            help="Logs (files, folders, globs) to read the poses from.", show_default=False
        ),
    ] = None,
    index_dir: Annotated[
        Path | None, typer.Option("--index", help="Export an index's scan poses instead.")
    ] = None,
    graph: Annotated[
        Path | None,
        typer.Option(help="Export a g2o file posegraph wrote (built or -optimized) instead."),
    ] = None,
    pose_source: Annotated[
        str, typer.Option("--poses", help="LOGS: the pose source (auto, tf, topic:/name, ...).")
    ] = "auto",
    fmt: Annotated[
        TrajectoryFormat, typer.Option("--format", help="tum (stamped) or kitti (3x4 a line).")
    ] = "tum",
    session: Annotated[
        list[str] | None, typer.Option(help="Sessions to export (names or globs; repeat).")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Export each session's trajectory as TUM or KITTI files, for evo.

    From logs with any pose source (the ground truth, the odometry) at every scan's stamp,
    from an index (the poses it was indexed with), or from a pose graph's g2o file (the
    optimised one included), one SESSION.tum or SESSION.kitti per session in OUT.

    cvtstream poses fleet/ --poses topic:/ground_truth/pose --out gt

    cvtstream poses --graph graph-optimized.g2o --out opt

    evo_ape tum gt/00-base.tum opt/00-base.tum
    """
    from cvtstream.pipeline.poses import PosesStage, export_poses

    stage = PosesStage(out=out, format=fmt, index=index_dir, logs=logs or None, poses=pose_source,
                       graph=graph, sessions=session)  # fmt: skip
    result = export_poses(stage)
    facts = result.summary()
    for problem in result.problems:
        err_console.print(problem, style="yellow", markup=False)
    if as_json:
        emit("summary", **facts, exit_code=1 if result.problems else 0)
    else:
        total = sum(result.poses.values())
        files = count(len(result.files), f"{fmt.upper()} file")
        console.print(f"{out}: {files}, {count(total, 'pose')}", markup=False)
        for reason, n in result.skipped.items():
            console.print(f"  skipped {n}: {reason}", markup=False)
    if result.problems:
        raise typer.Exit(1)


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
    logs: LogsRoot = None,
    as_json: JsonFlag = False,
) -> None:
    """Write a Foxglove view of an index and its matches: one MCAP to open in Foxglove.

    Each session's trajectory, and a line per match coloured by what it is (verified, true,
    false, unknown), as foxglove.SceneUpdate; with --clouds the matched scans as
    foxglove.PointCloud in the map frame.

    Beside OUT goes a Foxglove layout, OUT's name with .layout.json for .mcap (view.mcap:
    view.layout.json): import it (Layouts, Import from file) for a 3D panel showing every
    topic of the view and the match lines' messages, without arranging panels.
    """
    from cvtstream.pipeline.foxglove import FoxgloveStage, run_foxglove

    stage = FoxgloveStage(index=index_dir, matches=matches_dir, out=out, clouds=clouds,
                          max_clouds=max_clouds, sessions=session, logs=logs)  # fmt: skip
    view = run_foxglove(stage)
    if as_json:
        emit("summary", **view.summary(), exit_code=0)
        return
    console.print(f"{view.out}: {count(len(view.sessions), 'trajectory', 'trajectories')}, "
                  f"{count(view.lines, 'match line')}, {count(view.clouds, 'cloud')}; Foxglove "
                  f"layout: {view.layout}")  # fmt: skip
    for reason in [*view.skipped_sessions, *view.skipped_clouds][:20]:
        err_console.print(f"[yellow]skipped: {reason}")
