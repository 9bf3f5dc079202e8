"""The ``match`` command: each query session's nearest database scans, optionally verified."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cvtstream.choices import DEFAULT_TOP_K, Against, EngineKind, SearchMethod
from cvtstream.cli.output import JsonFlag, console, count, emit, err_console
from cvtstream.cli.stage_file import ConfigFile, LogsRoot, layered, validated
from cvtstream.errors import ConfigError

if TYPE_CHECKING:
    from collections.abc import Callable

    import pyarrow as pa

    from cvtstream.pipeline import MatchResult
    from cvtstream.retrieval import TaskResult


def _part_printer() -> Callable[[TaskResult], None]:
    """One line per query session searched, for the first few."""
    shown = [0]

    def show(done: TaskResult) -> None:
        shown[0] += 1
        dbs = done.task.dbs
        named = ", ".join(dbs) if len(dbs) <= 5 else f"{len(dbs)} sessions"
        if shown[0] <= 20:
            found = count(done.table.num_rows, "match", "matches")
            console.print(f"{done.task.query}: {found} against {named} "
                          f"({done.method}){_verified_note(done.table)}")  # fmt: skip

    return show


def verify_counts(table: pa.Table) -> dict[str, int]:
    """How many candidates of a matches table verification verified, rejected or could not
    check (empty when it was not verified)."""
    status = [s for s in table.column("verify_status").to_pylist() if s is not None]
    return {k: status.count(k) for k in ("verified", "rejected", "unverifiable")} if status else {}


def _verified_note(table: pa.Table) -> str:
    counts = verify_counts(table)
    if not counts:
        return ""
    return "; " + ", ".join(f"{n} {k}" for k, n in counts.items())


def print_match_result(result: MatchResult) -> None:
    recall = result.recall
    note = ""
    if recall.get("recall_sample"):
        sampled = count(recall["recall_sample"], "sampled query", "sampled queries")
        note = (f"; against exact search on {sampled}: "
                f"Recall@1 {recall['recall_at_1_vs_exact']:.3f}, top-k overlap "
                f"{recall['recall_vs_exact']:.3f}")  # fmt: skip
    nodes = f" on {count(len(result.nodes), 'Ray node')}" if result.nodes else ""
    console.print(
        f"{count(len(result.queries), 'query session')}: {result.searched} searched now{nodes} "
        f"({count(result.rows, 'match', 'matches')}), {result.already_done} already done; "
        f"{result.method}{note}; "
        f"{result.seconds:.1f} s"
    )
    console.print(f"matches: {result.out / 'matches'}/*/part-0.parquet")


def _check_sessions(index_dir: Path, patterns: list[str]) -> None:
    """A session the index does not hold is named first: a typo in --query is the problem,
    not the settings refused for want of the --db that would follow."""
    from cvtstream.retrieval.matching import select
    from cvtstream.store.index_dir import IndexDir

    known = list(IndexDir(index_dir).sessions())
    if known:  # no index there: match says so, in its own words
        select(known, patterns, str(index_dir))


def match(
    ctx: typer.Context,
    index_dir: Annotated[Path, typer.Option("--index", help="Descriptor index folder.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for matches/ and match.json.")],
    query: Annotated[
        list[str] | None, typer.Option(help="Query sessions: names or globs (repeat).")
    ] = None,
    db: Annotated[
        list[str] | None,
        typer.Option(help="Database sessions: names or globs (repeat; all-others: default all)."),
    ] = None,
    against: Annotated[
        Against,
        typer.Option(help="each: every database on its own; all-others: all of them together."),
    ] = "each",
    top_k: Annotated[
        int, typer.Option(help="Results per query (per database with each).")
    ] = DEFAULT_TOP_K,
    method: Annotated[SearchMethod, typer.Option(help="FAISS search.")] = "auto",
    loop: Annotated[bool, typer.Option(help="Loop closure inside each query session.")] = False,
    radius: Annotated[float, typer.Option(help="is_true: within this many metres.")] = 15.0,
    engine: Annotated[EngineKind, typer.Option(help="Where the searches run.")] = "local",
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
    logs: LogsRoot = None,
    config: ConfigFile = None,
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

    The rarely changed settings (loop windows, IVF-PQ probes, Scan Context's re-ranking,
    verification's thresholds) come from --config, a YAML of a pipeline's match: section.
    """
    from rich.progress import Progress

    from cvtstream.pipeline import MatchEvents, MatchStage, match_index

    fields = layered(ctx, config, {
        "out": ("out", out), **({"query": ("queries", query)} if query else {}),
        "db": ("db", db or []), "against": ("against", against), "top_k": ("top_k", top_k),
        "method": ("method", method),
        "loop": ("loop", loop), "radius": ("radius", radius), "engine": ("engine.kind", engine),
        "workers": ("engine.workers", workers), "ray_address": ("engine.address", ray_address),
        "overwrite": ("overwrite", overwrite),
    })  # fmt: skip
    if "queries" not in fields:
        raise ConfigError("Missing option '--query' (or queries: in the --config file)")
    named = [fields.get("queries"), fields.get("db")]
    _check_sessions(index_dir, [p for ps in named if isinstance(ps, list) for p in ps
                                if isinstance(p, str)])  # fmt: skip
    if verify and not fields.get("verify"):
        fields["verify"] = {}  # --verify with the file's verify: section, or the defaults
    if logs is not None:
        if not isinstance(fields.get("verify"), dict):
            raise ConfigError("--logs says where --verify reads the scans: pass --verify too")
        fields["verify"]["logs"] = str(logs)
    stage = validated(MatchStage, config, fields)
    if as_json:
        result = match_index(index_dir, stage, MatchEvents(part=lambda part: emit(
            "part", query=part.task.query, db=list(part.task.dbs), rows=part.table.num_rows,
            method=part.method, **verify_counts(part.table),
        )))  # fmt: skip
        emit("summary", **result.summary(), exit_code=0)
        return
    show = _part_printer()

    def done(part: TaskResult) -> None:
        show(part)
        bar.advance(task, 1)

    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("matching", total=None)
        result = match_index(index_dir, stage, MatchEvents(part=done))
    print_match_result(result)
