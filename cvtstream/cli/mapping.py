"""Commands that turn matches into maps and views: ``posegraph`` and ``foxglove``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cvtstream.cli.output import JsonFlag, console, emit, err_console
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
        Path | None,
        typer.Option(help="--optimize: folder for SESSION.tum (default: OUT's name + '-tum')."),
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

    A vertex per posed scan (VERTEX_SE3:QUAT), odometry edges between a session's consecutive
    scans and a loop edge per verified match (EDGE_SE3:QUAT, information from the fitness).
    With --optimize (pip install 'cvtstream[optimize]'), the sessions are merged into the
    anchor's frame through their loop edges and solved; the optimised poses are written as
    g2o values and a TUM file per session. With --gnss, fixes read from the logs hold the
    graph instead of the anchor, and the poses are east-north-up metres from the datum.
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
    edges = f"{facts['odometry_edges']} odometry and {facts['loop_edges']} loop edges"
    console.print(f"{out}: {facts['vertices']} vertices in {len(facts['sessions'])} sessions, "
                  f"{edges}")  # fmt: skip
    for reason, n in result.graph.skipped.items():
        console.print(f"  skipped {n}: {reason}")
    for name, problem in facts.get("gnss_problems", {}).items():
        console.print(f"[yellow]{name}: {problem}")
    if result.solved is None:
        return
    frame = (f"east-north-up from {', '.join(f'{v:.7g}' for v in facts['datum'])} "
             f"({facts['gnss_priors_used']} GNSS priors)" if facts["datum"]
             else f"{facts['merged'][0]}'s frame")  # fmt: skip
    console.print(f"optimised in {facts['iterations']} iterations (error "
                  f"{facts['initial_error']:.4g} -> {facts['final_error']:.4g}; "
                  f"{facts['outlier_loops']} loop edges dropped as outliers); merged into "
                  f"{frame}: {', '.join(facts['merged'])}; TUM files in "
                  f"{stage.tum_folder}")  # fmt: skip
    if facts["unconnected"]:
        alone = ", ".join(facts["unconnected"])
        console.print("[yellow]not linked to the anchor by any verified loop closure "
                      f"(left in their own frames): {alone}")  # fmt: skip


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
    """
    from cvtstream.pipeline.foxglove import FoxgloveStage, run_foxglove

    stage = FoxgloveStage(index=index_dir, matches=matches_dir, out=out, clouds=clouds,
                          max_clouds=max_clouds, sessions=session, logs=logs)  # fmt: skip
    view = run_foxglove(stage)
    if as_json:
        emit("summary", **view.summary(), exit_code=0)
        return
    console.print(f"{view.out}: {len(view.sessions)} trajectories, {view.lines} match lines, "
                  f"{view.clouds} clouds")  # fmt: skip
    for reason in [*view.skipped_sessions, *view.skipped_clouds][:20]:
        err_console.print(f"[yellow]skipped: {reason}")
