"""Loop closures before and after geometric verification, and the relative poses' errors.

Before: every query's top-1 is a loop closure once its descriptor distance is below the
threshold (the PR curve of the report). After: only the verified top-1s can be, so the curve
runs over them, with recall still counted against every query that has a true match. The
queries compared are those whose top-1 was put to registration. The relative-pose errors are
those of verified true top-1s against the ground truth (``pose_error_m``/``_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.evaluation.direction import PAIR_HEAD
from cvtstream.evaluation.metrics import pr_curve

__all__ = [
    "COLUMNS",
    "Top1Checks",
    "VerifyPool",
    "cell",
    "html_table",
    "markdown_lines",
    "numbers",
]

#: The matches columns this needs besides the report's own.
COLUMNS = ["verify_status", "pose_error_m", "pose_error_deg"]
Bool = npt.NDArray[np.bool_]
F64 = npt.NDArray[np.float64]
_ERROR_EDGES_M = [0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, float("inf")]


@dataclass
class Top1Checks:
    """Per query row of one search: its top-1's verification, and that pair's pose error."""

    attempted: Bool
    verified: Bool
    unverifiable: Bool
    error_m: F64
    error_deg: F64

    @classmethod
    def of(cls, n: int, qrow: npt.NDArray[np.int64], c: dict[str, Any]) -> Top1Checks:
        top = c["rank"] == 0
        status = c["verify_status"][top]
        out = cls(np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, np.nan),
                  np.full(n, np.nan))  # fmt: skip
        rows = qrow[top]
        out.attempted[rows] = np.array([s is not None for s in status], dtype=bool)
        out.verified[rows] = status == "verified"
        out.unverifiable[rows] = status == "unverifiable"
        out.error_m[rows] = c["pose_error_m"][top]
        out.error_deg[rows] = c["pose_error_deg"][top]
        return out


def numbers(d: F64, true: Bool, has: Bool, checks: Top1Checks) -> dict[str, Any] | None:
    """The before/after numbers of one search (or pooled arrays); None when not verified."""
    a = checks.attempted
    if not a.any():
        return None
    v = checks.verified & a
    wanted = int(has[a].sum())
    before = pr_curve(d[a], true[a], has[a])
    after = pr_curve(d[v], true[v], has[a])
    true_top1 = int((true & a).sum())
    kept = int((true & v).sum())
    good = v & true & np.isfinite(checks.error_m)

    def share(x: int, of: int) -> float | None:
        return x / of if of else None

    def defined(x: float) -> float | None:
        return None if np.isnan(x) else float(x)

    em, ed = checks.error_m[good], checks.error_deg[good]
    return {
        "candidates": int(a.sum()),
        "verified": int(v.sum()),
        "unverifiable": int((a & checks.unverifiable).sum()),
        "with_true_match": wanted,
        "before": {"precision": share(true_top1, int(a.sum())),
                   "recall": share(true_top1, wanted), "f1_max": defined(before.f1_max)},
        "after": {"precision": share(kept, int(v.sum())), "recall": share(kept, wanted),
                  "f1_max": defined(after.f1_max)},
        "kept_of_true_top1": share(kept, true_top1),
        "pose_error": {
            "pairs": int(good.sum()),
            "median_m": float(np.median(em)) if len(em) else None,
            "p90_m": float(np.percentile(em, 90)) if len(em) else None,
            "median_deg": float(np.median(ed)) if len(ed) else None,
            "p90_deg": float(np.percentile(ed, 90)) if len(ed) else None,
            "edges_m": _ERROR_EDGES_M,
            "counts": np.histogram(em, _ERROR_EDGES_M)[0].tolist(),
        },
    }  # fmt: skip


@dataclass
class VerifyPool:
    """Every search's top-1s together, for the pooled numbers."""

    parts: list[tuple[F64, Bool, Bool, Top1Checks]] = field(default_factory=list)

    def add(self, d: F64, true: Bool, has: Bool, checks: Top1Checks) -> None:
        if checks.attempted.any():
            self.parts.append((d, true, has, checks))

    def numbers(self) -> dict[str, Any] | None:
        if not self.parts:
            return None
        cat = [np.concatenate(x) for x in zip(*[p[:3] for p in self.parts], strict=True)]
        checks = Top1Checks(*(np.concatenate([getattr(p[3], f) for p in self.parts])
                              for f in ("attempted", "verified", "unverifiable", "error_m",
                                        "error_deg")))  # fmt: skip
        return numbers(cat[0], cat[1], cat[2], checks)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _f1(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def cell(v: dict[str, Any]) -> str:
    """Verified precision / share of true top-1s kept, for a side-by-side table."""
    return f"{_pct(v['after']['precision'])} / {_pct(v['kept_of_true_top1'])}"


def _row(v: dict[str, Any]) -> list[str]:
    b, a, e = v["before"], v["after"], v["pose_error"]
    errors = ("–" if e["median_m"] is None
              else f"{e['median_m']:.3f} m / {e['median_deg']:.2f}° "
                   f"({e['p90_m']:.3f} m / {e['p90_deg']:.2f}°)")  # fmt: skip
    return [
        str(v["candidates"]), str(v["verified"]),
        f"{_pct(b['precision'])} → {_pct(a['precision'])}",
        f"{_pct(b['recall'])} → {_pct(a['recall'])}", f"{_f1(b['f1_max'])} → {_f1(a['f1_max'])}",
        _pct(v["kept_of_true_top1"]), errors,
    ]  # fmt: skip


_HEAD = ["top-1s checked", "verified", "precision %", "recall %", "F1max", "true kept %",
         "pose error median (p90)"]  # fmt: skip


def markdown_lines(report: dict[str, Any], pairs: list[dict[str, Any]]) -> list[str]:
    """The report.md section (nothing when the matches were not verified)."""
    total = report["total"].get("verification")
    rows = [p for p in pairs if p.get("verification")]
    if total is None and not rows:
        return []
    lines = ["", "Loop closures before → after verification (top-1s put to registration; "
             "pose error of verified true top-1s against the ground truth)", "",
             f"{PAIR_HEAD} " + " | ".join(_HEAD) + " |",
             "|---|---" + "|---" * len(_HEAD) + "|"]  # fmt: skip
    for p in rows:
        lines.append(f"| {p['query']} | {p['db']} | " + " | ".join(_row(p["verification"])) + " |")
    if total is not None:
        lines.append("| **all pairs** | | " + " | ".join(_row(total)) + " |")
    return lines


def html_table(reports: dict[str, dict[str, Any]]) -> list[str]:
    """The report.html section, models side by side (nothing when none was verified)."""
    import html

    if not any(r["total"].get("verification") for r in reports.values()):
        return []
    out = ["<h2>Loop closures before and after verification</h2>",
           "<p class='note'>Top-1s put to registration, before → after; the pose error is that "
           "of verified true top-1s against the ground truth, median (90th percentile).</p>",
           "<table><tr><th>model</th><th>query</th><th>database</th>"
           + "".join(f"<th>{h}</th>" for h in _HEAD) + "</tr>"]  # fmt: skip
    for model, rep in reports.items():
        for p in rep["pairs"]:
            if p.get("verification"):
                cells = [model, p["query"], p["db"], *_row(p["verification"])]
                out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
        total = rep["total"].get("verification")
        if total:
            cells = [model, "all pairs", "", *_row(total)]
            out.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
    return [*out, "</table>"]
