"""The self-contained HTML report: every table and plot in one file, images embedded.

Plots (matplotlib, Agg, PNG as base64): Recall@N and PR curves (with the F1max point) of every
model's pooled pairs, and of each model's pairs in a plot of its own while there are few (a
legend of a dozen lines, not of every model's); the AR@1 matrix as a heat map; the distance
histograms of true and false top-1 matches; and for the worst and best pairs a trajectory map
with each query's top-1 drawn as an arc (green true, red false; dotted where registration
rejected it). Several models (one report each) go side by side in one page, whose size stays
flat with the fleet; each model keeps one line style and marker in every plot, each pair one
colour, and legends lie beside the axes, never over the curves. Plots sit in a grid that
fills the page's width at any size, a table of contents leads to every section, and each
plotted pair is a section that folds away (``<details>``).
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypedDict
from urllib.parse import quote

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
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1em 2em;color:#222}
h1{margin-bottom:.2em} h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6em 0;display:block;overflow-x:auto;max-width:100%;
font-size:.92em}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right;white-space:nowrap}
th{background:#f4f4f4} #provenance td{white-space:normal}
td:first-child,td:nth-child(2){text-align:left} .note{color:#666;font-size:.9em}
.plots{display:grid;grid-template-columns:repeat(auto-fill,minmax(min(100%,34em),1fr));
gap:.6em 1.2em;align-items:start}
.row{display:flex;flex-wrap:wrap;gap:.6em 1.2em;align-items:flex-start;justify-content:space-around}
img{max-width:100%;max-height:34em;height:auto;display:block;margin:.4em auto}
nav ol{columns:22em;margin:.4em 0;padding-left:0;list-style:none}
nav li.sub{margin-left:1.2em;font-size:.92em} nav a,.outputs a{text-decoration:none}
details{border:1px solid #ddd;border-radius:4px;margin:.5em 0;padding:0 .8em}
summary{cursor:pointer;padding:.4em 0;font-weight:600}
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


def _legend(ax: Any, below: bool = False) -> None:
    """The legend outside the axes, so that it hides no curve, however many there are: right of
    them, or ``below`` them where the labels are long, so the figure is no wider than its axes
    and shown at full size its type stays readable."""
    rows = len(ax.get_legend_handles_labels()[1])
    if below:
        from matplotlib.transforms import ScaledTranslation

        # Half an inch under the axes, clear of the ticks and the x label at any axes height.
        under = ax.transAxes + ScaledTranslation(0, -0.5, ax.figure.dpi_scale_trans)
        ax.legend(fontsize=9, loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=under,
                  borderaxespad=0.0, ncol=1 + rows // 13, frameon=False)  # fmt: skip
        return
    ax.legend(fontsize=9, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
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


def _groups(reports: Mapping[str, Report]) -> list[tuple[dict[str, Report], bool]]:
    """Which curves go in one plot: every model's pooled pairs together, then each model's
    pairs in a plot of their own while there are few, so that no legend lists every pair of
    every model. One model's pooled curve and pairs share one plot."""
    each = {m: r for m, r in reports.items() if 1 < len(r.pairs) <= FEW}
    if len(reports) == 1:
        return [(dict(reports), bool(each))]
    return [(dict(reports), False), *(({m: r}, True) for m, r in each.items())]


def _title(models: Mapping[str, Report], each: bool, what: str) -> str:
    """A curve plot's title, saying whose pairs it draws: the tests and readers tell the
    plots apart by it."""
    if not each:
        return f"{what}: all pairs pooled"
    return f"{', '.join(models)}: {what[0].lower() + what[1:]} of each pair"


def _recall_plot(reports: Mapping[str, Report], each: bool, styles: dict[str, _Style]) -> str:
    import matplotlib.pyplot as plt

    colours = _pair_colours([p for r in reports.values() for p in r.pairs] if each else [])
    fig, ax = plt.subplots(figsize=(5.5, 3.0))
    for model, rep in reports.items():
        style = styles[model]
        total = rep.total.recall_at_n
        if total:
            curve = [np.nan if v is None else 100 * v for v in total]
            ax.plot(range(1, len(curve) + 1), curve, lw=2.5, color="k", ms=4, **style,
                    label=f"{model}: all pairs")  # fmt: skip
        for pair in rep.pairs if each else []:
            curve = [np.nan if v is None else 100 * v for v in pair.recall_at_n]
            ax.plot(range(1, len(curve) + 1), curve, lw=1, ms=3, **style,
                    color=colours[pair.query, pair.db],
                    label=f"{model}: {_pair_name(pair)}")  # fmt: skip
    ax.set(xlabel="N", ylabel="Recall@N (%)", ylim=(0, 101),
           title=_title(reports, each, "Recall@N"))  # fmt: skip
    ax.grid(alpha=0.3)
    _legend(ax, below=True)
    also = " and of each pair" if each else ""
    return _png(fig, f"Recall@N (%) against N for {', '.join(reports)}: all pairs pooled{also}")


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


def _pr_plot(reports: Mapping[str, Report], each: bool, styles: dict[str, _Style]) -> str | None:
    import matplotlib.pyplot as plt

    pooled = [(m, r.total.pr) for m, r in reports.items() if _has_curve(r.total)]
    if not pooled:
        return None
    mine = {m: [p for p in reports[m].pairs if _has_curve(p)] if each else [] for m, _ in pooled}
    colours = _pair_colours([p for pairs in mine.values() for p in pairs])
    fig, ax = plt.subplots(figsize=(5.5, 3.0))
    for model, pr in pooled:
        _pr_line(ax, pr, f"{model}: all pairs", 2.5, "k", styles[model])
        for pair in mine[model]:
            _pr_line(ax, pair.pr, f"{model}: {_pair_name(pair)}", 1,
                     colours[pair.query, pair.db], styles[model])  # fmt: skip
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title=_title(reports, each, "Precision and recall"))  # fmt: skip
    ax.grid(alpha=0.3)
    _legend(ax, below=True)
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
    _legend(ax, below=True)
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


MAP_SIDES = 2.0  # a map's long side against its short one at most: no sliver of a straight route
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
    half the long one, so that a straight route is not a sliver."""
    finite = points[np.isfinite(points).all(axis=1)]
    if not len(finite):
        return np.zeros(2), np.full(2, 20.0)
    low, high = finite.min(axis=0), finite.max(axis=0)
    size = np.maximum((high - low) * 1.1, 20.0)
    return (low + high) / 2, np.maximum(size, size.max() / MAP_SIDES)


#: How a top-1 arc is drawn by what registration said of it: (status, line style, marker).
_CHECKS = (("verified", "-", "o"), ("rejected", ":", "x"), ("", "--", "o"))


def _map_plot(model: str, pair: Pair, plot: PairPlot) -> str:
    """Both tracks with each query's top-1 as an arc, in equal aspect; the figure takes the
    shape of the window, at most 4.5 inches either way, so the arcs fill it whichever way the
    route runs and no map outgrows a screen. Verified top-1s are drawn solid and rejected ones
    dotted, the colour still the ground truth's, so a rejected true match shows."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    db, q = plot.db_xy.reshape(-1, 2), plot.query_xy.reshape(-1, 2)
    start, end = plot.top1_from.reshape(-1, 2), plot.top1_to.reshape(-1, 2)
    true, status = plot.top1_true, plot.top1_status
    known = np.isfinite(start).all(axis=1) & np.isfinite(end).all(axis=1)
    start, end, true = start[known], end[known], true[known]
    checked = status is not None
    said = np.array(["" if status is None or s not in ("verified", "rejected") else s
                     for s in (status[known] if status is not None else true)])  # fmt: skip
    arcs = _arcs(start, end)
    centre, size = _window(np.vstack([db, q, arcs.reshape(-1, 2)]))
    wide = size[0] / size[1]
    fig, ax = plt.subplots(figsize=(4.5, 4.5 / wide) if wide >= 1 else (4.5 * wide, 4.5))
    style = "-" if plot.connect else "."
    ax.plot(db[:, 0], db[:, 1], style, color="0.6", lw=2, ms=1, label=f"database {pair.db}")
    ax.plot(q[:, 0], q[:, 1], "-", color="tab:blue", lw=1, label=f"query {pair.query}")
    for outcome, colour in ((True, "tab:green"), (False, "tab:red")):
        for check, ls, marker in _CHECKS if checked else (("", "-", "o"),):
            mine = (true == outcome) & (said == check)
            if checked and not mine.any():
                continue
            how = f", {check or 'not verified'}" if checked else ""
            label = f"top-1 {'true' if outcome else 'false'}{how} ({int(mine.sum())})"
            ax.add_collection(LineCollection(list(arcs[mine]), colors=colour, linewidths=0.8,
                                             linestyles=ls, zorder=3, label=label))  # fmt: skip
            # The query end marked too: a true top-1 is short, its arc hardly longer than a dot.
            ax.plot(start[mine, 0], start[mine, 1], marker, color=colour, ms=2.5, zorder=4)
    ax.set_xlim(centre[0] - size[0] / 2, centre[0] + size[0] / 2)
    ax.set_ylim(centre[1] - size[1] / 2, centre[1] + size[1] / 2)
    ax.set(aspect="equal", title=f"{model}: {_pair_name(pair)}", xlabel="x (m)", ylabel="y (m)")
    _legend(ax, below=wide < 1)  # beside a tall map, the legend would make it square
    alt = (f"{model}: trajectory map of {_pair_name(pair)}, the database and query tracks with "
           f"each query's top-1 drawn as an arc, {int(true.sum())} true in green and "
           f"{int((~true).sum())} false in red")  # fmt: skip
    if checked:
        alt += (f"; {int((said == 'verified').sum())} verified by registration (solid) and "
                f"{int((said == 'rejected').sum())} rejected (dotted)")  # fmt: skip
    return _png(fig, alt)


def _histogram(title: str, h: Histogram, alt: str, size: tuple[float, float] = (6, 3)) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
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
    # Small enough to sit beside its map on a narrow page.
    return _histogram(name, counts, f"{name}: histogram of the top-1 descriptor distances, "
                      "true and false matches apart", size=(3.8, 2.6))  # fmt: skip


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
        "<p class='note'>Each query session against all its databases "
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


class _Page:
    """The page's sections as they are added, and the table of contents that leads to them."""

    def __init__(self) -> None:
        self.body: list[str] = []
        # The provenance section comes first, from :mod:`.provenance`.
        self.contents = ["<li><a href='#provenance'>Provenance</a></li>"]

    def section(self, key: str, title: str, body: Sequence[str], grid: bool = False) -> None:
        """A section headed ``title``, listed in the contents; ``grid``: its body is plots,
        laid side by side as the page's width allows."""
        self.contents.append(f"<li><a href='#{key}'>{html.escape(title)}</a></li>")
        inner = ["<div class='plots'>", *body, "</div>"] if grid else list(body)
        self.body += [f"<section id='{key}'><h2>{html.escape(title)}</h2>", *inner, "</section>"]

    def folded(self, key: str, title: str, body: Sequence[str], open_: bool) -> None:
        """A sub-section that folds away, listed in the contents under the last section."""
        self.contents.append(f"<li class='sub'><a href='#{key}'>{html.escape(title)}</a></li>")
        self.body += [f"<details id='{key}'{' open' if open_ else ''}><summary>"
                      f"{html.escape(title)}</summary><div class='row'>", *body,
                      "</div></details>"]  # fmt: skip


def _outputs(links: Mapping[str, str]) -> list[str]:
    """The line of links to the other outputs, so the page leads to the numbers behind it."""
    if not links:
        return []
    items = ", ".join(f"<a href='{html.escape(quote(href))}'>{html.escape(label)}</a>"
                      for label, href in links.items())  # fmt: skip
    return [f"<p class='outputs'>Outputs: {items}.</p>"]


def render_html(reports: Mapping[str, Report], links: Mapping[str, str] | None = None) -> str:
    """One page for one or more models' reports, with their plot data; ``links`` (label:
    relative path) are the other outputs the page leads to. Its size does not grow with the
    fleet: pairs and sessions beyond a screenful are listed worst and best only, and only
    those pairs get maps. Every section is in the contents; each pair's maps fold away, the
    worst pair of each model open."""
    import matplotlib

    matplotlib.use("Agg")
    first = next(iter(reports.values()))
    esc = html.escape
    styles = _model_styles(reports)
    page = _Page()
    page.section("summary", "Summary", _pairs_table(reports))
    checked = verification.html_table(reports)
    if checked:
        page.section("verification", "Loop closures before and after verification", checked)
    page.section("sessions", "Sessions", _sessions_table(reports))
    # Each group's Recall@N beside its PR curves: one row of the grid on a wide page.
    curves = [p for r, each in _groups(reports)
              for p in (_recall_plot(r, each, styles), _pr_plot(r, each, styles)) if p]  # fmt: skip
    page.section("curves", "Recall@N, precision and recall", curves, grid=True)
    turned = [(m, p, p.rotation) for m, r in reports.items() for p in r.pairs if p.rotation]
    if turned:
        page.section("yaw", "Recall@1 with the queries turned",
                     [_rotation_plot(list(reports), turned)], grid=True)  # fmt: skip
    matrices = [m for m in (_matrix_plot(name, rep) for name, rep in reports.items()) if m]
    if matrices:
        page.section("matrix", "AR@1 over all session pairs", matrices, grid=True)
    pooled = [_histogram(f"{model}: all pairs", rep.plots.pooled,
                         f"{model}: histogram of the top-1 descriptor distances over all pairs, "
                         "true and false matches apart")
              for model, rep in reports.items() if rep.plots.pooled]  # fmt: skip
    page.section("distances", "Top-1 distances", pooled, grid=True)
    notes = [f"<p class='note'>{esc(m)}: the worst and the best pairs by AR@1.</p>"
             for m, rep in reports.items() if len(rep.pairs) > len(rep.plots.pairs)]  # fmt: skip
    page.section("maps", "Trajectories and top-1 matches", notes)
    for k, (model, rep) in enumerate(reports.items()):
        plots = rep.plots.pairs
        worst = min(plots, key=lambda i: (rep.pairs[i].ar1 or 0.0, i), default=None)
        for i in sorted(plots):
            pair = rep.pairs[i]
            title = f"{model}: {_pair_name(pair)}, AR@1 {recall_cell(pair, pair.ar1)} %"
            page.folded(f"pair-{k}-{i}", title, [_map_plot(model, pair, plots[i]),
                        _pair_histogram(model, pair, plots[i])], open_=i == worst)  # fmt: skip
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        "<title>cvtstream place recognition report</title>",
        f"<style>{_STYLE}</style></head><body>",
        "<h1>Place recognition report</h1>",
        *_outputs(links or {}),
        "<nav id='contents'><b>Contents</b><ol>",
        *page.contents,
        "</ol></nav>",
        *provenance.html_lines({name: r.provenance for name, r in reports.items()}),
        f"<p class='note'>True match within {first.radius_m:g} m (protocol "
        f"{esc(first.protocol)}). Recall counts only queries with a true match in the "
        "database. A top-1 is accepted below a distance threshold and is a true positive when "
        f"it lies within the radius (PR, F1max, AUC). {NA}: no query has a true match (no "
        "ground truth), so recall, F1max and AUC are undefined. Models: "
        + ", ".join(esc(m) for m in reports)
        + ".</p>",
        *page.body,
        "</body></html>",
    ]
    return "\n".join(parts)


def _links(reports: Mapping[str, Report], out: Path) -> dict[str, str]:
    """The other outputs that exist, by label, as paths relative to the page: report.json and
    report.md beside it, each model's own report when several share the page, and the
    Foxglove views (``*.mcap``) kept in a model's matches folder, where
    ``cvtstream foxglove --out`` is shown writing them."""
    folder = out.parent
    wanted = {"report.json": folder / "report.json", "report.md": folder / "report.md"}
    for model, rep in reports.items():
        if len(reports) > 1:
            wanted |= {f"{model}/{f}": folder / model / f for f in ("report.html", "report.json")}
        for view in sorted(Path(rep.matches).glob("*.mcap")):
            wanted[f"{model}: Foxglove view {view.name}"] = view
    return {label: Path(os.path.relpath(path, folder)).as_posix()
            for label, path in wanted.items() if path.is_file()}  # fmt: skip


def write_html(reports: Mapping[str, Report], path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, render_html(reports, _links(reports, out)))
    return out
