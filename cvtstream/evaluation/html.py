"""The self-contained HTML report: every table and plot in one file, images embedded.

Plots (matplotlib, Agg, PNG as base64): Recall@N and PR curves (with the F1max point) of every
model's pooled pairs, and of each pair while there are few; the AR@1 matrix as a heat map; the
distance histograms of true and false top-1 matches; and for the worst and best pairs a
trajectory map with each query's top-1 drawn as an arc (green true, red false). Several
models (one report each) go side by side in one page, whose size stays flat with the fleet;
each model keeps one line style and marker in every plot, each pair one colour, and legends
lie beside the axes, never over the curves.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from cvtstream.atomic import write_text_atomic
from cvtstream.evaluation import provenance, verification
from cvtstream.evaluation.cells import NA, judged, pr_cells, recall_cell
from cvtstream.evaluation.direction import pair_label
from cvtstream.evaluation.types import (
    PR,
    Histogram,
    Pair,
    PairPlot,
    Report,
    Session,
    Total,
    YawStudy,
    plotted_pairs,
)

__all__ = ["render_html", "write_html"]

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em;color:#222}
h1{margin-bottom:.2em} h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6em 0} td,th{border:1px solid #ccc;padding:.25em .6em;
text-align:right} th{background:#f4f4f4} td:first-child,td:nth-child(2){text-align:left}
img{max-width:100%;height:auto;display:block;margin:.4em 0} .note{color:#666;font-size:.9em}
.warning{color:#fff;background:#b00020;padding:.6em 1em;font-size:1.1em}
#provenance td{text-align:left;overflow-wrap:anywhere;max-width:22em}
"""


def _png(fig: Any, alt: str) -> str:
    """The figure as an embedded image; ``alt`` says what it shows, for those who cannot see
    it. The tight box takes in the legends, which lie outside the axes."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _pair_name(pair: Pair) -> str:
    """The one way the page names a pair, in titles, legends and alt texts alike."""
    return pair_label(pair.query, pair.db)


def _legend(ax: Any) -> None:
    """The legend right of the axes, so that it hides no curve, however many there are."""
    rows = len(ax.get_legend_handles_labels()[1])
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
              ncol=1 + rows // 25)  # fmt: skip


_LINESTYLES = ["-", "--", ":", "-."]
_MARKERS = ["o", "s", "^", "D", "v", "P"]


class _Style(TypedDict):
    ls: str
    marker: str


def _model_styles(models: Iterable[str]) -> dict[str, _Style]:
    """One line style and marker per model, the same in every plot: models are told apart by
    the line, pairs by the colour."""
    return {m: {"ls": _LINESTYLES[i % len(_LINESTYLES)], "marker": _MARKERS[i % len(_MARKERS)]}
            for i, m in enumerate(models)}  # fmt: skip


def _pair_colours(pairs: Sequence[Pair]) -> dict[tuple[str, str], Any]:
    """One colour per (query, db), the same for every model, so one pair compares across them;
    black is left to the pooled curves."""
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys((p.query, p.db) for p in pairs))
    cmap = plt.get_cmap("tab10" if len(keys) <= 10 else "tab20")
    return {key: cmap(i % cmap.N) for i, key in enumerate(keys)}


FEW = 12  # pairs drawn one by one in the Recall@N and PR plots at most
LISTED = 60  # pairs and sessions listed one by one; beyond, the worst and best
LABELLED = 30  # sessions a side up to which the AR@1 matrix names and numbers its cells


def _recall_plot(reports: Mapping[str, Report]) -> str:
    import matplotlib.pyplot as plt

    styles = _model_styles(reports)
    few = [p for r in reports.values() if len(r.pairs) <= FEW for p in r.pairs]
    colours = _pair_colours(few)
    fig, ax = plt.subplots(figsize=(7, 4))
    for model, rep in reports.items():
        style = styles[model]
        total = rep.total.recall_at_n
        if total:
            curve = [np.nan if v is None else 100 * v for v in total]
            ax.plot(range(1, len(curve) + 1), curve, lw=2.5, color="k", ms=4, **style,
                    label=f"{model}: all pairs")  # fmt: skip
        if len(rep.pairs) <= FEW:
            for pair in rep.pairs:
                curve = [np.nan if v is None else 100 * v for v in pair.recall_at_n]
                ax.plot(range(1, len(curve) + 1), curve, lw=1, ms=3, **style,
                        color=colours[pair.query, pair.db],
                        label=f"{model}: {_pair_name(pair)}")  # fmt: skip
    ax.set(xlabel="N", ylabel="Recall@N (%)", ylim=(0, 101), title="Recall@N")
    ax.grid(alpha=0.3)
    _legend(ax)
    each = " and of each pair" if few else ""
    return _png(fig, f"Recall@N (%) against N for {', '.join(reports)}: all pairs pooled{each}")


def _pr_line(ax: Any, pr: PR, label: str, lw: float, colour: Any, style: _Style) -> None:
    """The curve with its F1max point marked; the value goes in the legend, since labels at
    the points crowd each other where the curves end."""
    p, r = np.array(pr.precision), np.array(pr.recall)
    label = f"{label}, F1max {pr.f1_max:.2f} at {pr.threshold:.3g}"
    ax.plot(r, p, lw=lw, color=colour, ls=style["ls"], label=label)
    if len(p):
        best = int(np.argmax(np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0)))
        ax.plot(r[best], p[best], style["marker"], color=colour, ms=5)


def _has_curve(row: Pair | Total) -> bool:
    """Whether a pair or total has a PR curve to draw: none without true matches."""
    return judged(row) and row.pr.f1_max is not None


def _pr_plot(reports: Mapping[str, Report]) -> str | None:
    import matplotlib.pyplot as plt

    pooled = [(m, r.total.pr) for m, r in reports.items() if _has_curve(r.total)]
    if not pooled:
        return None
    styles = _model_styles(reports)
    each = {m: [p for p in reports[m].pairs if _has_curve(p)]
            if 1 < len(reports[m].pairs) <= FEW else [] for m, _ in pooled}  # fmt: skip
    colours = _pair_colours([p for pairs in each.values() for p in pairs])
    fig, ax = plt.subplots(figsize=(6, 4))
    for model, pr in pooled:
        _pr_line(ax, pr, f"{model}: all pairs", 2.5, "k", styles[model])
        for pair in each[model]:
            _pr_line(ax, pair.pr, f"{model}: {_pair_name(pair)}", 1,
                     colours[pair.query, pair.db], styles[model])  # fmt: skip
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title="Precision and recall over every top-1 distance")  # fmt: skip
    ax.grid(alpha=0.3)
    _legend(ax)
    alt = (f"Precision against recall over the top-1 distance threshold for "
           f"{', '.join(m for m, _ in pooled)}: all pairs pooled"
           f"{' and each pair' if colours else ''}, the F1max point of each marked")  # fmt: skip
    return _png(fig, alt)


def _rotation_plot(models: list[str], turned: list[tuple[str, Pair, YawStudy]]) -> str:
    """``models`` are every model of the page, in order, so each keeps its line style."""
    import matplotlib.pyplot as plt

    styles = _model_styles(models)
    colours = _pair_colours([pair for _, pair, _ in turned])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for model, pair, rot in turned:
        values = [np.nan if v is None else 100 * v for v in rot.recall_at_1]
        colour = colours[pair.query, pair.db]
        ax.plot(rot.angles_deg, values, **styles[model], color=colour,
                label=f"{model}: {_pair_name(pair)}")  # fmt: skip
    ax.set(xlabel="query turned by (degrees)", ylabel="Recall@1 (%)", ylim=(0, 101),
           title="Yaw study: Recall@1 under query rotation")  # fmt: skip
    ax.grid(alpha=0.3)
    _legend(ax)
    names = ", ".join(f"{m}: {_pair_name(p)}" for m, p, _ in turned[:FEW])
    names += f" and {len(turned) - FEW} more pairs" if len(turned) > FEW else ""
    return _png(fig, f"Recall@1 (%) against the yaw the queries are turned by, for {names}")


def _matrix_plot(model: str, rep: Report) -> str | None:
    """The AR@1 matrix as a heat map, rows queries and columns databases; cells are numbered
    and named while they are readable."""
    import matplotlib.pyplot as plt

    m = rep.ar1_matrix
    if not m.query:
        return None
    values = np.array([[np.nan if v is None else 100 * v for v in row] for row in m.values])
    rows, cols = values.shape
    small = max(rows, cols) <= LABELLED
    size = (1.6 + 1.1 * cols, 1.2 + 0.6 * rows) if small else (9.0, 8.0)
    # Many queries against one database would otherwise be a strip too thin to read.
    size = (max(size[0], size[1] / 3), max(size[1], size[0] / 3))
    fig, ax = plt.subplots(figsize=size)
    image = ax.imshow(values, vmin=0, vmax=100, cmap="viridis", aspect="auto",
                      interpolation="nearest")  # fmt: skip
    if small:
        ax.set_xticks(range(cols), m.db, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(rows), m.query, fontsize=8)
        for (i, j), v in np.ndenumerate(values):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.0f}", ha="center", va="center", color="w" if v < 60 else "k")
    shape = f"{_count(rows, 'query', 'queries')} x {_count(cols, 'database')}"
    ax.set(title=f"{model}: AR@1 (%), {shape}", xlabel="database (columns)",
           ylabel="query (rows)")  # fmt: skip
    fig.colorbar(image, ax=ax, fraction=0.05)
    return _png(fig, f"{model}: heat map of AR@1 (%) over {shape} (rows: query, columns: "
                "database)")  # fmt: skip


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else many or one + 's'}"


MAP_SIDES = 3.0  # a map's long side against its short one at most: no sliver of a straight route
BULGE = 0.3  # how far a top-1 arc bows out of its chord, as a share of the chord's length


def _arcs(start: np.ndarray, end: np.ndarray, points: int = 12) -> np.ndarray:
    """Each top-1 as an arc bowed to the left of its chord: along a straight route a chord would
    lie on the tracks and be lost under them."""
    t = np.linspace(0.0, 1.0, points)[None, :, None]
    chord = end - start
    control = (start + end) / 2 + BULGE * np.stack([-chord[:, 1], chord[:, 0]], axis=1)
    a, c, b = start[:, None], control[:, None], end[:, None]
    out: np.ndarray = (1 - t) ** 2 * a + 2 * t * (1 - t) * c + t**2 * b
    return out


def _window(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The centre and size of a window around the points, padded on the short side to at least
    a third of the long one, so that a straight route is not a sliver."""
    finite = points[np.isfinite(points).all(axis=1)]
    if not len(finite):
        return np.zeros(2), np.full(2, 20.0)
    low, high = finite.min(axis=0), finite.max(axis=0)
    size = np.maximum((high - low) * 1.1, 20.0)
    return (low + high) / 2, np.maximum(size, size.max() / MAP_SIDES)


def _map_plot(model: str, pair: Pair, plot: PairPlot) -> str:
    """Both tracks with each query's top-1 as an arc, in equal aspect; the figure takes the
    shape of the window, so the arcs fill it whichever way the route runs."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    db, q = plot.db_xy.reshape(-1, 2), plot.query_xy.reshape(-1, 2)
    start, end = plot.top1_from.reshape(-1, 2), plot.top1_to.reshape(-1, 2)
    true = plot.top1_true
    known = np.isfinite(start).all(axis=1) & np.isfinite(end).all(axis=1)
    start, end, true = start[known], end[known], true[known]
    arcs = _arcs(start, end)
    centre, size = _window(np.vstack([db, q, arcs.reshape(-1, 2)]))
    wide = size[0] / size[1]
    fig, ax = plt.subplots(figsize=(7.0, max(7.0 / wide, 2.0)) if wide >= 1 else (6.0 * wide, 6.0))
    style = "-" if plot.connect else "."
    ax.plot(db[:, 0], db[:, 1], style, color="0.6", lw=2, ms=1, label=f"database {pair.db}")
    ax.plot(q[:, 0], q[:, 1], "-", color="tab:blue", lw=1, label=f"query {pair.query}")
    for outcome, colour in ((True, "tab:green"), (False, "tab:red")):
        mine = true == outcome
        label = f"top-1 {'true' if outcome else 'false'} ({int(mine.sum())})"
        ax.add_collection(LineCollection(list(arcs[mine]), colors=colour, linewidths=0.7,
                                         zorder=3, label=label))  # fmt: skip
        # The query end marked too: a true top-1 is short, its arc hardly longer than a dot.
        ax.plot(start[mine, 0], start[mine, 1], "o", color=colour, ms=2, zorder=4)
    ax.set_xlim(centre[0] - size[0] / 2, centre[0] + size[0] / 2)
    ax.set_ylim(centre[1] - size[1] / 2, centre[1] + size[1] / 2)
    ax.set(aspect="equal", title=f"{model}: {_pair_name(pair)}", xlabel="x (m)", ylabel="y (m)")
    _legend(ax)
    alt = (f"{model}: trajectory map of {_pair_name(pair)}, the database and query tracks with "
           f"each query's top-1 drawn as an arc, {int(true.sum())} true in green and "
           f"{int((~true).sum())} false in red")  # fmt: skip
    return _png(fig, alt)


def _histogram(title: str, h: Histogram, alt: str) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    e = np.asarray(h.edges)
    width = np.diff(e)
    ax.bar(e[:-1], h.true, width=width, align="edge", alpha=0.6, color="tab:green",
           label=f"true ({int(np.sum(h.true))})")  # fmt: skip
    ax.bar(e[:-1], h.false, width=width, align="edge", alpha=0.6, color="tab:red",
           label=f"false ({int(np.sum(h.false))})")  # fmt: skip
    ax.set(xlabel="distance of the top-1 (the method's own)", ylabel="queries", title=title)
    _legend(ax)
    return _png(fig, alt)


def _pair_histogram(model: str, pair: Pair, plot: PairPlot) -> str:
    d, t = plot.top1_distance, plot.top1_true
    edges = np.linspace(0, max(float(d.max()) if d.size else 1.0, 1e-6), 30)
    name = f"{model}: {_pair_name(pair)}"
    counts = Histogram(edges=edges.tolist(), true=np.histogram(d[t], edges)[0].tolist(),
                       false=np.histogram(d[~t], edges)[0].tolist())  # fmt: skip
    return _histogram(name, counts, f"{name}: histogram of the top-1 descriptor distances, "
                      "true and false matches apart")  # fmt: skip


def _cells(values: Sequence[object]) -> str:
    return "".join(f"<td>{v}</td>" for v in values)


def _pairs_table(reports: Mapping[str, Report]) -> list[str]:
    esc = html.escape
    out = [
        "<table><tr><th>model</th><th>query</th><th>database</th><th>mode</th><th>queries</th>"
        "<th>with a true match</th><th>AR@1 %</th><th>AR@5 %</th><th>AR@20 %</th>"
        "<th>Recall@1% (k)</th><th>F1max</th><th>AUC</th></tr>"
    ]
    notes = []
    for model, rep in reports.items():
        pairs = rep.pairs
        shown = range(len(pairs)) if len(pairs) <= LISTED else plotted_pairs(pairs)
        for i in shown:
            p = pairs[i]
            one = p.recall_at_1pct
            f1, auc = pr_cells(p)
            out.append("<tr>" + _cells([
                esc(model), esc(p.query), esc(p.db), p.mode, p.queries, p.with_true_match,
                recall_cell(p, p.ar1), recall_cell(p, p.ar5), recall_cell(p, p.ar20),
                f"{recall_cell(p, one.value)} ({one.k})", f1, auc]) + "</tr>")  # fmt: skip
        t = rep.total
        if t.queries:
            f1, auc = pr_cells(t)
            out.append(
                "<tr><th>"
                + esc(model)
                + "</th>"
                + _cells(
                    [
                        "<b>all pairs</b>",
                        f"{t.pairs} pairs",
                        "",
                        t.queries,
                        t.with_true_match,
                        recall_cell(t, t.ar1),
                        recall_cell(t, t.ar5),
                        recall_cell(t, t.ar20),
                        "",
                        f1,
                        auc,
                    ]
                )
                + "</tr>"
            )
        if len(pairs) > LISTED:
            notes.append(f"{esc(model)}: the worst and best of {len(pairs)} pairs are listed; "
                         "report.json holds every one.")  # fmt: skip
    return [*out, *_end_table(notes)]


def _end_table(notes: list[str]) -> list[str]:
    return ["</table>", *(f"<p class='note'>{n}</p>" for n in notes)]


def _sessions_table(reports: Mapping[str, Report]) -> list[str]:
    """Each query session against all its databases together."""
    esc = html.escape
    out = [
        "<h2>Sessions</h2><p class='note'>Each query session against all its databases "
        "together (for separate searches, their top-k merged).</p>",
        "<table><tr><th>model</th><th>query</th><th>mode</th><th>databases</th>"
        "<th>queries</th><th>with a true match</th><th>AR@1 %</th><th>AR@5 %</th>"
        "<th>AR@20 %</th><th>F1max</th><th>AUC</th></tr>",
    ]
    notes = []
    for model, rep in reports.items():
        sessions: list[Session] = rep.sessions
        order = sorted(range(len(sessions)), key=lambda i: (sessions[i].ar1 or 0.0, i))
        shown = order if len(order) <= LISTED else order[: LISTED // 2] + order[-LISTED // 2 :]
        for i in sorted(shown):
            s = sessions[i]
            f1, auc = pr_cells(s)
            out.append("<tr>" + _cells([
                esc(model), esc(s.session), s.mode, s.databases, s.queries, s.with_true_match,
                recall_cell(s, s.ar1), recall_cell(s, s.ar5), recall_cell(s, s.ar20), f1,
                auc]) + "</tr>")  # fmt: skip
        if len(sessions) > LISTED:
            notes.append(f"{esc(model)}: the {LISTED // 2} worst and best of {len(sessions)} "
                         "sessions by AR@1; report.json holds every one.")  # fmt: skip
    return [*out, *_end_table(notes)]


def render_html(reports: Mapping[str, Report]) -> str:
    """One page for one or more models' reports, with their plot data. Its size does not grow
    with the fleet: pairs and sessions beyond a screenful are listed worst and best only, and
    only those pairs get maps."""
    import matplotlib

    matplotlib.use("Agg")
    first = next(iter(reports.values()))
    esc = html.escape
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>cvtstream place recognition report</title>",
        f"<style>{_STYLE}</style></head><body>",
        "<h1>Place recognition report</h1>",
        *provenance.html_lines({name: r.provenance for name, r in reports.items()}),
        f"<p class='note'>True match within {first.radius_m:g} m (protocol "
        f"{esc(first.protocol)}). Recall counts only queries with a true match in the "
        "database. A top-1 is accepted below a distance threshold and is a true positive when "
        f"it lies within the radius (PR, F1max, AUC). {NA}: no query has a true match (no "
        "ground truth), so recall, F1max and AUC are undefined. Models: "
        + ", ".join(esc(m) for m in reports)
        + ".</p>",
        "<h2>Summary</h2>",
        *_pairs_table(reports),
        *verification.html_table(reports),
        *_sessions_table(reports),
        "<h2>Recall@N</h2>",
        _recall_plot(reports),
    ]
    pr_plot = _pr_plot(reports)
    if pr_plot:
        parts += ["<h2>Precision and recall</h2>", pr_plot]
    turned = [(m, p, p.rotation) for m, r in reports.items() for p in r.pairs if p.rotation]
    if turned:
        parts += [
            "<h2>Recall@1 with the queries turned</h2>",
            _rotation_plot(list(reports), turned),
        ]
    matrices = [m for m in (_matrix_plot(name, rep) for name, rep in reports.items()) if m]
    if matrices:
        parts += ["<h2>AR@1 over all session pairs</h2>", *matrices]
    parts.append("<h2>Top-1 distances</h2>")
    for model, rep in reports.items():
        h = rep.plots.pooled
        if h:
            parts.append(_histogram(f"{model}: all pairs", h,
                                    f"{model}: histogram of the top-1 descriptor distances "
                                    "over all pairs, true and false matches apart"))  # fmt: skip
    parts.append("<h2>Trajectories and top-1 matches</h2>")
    for model, rep in reports.items():
        plots = rep.plots.pairs
        if len(rep.pairs) > len(plots):
            parts.append(f"<p class='note'>{esc(model)}: the worst and the best pairs by AR@1."
                         "</p>")  # fmt: skip
        for i in sorted(plots):
            pair = rep.pairs[i]
            parts += [_map_plot(model, pair, plots[i]), _pair_histogram(model, pair, plots[i])]
    parts.append("</body></html>")
    return "\n".join(parts)


def write_html(reports: Mapping[str, Report], path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, render_html(reports))
    return out
