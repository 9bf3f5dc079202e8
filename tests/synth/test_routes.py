"""How the sessions of a fleet revisit the first one."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.synth.routes import KINDS, SessionPlan, plan_sessions, session_kind
from cvtstream.synth.town import LANE_WIDTH, generate_town


def test_kinds_cycle_after_the_base() -> None:
    assert [session_kind(i) for i in range(7)] == [
        "base",
        "reverse",
        "lane",
        "partial",
        "repeat",
        "reverse",
        "lane",
    ]
    assert set(KINDS) == {session_kind(i) for i in range(5)}


def _track(plan: SessionPlan, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, seconds, 0.1)
    x, y, h = plan.drive.pose(t)
    return np.stack([x, y], axis=1), h


@pytest.mark.parametrize("seconds", [4.0, 40.0])
def test_each_kind_revisits_the_base_as_intended(seconds: float) -> None:
    town = generate_town(4, 6, 6)
    plans = plan_sessions(town.grid, 4, 5, seconds)
    assert [p.kind for p in plans] == list(KINDS)
    base, base_h = _track(plans[0], seconds)
    for plan in plans[1:]:
        track, heading = _track(plan, seconds)
        gap = np.linalg.norm(track[:, None] - base[None], axis=2)
        nearest = gap.argmin(axis=1)
        d = gap.min(axis=1)
        turn = np.angle(np.exp(1j * (heading - base_h[nearest])))
        if plan.kind == "partial":
            overlap = (d < 1.0).mean()
            assert 0.2 < overlap < 0.85, overlap  # about half on the base route
            continue
        on = d < 6.0  # beyond the base's last scan they may go on into new streets
        assert on.mean() > 0.7, plan.kind
        if plan.kind == "reverse":
            # The other way, in the opposite lane: two half lanes from the base.
            assert np.median(np.abs(np.abs(turn[on]) - np.pi)) < 0.05  # bends aside
            assert np.median(d[on]) == pytest.approx(LANE_WIDTH, abs=0.2)
        elif plan.kind == "lane":
            assert np.median(np.abs(turn[on])) < 0.05
            assert np.median(d[on]) == pytest.approx(LANE_WIDTH, abs=0.2)
        else:  # repeat: same lane, same way, another speed
            assert np.median(np.abs(turn[on])) < 0.05 and np.median(d[on]) < 0.6
            assert plan.cruise != plans[0].cruise


def test_plans_are_deterministic() -> None:
    town = generate_town(9, 5, 5)
    a = plan_sessions(town.grid, 9, 4, 10.0)
    b = plan_sessions(town.grid, 9, 4, 10.0)
    for p, q in zip(a, b, strict=True):
        assert p.nodes == q.nodes and p.cruise == q.cruise
        np.testing.assert_array_equal(p.drive.t, q.drive.t)


def test_routes_never_turn_back_on_themselves() -> None:
    town = generate_town(2, 5, 5)
    for plan in plan_sessions(town.grid, 2, 5, 120.0):
        steps = np.diff(np.array(plan.nodes), axis=0)
        dots = (steps[1:] * steps[:-1]).sum(axis=1)
        assert np.all(dots >= 0), plan.kind  # straight on or a turn, never a U-turn
