"""Paths, speed profiles and odometry drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.synth.motion import Drive, Path, wheel_odometry


def _corner(radius: float = 10.0) -> Path:
    """100 m east, then 100 m north, the corner rounded off."""
    return Path.through([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]], [radius])


def test_a_rounded_corner_has_the_lengths_and_headings_of_geometry() -> None:
    path = _corner()
    assert path.total == pytest.approx(200.0 - 20.0 + math.pi * 10.0 / 2)
    s = np.linspace(0.0, path.total, 2001)
    x, y, h, kappa = path.at(s)
    step = np.hypot(np.diff(x), np.diff(y))
    np.testing.assert_allclose(step, np.diff(s), rtol=1e-5)  # arc length is distance (chords)
    assert (x[0], y[0]) == (0.0, 0.0)
    assert x[-1] == pytest.approx(100.0) and y[-1] == pytest.approx(100.0)
    assert h[0] == 0.0 and h[-1] == pytest.approx(math.pi / 2)
    assert np.all(np.diff(h) >= 0) and set(np.round(kappa, 6)) == {0.0, 0.1}


def test_headings_unwrap_through_a_full_loop() -> None:
    square = [[0, 0], [50, 0], [50, 50], [0, 50], [0, 0], [50, 0]]
    path = Path.through(np.array(square, dtype=float), [5.0] * 4)
    _, _, h, _ = path.at(np.array([0.0, path.total]))
    assert h[-1] - h[0] == pytest.approx(2 * math.pi)


def test_bad_paths_are_refused() -> None:
    with pytest.raises(InvalidArgumentError, match="too large"):
        Path.through([[0, 0], [10, 0], [10, 10]], [20.0])
    with pytest.raises(InvalidArgumentError, match="distinct"):
        Path.through([[0, 0], [0, 0], [10, 10]], [1.0])


def test_the_driver_respects_cruise_bends_and_stops() -> None:
    path = _corner()
    drive = Drive.plan(path, cruise=12.0, stops=[50.0], dwell=[4.0])
    t = np.arange(0.0, drive.duration, 0.05)
    speed, accel, lateral = drive.kinematics(t[10:-10])
    assert speed.max() <= 12.0 + 1e-6
    assert np.abs(lateral).max() <= 2.0 * 1.1  # bends taken at the lateral limit
    # Accelerating and braking within limits (the last and first metres at the stop line
    # are where the 0.25 m grid of the profile shows).
    away = np.abs(drive.arc_at(t[10:-10]) - 50.0) > 1.0
    assert accel[away].max() <= 1.5 * 1.1 and accel[away].min() >= -2.5 * 1.1
    # Standing still at the stop line for the dwell time.
    at_stop = np.abs(drive.arc_at(t) - 50.0) < 1e-6
    assert at_stop.sum() * 0.05 == pytest.approx(4.0, abs=0.1)
    # It starts moving (a log starts mid-drive) and finishes the path.
    assert speed[0] > 5.0 and drive.arc_at(drive.duration) == pytest.approx(path.total)


def test_a_drive_can_start_part_way() -> None:
    drive = Drive.plan(_corner(), cruise=10.0, start=60.0)
    assert drive.arc_at(0.0) == 60.0
    with pytest.raises(InvalidArgumentError, match="not on the path"):
        Drive.plan(_corner(), cruise=10.0, start=1000.0)


def test_odometry_is_exact_without_errors_and_drifts_with_them() -> None:
    drive = Drive.plan(_corner(), cruise=10.0)
    t = np.arange(0.0, drive.duration, 0.02)
    x, y, yaw = drive.pose(t)
    rng = np.random.default_rng(3)
    exact = wheel_odometry(
        t, x, y, yaw, rng, scale_sd=0.0, bias_sd=0.0, speed_noise=0.0, yaw_rate_noise=0.0
    )
    assert exact.x[0] == exact.y[0] == exact.yaw[0] == 0.0  # odom starts at its origin
    end = np.hypot(exact.x[-1] - (x[-1] - x[0]), exact.y[-1] - (y[-1] - y[0]))
    assert end < 0.05 and exact.yaw[-1] == pytest.approx(yaw[-1] - yaw[0], abs=1e-3)
    drifts = []
    for seed in range(20):
        odo = wheel_odometry(t, x, y, yaw, np.random.default_rng(seed))
        drifts.append(np.hypot(odo.x[-1] - (x[-1] - x[0]), odo.y[-1] - (y[-1] - y[0])))
    # About 1 % of the 195 m driven: wheel odometry, not a ground truth in disguise.
    assert 0.3 < float(np.median(drifts)) < 8.0


def test_a_drive_starts_moving_without_a_jolt() -> None:
    """A log starts mid-drive: at t = 0 the car cruises, it does not accelerate from rest
    (which pitched the first sweeps of every session by 6-10 degrees)."""
    from cvtstream.synth.routes import plan_sessions
    from cvtstream.synth.town import generate_town

    town = generate_town(1, 6, 6)
    (plan,) = plan_sessions(town.grid, 1, 1, 10.0)
    speed, accel, _ = plan.drive.kinematics(np.array([0.0, 0.05, 0.1, 5.0]))
    assert np.allclose(speed, plan.cruise, rtol=0.02)
    assert np.abs(accel).max() < 0.5
