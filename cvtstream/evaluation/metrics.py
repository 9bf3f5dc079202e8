"""Place-recognition metrics, as the protocols of the literature define them.

Ground truth comes from the poses (:mod:`.ground_truth`): a database scan is a true match for
a query when their sensor positions are within ``radius`` metres (3-D). Everything here takes
plain arrays, so each metric can be checked by hand.

* :func:`recall_at_n` (NCLT / Oxford protocols): of the queries that have at least one true
  match in the database, the share whose top-N holds one. A query without any true match is
  left out, never counted as a miss. Recall@1% is Recall@k with k = max(round(|db| / 100), 1).
* :func:`pr_curve` (loop closure): each query's top-1 is accepted when its distance is at most
  a threshold; accepted and true is a true positive, accepted and false a false positive
  (also for queries with no true match), and every query that has a true match but no
  accepted true top-1 is a miss. Precision = TP / (TP + FP), recall = TP / (queries with a
  true match). The sweep covers every distinct top-1 distance, so it spans the whole range of
  the descriptor's distances (the released script swept only [0, 1] while CVTNet distances
  reach 12). F1max is the best 2PR / (P + R) with its threshold; AUC the trapezoidal area
  under precision over recall. Without any query that has a true match (a log without poses)
  recall, F1max, its threshold and AUC are undefined: NaN, never 0, so that no report shows a
  number for a run it cannot judge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["PRCurve", "pr_curve", "recall_at_n", "recall_at_one_percent"]

F64 = npt.NDArray[np.float64]


def recall_at_n(
    hits: npt.NDArray[np.bool_], has_match: npt.NDArray[np.bool_], n_max: int = 25
) -> F64:
    """Recall@1..n_max. ``hits`` [Q, K]: is the rank-r result of query q a true match
    (False where there is no result); ``has_match`` [Q]: does q have any true match."""
    h = np.asarray(hits, dtype=bool)
    valid = np.asarray(has_match, dtype=bool)
    if h.ndim != 2 or h.shape[0] != valid.shape[0]:
        raise ValueError(f"hits must be [Q, K] with Q = {valid.shape[0]}, got {h.shape}")
    if not valid.any():
        return np.full(n_max, np.nan)
    width = max(n_max, h.shape[1])
    padded = np.zeros((h.shape[0], width), dtype=bool)
    padded[:, : h.shape[1]] = h
    first = np.cumsum(padded, axis=1) > 0  # found within the top n
    out: F64 = first[valid, :n_max].mean(axis=0).astype(np.float64)
    return out


def recall_at_one_percent(
    hits: npt.NDArray[np.bool_], has_match: npt.NDArray[np.bool_], db_size: int
) -> tuple[float, int]:
    """(Recall@k, k) with k = max(round(db_size / 100), 1)."""
    k = max(round(db_size / 100), 1)
    curve = recall_at_n(hits, has_match, n_max=k)
    return float(curve[k - 1]), k


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall at each threshold (ascending), and the summary numbers.

    ``recall``, ``f1_max``, ``f1_threshold`` and ``auc`` are NaN when ``with_true_match`` is 0.
    """

    thresholds: F64
    precision: F64
    recall: F64
    f1_max: float
    f1_threshold: float
    auc: float
    queries: int
    with_true_match: int


def pr_curve(
    top1_distance: npt.ArrayLike,
    top1_true: npt.ArrayLike,
    has_match: npt.ArrayLike,
) -> PRCurve:
    """The loop-closure PR curve over every distinct top-1 distance (see the module doc)."""
    dist = np.asarray(top1_distance, dtype=np.float64)
    true = np.asarray(top1_true, dtype=bool)
    positives = int(np.asarray(has_match, dtype=bool).sum())
    if dist.shape != true.shape:
        raise ValueError("top1_distance and top1_true must have one entry per query")
    order = np.argsort(dist, kind="stable")  # ties: input order, deterministically
    d, t = dist[order], true[order]
    tp = np.cumsum(t)
    fp = np.cumsum(~t)
    last = np.r_[d[1:] != d[:-1], True] if len(d) else np.zeros(0, dtype=bool)
    thresholds, tp, fp = d[last], tp[last], fp[last]  # one point per distinct distance
    precision = np.divide(tp, tp + fp, out=np.ones_like(tp, dtype=np.float64), where=tp + fp > 0)
    if not positives:  # no query can be found: recall is 0 / 0, and so is all that needs it
        nan = np.full_like(tp, np.nan, dtype=np.float64)
        return PRCurve(thresholds=thresholds, precision=precision.astype(np.float64), recall=nan,
                       f1_max=float("nan"), f1_threshold=float("nan"), auc=float("nan"),
                       queries=len(dist), with_true_match=0)  # fmt: skip
    recall = tp / positives
    f1 = np.divide(
        2 * precision * recall, precision + recall,
        out=np.zeros_like(precision), where=precision + recall > 0,
    )  # fmt: skip
    best = int(np.argmax(f1)) if len(f1) else 0
    # AUC: precision over recall from (recall 0, precision 1), as scikit-learn draws it.
    r = np.r_[0.0, recall]
    p = np.r_[1.0, precision]
    auc = float(np.trapezoid(p, r)) if len(recall) else 0.0
    return PRCurve(
        thresholds=thresholds,
        precision=precision.astype(np.float64),
        recall=recall.astype(np.float64),
        f1_max=float(f1[best]) if len(f1) else 0.0,
        f1_threshold=float(thresholds[best]) if len(thresholds) else float("nan"),
        auc=auc,
        queries=len(dist),
        with_true_match=positives,
    )
