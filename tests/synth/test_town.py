"""The procedural town: deterministic, streets kept clear, and changing between sessions."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.synth.scene import Prisms, _Primitives
from cvtstream.synth.town import LANE_WIDTH, ROAD_HALF_WIDTH, Town, generate_town


@pytest.fixture(scope="module")
def town() -> Town:
    return generate_town(11, 5, 5)


def _where(p: _Primitives) -> np.ndarray:
    """Plan positions as complex numbers: one value per primitive to match them by."""
    return p.cx + 1j * p.cy


def _corners(p: Prisms) -> np.ndarray:
    """[K, 4, 2] plan corners of prisms."""
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    out = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        lx, ly = sx * p.hx, sy * p.hy
        out.append(np.stack([p.cx + c * lx - s * ly, p.cy + s * lx + c * ly], axis=1))
    return np.stack(out, axis=1)


def _off_road(town: Town, xy: np.ndarray) -> np.ndarray:
    """Distance of points from the nearest street centre line."""
    dx = np.abs(xy[..., 0, None] - town.grid.xs).min(axis=-1)
    dy = np.abs(xy[..., 1, None] - town.grid.ys).min(axis=-1)
    return np.minimum(dx, dy)


def test_same_seed_same_town_other_seed_other_town(town: Town) -> None:
    again = generate_town(11, 5, 5)
    np.testing.assert_array_equal(again.buildings.cx, town.buildings.cx)
    np.testing.assert_array_equal(again.crowns.r, town.crowns.r)
    np.testing.assert_array_equal(again.scene(2).prisms.yaw, town.scene(2).prisms.yaw)
    other = generate_town(12, 5, 5)
    assert len(other.buildings) != len(town.buildings) or not np.array_equal(
        other.buildings.cx, town.buildings.cx
    )


def test_the_town_has_what_a_town_has(town: Town) -> None:
    scene = town.scene(0)
    assert len(town.buildings) > 25 * 10  # 25 blocks, buildings along every side
    heights = town.buildings.zmax - town.buildings.zmin
    assert heights.min() >= 3.5 and heights.max() <= 45.0 and np.ptp(heights) > 15.0
    assert len(town.trunks) == len(town.crowns) > 100
    assert len(scene.cylinders) > len(town.trunks)  # poles too
    assert len(town.slots) > 300


def test_buildings_poles_and_trees_stay_off_the_road(town: Town) -> None:
    corners = _corners(town.buildings)
    assert _off_road(town, corners).min() > ROAD_HALF_WIDTH + 1.0  # behind the sidewalk
    fixed = town.fixed.cylinders
    poles = np.stack([fixed.cx, fixed.cy], axis=1)
    assert _off_road(town, poles).min() > ROAD_HALF_WIDTH  # on the sidewalk
    trunks = np.stack([town.trunks.cx, town.trunks.cy], axis=1)
    assert _off_road(town, trunks).min() > ROAD_HALF_WIDTH


def test_parked_cars_leave_both_lanes_free(town: Town) -> None:
    scene = town.scene(3)
    cars = scene.prisms.take(np.flatnonzero(scene.prisms.zmin >= 0.2))  # bodies and cabins
    cars = cars.take(np.flatnonzero(cars.zmin < 3.0))
    assert len(cars) > 100
    near = _off_road(town, _corners(cars))
    assert near.min() > 2 * LANE_WIDTH - 0.2  # inside the parking strip at most
    assert near.max() < ROAD_HALF_WIDTH + 0.2


def test_sessions_see_the_town_changed(town: Town) -> None:
    first, second = town.scene(0), town.scene(1)
    np.testing.assert_array_equal(town.scene(1).prisms.cx, second.prisms.cx)  # deterministic
    # Cars moved: the car prisms differ.
    assert not np.array_equal(first.prisms.cx, second.prisms.cx)
    # Trees: about 4 % felled, crowns grown or cut back.
    felled = 1.0 - len(second.ellipsoids) / len(first.ellipsoids)
    assert 0.0 < felled < 0.1
    kept = np.isin(_where(first.ellipsoids), _where(second.ellipsoids))
    ratio = second.ellipsoids.r / first.ellipsoids.r[kept]
    assert ratio.min() >= 0.8 and ratio.max() <= 1.2 and np.std(ratio) > 0.05
    # Buildings: about 3 % rebuilt higher or lower or torn down, the rest untouched.
    before, after = town.buildings_in(0), town.buildings_in(1)
    assert 0 < len(before) - len(after) < 0.05 * len(before)
    kept = np.flatnonzero(np.isin(_where(before), _where(after)))
    rebuilt = ~np.isclose(before.zmax[kept], after.zmax)
    assert 0 < rebuilt.sum() < 0.06 * len(before)
    assert np.array_equal(town.buildings_in(0).zmax, town.buildings.zmax)


def test_terrain_tilts_gently(town: Town) -> None:
    x, y = np.meshgrid(np.linspace(-300, 300, 61), np.linspace(-300, 300, 61))
    gx, gy = town.terrain_slope(x, y)
    slope = np.hypot(gx, gy)
    assert slope.max() < 0.02 and slope.mean() > 0.002
