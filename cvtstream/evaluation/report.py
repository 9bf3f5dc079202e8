"""Evaluation reports: every (query, database) session pair of a match run, each query session
against its databases together, and the whole run pooled.

Reads only Parquet: the descriptor table for positions and times (keys and positions only,
one session at a time), and the matches one query session's part at a time, so a report over
a thousand sessions holds one part's rows and every scan's position, nothing more. Ground truth
is recomputed here from the poses with the report's radius (a k-d tree per database), so one
match run can be judged at several radii. Writes ``report.json`` (every number, every pair;
its layout is :data:`REPORT_FIELDS`), ``report.md`` and the HTML page, each headed by its
provenance (:mod:`.provenance`). Pairs read query → database everywhere, as the field's
evaluations (CVTNet, OverlapTransformer, LoGG3D-Net) phrase them (:mod:`.direction`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cvtstream.atomic import write_text_atomic
from cvtstream.errors import ConfigError
from cvtstream.evaluation import provenance, verification
from cvtstream.evaluation.direction import PAIR_HEAD
from cvtstream.evaluation.ground_truth import SpatialIndex
from cvtstream.evaluation.metrics import PRCurve, pr_curve
from cvtstream.retrieval import iter_parts, loop_limits
from cvtstream.store.descriptors import KEY_COLUMNS, SessionRows, read_session, session_rows
from cvtstream.store.index_dir import IndexDir

__all__ = ["PROTOCOL_RADIUS", "REPORT_FIELDS", "build_report", "write_report"]

Protocol = Literal["nclt", "oxford", "kitti"]
PROTOCOL_RADIUS: dict[str, float] = {"nclt": 15.0, "oxford": 25.0, "kitti": 15.0}
N_MAX = 25
LOGG3D_TRUE_M = 3.0
LOGG3D_FALSE_M = 20.0
CURVE_POINTS = 100  # PR points kept per pair in report.json (the F1max point always)
PLOTTED = 2  # per model: the worst and the best pairs get maps and histograms
BACKGROUND_POINTS = 20_000  # database scans drawn behind an all-others map at most
ALL_OTHERS = "(all others)"
PART_COLUMNS = ["query_seq", "db_session", "db_seq", "rank", "distance", "geo_distance_m",
                *verification.COLUMNS]  # fmt: skip

REPORT_FIELDS = {
    "provenance": "what made the report: "
    + "; ".join(f"{k} ({v})" for k, v in provenance.FIELDS.items()),
    "pairs[].verification": "with match --verify: the top-1s put to registration, before and "
    "after (precision, recall, F1max), the share of true top-1s kept, and the relative-pose "
    "error of verified true top-1s (median, p90, histogram); null when not verified; "
    "total.verification pools them",
    "radius_m": "true-match radius (3-D, metres)",
    "protocol": "nclt | oxford | kitti: sets the default radius",
    "pairs[]": "one per (query, database) pair searched: query, db (the database: a "
    "session, or '(all others)'), mode (cross | all-others | loop), databases (sessions "
    "searched), queries, searched, with_true_match, recall_at_n (Recall@1..25, null past "
    "the matches' top-k), ar1, ar5, ar20, recall_at_1pct {value, k}, pr {rule, f1_max, "
    "threshold, auc, thresholds, precision, recall} (a top-1 accepted below the threshold is "
    "a true positive within the radius; curves thinned to about 100 points; f1_max, "
    "threshold, auc and recall null where no query has a true match, as in a log without "
    "poses)",
    "sessions[]": "each query session against all its databases together (cross: their "
    "top-k merged): session, mode, databases, queries, with_true_match, ar1, ar5, ar20, "
    "pr {f1_max, threshold, auc}",
    "total": "every pair's queries pooled: queries, with_true_match, recall_at_n, ar1, ar5, "
    "ar20, mean_ar1_over_pairs, pr (null where the pairs' metrics are)",
    "ar1_matrix": "{query: [...], db: [...], values: [[AR@1 or null]]} over session pairs: "
    "values[i][j] is query session query[i] against database db[j] (rows queries, columns "
    "databases; loop closure on the diagonal)",
    "search": "how the matches were searched (method, k, recall against exact search)",
    "pairs[].rotation": "with --rotate-queries: {angles_deg, recall_at_1} (queries re-embedded "
    "turned by each angle)",
}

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


def _pr_numbers(curve: PRCurve) -> dict[str, float | None]:
    """F1max, its threshold and AUC; all None without a query that has a true match."""
    return {"f1_max": _defined(curve.f1_max), "threshold": _defined(curve.f1_threshold),
            "auc": _defined(curve.auc)}  # fmt: skip


def _thin(curve: PRCurve, points: int = CURVE_POINTS) -> dict[str, list[float | None]]:
    """About ``points`` of the curve, evenly by index, the F1max point kept."""
    n = len(curve.thresholds)
    keep = np.arange(n)
    if n > points:
        f1 = 2 * curve.precision * curve.recall / np.maximum(curve.precision + curve.recall, 1e-12)
        keep = np.union1d(np.linspace(0, n - 1, points).astype(int), [int(np.argmax(f1))])
    return {
        "thresholds": curve.thresholds[keep].tolist(),
        "precision": curve.precision[keep].tolist(),
        "recall": [_defined(r) for r in curve.recall[keep].tolist()],
    }


def _pr(g: _Group, has: Bool, logg3d: bool, near3: Bool | None) -> dict[str, Any]:
    if logg3d and near3 is not None:
        # LoGG3D-Net's rule: a top-1 within 3 m is right, beyond 20 m wrong, and queries
        # whose top-1 lies between are left out; loops are those within 3 m.
        keep = g.searched & ((g.top1_geo <= LOGG3D_TRUE_M) | (g.top1_geo > LOGG3D_FALSE_M))
        curve = pr_curve(g.top1_d[keep], g.top1_geo[keep] <= LOGG3D_TRUE_M, near3[keep])
        rule = "logg3d 3 m / 20 m"
    else:
        s = g.searched
        curve = pr_curve(g.top1_d[s], g.top1_true[s], has[s])
        rule = None
    return {"rule": rule, **_pr_numbers(curve), **_thin(curve)}


def _summary(g: _Group, has: Bool, k: int, db_size: int) -> dict[str, Any]:
    curve = _curve(g.hits, has, k)
    k1 = max(round(db_size / 100), 1)
    return {
        "queries": len(has),
        "searched": int(g.searched.sum()),
        "with_true_match": int(has.sum()),
        "recall_at_n": curve,
        "ar1": curve[0],
        "ar5": curve[4],
        "ar20": curve[19],
        "recall_at_1pct": {"value": None if k1 > k else curve[k1 - 1], "k": k1},
    }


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

    def histogram(self, bins: int = 40) -> dict[str, Any]:
        """Top-1 distances of true and false top-1s, counted in common bins."""
        if not self.top1_d:
            return {}
        d, t = np.concatenate(self.top1_d), np.concatenate(self.top1_true)
        finite = np.isfinite(d)
        d, t = d[finite], t[finite]
        edges = np.linspace(0.0, max(float(d.max()) if d.size else 1.0, 1e-6), bins + 1)
        return {"edges": edges.tolist(), "true": np.histogram(d[t], edges)[0].tolist(),
                "false": np.histogram(d[~t], edges)[0].tolist()}  # fmt: skip

    def numbers(self, pairs: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {"pairs": len(pairs)}
        if not pairs:
            return out
        curve = [
            float(self.found[i] / self.valid) if self.valid and i < self.kmin else None
            for i in range(N_MAX)
        ]
        pr = pr_curve(np.concatenate(self.top1_d), np.concatenate(self.top1_true),
                      np.concatenate(self.has))  # fmt: skip
        out.update(
            queries=self.queries,
            with_true_match=self.valid,
            recall_at_n=curve,
            ar1=curve[0],
            ar5=curve[4],
            ar20=curve[19],
            mean_ar1_over_pairs=_mean([p["ar1"] for p in pairs]),
            pr={**_pr_numbers(pr), **_thin(pr)},
        )
        return out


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


def _columns(table: pa.Table) -> dict[str, Any]:
    """A part's rows as arrays; ``db_code`` indexes ``db_names``."""
    db = table.column("db_session").combine_chunks().dictionary_encode()
    return {
        "query_seq": table.column("query_seq").to_numpy(),
        "rank": table.column("rank").to_numpy(),
        "distance": table.column("distance").to_numpy().astype(np.float64),
        "geo": table.column("geo_distance_m").to_numpy(zero_copy_only=False).astype(np.float64),
        "db_seq": table.column("db_seq").to_numpy(),
        "db_code": db.indices.to_numpy(zero_copy_only=False),
        "db_names": db.dictionary.to_pylist(),
        "verify_status": np.array(table.column("verify_status").to_pylist(), dtype=object),
        **{
            c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
            for c in ("pose_error_m", "pose_error_deg")
        },
    }


def _searches(
    meta: dict[str, Any], c: dict[str, Any]
) -> list[tuple[str, list[str], dict[str, Any]]]:
    """(label, databases, rows) of each search the part holds."""
    mode, dbs = meta["mode"], list(meta["db_sessions"])
    if mode != "cross":
        return [(dbs[0] if mode == "loop" else ALL_OTHERS, dbs, c)]
    order = np.argsort(c["db_code"], kind="stable")
    bounds = np.searchsorted(c["db_code"][order], np.arange(len(c["db_names"]) + 1))
    code = {name: i for i, name in enumerate(c["db_names"])}
    out = []
    for d in dbs:
        i = code.get(d)
        idx = order[bounds[i] : bounds[i + 1]] if i is not None else order[:0]
        out.append((d, [d], {key: (v[idx] if isinstance(v, np.ndarray) else v)
                             for key, v in c.items()}))  # fmt: skip
    return out


def build_report(
    index_dir: str | Path,
    matches_dir: str | Path,
    *,
    radius: float | None = None,
    protocol: Protocol = "nclt",
    logg3d: bool = False,
    command: str | None = None,
) -> dict[str, Any]:
    """Every number of the report, as ``report.json`` holds it. ``logg3d`` judges loop
    closure by LoGG3D-Net's 3 m / 20 m rule instead of the radius; ``command`` is what made
    the report, for its provenance (None: this process's command line)."""
    if protocol not in PROTOCOL_RADIUS:
        raise ConfigError(f"protocol must be one of {sorted(PROTOCOL_RADIUS)}, not {protocol!r}")
    radius = PROTOCOL_RADIUS[protocol] if radius is None else float(radius)
    if not radius > 0:
        raise ConfigError(f"radius must be positive, got {radius}")
    fleet = _Fleet(Path(index_dir))
    run_file = Path(matches_dir) / "match.json"
    run = json.loads(run_file.read_text()) if run_file.is_file() else {}
    pairs: list[dict[str, Any]] = []
    sessions: list[dict[str, Any]] = []
    pooled = _Pooled()
    verified = verification.VerifyPool()
    search = None
    for meta, table in iter_parts(matches_dir, columns=PART_COLUMNS):
        search = search or meta.get("search")
        qname, mode, k = meta["query_session"], meta["mode"], int(meta["search"]["k"])
        q = fleet.rows(qname)
        limits = None
        if mode == "loop":
            limits = loop_limits(q.stamp_ns, meta.get("exclude_frames"),
                                 meta.get("exclude_seconds"))  # fmt: skip
        any_has = np.zeros(len(q), dtype=bool)
        groups = []
        for label, dbs, c in _searches(meta, _columns(table)):
            g = _group(len(q), q.rows_of(c["query_seq"]), c["rank"], c["distance"],
                       c["geo"], k, radius)  # fmt: skip
            has = _has_true_match(fleet, q, mode, dbs, radius, limits)
            any_has |= has
            near3 = None
            if logg3d and mode == "loop":
                near3 = _has_true_match(fleet, q, mode, dbs, LOGG3D_TRUE_M, limits)
            size = len(q) if mode == "loop" else sum(len(fleet.rows(d)) for d in dbs)
            pr = _pr(g, has, logg3d and mode == "loop", near3)
            pr["rule"] = pr["rule"] or f"within {radius:g} m"
            checks = verification.Top1Checks.of(len(q), q.rows_of(c["query_seq"]), c)
            pairs.append(
                {
                    "query": qname,
                    "db": label,
                    "mode": mode,
                    "databases": len(dbs),
                    "search": meta["search"],
                    **_summary(g, has, k, size),
                    "pr": pr,
                    "verification": verification.numbers(g.top1_d, g.top1_true, has, checks),
                }
            )
            pooled.add(g, has, k)
            verified.add(g.top1_d, g.top1_true, has, checks)
            groups.append(g)
        g = _merged(groups, k, radius) if len(groups) > 1 else groups[0]
        databases = len(meta["db_sessions"])
        summary = _summary(g, any_has, k, sum(len(fleet.rows(d)) for d in meta["db_sessions"]))
        whole = pr_curve(g.top1_d[g.searched], g.top1_true[g.searched], any_has[g.searched])
        sessions.append({"session": qname, "mode": mode, "databases": databases,
                         **{key: summary[key] for key in ("queries", "with_true_match", "ar1",
                                                          "ar5", "ar20")},
                         "pr": _pr_numbers(whole)})  # fmt: skip
    cross = [p for p in pairs if p["mode"] != "all-others"]  # loop closure: the diagonal
    dbs = sorted({p["db"] for p in cross})
    queries = sorted({p["query"] for p in cross})
    values: list[list[float | None]] = [[None for _ in dbs] for _ in queries]
    at_q, at_db = {q: i for i, q in enumerate(queries)}, {d: j for j, d in enumerate(dbs)}
    for p in cross:
        values[at_q[p["query"]]][at_db[p["db"]]] = p["ar1"]
    report = {
        "provenance": provenance.of_run(index_dir, matches_dir, command),
        "radius_m": radius,
        "protocol": protocol,
        "index": str(index_dir),
        "matches": str(matches_dir),
        "search": {**(search or {}), **run.get("recall", {})} if search else None,
        "pairs": pairs,
        "sessions": sessions,
        "total": {**pooled.numbers(pairs), "verification": verified.numbers()},
        "ar1_matrix": {"query": queries, "db": dbs, "values": values},
        "fields": REPORT_FIELDS,
    }
    report["_pooled"] = pooled.histogram()
    report["_plots"] = _plots(fleet, matches_dir, pairs, radius)
    return report


def plotted_pairs(pairs: list[dict[str, Any]]) -> list[int]:
    """Which pairs get maps and histograms: all of a few, else the worst and the best."""
    if len(pairs) <= 2 * PLOTTED:
        return list(range(len(pairs)))
    ranked = sorted((i for i, p in enumerate(pairs) if p["ar1"] is not None),
                    key=lambda i: (pairs[i]["ar1"], i))  # fmt: skip
    return sorted(set(ranked[:PLOTTED]) | set(ranked[-PLOTTED:]))


def _plots(
    fleet: _Fleet, matches_dir: str | Path, pairs: list[dict[str, Any]], radius: float
) -> dict[int, dict[str, Any]]:
    """Map and histogram data of the plotted pairs (their parts read a second time)."""
    chosen = plotted_pairs(pairs)
    wanted = {(pairs[i]["query"], pairs[i]["db"]): i for i in chosen}
    out: dict[int, dict[str, Any]] = {}
    for meta, table in iter_parts(matches_dir, only={q for q, _ in wanted}, columns=PART_COLUMNS):
        for label, dbs, c in _searches(meta, _columns(table)):
            i = wanted.get((meta["query_session"], label))
            if i is None:
                continue
            q = fleet.rows(meta["query_session"])
            top = c["rank"] == 0
            qxy = q.position[q.rows_of(c["query_seq"][top]), :2]
            to = np.full((int(top.sum()), 2), np.nan)
            for code, name in enumerate(c["db_names"]):
                mine = c["db_code"][top] == code
                if mine.any():
                    r = fleet.rows(name)
                    to[mine] = r.position[r.rows_of(c["db_seq"][top][mine]), :2]
            db_names = [d for d in dbs if d != q.session] or [q.session]
            track = np.concatenate([fleet.rows(n).position[:, :2] for n in db_names])
            if len(track) > BACKGROUND_POINTS:
                track = track[np.linspace(0, len(track) - 1, BACKGROUND_POINTS).astype(int)]
            geo = c["geo"][top]
            out[i] = {
                "db_xy": track.tolist(),
                "query_xy": q.position[:, :2].tolist(),
                "top1_from": qxy.tolist(),
                "top1_to": to.tolist(),
                "top1_true": (np.isfinite(geo) & (geo <= radius)).tolist(),
                "top1_distance": c["distance"][top].tolist(),
                "connect": len(db_names) == 1,
            }
    return out


def _mean(values: list[float | None]) -> float | None:
    real = [v for v in values if v is not None]
    return float(np.mean(real)) if real else None


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


NA = "n/a"  # a metric that needs true matches, where no query has one (no ground truth)


def judged(row: dict[str, Any]) -> bool:
    """Whether a pair, session or total has a query with a true match: without one, recall,
    F1max and AUC are not 0 but undefined, and shown as n/a."""
    return bool(row.get("with_true_match"))


def recall_cell(row: dict[str, Any], value: float | None) -> str:
    """A recall (%) of ``row``: n/a without true matches, "–" past the search's top-k."""
    return _pct(value) if judged(row) else NA


def pr_cells(row: dict[str, Any], threshold: bool = False) -> tuple[str, str]:
    """``row``'s F1max (with its threshold if asked) and AUC, or n/a for both."""
    pr = row.get("pr")
    if not judged(row) or not pr or pr.get("f1_max") is None:
        return NA, NA
    at = f" ({pr['threshold']:.3g})" if threshold and pr.get("threshold") is not None else ""
    return f"{pr['f1_max']:.3f}{at}", f"{pr['auc']:.3f}"


MARKDOWN_PAIRS = 200  # pairs listed in report.md; report.json has every one


def render_markdown(report: dict[str, Any], name: str | None = None) -> str:
    """``report.md``; ``name`` is the model's, for the provenance (default: its descriptor)."""
    search = report["search"] or {}
    recall = search.get("recall_vs_exact")
    note = f", recall against exact {recall:.3f}" if recall is not None else ""
    model = name or (report.get("provenance") or {}).get("model", {}).get("name", "model")
    lines = [
        "# Place recognition report",
        "",
        *provenance.markdown_lines({model: report}),
        f"True match within {report['radius_m']:g} m (protocol {report['protocol']}); search "
        f"{search.get('method')} top-{search.get('k')}{note}.",
        "Recall counts only queries with a true match in the database. A top-1 is accepted "
        "below a distance threshold and is a true positive within the radius (PR, F1max, AUC). "
        f"{NA}: no query has a true match (no ground truth), so recall, F1max and AUC are "
        "undefined.",
        "",
        f"{PAIR_HEAD} mode | queries | with a true match | AR@1 % | AR@5 % | AR@20 % "
        "| Recall@1% (k) | F1max (threshold) | AUC |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    pairs = report["pairs"]
    shown = pairs if len(pairs) <= MARKDOWN_PAIRS else [pairs[i] for i in plotted_pairs(pairs)]
    for p in shown:
        f1, auc = pr_cells(p, threshold=True)
        one = p["recall_at_1pct"]
        lines.append(
            f"| {p['query']} | {p['db']} | {p['mode']} | {p['queries']} | {p['with_true_match']} "
            f"| {recall_cell(p, p['ar1'])} | {recall_cell(p, p['ar5'])} "
            f"| {recall_cell(p, p['ar20'])} | {recall_cell(p, one['value'])} ({one['k']}) "
            f"| {f1} | {auc} |"
        )
    if len(shown) < len(pairs):
        lines.append(
            f"| ({len(pairs) - len(shown)} more pairs in report.json) | | | | | | | | | | |"
        )
    t = report["total"]
    if t.get("queries"):
        f1, auc = pr_cells(t, threshold=True)
        lines.append(
            f"| **all pairs** | | | {t['queries']} | {t['with_true_match']} "
            f"| {recall_cell(t, t['ar1'])} | {recall_cell(t, t['ar5'])} "
            f"| {recall_cell(t, t['ar20'])} | | {f1} | {auc} |"
        )
    turned = [p for p in pairs if p.get("rotation")]
    if turned:
        angles = turned[0]["rotation"]["angles_deg"]
        lines += ["", "Recall@1 % with every query scan turned (the yaw study)", ""]
        lines.append(f"{PAIR_HEAD} " + " | ".join(f"{a:g}°" for a in angles) + " |")
        lines.append("|---|---" + "|---" * len(angles) + "|")
        for p in turned:
            cells = " | ".join(_pct(v) for v in p["rotation"]["recall_at_1"])
            lines.append(f"| {p['query']} | {p['db']} | {cells} |")
    lines += verification.markdown_lines(report, shown)
    m = report["ar1_matrix"]
    if m["query"] and len(m["db"]) <= 30:
        unjudged = {(p["query"], p["db"]) for p in pairs if not judged(p)}
        lines += ["", "AR@1 % (rows: query, columns: database)", ""]
        lines.append("| query \\ database | " + " | ".join(m["db"]) + " |")
        lines.append("|---" * (len(m["db"]) + 1) + "|")
        for query, row in zip(m["query"], m["values"], strict=True):
            values = [NA if (query, d) in unjudged else _pct(v)
                      for d, v in zip(m["db"], row, strict=True)]  # fmt: skip
            lines.append(f"| {query} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


def side_by_side(reports: dict[str, dict[str, Any]]) -> str:
    """One table comparing models (one report each) on the same session pairs."""
    names = list(reports)
    lines = [
        "# Place recognition: models side by side",
        "",
        *provenance.markdown_lines(reports),
        "AR@1 / AR@5 / AR@20 % per (query, database) session pair; recall counts only queries "
        "with a true match in the database. Each model's full report: `<model>/report.md`.",
        "",
        f"{PAIR_HEAD} " + " | ".join(names) + " |",
        "|---|---" + "|---" * len(names) + "|",
    ]
    index = {name: {(p["query"], p["db"]): p for p in r["pairs"]} for name, r in reports.items()}
    keys = list(dict.fromkeys(key for name in names for key in index[name]))
    for query, db in keys[:MARKDOWN_PAIRS]:
        cells = []
        for name in names:
            pair = index[name].get((query, db))
            cells.append(
                "–" if pair is None else NA if not judged(pair)
                else f"{_pct(pair['ar1'])} / {_pct(pair['ar5'])} / {_pct(pair['ar20'])}"
            )  # fmt: skip
        lines.append(f"| {query} | {db} | " + " | ".join(cells) + " |")
    if len(keys) > MARKDOWN_PAIRS:
        lines.append(f"| ({len(keys) - MARKDOWN_PAIRS} more pairs in each report.json) | |"
                     + " |" * len(names))  # fmt: skip
    totals = [recall_cell(reports[n]["total"], reports[n]["total"].get("ar1"))
              if reports[n]["total"].get("pairs") else "–" for n in names]  # fmt: skip
    lines.append("| **all pairs, AR@1** | | " + " | ".join(totals) + " |")
    f1 = [pr_cells(r["total"])[0] if r["total"].get("pr") else "–"
          for r in reports.values()]  # fmt: skip
    lines.append("| **all pairs, F1max** | | " + " | ".join(f1) + " |")
    checked = [r["total"].get("verification") for r in reports.values()]
    if any(checked):
        cells = ["–" if v is None else f"{verification.cell(v)}" for v in checked]
        lines.append("| **verified: precision / kept %** | | " + " | ".join(cells) + " |")
    radius = {r["radius_m"] for r in reports.values()}
    lines += ["", f"True match within {', '.join(f'{x:g}' for x in sorted(radius))} m."]
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], out: str | Path, name: str = "model") -> tuple[Path, Path]:
    """``report.json``, ``report.md`` and the self-contained ``report.html`` into ``out``."""
    from cvtstream.evaluation.html import write_html

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    json_path, md_path = folder / "report.json", folder / "report.md"
    numbers = {k: v for k, v in report.items() if not k.startswith("_")}
    write_text_atomic(json_path, json.dumps(numbers, indent=1))
    write_text_atomic(md_path, render_markdown(report, name))
    write_html({name: report}, folder / "report.html")
    return json_path, md_path
