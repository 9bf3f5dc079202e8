"""Place retrieval with FAISS: for each query scan, the nearest database scans by descriptor.

Distances are squared L2 on the descriptors, as the released code thresholds them. The
descriptor table is first copied into one row space for searching (:mod:`.fleet_index`,
kept beside the table and grown as sessions are indexed); searches are exact (FAISS's
flat search, BLAS) up to a size, and use a compressed IVF-PQ index re-ranked exactly above it
(:mod:`.ivfpq`). :func:`search` answers in memory; ``cvtstream match`` (the pipeline's match
job) streams one query session at a time to Parquet, on one machine or a Ray cluster.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.choices import DEFAULT_TOP_K, Against, SearchMethod
from cvtstream.retrieval.fleet_index import FleetIndex, SessionRange
from cvtstream.retrieval.ivfpq import IvfPqSettings
from cvtstream.retrieval.matches import iter_parts, part_path, read_matches, write_part
from cvtstream.retrieval.matching import (
    EXACT_LIMIT,
    MatchSettings,
    QueryTask,
    RecallSample,
    TaskResult,
    loop_limits,
    plan,
    resolve_method,
    run_task,
    sample_rows,
)
from cvtstream.retrieval.yaw import estimate_yaw, match_yaw
from cvtstream.store.descriptors import (
    SessionRows,
    descriptor_matrix,
    read_session,
    session_rows,
    signature_array,
    signature_shape,
)
from cvtstream.store.index_dir import IndexDir

__all__ = [
    "EXACT_LIMIT",
    "FleetIndex",
    "IvfPqSettings",
    "MatchSettings",
    "Matches",
    "Prepared",
    "QueryTask",
    "RecallSample",
    "SessionRange",
    "SessionScans",
    "TaskResult",
    "estimate_yaw",
    "iter_parts",
    "load_sessions",
    "loop_limits",
    "match_yaw",
    "part_path",
    "plan",
    "prepare",
    "read_matches",
    "resolve_method",
    "run_task",
    "sample_rows",
    "search",
    "write_matches",
    "write_part",
]


@dataclass
class Prepared:
    """A match run ready to go: the up-to-date search index, the query sessions, the method
    and which query rows check the compressed index against exact search."""

    fleet: FleetIndex
    settings: MatchSettings
    tasks: list[QueryTask]
    method: str
    index: Any
    sample: dict[str, npt.NDArray[np.int64]]

    def metadata(self, task: QueryTask, recall: RecallSample) -> dict[str, Any]:
        """What a query session's part records of how it was searched."""
        s = self.settings
        search: dict[str, Any] = {"method": self.method, "requested": s.method, "k": s.top_k}
        if self.fleet.retrieval:
            search["rerank"] = {**self.fleet.retrieval, **s.rerank.model_dump()}
        if self.method == "ivfpq":
            entry = self.fleet.catalog["ivfpq"]
            nprobe, candidates = s.ivfpq.search(bool(self.fleet.retrieval))
            search.update(factory=entry["factory"], nprobe=nprobe, candidates=candidates,
                          trained_rows=entry["trained_rows"], **recall.as_dict())  # fmt: skip
        else:
            search.update(recall_vs_exact=None, recall_at_1_vs_exact=None, recall_sample=None)
        return {
            "search": search,
            "mode": s.mode,
            "exclude_frames": s.exclude_frames if s.loop else None,
            "exclude_seconds": s.exclude_seconds if s.loop else None,
            "db_sessions": list(task.dbs),
            "query_session": task.query,
            "radius_m": s.radius,
            "yaw_top": s.yaw_top,
        }


def prepare(index_dir: str | Path, settings: MatchSettings) -> Prepared:
    """Bring the search index up to date, plan the query sessions, choose the method (and
    build the compressed index when it is needed and missing)."""
    fleet = FleetIndex.open(index_dir)
    tasks = plan(fleet, settings)
    method = resolve_method(fleet, tasks, settings)
    index = fleet.ivfpq(settings.ivfpq) if method == "ivfpq" else None
    sample = sample_rows(fleet, tasks) if method == "ivfpq" else {}
    return Prepared(fleet, settings, tasks, method, index, sample)


@dataclass
class Matches:
    """One query session's matches: a row per (query scan, database, rank), and how."""

    table: Any
    metadata: dict[str, Any]


def search(
    index_dir: str | Path,
    *,
    queries: Sequence[str],
    db: Sequence[str] = (),
    top_k: int = DEFAULT_TOP_K,
    method: SearchMethod = "auto",
    loop: bool = False,
    against: Against = "each",
    exclude_frames: int | None = None,
    exclude_seconds: float | None = None,
    radius_m: float = 15.0,
    yaw_top: int = 1,
    ivfpq: IvfPqSettings | None = None,
) -> dict[str, Matches]:
    """Match every scan of each query session (names or globs), in memory; see
    :class:`MatchSettings` for the modes. Loop closure excludes the last 100 scans unless
    ``exclude_frames`` or ``exclude_seconds`` say otherwise."""
    settings = MatchSettings(
        queries=list(queries), db=list(db), top_k=top_k, method=method, loop=loop, against=against,
        exclude_frames=exclude_frames, exclude_seconds=exclude_seconds, radius=radius_m,
        yaw_top=yaw_top, ivfpq=ivfpq or IvfPqSettings(),
    )  # fmt: skip
    run = prepare(index_dir, settings)
    out = {}
    for task in run.tasks:
        result = run_task(
            run.fleet, task, settings, run.method, run.index, run.sample.get(task.query)
        )
        out[task.query] = Matches(result.table, run.metadata(task, result.recall))
    return out


def write_matches(
    out: str | Path, matches: dict[str, Matches], extra: dict[str, Any]
) -> list[Path]:
    """Each query session's matches as ``out/matches/NAME/part-0.parquet``."""
    return [write_part(out, name, m.table, {**extra, **m.metadata}) for name, m in matches.items()]


@dataclass
class SessionScans(SessionRows):
    """One session's scans in time order, with their descriptors and yaw signatures."""

    descriptors: npt.NDArray[np.float32]
    signatures: npt.NDArray[np.uint8] | None = None


def load_sessions(
    index_dir: str | Path, sessions: Sequence[str] | None = None
) -> list[SessionScans]:
    """The named sessions of a descriptor index, whole (all, in name order, when None): for
    studies of a few sessions; matching at fleet scale reads :class:`FleetIndex` instead."""
    from cvtstream.errors import ConfigError

    root = Path(index_dir)
    parts = IndexDir(root).sessions()
    names = list(parts) if sessions is None else list(sessions)
    missing = [s for s in names if s not in parts]
    if missing:
        known = ", ".join(parts) or "none"
        raise ConfigError(f"{root}: no session {', '.join(missing)} (sessions: {known})")
    out = []
    for name in names:
        table = read_session(parts[name])
        rows = session_rows(name, table)
        shape = signature_shape(parts[name][0])
        signatures = None
        if shape and "yaw_signature" in table.column_names:
            signatures = signature_array(table, shape)
        out.append(SessionScans(name, rows.seq, rows.stamp_ns, rows.position,
                                descriptor_matrix(table), signatures))  # fmt: skip
    return out
