"""The self-contained HTML report: every table and plot in one file, images embedded.

Plots (matplotlib, Agg, PNG as base64): Recall@N curves of every pair, PR curves of loop
closure pairs with their F1max point, the AR@1 matrix, a trajectory map per pair with each
query's top-1 drawn as a line (green true, red false), and the distance histograms of true
and false top-1 matches. Several models (one report each) go side by side in one page.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from cvtstream.atomic import write_text_atomic

__all__ = ["render_html", "write_html"]

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em;color:#222}
h1{margin-bottom:.2em} h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6em 0} td,th{border:1px solid #ccc;padding:.25em .6em;
text-align:right} th{background:#f4f4f4} td:first-child,td:nth-child(2){text-align:left}
img{max-width:100%;height:auto;display:block;margin:.4em 0} .note{color:#666;font-size:.9em}
"""


def _png(fig: Any) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return f'<img alt="plot" src="data:image/png;base64,{data}">'


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def _recall_plot(reports: dict[str, dict[str, Any]]) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for model, rep in reports.items():
        for pair in rep["pairs"]:
            curve = [np.nan if v is None else 100 * v for v in pair["recall_at_n"]]
            ax.plot(range(1, len(curve) + 1), curve, marker=".",
                    label=f"{model}: {pair['db']} → {pair['query']}")  # fmt: skip
    ax.set(xlabel="N", ylabel="Recall@N (%)", ylim=(0, 101), title="Recall@N")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def _pr_plot(reports: dict[str, dict[str, Any]]) -> str | None:
    import matplotlib.pyplot as plt

    pairs = [(m, p) for m, r in reports.items() for p in r["pairs"] if p.get("pr")]
    if not pairs:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for model, pair in pairs:
        pr = pair["pr"]
        line = ax.plot(pr["recall"], pr["precision"], label=f"{model}: {pair['query']}")[0]
        p, r = np.array(pr["precision"]), np.array(pr["recall"])
        if len(p):
            best = int(np.argmax(np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0)))
            ax.plot(r[best], p[best], "o", color=line.get_color())
            ax.annotate(f"F1max {pr['f1_max']:.2f} @ {pr['threshold']:.3g}", (r[best], p[best]),
                        fontsize=7, xytext=(4, -10), textcoords="offset points")  # fmt: skip
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title="Loop closure: precision and recall over every top-1 distance")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)


def _rotation_plot(turned: list[tuple[str, dict[str, Any]]]) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for model, pair in turned:
        rot = pair["rotation"]
        values = [np.nan if v is None else 100 * v for v in rot["recall_at_1"]]
        ax.plot(rot["angles_deg"], values, marker="o",
                label=f"{model}: {pair['db']} → {pair['query']}")  # fmt: skip
    ax.set(xlabel="query turned by (degrees)", ylabel="Recall@1 (%)", ylim=(0, 101),
           title="Yaw study: Recall@1 under query rotation")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)


def _matrix_plot(model: str, rep: dict[str, Any]) -> str | None:
    import matplotlib.pyplot as plt

    m = rep["ar1_matrix"]
    if not m["db"]:
        return None
    values = np.array([[np.nan if v is None else 100 * v for v in row] for row in m["values"]])
    fig, ax = plt.subplots(figsize=(1.6 + 1.1 * len(m["query"]), 1.2 + 0.6 * len(m["db"])))
    image = ax.imshow(values, vmin=0, vmax=100, cmap="viridis")
    ax.set_xticks(range(len(m["query"])), m["query"], rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(m["db"])), m["db"], fontsize=8)
    for (i, j), v in np.ndenumerate(values):
        if np.isfinite(v):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", color="w" if v < 60 else "k")
    ax.set(title=f"{model}: AR@1 (%)", xlabel="query", ylabel="database")
    fig.colorbar(image, ax=ax, fraction=0.05)
    return _png(fig)


def _map_plot(model: str, pair: dict[str, Any], plot: dict[str, Any]) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    db, q = np.asarray(plot["db_xy"]), np.asarray(plot["query_xy"])
    ax.plot(db[:, 0], db[:, 1], "-", color="0.6", lw=2, label=f"database {pair['db']}")
    ax.plot(q[:, 0], q[:, 1], "-", color="tab:blue", lw=1, label=f"query {pair['query']}")
    for a, b, true in zip(plot["top1_from"], plot["top1_to"], plot["top1_true"], strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", lw=0.6, color="tab:green" if true else "tab:red")
    ax.plot([], [], color="tab:green", label="top-1 true")
    ax.plot([], [], color="tab:red", label="top-1 false")
    # A square window around both tracks: a straight route in equal aspect is otherwise a
    # sliver too thin to read.
    both = np.vstack([db, q])
    finite = both[np.isfinite(both).all(axis=1)]
    if len(finite):
        low, high = finite.min(axis=0), finite.max(axis=0)
        centre, half = (low + high) / 2, max(float((high - low).max()) * 0.55, 10.0)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set(aspect="equal", title=f"{model}: {pair['db']} → {pair['query']}", xlabel="x (m)",
           ylabel="y (m)")  # fmt: skip
    ax.legend(fontsize=7)
    return _png(fig)


def _histogram(model: str, pair: dict[str, Any], plot: dict[str, Any]) -> str:
    import matplotlib.pyplot as plt

    d = np.asarray(plot["top1_distance"], dtype=float)
    t = np.asarray(plot["top1_true"], dtype=bool)
    fig, ax = plt.subplots(figsize=(6, 3))
    bins = np.linspace(0, max(float(d.max()) if d.size else 1.0, 1e-6), 30).tolist()
    ax.hist(d[t], bins=bins, alpha=0.6, label=f"true ({int(t.sum())})", color="tab:green")
    ax.hist(d[~t], bins=bins, alpha=0.6, label=f"false ({int((~t).sum())})", color="tab:red")
    ax.set(xlabel="descriptor distance of the top-1 (squared L2)", ylabel="queries",
           title=f"{model}: {pair['db']} → {pair['query']}")  # fmt: skip
    ax.legend(fontsize=7)
    return _png(fig)


def render_html(reports: dict[str, dict[str, Any]]) -> str:
    """One page for one or more models' reports (each as :func:`build_report` returns it,
    with its plot data)."""
    import matplotlib

    matplotlib.use("Agg")
    first = next(iter(reports.values()))
    esc = html.escape
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>cvtstream place recognition report</title>",
        f"<style>{_STYLE}</style></head><body>",
        "<h1>Place recognition report</h1>",
        f"<p class='note'>True match within {first['radius_m']:g} m (protocol "
        f"{esc(first['protocol'])}). Recall counts only queries with a true match in the "
        "database. Models: " + ", ".join(esc(m) for m in reports) + ".</p>",
        "<h2>Summary</h2><table><tr><th>model</th><th>db</th><th>query</th><th>mode</th>"
        "<th>queries</th><th>with a true match</th><th>AR@1 %</th><th>AR@5 %</th>"
        "<th>AR@20 %</th><th>Recall@1% (k)</th><th>F1max</th><th>AUC</th></tr>",
    ]
    for model, rep in reports.items():
        for p in rep["pairs"]:
            pr = p.get("pr")
            one = p["recall_at_1pct"]
            f1 = f"{pr['f1_max']:.3f}" if pr else "–"
            auc = f"{pr['auc']:.3f}" if pr else "–"
            parts.append(
                f"<tr><td>{esc(model)}</td><td>{esc(p['db'])}</td><td>{esc(p['query'])}</td>"
                f"<td>{p['mode']}</td><td>{p['queries']}</td><td>{p['with_true_match']}</td>"
                f"<td>{_pct(p['ar1'])}</td><td>{_pct(p['ar5'])}</td><td>{_pct(p['ar20'])}</td>"
                f"<td>{_pct(one['value'])} ({one['k']})</td>"
                f"<td>{f1}</td><td>{auc}</td></tr>"
            )
    parts.append("</table>")
    parts += ["<h2>Recall@N</h2>", _recall_plot(reports)]
    pr_plot = _pr_plot(reports)
    if pr_plot:
        parts += ["<h2>Loop closure</h2>", pr_plot]
    turned = [(m, p) for m, r in reports.items() for p in r["pairs"] if p.get("rotation")]
    if turned:
        parts += ["<h2>Recall@1 with the queries turned</h2>", _rotation_plot(turned)]
    parts.append("<h2>AR@1 over all session pairs</h2>")
    for model, rep in reports.items():
        matrix = _matrix_plot(model, rep)
        if matrix:
            parts.append(matrix)
    parts.append("<h2>Trajectories and top-1 matches</h2>")
    for model, rep in reports.items():
        for pair, plot in zip(rep["pairs"], rep.get("_plots", []), strict=False):
            parts += [_map_plot(model, pair, plot), _histogram(model, pair, plot)]
    parts.append("</body></html>")
    return "\n".join(parts)


def write_html(reports: dict[str, dict[str, Any]], path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, render_html(reports))
    return out
