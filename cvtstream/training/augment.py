"""Augmentation that fits the sensor model, applied to a scan's points before projection.

What differs between two drives past the same place, and what a network trained on one fleet
must not depend on: range noise along each ray, returns lost (dark or wet surfaces, rain),
another vehicle's mount height and pitch, and traffic hiding part of the view. Each is applied
to the points in the sensor frame, so the range-view and bird's-eye images stay consistent with
each other, as they are for a real scan. Yaw is left alone: CVTNet is yaw-invariant by
construction (the yaw study in benchmarks/README.md measures it), so turning scans teaches it
nothing.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator

from cvtstream.config import Settings

__all__ = ["Augmentation", "augment_points"]

F32 = npt.NDArray[np.float32]


class Augmentation(Settings):
    """How much each effect varies; every draw is uniform in ``[0, max]`` or ``[-max, max]``."""

    what: ClassVar[str] = "augmentation"

    range_noise_m: float = Field(default=0.03, ge=0, le=1, description="sigma along each ray")
    dropout: float = Field(default=0.2, ge=0, lt=1, description="largest share of points lost")
    height_m: float = Field(default=0.2, ge=0, le=1, description="mount height change, +-")
    pitch_deg: float = Field(default=2.0, ge=0, le=10, description="mount pitch change, +-")
    roll_deg: float = Field(default=1.0, ge=0, le=10, description="mount roll change, +-")
    occlusion: float = Field(default=0.5, ge=0, le=1, description="chance of an occluder")
    occluder_deg: tuple[float, float] = (5.0, 40.0)
    occluder_m: tuple[float, float] = (2.5, 12.0)
    occluder_top_m: tuple[float, float] = Field(
        default=(1.4, 3.5), description="occluder's top above the ground"
    )

    @model_validator(mode="after")
    def _ordered(self) -> Augmentation:
        for name in ("occluder_deg", "occluder_m", "occluder_top_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, not {lo, hi}")
        return self


def augment_points(
    points: npt.NDArray[np.floating],
    settings: Augmentation,
    rng: np.random.Generator,
    sensor_height_m: float,
) -> F32:
    """A new [M, 3] float32 cloud: ``points`` [N, >=3] (sensor frame, z up, the sensor
    ``sensor_height_m`` above the ground) as another drive might have seen them."""
    xyz = np.array(points[:, :3], dtype=np.float32)
    if settings.occlusion and rng.random() < settings.occlusion:
        xyz = _occlude(xyz, settings, rng, sensor_height_m)
    if settings.dropout:
        xyz = xyz[rng.random(xyz.shape[0]) >= rng.uniform(0.0, settings.dropout)]
    pitch = math.radians(rng.uniform(-settings.pitch_deg, settings.pitch_deg))
    roll = math.radians(rng.uniform(-settings.roll_deg, settings.roll_deg))
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    turn = np.array(
        [[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]], dtype=np.float32
    )
    xyz = xyz @ turn.T
    # A sensor mounted dz higher sees everything dz lower.
    xyz[:, 2] -= np.float32(rng.uniform(-settings.height_m, settings.height_m))
    if settings.range_noise_m:
        r = np.linalg.norm(xyz, axis=1)
        noise = rng.normal(0.0, settings.range_noise_m, r.shape[0]).astype(np.float32)
        scale = np.where(r > 0, 1.0 + noise / np.maximum(r, 1e-6), 1.0).astype(np.float32)
        xyz *= scale[:, None]
    return xyz


def _occlude(
    xyz: F32, settings: Augmentation, rng: np.random.Generator, sensor_height_m: float
) -> F32:
    """A vertical surface (a van, a truck) ``d`` metres away across an azimuth sector: rays
    that would pass it below its top end on it instead."""
    width = math.radians(rng.uniform(*settings.occluder_deg))
    start = rng.uniform(-math.pi, math.pi)
    d = rng.uniform(*settings.occluder_m)
    top = rng.uniform(*settings.occluder_top_m) - sensor_height_m  # in sensor z
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    inside = np.mod(azimuth - start, 2 * math.pi) < width
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    beyond = inside & (rho > d)
    z_at_d = xyz[:, 2] * d / np.maximum(rho, 1e-6)
    hidden = beyond & (z_at_d < top) & (z_at_d > -sensor_height_m)
    out = xyz.copy()
    out[hidden] *= (d / rho[hidden])[:, None]
    return out
