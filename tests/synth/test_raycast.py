"""The ray caster against geometry worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvtstream.synth.raycast import cast_sweep
from cvtstream.synth.scene import Ellipsoids, Scene, cylinders, ellipsoids, prisms
from cvtstream.synth.sensors import sensor
from cvtstream.synth.town import generate_town

VLP = sensor("vlp16")
N = VLP.azimuth_steps
AHEAD = N // 2  # firing N/2 points along +x
ELEV = np.radians(VLP.elevations_deg)


def _still(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    return np.tile([x, y], (N, 1)), np.full(N, yaw)


def _wall(distance: float, height: float = 50.0) -> Scene:
    """A wall across the +x axis, ``distance`` metres ahead, 400 m wide."""
    return Scene(
        prisms([(distance + 0.5, 0.0, 0.0, height, 0.5, 0.5, 200.0, 0.0)]),
        cylinders([]),
        Ellipsoids.concat([]),
    )


def test_wall_ranges_are_exact_per_beam() -> None:
    origins, headings = _still()
    sweep = cast_sweep(_wall(20.0), VLP, origins, headings, 1.8)
    column = sweep.ranges[:, AHEAD].astype(np.float64)
    down = ELEV < 0
    ground = 1.8 / np.tan(-ELEV)
    expected = np.where(down & (ground < 20.0), 1.8 / np.sin(np.abs(ELEV)), 20.0 / np.cos(ELEV))
    np.testing.assert_allclose(column, expected, atol=2e-3)  # keys hold millimetres


def test_beams_over_a_low_wall_see_nothing_or_the_ground() -> None:
    origins, headings = _still()
    sweep = cast_sweep(_wall(10.0, height=2.0), VLP, origins, headings, 1.8)
    column = sweep.ranges[:, AHEAD]
    top = 1.8 + 10.0 * np.tan(ELEV)  # height of each beam at the wall
    assert np.all(column[top > 2.001] == 0)  # over the wall into the sky
    assert np.all(column[(top < 1.999) & (top > 0.0)] > 0)


def test_cylinder_and_crown_are_hit_where_they_stand() -> None:
    scene = Scene(
        prisms([]),
        cylinders([(10.0, 0.0, 0.0, 5.0, 0.5, 0.5)]),  # a 0.5 m post 10 m ahead
        ellipsoids([(0.0, -8.0, 1.0, 7.0, 0.4, 2.0, 0.3)]),  # a crown 8 m to the right
    )
    origins, headings = _still()
    sweep = cast_sweep(scene, VLP, origins, headings, 1.8)
    level = int(np.argmin(np.abs(ELEV)))  # the beam nearest the horizon
    flat = 9.5 / math.cos(ELEV[level])
    assert sweep.ranges[level, AHEAD] == pytest.approx(flat, abs=2e-3)
    right = int(np.argmin(np.abs(VLP.azimuths + np.pi / 2)))
    # Along that ray the crown (plan radius 2 around 8 m out, z 1..7) is entered where
    # ((8 - d) / 2)^2 + ((1.8 + d tan(e) - 4) / 3)^2 = 1, at the smaller root d.
    s = math.tan(ELEV[level])
    roots = np.roots([1 / 4 + s * s / 9, -4 + 2 * s * (-2.2) / 9, 16 + 2.2**2 / 9 - 1])
    horizontal = sweep.ranges[level, right] * math.cos(ELEV[level])
    assert horizontal == pytest.approx(float(roots.real.min()), abs=2e-3)


def test_turning_by_whole_firings_shifts_the_image_by_whole_columns() -> None:
    town = generate_town(5, 4, 4)
    scene = town.scene(0)
    x, y = float(town.grid.xs[2]) + 30.0, float(town.grid.ys[2]) - 1.45
    base = cast_sweep(scene, VLP, *_still(x, y, 0.3), 1.73)
    for k in (1, 7, N // 4, N // 2):
        turned = cast_sweep(scene, VLP, *_still(x, y, 0.3 + 2 * math.pi * k / N), 1.73)
        # Turning left by k firings: column c now looks where column c - k looked (the head
        # turns clockwise, so azimuth falls along the columns).
        rolled = np.roll(base.ranges, k, axis=1)
        same = np.isclose(turned.ranges, rolled, atol=2e-3)
        assert same.mean() > 0.999, k  # float ties at primitive edges aside


def test_motion_during_the_sweep_is_in_the_points() -> None:
    scene = _wall(30.0)
    speed = 10.0
    t = np.arange(N) / (N * VLP.rate_hz)
    moving = np.stack([speed * t, np.zeros(N)], axis=1)
    still = cast_sweep(scene, VLP, *_still(), 1.8)
    driving = cast_sweep(scene, VLP, moving, np.zeros(N), 1.8)
    level = int(np.argmin(np.abs(ELEV)))
    # The forward firing happens half a sweep in: 0.5 m closer at 10 m/s.
    shift = (still.ranges[level, AHEAD] - driving.ranges[level, AHEAD]) * math.cos(ELEV[level])
    assert shift == pytest.approx(speed * t[AHEAD], abs=2e-3)


def test_pitching_up_moves_ground_hits_out() -> None:
    empty = Scene(prisms([]), cylinders([]), Ellipsoids.concat([]))
    flat = cast_sweep(empty, VLP, *_still(), 1.8)
    pitched = cast_sweep(empty, VLP, *_still(), 1.8, pitch=math.radians(1.0))
    lowest = VLP.beams - 1  # -15 deg: hits the ground 6.7 m ahead, 8.1 m when 1 deg up
    ahead = pitched.ranges[lowest, AHEAD] * math.cos(ELEV[lowest] + math.radians(1.0))
    assert ahead == pytest.approx(1.8 / math.tan(math.radians(14.0)), abs=2e-3)
    behind = N // 4 * 0  # firing 0 looks backwards: the tilt lowers those beams
    back = pitched.ranges[lowest, behind] * math.cos(ELEV[lowest] - math.radians(1.0))
    assert back == pytest.approx(1.8 / math.tan(math.radians(16.0)), abs=2e-3)
    assert flat.ranges[lowest, AHEAD] == pytest.approx(flat.ranges[lowest, behind], abs=2e-3)


def test_imperfections_have_the_sensor_s_size() -> None:
    scene = _wall(20.0)
    origins, headings = _still()
    exact = cast_sweep(scene, VLP, origins, headings, 1.8)
    noisy = cast_sweep(scene, VLP, origins, headings, 1.8, np.random.default_rng(0))
    both = (exact.ranges > 0) & (noisy.ranges > 0)
    error = (noisy.ranges - exact.ranges)[both]
    assert np.std(error) == pytest.approx(VLP.range_noise, rel=0.1)
    lost = 1.0 - noisy.returns / exact.returns
    assert 0.0 < lost < 0.05  # dropout and the fade of weak far returns
    assert noisy.intensity[both].min() >= 1
