"""Matching sessions: which query sessions search which database rows, and the matches table.

Three questions, one per mode:

* ``each`` (cross-session): every query session against each database session on its own,
  so every (database, query) pair has its own top-k; a session is never its own database.
* ``all-others``: each query scan's top-k over every other database session together ("has
  any other drive been here?"), without searching session pairs one by one.
* ``loop``: each session against its own past, scans older than the exclusion window only.

Every search is one FAISS call per query session and database range (loop closure: per block
of queries whose windows differ by little, fetching enough candidates to drop what a query's
window excludes, so the result is exactly the per-query one). The matches table is built
with array operations from the search result.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from pydantic import Field, model_validator

from cvtstream.choices import DEFAULT_TOP_K, Against, SearchMethod
from cvtstream.config import Settings
from cvtstream.descriptors.settings import RerankSettings
from cvtstream.errors import ConfigError
from cvtstream.retrieval import knn
from cvtstream.retrieval.fleet_index import FleetIndex, SessionRange
from cvtstream.retrieval.ivfpq import IvfPqSettings
from cvtstream.retrieval.matches import upgrade
from cvtstream.retrieval.rerank import rerank, reranker_for
from cvtstream.retrieval.yaw import match_yaw, spectra
from cvtstream.store.schema import table_schema

__all__ = [
    "EXACT_LIMIT",
    "MatchSettings",
    "QueryTask",
    "RecallSample",
    "TaskResult",
    "loop_limits",
    "nearest",
    "plan",
    "resolve_method",
    "run_task",
    "sample_rows",
]

EXACT_LIMIT = 50_000  # rows one search may cover before ``auto`` takes the compressed index
RECALL_SAMPLE = 1000  # queries whose approximate top-k is checked against exact search
RECALL_TASKS = 10  # query sessions the sample is drawn from (exact search costs a pass each)
LOOP_ROOM = 64  # loop closure: how much the windows of one block of queries may differ
LOOP_BLOCK = 1024  # loop closure: queries per search at most

Mode = Literal["cross", "all-others", "loop"]


class MatchSettings(Settings):
    """What to match against what, and how; ``queries`` and ``db`` take names or globs."""

    what: ClassVar[str] = "match settings"

    queries: list[str] = Field(min_length=1)
    db: list[str] = Field(default_factory=list)
    against: Against = "each"
    loop: bool = False
    top_k: int = Field(default=DEFAULT_TOP_K, ge=1, le=1000)
    method: SearchMethod = "auto"
    exclude_frames: int | None = Field(default=None, ge=0)
    exclude_seconds: float | None = Field(default=None, ge=0)
    radius: float = Field(default=15.0, gt=0)
    yaw_top: int = Field(
        default=1, ge=0, le=1000, description="each query's best matches given a yaw estimate"
    )
    exact_limit_gb: float = Field(default=2.0, gt=0, description="exact search's memory cap")
    ivfpq: IvfPqSettings = IvfPqSettings()
    rerank: RerankSettings = RerankSettings()

    @model_validator(mode="before")
    @classmethod
    def _window(cls, data: Any) -> Any:
        """Loop closure excludes the last 100 scans unless a window is given."""
        window = ("exclude_frames", "exclude_seconds")
        if isinstance(data, dict) and data.get("loop") and all(data.get(k) is None for k in window):
            data = {**data, "exclude_frames": 100}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> MatchSettings:
        if self.loop and self.against == "all-others":
            raise ValueError("loop closure searches a session's own past; it cannot be "
                             "combined with against: all-others")  # fmt: skip
        if not self.loop and self.against == "each" and not self.db:
            raise ValueError("cross-session matching needs --db sessions (or --loop, or "
                             "--against all-others)")  # fmt: skip
        return self

    @property
    def mode(self) -> Mode:
        return "loop" if self.loop else "all-others" if self.against == "all-others" else "cross"


@dataclass(frozen=True)
class QueryTask:
    """One query session and its databases: searched one by one (cross), together
    (all-others), or its own past (loop)."""

    query: str
    dbs: tuple[str, ...]


def some(names: Sequence[str], shown: int = 8) -> str:
    """The first few ``names`` and how many in all: a fleet's hundred sessions would bury the
    message that lists them."""
    if not names:
        return "none"
    if len(names) <= shown:
        return ", ".join(names)
    return f"{', '.join(names[:shown])}, ... {len(names)} in all"


def select(known: Sequence[str], patterns: Sequence[str], where: str) -> list[str]:
    """The sessions named by ``patterns`` (names or globs), in the index's order."""
    chosen: set[str] = set()
    for pattern in patterns:
        hits = [n for n in known if fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            raise ConfigError(f"{where}: no session {pattern} (sessions: {some(known)})")
        chosen.update(hits)
    return [n for n in known if n in chosen]


def plan(fleet: FleetIndex, settings: MatchSettings) -> list[QueryTask]:
    """The query sessions to search, each with its databases."""
    where = str(fleet.index_dir)
    queries = select(fleet.names, settings.queries, where)
    if settings.loop:
        return [QueryTask(q, (q,)) for q in queries]
    dbs = select(fleet.names, settings.db, where) if settings.db else fleet.names
    tasks = []
    for q in queries:
        others = tuple(d for d in dbs if d != q)
        if not others:
            raise ConfigError(f"query session {q} has no database session but itself (a "
                              "session is never its own database; --loop matches it against "
                              "its own past)")  # fmt: skip
        tasks.append(QueryTask(q, others))
    return tasks


def _largest_search(fleet: FleetIndex, tasks: Sequence[QueryTask], mode: Mode) -> int:
    """The most database rows any one search covers."""
    sizes = [
        sum(fleet.session(d).count for d in t.dbs) if mode == "all-others"
        else max(fleet.session(d).count for d in t.dbs)
        for t in tasks
    ]  # fmt: skip
    return max(sizes, default=0)


def resolve_method(
    fleet: FleetIndex, tasks: Sequence[QueryTask], settings: MatchSettings
) -> Literal["exact", "ivfpq"]:
    """``auto``: exact up to ``EXACT_LIMIT`` rows per search, the compressed index above.
    ``exact`` is refused where it would hold more descriptors than ``exact_limit_gb``."""
    rows = _largest_search(fleet, tasks, settings.mode)
    if settings.method == "auto":
        return "exact" if rows <= EXACT_LIMIT else "ivfpq"
    if settings.method == "exact":
        need = rows * fleet.key_dim * 4 / 2**30
        if need > settings.exact_limit_gb:
            raise ConfigError(
                f"exact search over {rows:,} scans would hold {need:.1f} GiB of descriptors in "
                f"memory, over the exact limit of {settings.exact_limit_gb:g} GiB: use --method "
                "ivfpq (or auto), or raise exact_limit_gb"
            )
    return settings.method


def loop_limits(
    stamp_ns: npt.NDArray[np.int64], frames: int | None, seconds: float | None
) -> npt.NDArray[np.int64]:
    """How many of a session's first scans each of its scans may match in loop closure: those
    more than ``frames`` scans and/or ``seconds`` older (both when both are given)."""
    i = np.arange(len(stamp_ns), dtype=np.int64)
    n = i if frames is None else np.maximum(i - frames, 0)
    if seconds is not None:
        older = np.searchsorted(stamp_ns, stamp_ns - int(seconds * 1e9), side="left")
        n = np.minimum(n, np.minimum(older, i))
    return n.astype(np.int64)


@dataclass
class RecallSample:
    """Approximate against exact search on sampled queries: top-k overlap and top-1 agreement."""

    queries: int = 0
    top1_same: int = 0
    topk_found: int = 0
    topk_total: int = 0

    def add(self, approx: knn.Found, truth: knn.Found) -> None:
        for got, want in zip(approx.ids, truth.ids, strict=True):
            want_set = {int(x) for x in want if x >= 0}
            if not want_set:
                continue
            self.queries += 1
            self.top1_same += int(got[0] == want[0])
            self.topk_found += len(want_set & {int(x) for x in got if x >= 0})
            self.topk_total += len(want_set)

    def merge(self, other: RecallSample) -> None:
        self.queries += other.queries
        self.top1_same += other.top1_same
        self.topk_found += other.topk_found
        self.topk_total += other.topk_total

    def as_dict(self) -> dict[str, Any]:
        return {
            "recall_sample": self.queries,
            "recall_at_1_vs_exact": self.top1_same / self.queries if self.queries else None,
            "recall_vs_exact": self.topk_found / self.topk_total if self.topk_total else None,
        }


@dataclass
class TaskResult:
    """One query session's matches, and its part of the recall sample."""

    task: QueryTask
    table: pa.Table
    method: str
    recall: RecallSample = field(default_factory=RecallSample)


def sample_rows(fleet: FleetIndex, tasks: Sequence[QueryTask]) -> dict[str, npt.NDArray[np.int64]]:
    """Query rows (within their session) checked against exact search: up to
    ``RECALL_SAMPLE`` rows, evenly over up to ``RECALL_TASKS`` query sessions evenly chosen."""
    if not tasks:
        return {}
    picks = np.unique(np.linspace(0, len(tasks) - 1, min(len(tasks), RECALL_TASKS)).astype(int))
    per = max(1, RECALL_SAMPLE // len(picks))
    out = {}
    for i in picks.tolist():
        n = fleet.session(tasks[i].query).count
        out[tasks[i].query] = np.unique(np.linspace(0, n - 1, min(n, per)).astype(np.int64))
    return out


def _search(
    fleet: FleetIndex,
    method: str,
    index: Any,
    settings: MatchSettings,
    queries: npt.NDArray[np.float32],
    ranges: Sequence[tuple[int, int]],
    limit: npt.NDArray[np.int64] | None = None,
) -> knn.Found:
    k = first_stage_k(fleet, settings)
    if method == "exact":
        return knn.exact(fleet, queries, k, ranges, limit)
    nprobe, candidates = settings.ivfpq.search(bool(fleet.retrieval))
    return knn.compressed(fleet, index, queries, k, ranges, nprobe=nprobe,
                          candidates=candidates, limit=limit)  # fmt: skip


def nearest(
    fleet: FleetIndex,
    descriptors: npt.NDArray[np.float32],
    k: int,
    ranges: Sequence[tuple[int, int]],
    rerank_settings: RerankSettings | None = None,
) -> tuple[knn.Found, npt.NDArray[np.float32] | None]:
    """Exact top-``k`` of descriptors given in memory, ranked as ``match`` ranks them: squared
    L2, or a re-ranked method's candidates by its own distance (then with its yaw)."""
    reranker = reranker_for(fleet.retrieval, rerank_settings)
    if reranker is None:
        return knn.exact(fleet, descriptors, k, ranges), None
    settings = rerank_settings or RerankSettings()
    found = knn.exact(fleet, reranker.keys(descriptors), settings.candidates, ranges)
    distance, ids, yaw = rerank(reranker, fleet.rescore, reranker.prepare(descriptors),
                                found.ids, k)  # fmt: skip
    return knn.Found(distance, ids), yaw


def first_stage_k(fleet: FleetIndex, settings: MatchSettings) -> int:
    """How many rows FAISS finds per query: the top-k, or a re-ranked method's candidates."""
    return settings.rerank.candidates if fleet.retrieval else settings.top_k


def _loop_groups(
    fleet: FleetIndex,
    method: str,
    index: Any,
    settings: MatchSettings,
    task: QueryTask,
    queries: npt.NDArray[np.float32],
) -> knn.Found:
    """Loop closure: blocks of queries whose windows differ by at most ``LOOP_ROOM`` rows."""
    q = fleet.session(task.query)
    limits = loop_limits(np.asarray(fleet.rows["stamp_ns"][q.start : q.stop]),
                         settings.exclude_frames, settings.exclude_seconds)  # fmt: skip
    k = first_stage_k(fleet, settings)
    out = knn.Found(np.full((q.count, k), np.inf, np.float32), np.full((q.count, k), -1, np.int64))
    todo = np.flatnonzero(limits > 0)
    while todo.size:
        block = todo[:LOOP_BLOCK]
        block = block[limits[block] - limits[block[0]] <= LOOP_ROOM]
        top = q.start + int(limits[block].max())
        found = _search(fleet, method, index, settings, queries[block], [(q.start, top)],
                        limit=q.start + limits[block])  # fmt: skip
        out.distance[block], out.ids[block] = found.distance, found.ids
        todo = todo[len(block) :]
    return out


def _exact_of_sample(
    fleet: FleetIndex,
    settings: MatchSettings,
    task: QueryTask,
    queries: npt.NDArray[np.float32],
    rows: npt.NDArray[np.int64],
    ranges: Sequence[tuple[int, int]],
) -> knn.Found:
    """Exact search for the sampled query rows (one by one in loop closure: their windows
    differ too much to share a search)."""
    k = first_stage_k(fleet, settings)
    if not settings.loop:
        return knn.exact(fleet, queries[rows], k, ranges)
    q = fleet.session(task.query)
    limits = loop_limits(np.asarray(fleet.rows["stamp_ns"][q.start : q.stop]),
                         settings.exclude_frames, settings.exclude_seconds)[rows]  # fmt: skip
    each = [knn.exact(fleet, queries[r : r + 1], k, [(q.start, q.start + int(n))])
            for r, n in zip(rows.tolist(), limits.tolist(), strict=True)]  # fmt: skip
    return knn.Found(np.vstack([f.distance for f in each]), np.vstack([f.ids for f in each]))


def run_task(
    fleet: FleetIndex,
    task: QueryTask,
    settings: MatchSettings,
    method: str,
    index: Any = None,
    sample: npt.NDArray[np.int64] | None = None,
    yaw_each: int = 0,
) -> TaskResult:
    """Search one query session; ``sample`` rows are also searched exactly (recall). Besides
    each query's ``yaw_top`` best matches, the ``yaw_each`` best of every search get a yaw
    (what verification starts from)."""
    q = fleet.session(task.query)
    queries = np.ascontiguousarray(fleet.keys[q.start : q.stop])
    recall = RecallSample()
    groups: list[tuple[str, knn.Found]] = []
    if settings.mode == "loop":
        groups.append((task.query, _loop_groups(fleet, method, index, settings, task, queries)))
        searches = [(task.query, [(q.start, q.stop)])]
    elif settings.mode == "all-others":
        ranges = fleet.ranges(task.dbs)
        groups.append(("", _search(fleet, method, index, settings, queries, ranges)))
        searches = [("", ranges)]
    else:
        searches = [(d, fleet.ranges([d])) for d in task.dbs]
        for name, ranges in searches:
            groups.append((name, _search(fleet, method, index, settings, queries, ranges)))
    if method != "exact" and sample is not None and len(sample):
        for (_, ranges), (_, found) in zip(searches, groups, strict=True):
            truth = _exact_of_sample(fleet, settings, task, queries, sample, ranges)
            recall.add(knn.Found(found.distance[sample], found.ids[sample]), truth)
    reranker = reranker_for(fleet.retrieval, settings.rerank)
    if reranker is not None:  # the method's own distance ranks, its best shift gives the yaw
        own = reranker.prepare(np.ascontiguousarray(fleet.descriptors[q.start : q.stop]))
        # candidates scattered over more rows than exact search's usual reach map too many
        # pages of the tables to keep until the query session ends: given back block by block
        spans = [sum(hi - lo for lo, hi in r) for _, r in searches]
        done = [rerank(reranker, fleet.rescore, own, found.ids, settings.top_k,
                       fleet.release if span > EXACT_LIMIT else None)
                for (_, found), span in zip(groups, spans, strict=True)]  # fmt: skip
        distance = np.stack([d for d, _, _ in done])
        ids = np.stack([i for _, i, _ in done])
        yaw = np.stack([y for _, _, y in done])
    else:
        distance = np.stack([found.distance for _, found in groups])  # [searches, Q, k]
        ids = np.stack([found.ids for _, found in groups])
        yaw = _yaw(fleet, q, ids, distance, settings.yaw_top, yaw_each)
    table = _table(fleet, q, distance, ids, yaw, settings)
    fleet.release()
    return TaskResult(task, table, method, recall)


def _yaw(
    fleet: FleetIndex,
    q: SessionRange,
    ids: npt.NDArray[np.int64],
    distance: npt.NDArray[np.float32],
    top: int,
    each: int = 0,
) -> npt.NDArray[np.float32]:
    """[searches, Q, k] relative yaw of each query's ``top`` nearest matches over all its
    searches, and of the ``each`` nearest of every search (NaN elsewhere)."""
    yaw = np.full(ids.shape, np.nan, dtype=np.float32)
    if fleet.signatures is None or not (top or each):
        return yaw
    searches, queries, k = ids.shape
    flat_ids = ids.transpose(1, 0, 2).reshape(queries, searches * k)  # by search, then rank
    flat_d = distance.transpose(1, 0, 2).reshape(queries, searches * k)
    best = np.argsort(flat_d, axis=1, kind="stable")[:, :top]
    if each:
        per_search = (np.arange(searches)[:, None] * k + np.arange(min(each, k))).reshape(-1)
        # a position in both lists gets its yaw twice, the same both times
        best = np.hstack([best, np.broadcast_to(per_search, (queries, len(per_search)))])
    chosen = np.take_along_axis(flat_ids, best, axis=1)
    found = match_yaw(spectra(fleet.signatures[q.start : q.stop]), fleet.signatures, chosen)
    rows = np.broadcast_to(np.arange(queries)[:, None], best.shape)
    search, rank = np.divmod(best, k)
    keep = chosen >= 0
    yaw[search[keep], rows[keep], rank[keep]] = found[keep]
    return yaw


def _table(
    fleet: FleetIndex,
    q: SessionRange,
    distance: npt.NDArray[np.float32],
    ids: npt.NDArray[np.int64],
    yaw: npt.NDArray[np.float32],
    settings: MatchSettings,
) -> pa.Table:
    """The matches table of a query session's searches [searches, Q, k]: a row per (search,
    query scan, rank) found, in that order."""
    valid = ids >= 0
    _, qi, rank = np.nonzero(valid)
    found = ids[valid]
    mine = np.asarray(fleet.rows[q.start : q.stop])  # the query session's rows, then each match's
    theirs = fleet.rows[found]
    diff = theirs["xyz"] - mine["xyz"][qi]
    gap = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    known = np.isfinite(gap)
    yaws = yaw[valid]
    names = pa.array(fleet.names, pa.string())
    columns = {
        "query_session": names.take(pa.array(np.full(len(found), fleet.sessions.index(q)))),
        "query_seq": pa.array(mine["seq"][qi]),
        "query_stamp_ns": pa.array(mine["stamp_ns"][qi]),
        "db_session": names.take(pa.array(fleet.session_of(found))),
        "db_seq": pa.array(theirs["seq"]),
        "db_stamp_ns": pa.array(theirs["stamp_ns"]),
        "rank": pa.array(rank.astype(np.int32)),
        "distance": pa.array(distance[valid].astype(np.float32, copy=False)),
        "yaw_deg": pa.array(yaws, mask=np.isnan(yaws)),
        "geo_distance_m": pa.array(gap, mask=~known),
        "is_true": pa.array(gap <= settings.radius, mask=~known),
    }
    return upgrade(pa.Table.from_pydict(columns, schema=table_schema("matches", version=1)))
