"""Metrics against cases worked by hand and against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import auc, precision_recall_curve

from cvtstream.evaluation.metrics import (
    pr_curve,
    recall_at_n,
    recall_at_one_percent,
)


def test_recall_at_n_by_hand() -> None:
    hits = np.array(
        [
            [True, False, False],  # found at rank 0
            [False, False, True],  # found at rank 2
            [False, False, False],  # missed
            [False, True, False],  # no true match in the database: left out, not a miss
        ]
    )
    has = np.array([True, True, True, False])
    curve = recall_at_n(hits, has, n_max=5)
    np.testing.assert_allclose(curve, [1 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3])
    assert np.isnan(recall_at_n(hits, np.zeros(4, bool), 3)).all()


def test_recall_at_one_percent_uses_a_hundredth_of_the_database() -> None:
    hits = np.zeros((2, 5), dtype=bool)
    hits[0, 2] = True
    has = np.array([True, True])
    assert recall_at_one_percent(hits, has, db_size=320) == (0.5, 3)
    assert recall_at_one_percent(hits, has, db_size=40) == (0.0, 1)  # at least 1


def test_pr_curve_by_hand() -> None:
    # distances 1, 2, 3, 4: true, false, true, false; three queries have a true match.
    pr = pr_curve([3.0, 1.0, 4.0, 2.0], [True, True, False, False], [True, True, True, False])
    np.testing.assert_allclose(pr.thresholds, [1, 2, 3, 4])
    np.testing.assert_allclose(pr.precision, [1, 1 / 2, 2 / 3, 2 / 4])
    np.testing.assert_allclose(pr.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    f1 = [2 * p * r / (p + r) for p, r in zip(pr.precision, pr.recall, strict=True)]
    assert pr.f1_max == pytest.approx(max(f1)) and pr.f1_threshold == 3.0
    assert pr.with_true_match == 3 and pr.queries == 4


def test_pr_curve_ties_are_one_threshold() -> None:
    pr = pr_curve([1.0, 1.0, 2.0], [True, False, True], [True, True, True])
    np.testing.assert_allclose(pr.thresholds, [1.0, 2.0])
    np.testing.assert_allclose(pr.precision, [0.5, 2 / 3])


def test_pr_curve_without_a_true_match_is_undefined_not_zero() -> None:
    # No query has a true match (a log without poses): recall is 0 / 0, and so F1 and AUC.
    pr = pr_curve([2.0, 1.0, 3.0], [False, False, False], [False, False, False])
    assert np.isnan(pr.f1_max) and np.isnan(pr.auc) and np.isnan(pr.f1_threshold)
    assert np.isnan(pr.recall).all() and len(pr.recall) == 3
    np.testing.assert_allclose(pr.precision, [0.0, 0.0, 0.0])  # precision is defined: 0
    assert pr.with_true_match == 0 and pr.queries == 3
    assert np.isnan(pr_curve([], [], []).f1_max)


@pytest.mark.parametrize("seed", range(5))
def test_pr_curve_and_auc_agree_with_scikit_learn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 300
    true = rng.random(n) < 0.4
    distance = np.where(true, rng.gamma(2.0, 1.0, n), rng.gamma(4.0, 1.5, n)).round(2)
    # When every query with a true match has it at top-1, positives are the true top-1s and
    # the curve is scikit-learn's with score = -distance.
    ours = pr_curve(distance, true, true)
    precision, recall, thresholds = precision_recall_curve(true, -distance)
    # scikit-learn lists thresholds on the score (ascending), its curve ending at (0, 1).
    ref = sorted(zip(-thresholds, precision[:-1], recall[:-1], strict=True))
    np.testing.assert_allclose(ours.thresholds, [t for t, _, _ in ref])
    np.testing.assert_allclose(ours.precision, [p for _, p, _ in ref])
    np.testing.assert_allclose(ours.recall, [r for _, _, r in ref])
    assert ours.auc == pytest.approx(auc(recall, precision))
    best = np.max(2 * precision * recall / np.maximum(precision + recall, 1e-12))
    assert ours.f1_max == pytest.approx(best)
