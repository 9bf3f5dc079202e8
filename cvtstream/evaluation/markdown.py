"""report.md: one model's report as tables (:func:`render_markdown`), or several models side by
side on the same session pairs (:func:`side_by_side`), each headed by its provenance.
"""

from __future__ import annotations

from collections.abc import Mapping

from cvtstream.evaluation import provenance, verification
from cvtstream.evaluation.cells import NA, judged, pct, pr_cells, recall_cell
from cvtstream.evaluation.direction import PAIR_HEAD
from cvtstream.evaluation.types import Pair, Report, plotted_pairs

__all__ = ["MARKDOWN_PAIRS", "render_markdown", "side_by_side"]

MARKDOWN_PAIRS = 200  # pairs listed in report.md; report.json has every one


def render_markdown(report: Report, name: str | None = None) -> str:
    """``report.md``; ``name`` is the model's, for the provenance (default: its descriptor)."""
    search = report.search or {}
    recall = search.get("recall_vs_exact")
    note = f", recall against exact {recall:.3f}" if recall is not None else ""
    model = name or report.provenance.model.name
    lines = [
        "# Place recognition report",
        "",
        *provenance.markdown_lines({model: report.provenance}),
        f"True match within {report.radius_m:g} m (protocol {report.protocol}); search "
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
    pairs = report.pairs
    shown = pairs if len(pairs) <= MARKDOWN_PAIRS else [pairs[i] for i in plotted_pairs(pairs)]
    for p in shown:
        f1, auc = pr_cells(p, threshold=True)
        one = p.recall_at_1pct
        lines.append(
            f"| {p.query} | {p.db} | {p.mode} | {p.queries} | {p.with_true_match} "
            f"| {recall_cell(p, p.ar1)} | {recall_cell(p, p.ar5)} "
            f"| {recall_cell(p, p.ar20)} | {recall_cell(p, one.value)} ({one.k}) "
            f"| {f1} | {auc} |"
        )
    if len(shown) < len(pairs):
        lines.append(
            f"| ({len(pairs) - len(shown)} more pairs in report.json) | | | | | | | | | | |"
        )
    t = report.total
    if t.queries:
        f1, auc = pr_cells(t, threshold=True)
        lines.append(
            f"| **all pairs** | | | {t.queries} | {t.with_true_match} "
            f"| {recall_cell(t, t.ar1)} | {recall_cell(t, t.ar5)} "
            f"| {recall_cell(t, t.ar20)} | | {f1} | {auc} |"
        )
    lines += _yaw_lines(pairs)
    lines += verification.markdown_lines(report.total.verification, shown)
    m = report.ar1_matrix
    if m.query and len(m.db) <= 30:
        unjudged = {(p.query, p.db) for p in pairs if not judged(p)}
        lines += ["", "AR@1 % (rows: query, columns: database)", ""]
        lines.append("| query \\ database | " + " | ".join(m.db) + " |")
        lines.append("|---" * (len(m.db) + 1) + "|")
        for query, row in zip(m.query, m.values, strict=True):
            values = [NA if (query, d) in unjudged else pct(v)
                      for d, v in zip(m.db, row, strict=True)]  # fmt: skip
            lines.append(f"| {query} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


def _yaw_lines(pairs: list[Pair]) -> list[str]:
    """The yaw study's table (nothing without one)."""
    turned = [(p, p.rotation) for p in pairs if p.rotation]
    if not turned:
        return []
    angles = turned[0][1].angles_deg
    lines = ["", "Recall@1 % with every query scan turned (the yaw study)", ""]
    lines.append(f"{PAIR_HEAD} " + " | ".join(f"{a:g}°" for a in angles) + " |")
    lines.append("|---|---" + "|---" * len(angles) + "|")
    for p, study in turned:
        cells = " | ".join(pct(v) for v in study.recall_at_1)
        lines.append(f"| {p.query} | {p.db} | {cells} |")
    return lines


def side_by_side(reports: Mapping[str, Report]) -> str:
    """One table comparing models (one report each) on the same session pairs."""
    names = list(reports)
    lines = [
        "# Place recognition: models side by side",
        "",
        *provenance.markdown_lines({name: r.provenance for name, r in reports.items()}),
        "AR@1 / AR@5 / AR@20 % per (query, database) session pair; recall counts only queries "
        "with a true match in the database. Each model's full report: `<model>/report.md`.",
        "",
        f"{PAIR_HEAD} " + " | ".join(names) + " |",
        "|---|---" + "|---" * len(names) + "|",
    ]
    index = {name: {(p.query, p.db): p for p in r.pairs} for name, r in reports.items()}
    keys = list(dict.fromkeys(key for name in names for key in index[name]))
    for query, db in keys[:MARKDOWN_PAIRS]:
        cells = []
        for name in names:
            pair = index[name].get((query, db))
            cells.append(
                "–" if pair is None else NA if not judged(pair)
                else f"{pct(pair.ar1)} / {pct(pair.ar5)} / {pct(pair.ar20)}"
            )  # fmt: skip
        lines.append(f"| {query} | {db} | " + " | ".join(cells) + " |")
    if len(keys) > MARKDOWN_PAIRS:
        lines.append(f"| ({len(keys) - MARKDOWN_PAIRS} more pairs in each report.json) | |"
                     + " |" * len(names))  # fmt: skip
    totals = [recall_cell(r.total, r.total.ar1) if r.total.pairs else "–"
              for r in reports.values()]  # fmt: skip
    lines.append("| **all pairs, AR@1** | | " + " | ".join(totals) + " |")
    f1 = [pr_cells(r.total)[0] for r in reports.values()]
    lines.append("| **all pairs, F1max** | | " + " | ".join(f1) + " |")
    checked = [r.total.verification for r in reports.values()]
    if any(checked):
        cells = ["–" if v is None else f"{verification.cell(v)}" for v in checked]
        lines.append("| **verified: precision / kept %** | | " + " | ".join(cells) + " |")
    radius = {r.radius_m for r in reports.values()}
    lines += ["", f"True match within {', '.join(f'{x:g}' for x in sorted(radius))} m."]
    return "\n".join(lines) + "\n"
