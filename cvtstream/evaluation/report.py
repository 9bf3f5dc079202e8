"""Evaluation reports: every (database, query) session pair of a match run, and the total.

Reads only Parquet (the descriptor table for positions and times, the matches table) and
writes ``report.json`` (every number; its layout is described in :data:`REPORT_FIELDS`) and
``report.md`` (the tables a review shows). Ground truth is recomputed here from the poses
with the report's radius, so one match run can be judged at several radii.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow.compute as pc

from cvtstream.atomic import write_text_atomic
from cvtstream.errors import ConfigError, SourceError
from cvtstream.evaluation.metrics import has_true_match, pr_curve, recall_at_n
from cvtstream.retrieval import SessionScans, load_sessions, read_matches
from cvtstream.store.parquet import part_metadata

__all__ = ["PROTOCOL_RADIUS", "REPORT_FIELDS", "build_report", "write_report"]

Protocol = Literal["nclt", "oxford", "kitti"]
PROTOCOL_RADIUS: dict[str, float] = {"nclt": 15.0, "oxford": 25.0, "kitti": 15.0}
N_MAX = 25
LOGG3D_TRUE_M = 3.0
LOGG3D_FALSE_M = 20.0

REPORT_FIELDS = {
    "radius_m": "true-match radius (3-D, metres)",
    "protocol": "nclt | oxford | kitti: sets the default radius",
    "pairs[]": "one per (db, query) session pair: db, query, mode (cross | loop), queries, "
    "with_true_match, recall_at_n (Recall@1..25, null past the matches' top-k), ar1, ar5, ar20, "
    "recall_at_1pct {value, k}, and for loop closure pr {f1_max, threshold, auc, thresholds, "
    "precision, recall}",
    "total": "the same over every pair's queries pooled",
    "ar1_matrix": "{db: [...], query: [...], values: [[AR@1 or null]]} over all pairs",
    "search": "how the matches were searched (method, k, recall against exact search)",
    "pairs[].rotation": "with --rotate-queries: {angles_deg, recall_at_1} (queries re-embedded "
    "turned by each angle)",
}


def _pair_metrics(
    q: SessionScans,
    db: SessionScans,
    rows: dict[str, np.ndarray],
    radius: float,
    loop: bool,
    exclude_frames: int | None,
    exclude_seconds: float | None,
    k: int,
    logg3d: bool = False,
) -> dict[str, Any]:
    """Metrics of one pair from its match rows (already filtered to the pair)."""
    from cvtstream.retrieval import loop_candidates

    n = len(q)
    hits = np.zeros((n, k), dtype=bool)
    top1_d = np.full(n, np.inf)
    top1_true = np.zeros(n, dtype=bool)
    top1_geo = np.full(n, np.inf)
    searched = np.zeros(n, dtype=bool)
    index_of = {int(s): i for i, s in enumerate(q.seq)}  # seq -> row (time order)
    for seq, rank, dist, geo in zip(
        rows["query_seq"], rows["rank"], rows["distance"], rows["geo_distance_m"], strict=True
    ):
        i = index_of[int(seq)]
        searched[i] = True
        true = bool(np.isfinite(geo) and geo <= radius)
        if rank < k:
            hits[i, rank] = true
        if rank == 0:
            top1_d[i], top1_true[i] = dist, true
            top1_geo[i] = geo if np.isfinite(geo) else np.inf
    if loop:
        allowed = np.zeros((n, len(db)), dtype=bool)
        for i in range(n):
            allowed[i, : loop_candidates(q, i, exclude_frames, exclude_seconds)] = True
    else:
        allowed = None
    has = has_true_match(q.position, db.position, radius, allowed)
    has &= np.isfinite(q.position).all(axis=1)
    curve = recall_at_n(hits, has, N_MAX)
    curve_list = [None if (i >= k or math.isnan(v)) else float(v) for i, v in enumerate(curve)]
    k1 = max(round(len(db) / 100), 1)
    one_pct = None if k1 > k else curve_list[k1 - 1]
    out: dict[str, Any] = {
        "queries": int(n),
        "searched": int(searched.sum()),
        "with_true_match": int(has.sum()),
        "recall_at_n": curve_list,
        "ar1": curve_list[0],
        "ar5": curve_list[4] if k >= 5 else None,
        "ar20": curve_list[19] if k >= 20 else None,
        "recall_at_1pct": {"value": one_pct, "k": k1},
    }
    if loop:
        if logg3d:
            # LoGG3D-Net's rule: a top-1 within 3 m is right, beyond 20 m wrong, and queries
            # whose top-1 lies between are left out; loops are those within 3 m.
            near = has_true_match(q.position, db.position, LOGG3D_TRUE_M, allowed)
            keep = searched & ((top1_geo <= LOGG3D_TRUE_M) | (top1_geo > LOGG3D_FALSE_M))
            pr = pr_curve(top1_d[keep], top1_geo[keep] <= LOGG3D_TRUE_M, near[keep])
        else:
            pr = pr_curve(top1_d[searched], top1_true[searched], has[searched])
        out["pr"] = {
            "rule": "logg3d 3 m / 20 m" if logg3d else f"within {radius:g} m",
            "f1_max": pr.f1_max,
            "threshold": pr.f1_threshold,
            "auc": pr.auc,
            "thresholds": pr.thresholds.tolist(),
            "precision": pr.precision.tolist(),
            "recall": pr.recall.tolist(),
        }
    out["_hits"], out["_has"] = hits, has
    rows_xy = {int(seq): i for i, seq in enumerate(q.seq)}
    db_row = {int(seq): j for j, seq in enumerate(db.seq)}
    top = rows["rank"] == 0
    frm, to = [], []
    for seq, dseq in zip(rows["query_seq"][top], rows["db_seq"][top], strict=True):
        frm.append(q.position[rows_xy[int(seq)], :2].tolist())
        to.append(db.position[db_row[int(dseq)], :2].tolist())
    out["_plot"] = {
        "db_xy": db.position[:, :2].tolist(),
        "query_xy": q.position[:, :2].tolist(),
        "top1_from": frm,
        "top1_to": to,
        "top1_true": top1_true[searched].tolist(),
        "top1_distance": top1_d[searched].tolist(),
    }
    return out


def build_report(
    index_dir: str | Path,
    matches_dir: str | Path,
    *,
    radius: float | None = None,
    protocol: Protocol = "nclt",
    logg3d: bool = False,
) -> dict[str, Any]:
    """Every number of the report, as ``report.json`` holds it. ``logg3d`` judges loop
    closure by LoGG3D-Net's 3 m / 20 m rule instead of the radius."""
    if protocol not in PROTOCOL_RADIUS:
        raise ConfigError(f"protocol must be one of {sorted(PROTOCOL_RADIUS)}, not {protocol!r}")
    radius = PROTOCOL_RADIUS[protocol] if radius is None else float(radius)
    if not radius > 0:
        raise ConfigError(f"radius must be positive, got {radius}")
    table = read_matches(matches_dir)
    parts = sorted(Path(matches_dir, "matches").rglob("part-*.parquet"))
    if not parts:
        raise SourceError(Path(matches_dir), "no matches found (run cvtstream match first)")
    metas = {m["query_session"]: m for m in (part_metadata(p) for p in parts)}
    sessions = sorted(
        set(table.column("query_session").to_pylist()) | set(table.column("db_session").to_pylist())
    )
    scans = {s.session: s for s in load_sessions(index_dir, sessions)}
    pairs, pooled_hits, pooled_has, plots = [], [], [], []
    for qname in sorted(metas):
        meta = metas[qname]
        loop = meta["mode"] == "loop"
        k = int(meta["search"]["k"])
        for dname in meta["db_sessions"]:
            mask = pc.and_(
                pc.equal(table.column("query_session"), qname),
                pc.equal(table.column("db_session"), dname),
            )
            sub = table.filter(mask)
            cols = {
                "query_seq": sub.column("query_seq").to_numpy(),
                "rank": sub.column("rank").to_numpy(),
                "distance": sub.column("distance").to_numpy(),
                "geo_distance_m": sub.column("geo_distance_m").to_numpy(zero_copy_only=False)
                .astype(np.float64),
                "db_seq": sub.column("db_seq").to_numpy(),
            }  # fmt: skip
            metrics = _pair_metrics(
                scans[qname], scans[dname], cols, radius, loop,
                meta.get("exclude_frames"), meta.get("exclude_seconds"), k, logg3d,
            )  # fmt: skip
            pooled_hits.append(metrics.pop("_hits"))
            pooled_has.append(metrics.pop("_has"))
            plots.append(metrics.pop("_plot"))
            pairs.append(
                {"db": dname, "query": qname, "mode": meta["mode"], "search": meta["search"],
                 **metrics}
            )  # fmt: skip
    total: dict[str, Any] = {"pairs": len(pairs)}
    if pairs:
        width = max(h.shape[1] for h in pooled_hits)
        hits = np.zeros((sum(len(h) for h in pooled_hits), width), dtype=bool)
        row = 0
        for h in pooled_hits:
            hits[row : row + len(h), : h.shape[1]] = h
            row += len(h)
        has = np.concatenate(pooled_has)
        curve = recall_at_n(hits, has, N_MAX)
        kmin = min(h.shape[1] for h in pooled_hits)
        listed = [None if (i >= kmin or math.isnan(v)) else float(v) for i, v in enumerate(curve)]
        total.update(
            queries=len(has),
            with_true_match=int(has.sum()),
            recall_at_n=listed,
            ar1=listed[0],
            ar5=listed[4] if kmin >= 5 else None,
            ar20=listed[19] if kmin >= 20 else None,
            mean_ar1_over_pairs=_mean([p["ar1"] for p in pairs]),
        )
    dbs = sorted({p["db"] for p in pairs})
    queries = sorted({p["query"] for p in pairs})
    values = [[None for _ in queries] for _ in dbs]
    for p in pairs:
        values[dbs.index(p["db"])][queries.index(p["query"])] = p["ar1"]
    first = next(iter(metas.values())) if metas else {}
    return {
        "radius_m": radius,
        "protocol": protocol,
        "index": str(index_dir),
        "matches": str(matches_dir),
        "search": first.get("search"),
        "pairs": pairs,
        "total": total,
        "ar1_matrix": {"db": dbs, "query": queries, "values": values},
        "fields": REPORT_FIELDS,
        "_plots": plots,  # for the HTML report; not written to report.json
    }


def _mean(values: list[float | None]) -> float | None:
    real = [v for v in values if v is not None]
    return float(np.mean(real)) if real else None


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def render_markdown(report: dict[str, Any]) -> str:
    lines = [
        "# Place recognition report",
        "",
        f"Index `{report['index']}`, matches `{report['matches']}`; true match within "
        f"{report['radius_m']:g} m (protocol {report['protocol']}); search "
        f"{(report['search'] or {}).get('method')} top-{(report['search'] or {}).get('k')}.",
        "Recall counts only queries with a true match in the database.",
        "",
        "| db | query | mode | queries | with a true match | AR@1 % | AR@5 % | AR@20 % "
        "| Recall@1% (k) | F1max (threshold) | AUC |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in report["pairs"]:
        pr = p.get("pr")
        f1 = f"{pr['f1_max']:.3f} ({pr['threshold']:.3g})" if pr else "–"
        auc = f"{pr['auc']:.3f}" if pr else "–"
        one = p["recall_at_1pct"]
        lines.append(
            f"| {p['db']} | {p['query']} | {p['mode']} | {p['queries']} | {p['with_true_match']} "
            f"| {_pct(p['ar1'])} | {_pct(p['ar5'])} | {_pct(p['ar20'])} "
            f"| {_pct(one['value'])} ({one['k']}) | {f1} | {auc} |"
        )
    t = report["total"]
    if t.get("queries"):
        lines.append(
            f"| **all pairs** | | | {t['queries']} | {t['with_true_match']} | {_pct(t['ar1'])} "
            f"| {_pct(t['ar5'])} | {_pct(t['ar20'])} | | | |"
        )
    turned = [p for p in report["pairs"] if p.get("rotation")]
    if turned:
        angles = turned[0]["rotation"]["angles_deg"]
        lines += ["", "Recall@1 % with every query scan turned (the yaw study)", ""]
        lines.append("| db | query | " + " | ".join(f"{a:g}°" for a in angles) + " |")
        lines.append("|---|---" + "|---" * len(angles) + "|")
        for p in turned:
            cells = " | ".join(_pct(v) for v in p["rotation"]["recall_at_1"])
            lines.append(f"| {p['db']} | {p['query']} | {cells} |")
    m = report["ar1_matrix"]
    if m["db"]:
        lines += ["", "AR@1 % (rows: database, columns: query)", ""]
        lines.append("| db \\ query | " + " | ".join(m["query"]) + " |")
        lines.append("|---" * (len(m["query"]) + 1) + "|")
        for name, row in zip(m["db"], m["values"], strict=True):
            lines.append(f"| {name} | " + " | ".join(_pct(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


def side_by_side(reports: dict[str, dict[str, Any]]) -> str:
    """One table comparing models (one report each) on the same session pairs."""
    names = list(reports)
    lines = [
        "# Place recognition: models side by side",
        "",
        "AR@1 / AR@5 / AR@20 % per (database, query) session pair; recall counts only queries "
        "with a true match in the database. Each model's full report: `<model>/report.md`.",
        "",
        "| db | query | " + " | ".join(names) + " |",
        "|---|---" + "|---" * len(names) + "|",
    ]
    keys: list[tuple[str, str]] = []
    for rep in reports.values():
        for p in rep["pairs"]:
            if (p["db"], p["query"]) not in keys:
                keys.append((p["db"], p["query"]))
    for db, query in keys:
        cells = []
        for name in names:
            pair = next(
                (p for p in reports[name]["pairs"] if (p["db"], p["query"]) == (db, query)), None
            )
            cells.append(
                "–" if pair is None
                else f"{_pct(pair['ar1'])} / {_pct(pair['ar5'])} / {_pct(pair['ar20'])}"
            )  # fmt: skip
        lines.append(f"| {db} | {query} | " + " | ".join(cells) + " |")
    totals = [_pct(reports[n]["total"].get("ar1")) for n in names]
    lines.append("| **all pairs, AR@1** | | " + " | ".join(totals) + " |")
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
    write_text_atomic(md_path, render_markdown(report))
    write_html({name: report}, folder / "report.html")
    return json_path, md_path
