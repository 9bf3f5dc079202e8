"""How a report's numbers are shown in a table cell, in report.md, report.html and the terminal
alike: recalls in per cent, "–" past the search's top-k, and n/a where nothing can be judged.
"""

from __future__ import annotations

from cvtstream.evaluation.types import Pair, Session, Total

__all__ = ["NA", "judged", "pct", "pr_cells", "recall_cell"]

NA = "n/a"  # a metric that needs true matches, where no query has one (no ground truth)

Row = Pair | Session | Total


def pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def judged(row: Row) -> bool:
    """Whether a pair, session or total has a query with a true match: without one, recall,
    F1max and AUC are not 0 but undefined, and shown as n/a."""
    return bool(row.with_true_match)


def recall_cell(row: Row, value: float | None) -> str:
    """A recall (%) of ``row``: n/a without true matches, "–" past the search's top-k."""
    return pct(value) if judged(row) else NA


def pr_cells(row: Row, threshold: bool = False) -> tuple[str, str]:
    """``row``'s F1max (with its threshold if asked) and AUC, or n/a for both."""
    pr = row.pr
    if not judged(row) or pr.f1_max is None:
        return NA, NA
    at = f" ({pr.threshold:.3g})" if threshold and pr.threshold is not None else ""
    return f"{pr.f1_max:.3f}{at}", f"{pr.auc:.3f}"
