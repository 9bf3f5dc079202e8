"""Loop closures before and after geometric verification, and the relative poses' errors.

Before: every query's top-1 is a loop closure once its descriptor distance is below the
threshold (the PR curve of the report). After: only the verified top-1s can be, so the curve
runs over them, with recall still counted against every query that has a true match. The
queries compared are those whose top-1 was put to registration. The relative-pose errors are
those of verified true top-1s against the ground truth (``pose_error_m``/``_deg``).
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cvtstream.evaluation.cells import NA, pct
from cvtstream.evaluation.direction import PAIR_HEAD
from cvtstream.evaluation.metrics import pr_curve
from cvtstream.evaluation.types import Outcome, Pair, PoseError, Report, Verification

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
    def of(
        cls, n: int, qrow: npt.NDArray[np.int64], top: Bool, status: npt.NDArray[np.object_],
        error_m: F64, error_deg: F64,
    ) -> Top1Checks:  # fmt: skip
        """From a search's rows: ``top`` marks the top-1s, the rest are the matches' columns."""
        status = status[top]
        out = cls(np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.full(n, np.nan),
                  np.full(n, np.nan))  # fmt: skip
        rows = qrow[top]
        out.attempted[rows] = np.array([s is not None for s in status], dtype=bool)
        out.verified[rows] = status == "verified"
        out.unverifiable[rows] = status == "unverifiable"
        out.error_m[rows] = error_m[top]
        out.error_deg[rows] = error_deg[top]
        return out


def numbers(d: F64, true: Bool, has: Bool, checks: Top1Checks) -> Verification | None:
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
    return Verification(
        candidates=int(a.sum()),
        verified=int(v.sum()),
        unverifiable=int((a & checks.unverifiable).sum()),
        with_true_match=wanted,
        before=Outcome(precision=share(true_top1, int(a.sum())),
                       recall=share(true_top1, wanted), f1_max=defined(before.f1_max)),
        after=Outcome(precision=share(kept, int(v.sum())), recall=share(kept, wanted),
                      f1_max=defined(after.f1_max)),
        kept_of_true_top1=share(kept, true_top1),
        pose_error=PoseError(
            pairs=int(good.sum()),
            median_m=float(np.median(em)) if len(em) else None,
            p90_m=float(np.percentile(em, 90)) if len(em) else None,
            median_deg=float(np.median(ed)) if len(ed) else None,
            p90_deg=float(np.percentile(ed, 90)) if len(ed) else None,
            edges_m=_ERROR_EDGES_M,
            counts=np.histogram(em, _ERROR_EDGES_M)[0].tolist(),
        ),
    )  # fmt: skip


@dataclass
class VerifyPool:
    """Every search's top-1s together, for the pooled numbers."""

    parts: list[tuple[F64, Bool, Bool, Top1Checks]] = field(default_factory=list)

    def add(self, d: F64, true: Bool, has: Bool, checks: Top1Checks) -> None:
        if checks.attempted.any():
            self.parts.append((d, true, has, checks))

    def numbers(self) -> Verification | None:
        if not self.parts:
            return None
        cat = [np.concatenate(x) for x in zip(*[p[:3] for p in self.parts], strict=True)]
        checks = Top1Checks(*(np.concatenate([getattr(p[3], f) for p in self.parts])
                              for f in ("attempted", "verified", "unverifiable", "error_m",
                                        "error_deg")))  # fmt: skip
        return numbers(cat[0], cat[1], cat[2], checks)


def _f1(x: float | None) -> str:
    return NA if x is None else f"{x:.3f}"


def cell(v: Verification) -> str:
    """Verified precision / share of true top-1s kept, for a side-by-side table."""
    return f"{pct(v.after.precision)} / {pct(v.kept_of_true_top1)}"


def _row(v: Verification) -> list[str]:
    b, a, e = v.before, v.after, v.pose_error
    errors = ("–" if e.median_m is None
              else f"{e.median_m:.3f} m / {e.median_deg:.2f}° "
                   f"({e.p90_m:.3f} m / {e.p90_deg:.2f}°)")  # fmt: skip
    return [
        str(v.candidates), str(v.verified), f"{pct(b.precision)} → {pct(a.precision)}",
        f"{pct(b.recall)} → {pct(a.recall)}", f"{_f1(b.f1_max)} → {_f1(a.f1_max)}",
        pct(v.kept_of_true_top1), errors,
    ]  # fmt: skip


_HEAD = ["top-1s checked", "verified", "precision %", "recall %", "F1max", "true kept %",
         "pose error median (p90)"]  # fmt: skip


def markdown_lines(total: Verification | None, pairs: Sequence[Pair]) -> list[str]:
    """The report.md section: ``pairs`` and their ``total`` (nothing when the matches were not
    verified)."""
    rows = [(p, p.verification) for p in pairs if p.verification]
    if total is None and not rows:
        return []
    lines = ["", "Loop closures before → after verification (top-1s put to registration; "
             "pose error of verified true top-1s against the ground truth)", "",
             f"{PAIR_HEAD} " + " | ".join(_HEAD) + " |",
             "|---|---" + "|---" * len(_HEAD) + "|"]  # fmt: skip
    for p, v in rows:
        lines.append(f"| {p.query} | {p.db} | " + " | ".join(_row(v)) + " |")
    if total is not None:
        lines.append("| **all pairs** | | " + " | ".join(_row(total)) + " |")
    return lines


def html_table(reports: Mapping[str, Report]) -> list[str]:
    """The report.html section's body, models side by side (nothing when none was
    verified); the page heads it."""
    if not any(r.total.verification for r in reports.values()):
        return []
    out = ["<p class='note'>Top-1s put to registration, before → after; the pose error is that "
           "of verified true top-1s against the ground truth, median (90th percentile).</p>",
           "<table><tr><th>model</th><th>query</th><th>database</th>"
           + "".join(f"<th>{h}</th>" for h in _HEAD) + "</tr>"]  # fmt: skip
    for model, rep in reports.items():
        for p in rep.pairs:
            if p.verification:
                cells = [model, p.query, p.db, *_row(p.verification)]
                out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
        total = rep.total.verification
        if total:
            cells = [model, "all pairs", "", *_row(total)]
            out.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
    return [*out, "</table>"]
