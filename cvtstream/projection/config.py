"""ProjectionConfig: how a cloud becomes CVTNet's ``[C, H, W]`` image, validated and frozen.

C is the RIV channels (range in metres, one per range band, optionally preceded by one for all
points) then the BEV channels (height above the ground, one per height band, optionally
preceded by one for all heights); H rows and W columns are shared by both views.
"""

from __future__ import annotations

import itertools
import math
from typing import ClassVar

from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError

from cvtstream.config import Settings
from cvtstream.errors import ConfigError

__all__ = ["ProjectionConfig"]


class ProjectionConfig(Settings):
    """How a cloud becomes RIV and BEV images; frozen, so it can key caches and be shared.

    Invalid settings raise :class:`~cvtstream.errors.ConfigError` naming the field. No field
    exists for the released quirk: it is fully expressed by the fov values (the mirror image,
    see :mod:`cvtstream.projection.presets`) and ``bev_height_offset`` (the released hard-coded 2).
    """

    what: ClassVar[str] = "projection config"

    fov_up_deg: float = Field(
        ge=-90.0,
        le=90.0,
        description="Elevation (degrees, z up, positive up) mapped to the top edge of row 0.",
    )
    fov_down_deg: float = Field(
        ge=-90.0,
        le=90.0,
        description="Elevation mapped to the bottom edge of the last row; below fov_up_deg.",
    )
    height: int = Field(
        default=32,
        strict=True,
        gt=0,
        description="Rows; the released network needs 32 (64 for its KITTI variant).",
    )
    width: int = Field(
        default=900,
        strict=True,
        gt=0,
        description="Columns, shared by RIV and BEV; 900 for the released network.",
    )
    range_bands: tuple[float, ...] = Field(
        description="RIV layer edges in metres (3-D range d): layer k keeps e[k] < d < e[k+1].",
    )
    height_bands: tuple[float, ...] = Field(
        description="BEV layer edges in metres (z): layer k keeps e[k] < z < e[k+1].",
    )
    max_range: float = Field(
        gt=0.0,
        description="The all-points RIV layer keeps 0 < d < max_range; every BEV layer needs "
        "d < max_range; BEV rows are d*cos(elevation) / max_range * height.",
    )
    bev_height_offset: float = Field(
        default=2.0,
        description="BEV value = z + offset, i.e. height above the ground for a sensor this high "
        "(the released code hard-codes 2).",
    )
    include_all_layers: bool = Field(
        default=True,
        strict=True,
        description="Prepend the all-ranges RIV channel and the all-heights BEV channel.",
    )

    @model_validator(mode="after")
    def _check(self) -> ProjectionConfig:
        if self.fov_up_deg <= self.fov_down_deg:
            raise PydanticCustomError(
                "fov_order",
                "fov_up_deg ({up}) must be above fov_down_deg ({down})",
                {"up": self.fov_up_deg, "down": self.fov_down_deg},
            )
        _check_edges("range_bands", self.range_bands)
        _check_edges("height_bands", self.height_bands)
        if self.range_bands[0] < 0:
            raise PydanticCustomError(
                "bands",
                "range_bands must start at 0 or above, got {first}",
                {"first": self.range_bands[0]},
            )
        return self

    @property
    def riv_channels(self) -> int:
        """RIV channels: one per range band, plus the all-points one when included."""
        return len(self.range_bands) - 1 + int(self.include_all_layers)

    @property
    def bev_channels(self) -> int:
        """BEV channels: one per height band, plus the all-heights one when included."""
        return len(self.height_bands) - 1 + int(self.include_all_layers)

    @property
    def channels(self) -> int:
        """Total channels C of the ``[C, H, W]`` image (10 for the official preset)."""
        return self.riv_channels + self.bev_channels

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of one projected scan."""
        return (self.channels, self.height, self.width)

    @classmethod
    def for_sensor(
        cls,
        *,
        fov_up_deg: float,
        fov_down_deg: float,
        beams: int,
        max_range: float = 60.0,
        sensor_height: float = 1.75,
        height: int = 32,
        width: int = 900,
        include_all_layers: bool = True,
    ) -> ProjectionConfig:
        """A sensor-correct config for any spinning LiDAR, by one rule (so sensors compare).

        - Rows: ``height`` stays 32 whatever ``beams`` is, because the released network's conv
          stack reduces exactly 32 rows to one (64 for its KITTI variant). Each row covers
          ``(fov_up_deg - fov_down_deg) / height`` degrees, with the FOV from the sensor
          datasheet in a z-up frame, positive up. With fewer beams than rows each beam gets
          its own row and rows between beams stay empty; with more, about ``beams / height``
          beams share a row and the nearest point wins.
        - Range bands: 4 equal bands from 0 to ``max_range`` (60 m gives the released
          ``[0, 15, 30, 45, 60]``).
        - Height bands, from the sensor height h (ground at z = -h): ``[-h - 1.25, -h + 0.25,
          0, 1.5, 5]``: below and at the ground, ground to sensor, up to 1.5 m above the sensor,
          up to 5 m above it. With the default h = 1.75 (KITTI's roof mount is 1.73 m) this is
          exactly the paper's KITTI bands ``[-3, -1.5, 0, 1.5, 5]``.
        - ``bev_height_offset`` = h, so a BEV value is the height above the ground, which is
          what the released hard-coded 2 stands for.

        ``beams`` does not change the image size; it is checked and documents the sensor.
        """
        if isinstance(beams, bool) or not isinstance(beams, int) or beams < 1:
            raise ConfigError(f"beams must be a positive whole number, got {beams!r}")
        if not math.isfinite(max_range) or max_range <= 0:
            raise ConfigError(f"max_range must be a positive number of metres, got {max_range!r}")
        if not math.isfinite(sensor_height) or sensor_height <= 0.25:
            raise ConfigError(
                f"sensor_height must be above 0.25 m (room for the ground band): {sensor_height!r}"
            )
        step = max_range / 4.0
        h = float(sensor_height)
        return cls(
            fov_up_deg=fov_up_deg,
            fov_down_deg=fov_down_deg,
            height=height,
            width=width,
            range_bands=(0.0, step, 2.0 * step, 3.0 * step, float(max_range)),
            height_bands=(-h - 1.25, -h + 0.25, 0.0, 1.5, 5.0),
            max_range=max_range,
            bev_height_offset=h,
            include_all_layers=include_all_layers,
        )


def _check_edges(name: str, edges: tuple[float, ...]) -> None:
    """Band edges must make at least one band and increase strictly (else layers overlap)."""
    if len(edges) < 2:
        raise PydanticCustomError(
            "bands",
            "{name} needs at least 2 edges (one band), got {n}",
            {"name": name, "n": len(edges)},
        )
    for lo, hi in itertools.pairwise(edges):
        if not lo < hi:
            raise PydanticCustomError(
                "bands",
                "{name} must increase strictly, but {lo} is followed by {hi}",
                {"name": name, "lo": lo, "hi": hi},
            )
