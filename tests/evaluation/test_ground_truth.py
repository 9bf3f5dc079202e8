"""Ground truth by k-d tree equals the brute-force check, with and without a predicate."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.evaluation.ground_truth import SpatialIndex


def _brute(q: np.ndarray, d: np.ndarray, radius: float, allowed: np.ndarray | None) -> np.ndarray:
    gap = np.linalg.norm(q[:, None] - d[None], axis=2)
    near = gap <= radius
    if allowed is not None:
        near &= allowed
    return near.any(axis=1)


@pytest.mark.parametrize("radius", [0.5, 3.0, 15.0])
def test_any_within_is_the_brute_force_answer(radius: float) -> None:
    rng = np.random.default_rng(int(radius * 10))
    d = rng.uniform(0, 60, (500, 3))
    d[::17] = np.nan  # scans without a pose are never a match
    q = rng.uniform(0, 60, (300, 3))
    q[::23] = np.nan
    owner = rng.integers(0, 5, len(d))
    mine = rng.integers(0, 5, len(q))
    index = SpatialIndex(d)
    assert len(index) == int(np.isfinite(d).all(axis=1).sum())
    np.testing.assert_array_equal(index.any_within(q, radius), _brute(q, d, radius, None))
    other = owner[None, :] != mine[:, None]
    got = index.any_within(q, radius, lambda rows, cand: owner[cand] != mine[rows][:, None])
    np.testing.assert_array_equal(got, _brute(q, d, radius, other))


def test_the_radius_is_inclusive_and_many_excluded_neighbours_do_not_hide_a_match() -> None:
    own = np.zeros((200, 3))  # a vehicle standing still: 200 of its own scans at one spot
    d = np.vstack([own, [[5.0, 0.0, 0.0]]])  # and one scan of another session, 5 m away
    owner = np.r_[np.zeros(200, int), 1]
    index = SpatialIndex(d)
    q = np.zeros((1, 3))
    assert index.any_within(q, 5.0, lambda rows, cand: owner[cand] != 0).tolist() == [True]
    assert index.any_within(q, 4.999, lambda rows, cand: owner[cand] != 0).tolist() == [False]
    window = np.array([3])  # loop closure: only the first three scans are old enough
    assert index.any_within(q, 1.0, lambda rows, cand: cand < window[rows][:, None]).tolist() == [
        True
    ]
    assert SpatialIndex(np.full((3, 3), np.nan)).any_within(q, 10.0).tolist() == [False]
