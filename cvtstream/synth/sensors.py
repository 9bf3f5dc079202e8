"""Spinning LiDAR models (beams, resolution, range, noise) and the clouds their drivers publish.

The models are data (``cvtstream/presets/sensors.yaml``). A sweep comes out of the ray caster
as beam x column images; :meth:`SensorModel.cloud` lays it out the way the sensor's ROS 2 driver
does, so the synthetic logs exercise the same decoding paths as real ones:

* ``velodyne`` (velodyne_pointcloud): unorganized, returns only, in firing order (column by
  column), fields ``x y z intensity`` float32, ``ring`` uint16 (0 = lowest beam), ``time``
  float32 (seconds after the header stamp), packed into 22 bytes a point;
* ``ouster`` (ouster-ros): organized, one row per beam (row 0 = top beam) and one column per
  firing, 48 bytes a point with ouster-ros's padding; beams without a return are (0, 0, 0) with
  range 0, as the driver writes them.
"""

from __future__ import annotations

import functools
import math
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError

from cvtstream.config import Settings, load_presets, pick

__all__ = ["OUSTER_POINT", "VELODYNE_POINT", "SensorModel", "sensor", "sensors"]

VELODYNE_POINT = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("intensity", "<f4"),
        ("ring", "<u2"),
        ("time", "<f4"),
    ]
)
"""velodyne_pointcloud's PointXYZIRT, 22 bytes, no padding."""

OUSTER_POINT = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
        "itemsize": 48,
    }
)
"""ouster-ros's point (x y z, pad, intensity, t ns, reflectivity, ring, ambient, range mm)."""


class SensorModel(Settings):
    """One spinning LiDAR: where its beams point, how finely it fires, how far and well it sees."""

    what: ClassVar[str] = "sensor model"

    name: str
    driver: Literal["velodyne", "ouster"]
    topic: str = Field(pattern=r"^/\S+$")
    frame_id: str = Field(min_length=1)
    beam_blocks: tuple[tuple[float, float, int], ...] = Field(min_length=1)
    azimuth_steps: int = Field(strict=True, ge=16, le=8192)
    rate_hz: float = Field(default=10.0, gt=0.0, le=40.0)
    max_range: float = Field(gt=0.0)
    min_range: float = Field(ge=0.0)
    range_noise: float = Field(ge=0.0, le=1.0)
    dropout: float = Field(ge=0.0, lt=1.0)
    projection_preset: str

    @model_validator(mode="after")
    def _check(self) -> SensorModel:
        for top, bottom, count in self.beam_blocks:
            if not (-90.0 < bottom <= top < 90.0) or count < 1 or (count == 1) != (top == bottom):
                raise PydanticCustomError(
                    "beams",
                    "beam block ({top}, {bottom}, {count}) must run top >= bottom inside +-90 "
                    "deg with at least one beam (exactly one when top == bottom)",
                    {"top": top, "bottom": bottom, "count": count},
                )
        if self.min_range >= self.max_range:
            raise PydanticCustomError(
                "ranges", "min_range must be below max_range", {"min": self.min_range}
            )
        return self

    @functools.cached_property
    def elevations_deg(self) -> npt.NDArray[np.float64]:
        """Beam elevations, top beam first (the row order of the ouster image)."""
        blocks = [np.linspace(top, bottom, count) for top, bottom, count in self.beam_blocks]
        return np.sort(np.concatenate(blocks))[::-1].copy()

    @property
    def beams(self) -> int:
        return int(self.elevations_deg.shape[0])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(highest, lowest) beam elevation."""
        e = self.elevations_deg
        return float(e[0]), float(e[-1])

    @property
    def sweep_ns(self) -> int:
        """Time one revolution takes."""
        return round(1e9 / self.rate_hz)

    @functools.cached_property
    def azimuths(self) -> npt.NDArray[np.float64]:
        """Sensor-frame azimuth of each firing, radians. The head turns clockwise seen from
        above (as Velodyne and Ouster heads do), starting behind the sensor, so azimuth falls
        from +pi by one step per firing."""
        n = self.azimuth_steps
        return math.pi - 2.0 * math.pi * np.arange(n, dtype=np.float64) / n

    def cloud(
        self,
        ranges: npt.NDArray[np.float32],
        intensity: npt.NDArray[np.uint8],
        *,
        directions: npt.NDArray[np.float64] | None = None,
    ) -> npt.NDArray[np.void]:
        """The driver's point array for a [beams, azimuth_steps] sweep (range 0 = no return).

        1-D (unorganized) for velodyne, 2-D [beams, steps] (organized) for ouster. Points lie
        along the beams' nominal directions, or along ``directions`` [3, beams, steps] (unit
        vectors in the sensor frame) where given.
        """
        r = ranges.astype(np.float64)
        if directions is None:
            e = np.radians(self.elevations_deg)[:, None]
            a = self.azimuths[None, :]
            horiz = r * np.cos(e)
            x = horiz * np.cos(a)
            y = horiz * np.sin(a)
            z = r * np.sin(e)
        else:
            x, y, z = r * directions[0], r * directions[1], r * directions[2]
        col_s = np.arange(self.azimuth_steps, dtype=np.float64) / (
            self.azimuth_steps * self.rate_hz
        )
        out: npt.NDArray[np.void]
        if self.driver == "ouster":
            out = np.zeros(ranges.shape, dtype=OUSTER_POINT)
            out["x"], out["y"], out["z"] = x, y, z  # no return: r = 0 gives (0, 0, 0)
            out["intensity"] = intensity.astype(np.float32) * 4.0
            out["t"] = np.broadcast_to(np.round(col_s * 1e9).astype(np.uint32), ranges.shape)
            out["reflectivity"] = intensity
            out["ring"] = np.arange(self.beams, dtype=np.uint16)[:, None]
            out["ambient"] = 40
            out["range"] = np.round(r * 1000.0).astype(np.uint32)
            return out
        # velodyne: returns only, column by column, ring 0 = lowest beam.
        hit = (ranges > 0).T  # [steps, beams]: firing order
        out = np.empty(int(np.count_nonzero(hit)), dtype=VELODYNE_POINT)
        out["x"] = x.T[hit]
        out["y"] = y.T[hit]
        out["z"] = z.T[hit]
        out["intensity"] = intensity.T[hit]
        ring = (self.beams - 1 - np.arange(self.beams, dtype=np.uint16))[None, :]
        out["ring"] = np.broadcast_to(ring, hit.shape)[hit]
        out["time"] = np.broadcast_to(col_s[:, None], hit.shape)[hit]
        return out


@functools.cache
def sensors() -> dict[str, SensorModel]:
    """Every sensor model of ``cvtstream/presets/sensors.yaml``, by name."""
    return load_presets("sensors.yaml", SensorModel)


def sensor(name: str) -> SensorModel:
    """The named sensor model; an unknown name is a ConfigError listing the known ones."""
    return pick(sensors(), name, "sensor")
