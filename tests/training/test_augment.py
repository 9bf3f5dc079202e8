"""Augmentation changes a scan as the sensor model says another drive might, and nothing else."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvtstream.errors import ConfigError
from cvtstream.training.augment import Augmentation, augment_points

HEIGHT = 1.75
OFF = Augmentation(range_noise_m=0, dropout=0, height_m=0, pitch_deg=0, roll_deg=0, occlusion=0)


def _street(n: int = 20_000, seed: int = 0) -> np.ndarray:
    """A ring of wall 20 m out (z from the ground to 6 m above it), in the sensor frame."""
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(-math.pi, math.pi, n)
    z = rng.uniform(-HEIGHT, 6.0 - HEIGHT, n)
    return np.stack([20 * np.cos(azimuth), 20 * np.sin(azimuth), z, np.ones(n)], 1).astype(
        np.float32
    )


def test_with_every_effect_off_the_points_are_the_scan_s() -> None:
    cloud = _street()
    out = augment_points(cloud, OFF, np.random.default_rng(1), HEIGHT)
    assert out.dtype == np.float32 and out.shape == (len(cloud), 3)
    np.testing.assert_allclose(out, cloud[:, :3], atol=1e-5)


def test_range_noise_moves_points_along_their_rays_by_its_sigma() -> None:
    cloud = _street()
    out = augment_points(cloud, OFF.model_copy(update={"range_noise_m": 0.05}),
                         np.random.default_rng(2), HEIGHT)  # fmt: skip
    before, after = np.linalg.norm(cloud[:, :3], axis=1), np.linalg.norm(out, axis=1)
    assert np.std(after - before) == pytest.approx(0.05, rel=0.05)
    # along the ray: the direction is kept
    cos = (out * cloud[:, :3]).sum(1) / (before * after)
    assert cos.min() > 1 - 1e-6


def test_dropout_loses_at_most_its_share() -> None:
    cloud = _street()
    lossy = OFF.model_copy(update={"dropout": 0.3})
    kept = [len(augment_points(cloud, lossy, np.random.default_rng(s), HEIGHT)) for s in range(20)]
    assert min(kept) >= 0.68 * len(cloud) and max(kept) <= len(cloud)
    assert len(set(kept)) > 1  # the share itself is drawn


def test_mount_height_and_pitch_move_the_ground() -> None:
    ground = np.stack(np.meshgrid(np.linspace(-15, 15, 61), np.linspace(-15, 15, 61)), -1)
    cloud = np.concatenate([ground.reshape(-1, 2), np.full((61 * 61, 1), -HEIGHT)], 1)
    cloud = cloud.astype(np.float32)
    heights = augment_points(cloud, OFF.model_copy(update={"height_m": 0.2}),
                             np.random.default_rng(3), HEIGHT)[:, 2]  # fmt: skip
    assert np.ptp(heights) < 1e-5 and 0 < abs(heights[0] + HEIGHT) <= 0.2  # flat, shifted
    tilted = augment_points(cloud, OFF.model_copy(update={"pitch_deg": 2.0}),
                            np.random.default_rng(4), HEIGHT)  # fmt: skip
    # a pitched sensor sees the flat ground as a plane tilted by at most 2 degrees
    slope = np.polyfit(tilted[:, 0], tilted[:, 2], 1)[0]
    assert 0 < abs(math.degrees(math.atan(slope))) <= 2.0 + 1e-6


def test_an_occluder_hides_a_sector_behind_a_near_surface() -> None:
    cloud = _street()
    rng = np.random.default_rng(5)
    out = augment_points(cloud, OFF.model_copy(update={"occlusion": 1.0}), rng, HEIGHT)
    rho = np.hypot(out[:, 0], out[:, 1])
    moved = rho < 19.99
    assert moved.any() and len(out) == len(cloud)
    # every hidden point now lies on one surface 2.5-12 m out, within one sector of 5-40 deg
    assert np.ptp(rho[moved]) < 1e-3 and 2.5 <= rho[moved].mean() <= 12.0
    azimuth = np.degrees(np.arctan2(out[moved, 1], out[moved, 0]))
    spread = min(np.ptp(azimuth), np.ptp(np.mod(azimuth, 360)))
    assert spread <= 40.0
    # the occluder has a top: the highest rays pass over it (the wall behind stays at 20 m)
    top = cloud[:, 2] * rho[moved].mean() / 20
    assert not moved[top > 3.5 - HEIGHT].any()


def test_nonsense_ranges_are_refused() -> None:
    with pytest.raises(ConfigError, match="occluder_m must be"):
        Augmentation(occluder_m=(5.0, 1.0))
    with pytest.raises(ConfigError, match="dropout"):
        Augmentation(dropout=1.0)
