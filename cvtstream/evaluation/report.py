"""Evaluation reports: every (query, database) session pair of a match run, each query session
against its databases together, and the whole run pooled.

Reads only Parquet: the descriptor table for positions and times (keys and positions only,
one session at a time), and the matches one query session's part at a time, so a report over
a thousand sessions holds one part's rows and every scan's position, nothing more. Ground truth
is recomputed here from the poses with the report's radius (a k-d tree per database), so one
match run can be judged at several radii. Writes ``report.json`` (every number, every pair;
its layout is :data:`~.types.REPORT_FIELDS`), ``report.md`` and the HTML page, each headed by
its provenance (:mod:`.provenance`). Pairs read query → database everywhere, as the field's
evaluations (CVTNet, OverlapTransformer, LoGG3D-Net) phrase them (:mod:`.direction`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cvtstream.atomic import write_text_atomic
from cvtstream.choices import EvalProtocol
from cvtstream.errors import ConfigError
from cvtstream.evaluation import provenance, verification
from cvtstream.evaluation.ground_truth import SpatialIndex
from cvtstream.evaluation.html import write_html
from cvtstream.evaluation.markdown import render_markdown
from cvtstream.evaluation.metrics import PRCurve, pr_curve
from cvtstream.evaluation.types import (
    PR,
    AR1Matrix,
    Histogram,
    JsonObject,
    Pair,
    PairPlot,
    Plots,
    PRSummary,
    RecallAtOnePercent,
    Report,
    Session,
    Total,
    plotted_pairs,
)
from cvtstream.retrieval import iter_parts, loop_limits
from cvtstream.store.descriptors import KEY_COLUMNS, SessionRows, read_session, session_rows
from cvtstream.store.index_dir import IndexDir

__all__ = ["PROTOCOL_RADIUS", "build_report", "write_report"]

PROTOCOL_RADIUS: dict[str, float] = {"nclt": 15.0, "oxford": 25.0, "kitti": 15.0}
N_MAX = 25
LOGG3D_TRUE_M = 3.0
LOGG3D_FALSE_M = 20.0
CURVE_POINTS = 100  # PR points kept per pair in report.json (the F1max point always)
BACKGROUND_POINTS = 20_000  # database scans drawn behind an all-others map at most
ALL_OTHERS = "(all others)"
PART_COLUMNS = ["query_seq", "db_session", "db_seq", "rank", "distance", "geo_distance_m",
                *verification.COLUMNS]  # fmt: skip

Bool = npt.NDArray[np.bool_]
F64 = npt.NDArray[np.float64]


@dataclass
class _Group:
    """One search's results for a query session, as arrays over its query rows."""

    hits: Bool  # [Q, k]: rank r of query q is a true match
    searched: Bool  # [Q]: the query has a result
    top1_d: F64
    top1_true: Bool
    top1_geo: F64
    distance: F64  # [Q, k], inf where none
    geo: F64  # [Q, k], NaN where none or unknown


def _group(
    n: int, qrow: npt.NDArray[np.int64], rank: npt.NDArray[Any], dist: F64, geo: F64, k: int,
    radius: float,
) -> _Group:  # fmt: skip
    true = np.isfinite(geo) & (geo <= radius)
    hits = np.zeros((n, k), dtype=bool)
    inside = rank < k
    hits[qrow[inside], rank[inside]] = true[inside]
    searched = np.zeros(n, dtype=bool)
    searched[qrow] = True
    top = rank == 0
    top1_d = np.full(n, np.inf)
    top1_d[qrow[top]] = dist[top]
    top1_true = np.zeros(n, dtype=bool)
    top1_true[qrow[top]] = true[top]
    top1_geo = np.full(n, np.inf)
    top1_geo[qrow[top]] = np.where(np.isfinite(geo[top]), geo[top], np.inf)
    dense_d = np.full((n, k), np.inf)
    dense_d[qrow[inside], rank[inside]] = dist[inside]
    dense_g = np.full((n, k), np.nan)
    dense_g[qrow[inside], rank[inside]] = geo[inside]
    return _Group(hits, searched, top1_d, top1_true, top1_geo, dense_d, dense_g)


def _merged(groups: list[_Group], k: int, radius: float) -> _Group:
    """Separate searches of one query session as one ranked list per query (their top-k
    merged by distance): the query session against all its databases together."""
    dist = np.hstack([g.distance for g in groups])
    geo = np.hstack([g.geo for g in groups])
    order = np.argsort(dist, axis=1, kind="stable")[:, :k]
    dist, geo = np.take_along_axis(dist, order, 1), np.take_along_axis(geo, order, 1)
    qrow, rank = np.nonzero(np.isfinite(dist))
    return _group(len(dist), qrow, rank, dist[qrow, rank], geo[qrow, rank], k, radius)


def _curve(hits: Bool, has: Bool, k: int) -> list[float | None]:
    """Recall@1..N_MAX over the queries with a true match (None past k or without any)."""
    if not has.any():
        return [None] * N_MAX
    found = np.cumsum(hits[has], axis=1) > 0
    values = found.mean(axis=0)
    return [float(values[i]) if i < min(k, hits.shape[1]) else None for i in range(N_MAX)]


def _defined(value: float) -> float | None:
    """A metric as report.json holds it: None (null) where it is undefined (NaN), never 0."""
    return None if np.isnan(value) else float(value)


def _pr_numbers(curve: PRCurve) -> PRSummary:
    """F1max, its threshold and AUC; all None without a query that has a true match."""
    return PRSummary(f1_max=_defined(curve.f1_max), threshold=_defined(curve.f1_threshold),
                     auc=_defined(curve.auc))  # fmt: skip


def _thinned(curve: PRCurve, rule: str | None, points: int = CURVE_POINTS) -> PR:
    """The curve's summary and about ``points`` of it, evenly by index, the F1max point kept."""
    n = len(curve.thresholds)
    keep = np.arange(n)
    if n > points:
        f1 = 2 * curve.precision * curve.recall / np.maximum(curve.precision + curve.recall, 1e-12)
        keep = np.union1d(np.linspace(0, n - 1, points).astype(int), [int(np.argmax(f1))])
    summary = _pr_numbers(curve)
    return PR(
        rule=rule,
        f1_max=summary.f1_max,
        threshold=summary.threshold,
        auc=summary.auc,
        thresholds=curve.thresholds[keep].tolist(),
        precision=curve.precision[keep].tolist(),
        recall=[_defined(r) for r in curve.recall[keep].tolist()],
    )


def _pr(g: _Group, has: Bool, radius: float, logg3d: bool, near3: Bool | None) -> PR:
    if logg3d and near3 is not None:
        # LoGG3D-Net's rule: a top-1 within 3 m is right, beyond 20 m wrong, and queries
        # whose top-1 lies between are left out; loops are those within 3 m.
        keep = g.searched & ((g.top1_geo <= LOGG3D_TRUE_M) | (g.top1_geo > LOGG3D_FALSE_M))
        curve = pr_curve(g.top1_d[keep], g.top1_geo[keep] <= LOGG3D_TRUE_M, near3[keep])
        return _thinned(curve, "logg3d 3 m / 20 m")
    s = g.searched
    return _thinned(pr_curve(g.top1_d[s], g.top1_true[s], has[s]), f"within {radius:g} m")


@dataclass
class _Pooled:
    """Every pair's queries together: recall counts, and top-1s for one PR curve."""

    found: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(N_MAX, np.int64))
    valid: int = 0
    queries: int = 0
    kmin: int = N_MAX
    top1_d: list[F64] = field(default_factory=list)
    top1_true: list[Bool] = field(default_factory=list)
    has: list[Bool] = field(default_factory=list)

    def add(self, g: _Group, has: Bool, k: int) -> None:
        width = np.zeros((int(has.sum()), N_MAX), dtype=bool)
        width[:, : min(k, N_MAX)] = g.hits[has][:, :N_MAX]
        self.found += (np.cumsum(width, axis=1) > 0).sum(axis=0)
        self.valid += int(has.sum())
        self.queries += len(has)
        self.kmin = min(self.kmin, k)
        s = g.searched
        self.top1_d.append(g.top1_d[s].astype(np.float32))
        self.top1_true.append(g.top1_true[s])
        self.has.append(has[s])

    def histogram(self, bins: int = 40) -> Histogram | None:
        """Top-1 distances of true and false top-1s, counted in common bins."""
        if not self.top1_d:
            return None
        d, t = np.concatenate(self.top1_d), np.concatenate(self.top1_true)
        finite = np.isfinite(d)
        d, t = d[finite], t[finite]
        edges = np.linspace(0.0, max(float(d.max()) if d.size else 1.0, 1e-6), bins + 1)
        return Histogram(edges=edges.tolist(), true=np.histogram(d[t], edges)[0].tolist(),
                         false=np.histogram(d[~t], edges)[0].tolist())  # fmt: skip

    def total(self, pairs: Sequence[Pair], verified: verification.VerifyPool) -> Total:
        curve = [
            float(self.found[i] / self.valid) if self.valid and i < self.kmin else None
            for i in range(N_MAX)
        ]
        pr = pr_curve(np.concatenate(self.top1_d), np.concatenate(self.top1_true),
                      np.concatenate(self.has))  # fmt: skip
        return Total(
            pairs=len(pairs),
            queries=self.queries,
            with_true_match=self.valid,
            recall_at_n=curve,
            ar1=curve[0],
            ar5=curve[4],
            ar20=curve[19],
            mean_ar1_over_pairs=_mean([p.ar1 for p in pairs]),
            pr=_thinned(pr, None),
            verification=verified.numbers(),
        )


class _Fleet:
    """Keys and positions of every session the matches name, and k-d trees over them."""

    def __init__(self, index_dir: Path) -> None:
        self.parts = IndexDir(index_dir).sessions()
        self.index_dir = index_dir
        self._rows: dict[str, SessionRows] = {}
        self._trees: dict[str, SpatialIndex] = {}
        self._all: tuple[list[str], npt.NDArray[np.int64], SpatialIndex] | None = None

    def rows(self, name: str) -> SessionRows:
        if name not in self._rows:
            if name not in self.parts:
                raise ConfigError(f"{self.index_dir}: no session {name} (the matches name it; "
                                  "were they made from another index?)")  # fmt: skip
            self._rows[name] = session_rows(name, read_session(self.parts[name], KEY_COLUMNS))
        return self._rows[name]

    def tree(self, name: str) -> SpatialIndex:
        if name not in self._trees:
            self._trees[name] = SpatialIndex(self.rows(name).position)
        return self._trees[name]

    def everyone(self) -> tuple[list[str], npt.NDArray[np.int64], SpatialIndex]:
        """Every session: names, the session of each point, one tree over all of them."""
        if self._all is None:
            names = list(self.parts)
            rows = [self.rows(n) for n in names]
            owner = np.concatenate([np.full(len(r), i, np.int64) for i, r in enumerate(rows)])
            tree = SpatialIndex(np.concatenate([r.position for r in rows]))
            self._all = (names, owner, tree)
        return self._all


def _has_true_match(
    fleet: _Fleet, q: SessionRows, mode: str, dbs: Sequence[str], radius: float,
    limits: npt.NDArray[np.int64] | None,
) -> Bool:  # fmt: skip
    if mode == "loop":
        assert limits is not None
        return fleet.tree(q.session).any_within(
            q.position, radius, lambda rows, cand: cand < limits[rows][:, None]
        )
    if mode == "all-others":
        names, owner, tree = fleet.everyone()
        allowed = np.isin(np.array(names), list(dbs))
        allowed[names.index(q.session)] = False
        return tree.any_within(q.position, radius, lambda _, cand: allowed[owner[cand]])
    (db,) = dbs
    return fleet.tree(db).any_within(q.position, radius)


@dataclass(frozen=True)
class _Part:
    """What a matches part's metadata says of its search."""

    query: str
    mode: str
    db_sessions: list[str]
    search: JsonObject
    k: int
    exclude_frames: int | None
    exclude_seconds: float | None

    @classmethod
    def of(cls, meta: Mapping[str, Any]) -> _Part:
        return cls(query=meta["query_session"], mode=meta["mode"],
                   db_sessions=list(meta["db_sessions"]), search=meta["search"],
                   k=int(meta["search"]["k"]), exclude_frames=meta.get("exclude_frames"),
                   exclude_seconds=meta.get("exclude_seconds"))  # fmt: skip


@dataclass(frozen=True)
class _Rows:
    """A part's rows (or one search's of them) as arrays; ``db_code`` indexes ``db_names``."""

    query_seq: npt.NDArray[np.int64]
    rank: npt.NDArray[np.int64]
    distance: F64
    geo: F64
    db_seq: npt.NDArray[np.int64]
    db_code: npt.NDArray[np.int64]
    db_names: list[str]
    verify_status: npt.NDArray[np.object_]
    pose_error_m: F64
    pose_error_deg: F64

    @classmethod
    def of(cls, table: pa.Table) -> _Rows:
        db = table.column("db_session").combine_chunks().dictionary_encode()

        def floats(name: str) -> F64:
            out: F64 = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
            return out

        return cls(
            query_seq=table.column("query_seq").to_numpy(),
            rank=table.column("rank").to_numpy(),
            distance=table.column("distance").to_numpy().astype(np.float64),
            geo=floats("geo_distance_m"),
            db_seq=table.column("db_seq").to_numpy(),
            db_code=db.indices.to_numpy(zero_copy_only=False),
            db_names=db.dictionary.to_pylist(),
            verify_status=np.array(table.column("verify_status").to_pylist(), dtype=object),
            pose_error_m=floats("pose_error_m"),
            pose_error_deg=floats("pose_error_deg"),
        )

    def take(self, idx: npt.NDArray[np.intp]) -> _Rows:
        """The rows at ``idx``."""
        arrays = {f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "db_names"}
        return replace(self, **arrays)

    def checks(self, n: int, qrow: npt.NDArray[np.int64]) -> verification.Top1Checks:
        return verification.Top1Checks.of(n, qrow, self.rank == 0, self.verify_status,
                                          self.pose_error_m, self.pose_error_deg)  # fmt: skip


def _searches(part: _Part, c: _Rows) -> list[tuple[str, list[str], _Rows]]:
    """(label, databases, rows) of each search the part holds."""
    mode, dbs = part.mode, part.db_sessions
    if mode != "cross":
        return [(dbs[0] if mode == "loop" else ALL_OTHERS, dbs, c)]
    order = np.argsort(c.db_code, kind="stable")
    bounds = np.searchsorted(c.db_code[order], np.arange(len(c.db_names) + 1))
    code = {name: i for i, name in enumerate(c.db_names)}
    out = []
    for d in dbs:
        i = code.get(d)
        idx = order[bounds[i] : bounds[i + 1]] if i is not None else order[:0]
        out.append((d, [d], c.take(idx)))
    return out


def build_report(
    index_dir: str | Path,
    matches_dir: str | Path,
    *,
    radius: float | None = None,
    protocol: EvalProtocol = "nclt",
    logg3d: bool = False,
    command: str | None = None,
) -> Report:
    """Every number of the report, and the plots' data. ``logg3d`` judges loop closure by
    LoGG3D-Net's 3 m / 20 m rule instead of the radius; ``command`` is what made the report,
    for its provenance (None: this process's command line)."""
    if protocol not in PROTOCOL_RADIUS:
        raise ConfigError(f"protocol must be one of {sorted(PROTOCOL_RADIUS)}, not {protocol!r}")
    radius = PROTOCOL_RADIUS[protocol] if radius is None else float(radius)
    if not radius > 0:
        raise ConfigError(f"radius must be positive, got {radius}")
    fleet = _Fleet(Path(index_dir))
    run_file = Path(matches_dir) / "match.json"
    run = json.loads(run_file.read_text()) if run_file.is_file() else {}
    pairs: list[Pair] = []
    sessions: list[Session] = []
    pooled = _Pooled()
    verified = verification.VerifyPool()
    search: JsonObject | None = None
    for meta, table in iter_parts(matches_dir, columns=PART_COLUMNS):
        part = _Part.of(meta)
        search = search or part.search
        mode, k = part.mode, part.k
        q = fleet.rows(part.query)
        limits = None
        if mode == "loop":
            limits = loop_limits(q.stamp_ns, part.exclude_frames, part.exclude_seconds)
        any_has = np.zeros(len(q), dtype=bool)
        groups = []
        for label, dbs, c in _searches(part, _Rows.of(table)):
            qrow = q.rows_of(c.query_seq)
            g = _group(len(q), qrow, c.rank, c.distance, c.geo, k, radius)
            has = _has_true_match(fleet, q, mode, dbs, radius, limits)
            any_has |= has
            near3 = None
            if logg3d and mode == "loop":
                near3 = _has_true_match(fleet, q, mode, dbs, LOGG3D_TRUE_M, limits)
            size = len(q) if mode == "loop" else sum(len(fleet.rows(d)) for d in dbs)
            checks = c.checks(len(q), qrow)
            curve = _curve(g.hits, has, k)
            k1 = max(round(size / 100), 1)
            pairs.append(
                Pair(
                    query=part.query,
                    db=label,
                    mode=mode,
                    databases=len(dbs),
                    search=part.search,
                    queries=len(has),
                    searched=int(g.searched.sum()),
                    with_true_match=int(has.sum()),
                    recall_at_n=curve,
                    ar1=curve[0],
                    ar5=curve[4],
                    ar20=curve[19],
                    recall_at_1pct=RecallAtOnePercent(None if k1 > k else curve[k1 - 1], k1),
                    pr=_pr(g, has, radius, logg3d and mode == "loop", near3),
                    verification=verification.numbers(g.top1_d, g.top1_true, has, checks),
                )
            )
            pooled.add(g, has, k)
            verified.add(g.top1_d, g.top1_true, has, checks)
            groups.append(g)
        g = _merged(groups, k, radius) if len(groups) > 1 else groups[0]
        curve = _curve(g.hits, any_has, k)
        whole = pr_curve(g.top1_d[g.searched], g.top1_true[g.searched], any_has[g.searched])
        sessions.append(Session(session=part.query, mode=mode, databases=len(part.db_sessions),
                                queries=len(any_has), with_true_match=int(any_has.sum()),
                                ar1=curve[0], ar5=curve[4], ar20=curve[19],
                                pr=_pr_numbers(whole)))  # fmt: skip
    return Report(
        provenance=provenance.of_run(index_dir, matches_dir, command),
        radius_m=radius,
        protocol=protocol,
        index=str(index_dir),
        matches=str(matches_dir),
        search={**search, **run.get("recall", {})} if search else None,
        pairs=pairs,
        sessions=sessions,
        total=pooled.total(pairs, verified),
        ar1_matrix=_ar1_matrix(pairs),
        plots=Plots(pooled=pooled.histogram(), pairs=_plots(fleet, matches_dir, pairs, radius)),
    )


def _ar1_matrix(pairs: Sequence[Pair]) -> AR1Matrix:
    cross = [p for p in pairs if p.mode != "all-others"]  # loop closure: the diagonal
    dbs = sorted({p.db for p in cross})
    queries = sorted({p.query for p in cross})
    values: list[list[float | None]] = [[None for _ in dbs] for _ in queries]
    at_q, at_db = {q: i for i, q in enumerate(queries)}, {d: j for j, d in enumerate(dbs)}
    for p in cross:
        values[at_q[p.query]][at_db[p.db]] = p.ar1
    return AR1Matrix(query=queries, db=dbs, values=values)


def _plots(
    fleet: _Fleet, matches_dir: str | Path, pairs: Sequence[Pair], radius: float
) -> dict[int, PairPlot]:
    """Map data of the plotted pairs (their parts read a second time)."""
    chosen = plotted_pairs(pairs)
    wanted = {(pairs[i].query, pairs[i].db): i for i in chosen}
    out: dict[int, PairPlot] = {}
    for meta, table in iter_parts(matches_dir, only={q for q, _ in wanted}, columns=PART_COLUMNS):
        part = _Part.of(meta)
        for label, dbs, c in _searches(part, _Rows.of(table)):
            i = wanted.get((part.query, label))
            if i is None:
                continue
            q = fleet.rows(part.query)
            top = c.rank == 0
            qxy = q.position[q.rows_of(c.query_seq[top]), :2]
            to = np.full((int(top.sum()), 2), np.nan)
            for code, name in enumerate(c.db_names):
                mine = c.db_code[top] == code
                if mine.any():
                    r = fleet.rows(name)
                    to[mine] = r.position[r.rows_of(c.db_seq[top][mine]), :2]
            db_names = [d for d in dbs if d != q.session] or [q.session]
            track = np.concatenate([fleet.rows(n).position[:, :2] for n in db_names])
            if len(track) > BACKGROUND_POINTS:
                track = track[np.linspace(0, len(track) - 1, BACKGROUND_POINTS).astype(int)]
            geo = c.geo[top]
            status = c.verify_status[top]
            out[i] = PairPlot(
                db_xy=track,
                query_xy=q.position[:, :2],
                top1_from=qxy,
                top1_to=to,
                top1_true=np.isfinite(geo) & (geo <= radius),
                top1_distance=c.distance[top],
                connect=len(db_names) == 1,
                top1_status=status if any(v is not None for v in status) else None,
            )
    return out


def _mean(values: list[float | None]) -> float | None:
    real = [v for v in values if v is not None]
    return float(np.mean(real)) if real else None


def write_report(report: Report, out: str | Path, name: str = "model") -> tuple[Path, Path]:
    """``report.json``, ``report.md`` and the self-contained ``report.html`` into ``out``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    json_path, md_path = folder / "report.json", folder / "report.md"
    write_text_atomic(json_path, report.json_text())
    write_text_atomic(md_path, render_markdown(report, name))
    write_html({name: report}, folder / "report.html")
    return json_path, md_path
