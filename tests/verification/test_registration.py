"""Registering two scans with small_gicp and judging the result: the real KITTI 08 reverse
revisit registers from its estimated yaw (and not from identity), unrelated scans are not
accepted, and the bird's-eye offset search finds a planar offset."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from cvtstream.sources.scans import Scan, read_scans
from cvtstream.verification.registration import (
    Cloud,
    Registration,
    VerifySettings,
    accepted,
    offset_guess,
    prepare,
    register,
    start,
    yaw_transform,
)
from cvtstream.verification.verify import pose_error
from tests.conftest import shared_path

Matrix = npt.NDArray[np.float64]
SETTINGS = VerifySettings()


@dataclass(frozen=True)
class RealPair:
    db: Cloud  # the target
    query: Cloud  # the source
    truth: Matrix  # inv(db.pose) @ query.pose


def _yaw_deg(transform: Matrix) -> float:
    return math.degrees(math.atan2(transform[1, 0], transform[0, 0]))


@pytest.fixture(scope="module")
def kitti08() -> RealPair:
    """KITTI 08 frame 720 (database) and its reverse revisit (query), prepared once."""
    (db,) = list(read_scans(shared_path("data", "real", "kitti08_sessionA.mcap")))
    (q,) = list(read_scans(shared_path("data", "real", "kitti08_sessionB_reverse_revisit.mcap")))
    assert db.pose is not None and q.pose is not None
    truth = np.linalg.inv(db.pose) @ q.pose
    return RealPair(prepare(db.points, SETTINGS), prepare(q.points, SETTINGS), truth)


@pytest.mark.parametrize("yaw_error_deg", [-5.0, 5.0])
def test_the_kitti08_reverse_revisit_verifies_from_its_yaw_within_2_degrees(
    kitti08: RealPair, yaw_error_deg: float
) -> None:
    assert abs(_yaw_deg(kitti08.truth)) > 120  # driven the other way: a real reverse revisit
    init = yaw_transform(_yaw_deg(kitti08.truth) + yaw_error_deg)
    reg = register(kitti08.db, kitti08.query, init, SETTINGS)
    assert reg.converged
    assert accepted(reg, SETTINGS) is None, accepted(reg, SETTINGS)
    _, rotation_error = pose_error(kitti08.truth, reg.transform)
    assert rotation_error <= 2.0  # the translation of KITTI's (camera) poses is doubtful
    assert reg.transform.shape == (4, 4)
    np.testing.assert_allclose(reg.transform[3], [0, 0, 0, 1])
    rot = reg.transform[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)


def test_the_kitti08_reverse_revisit_does_not_verify_from_a_wrong_yaw_so_the_yaw_is_needed(
    kitti08: RealPair,
) -> None:
    straight = VerifySettings(flip=False)
    reg = register(kitti08.db, kitti08.query, np.eye(4), straight)
    assert accepted(reg, straight) is not None
    assert pose_error(kitti08.truth, reg.transform)[1] > 90  # it stayed the wrong way round
    # turned a quarter off the truth, neither that start nor its half turn verifies
    truth_yaw = np.degrees(np.arctan2(kitti08.truth[1, 0], kitti08.truth[0, 0]))
    off = register(kitti08.db, kitti08.query, yaw_transform(truth_yaw + 90.0), SETTINGS)
    assert accepted(off, SETTINGS) is not None
    # nor from identity, whose half turn (31 degrees off the truth) is weighed too
    assert accepted(register(kitti08.db, kitti08.query, np.eye(4), SETTINGS), SETTINGS)


@pytest.fixture(scope="module")
def fleet_scans(small_fleet: Path) -> list[Scan]:
    return list(read_scans(small_fleet))


def test_a_scan_registered_against_one_over_30_m_away_is_not_accepted(
    fleet_scans: list[Scan],
) -> None:
    where = np.array([s.pose[:3, 3] for s in fleet_scans])  # type: ignore[index]
    gaps = np.linalg.norm(where[:, None, :2] - where[None, :, :2], axis=-1)
    i, j = np.unravel_index(int(np.argmax(gaps)), gaps.shape)
    assert gaps[i, j] > 30
    db, query = prepare(fleet_scans[i].points, SETTINGS), prepare(fleet_scans[j].points, SETTINGS)
    for yaw in (0.0, 90.0, 180.0, -90.0):
        reg = register(db, query, yaw_transform(yaw), SETTINGS)
        assert accepted(reg, SETTINGS) is not None, (yaw, reg)


def test_too_few_points_after_downsampling_raise_value_error() -> None:
    few = prepare(np.array([[5.0, 0, 0], [0, 6.0, 0], [-7.0, 0, 0]]), SETTINGS)
    assert few.size == 3
    empty = prepare(np.zeros((0, 3)), SETTINGS)
    assert empty.size == 0
    many = prepare(np.random.default_rng(0).uniform(-20, 20, (2000, 3)), SETTINGS)
    for target, source in ((few, many), (many, few), (empty, empty)):
        with pytest.raises(ValueError, match="too few points after downsampling"):
            register(target, source, np.eye(4), SETTINGS)


def _moved(points: npt.ArrayLike, transform: Matrix) -> Matrix:
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    out: Matrix = xyz @ transform[:3, :3].T + transform[:3, 3]
    return out


def test_offset_guess_recovers_a_known_planar_offset_from_the_true_rotation(
    fleet_scans: list[Scan],
) -> None:
    truth = yaw_transform(30.0)
    truth[:2, 3] = (3.0, -2.0)
    scan = fleet_scans[0].points
    target, source = prepare(_moved(scan, truth), SETTINGS), prepare(scan, SETTINGS)
    guess, score = offset_guess(target, source, yaw_transform(30.0), SETTINGS.search_m)
    _, turned = offset_guess(target, source, yaw_transform(210.0), SETTINGS.search_m)
    assert score > turned  # the right way round agrees more than the wrong one
    np.testing.assert_allclose(guess[:3, :3], truth[:3, :3])  # the rotation is kept
    assert np.linalg.norm(guess[:2, 3] - truth[:2, 3]) <= 1.0
    assert guess[2, 3] == 0.0
    # no search: the rotation as given
    np.testing.assert_array_equal(offset_guess(target, source, yaw_transform(30.0), 0.0)[0],
                                  yaw_transform(30.0))  # fmt: skip
    # the start weighs the turned rotation too, and keeps the right one
    np.testing.assert_allclose(start(target, source, yaw_transform(210.0), SETTINGS)[:3, :3],
                               truth[:3, :3], atol=1e-9)  # fmt: skip
    # and registering from the rotation alone finds the whole pose
    reg = register(target, source, yaw_transform(30.0), SETTINGS)
    assert accepted(reg, SETTINGS) is None
    error_m, error_deg = pose_error(truth, reg.transform)
    assert error_m <= 0.05 and error_deg <= 0.1


def test_prepare_keeps_only_the_range_band_and_downsamples(fleet_scans: list[Scan]) -> None:
    points = fleet_scans[0].points
    settings = VerifySettings(min_range_m=5.0, max_range_m=30.0, voxel_m=1.0)
    cloud = prepare(points, settings)
    assert 10 < cloud.size < len(points)
    r = np.linalg.norm(cloud.xyz[:, :2], axis=1)
    slack = settings.voxel_m  # a voxel's mean lies within the voxel
    assert r.min() >= settings.min_range_m - slack and r.max() <= settings.max_range_m + slack
    assert prepare(points, VerifySettings(voxel_m=0.25)).size > prepare(points, SETTINGS).size


def test_yaw_transform_turns_about_z_counter_clockwise() -> None:
    np.testing.assert_allclose(yaw_transform(90.0) @ [1, 0, 0, 1], [0, 1, 0, 1], atol=1e-12)
    np.testing.assert_allclose(yaw_transform(-90.0) @ [1, 0, 5, 1], [0, -1, 5, 1], atol=1e-12)
    np.testing.assert_allclose(yaw_transform(0.0), np.eye(4))
    assert _yaw_deg(yaw_transform(-148.5)) == pytest.approx(-148.5)


def _reg(
    converged: bool = True, inliers: float = 0.9, fitness: float = 0.3, offset_m: float = 2.0
) -> Registration:
    transform = yaw_transform(170.0)
    transform[:3, 3] = (offset_m * 0.6, -offset_m * 0.8, 0.0)
    return Registration(transform, converged, 7, fitness, inliers)


def test_accepted_says_why_a_registration_does_not_verify() -> None:
    assert accepted(_reg(), SETTINGS) is None
    assert accepted(_reg(converged=False), SETTINGS) == "did not converge in 7 iterations"
    assert accepted(_reg(inliers=0.42), SETTINGS) == "inlier ratio 0.42 < 0.7"
    assert accepted(_reg(fitness=0.75), SETTINGS) == "fitness 0.75 m > 0.6 m"
    assert accepted(_reg(fitness=math.inf), SETTINGS) is not None
    assert accepted(_reg(offset_m=20.0), SETTINGS) == "registered 20.0 m apart > 15 m"
    assert accepted(_reg(offset_m=20.0), VerifySettings(max_offset_m=25.0)) is None
    # the thresholds themselves are inclusive
    assert accepted(_reg(inliers=0.7, fitness=0.6), SETTINGS) is None
