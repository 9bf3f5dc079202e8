"""Sensor models: the shipped presets say what the datasheets say, and bad models are refused."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.errors import ConfigError
from cvtstream.projection import preset
from cvtstream.synth.sensors import OUSTER_POINT, VELODYNE_POINT, SensorModel, sensor, sensors


@pytest.mark.parametrize(
    ("name", "beams", "top", "bottom", "steps"),
    [
        ("hdl32e", 32, 10.67, -30.67, 2250),
        ("hdl64e", 64, 2.0, -24.33, 2083),
        ("vlp16", 16, 15.0, -15.0, 1800),
        ("os1-128", 128, 22.5, -22.5, 1024),
    ],
)
def test_presets_match_the_datasheets(
    name: str, beams: int, top: float, bottom: float, steps: int
) -> None:
    model = sensor(name)
    assert model.beams == beams
    assert model.fov_deg == pytest.approx((top, bottom))
    assert model.azimuth_steps == steps
    assert np.all(np.diff(model.elevations_deg) < 0)  # top beam first, no duplicates
    assert model.azimuths[0] == pytest.approx(np.pi)  # the sweep starts behind the sensor
    assert np.all(np.diff(model.azimuths) < 0)  # and turns clockwise
    preset(model.projection_preset)  # every sensor names a projection preset that exists


def test_hdl64e_has_its_two_blocks_of_beam_spacing() -> None:
    spacing = -np.diff(sensor("hdl64e").elevations_deg)
    assert spacing[:31] == pytest.approx(np.full(31, 1 / 3), abs=1e-3)  # upper block
    assert spacing[32:] == pytest.approx(np.full(31, 0.5), abs=1e-3)  # lower block
    assert spacing[31] == pytest.approx(0.5, abs=1e-6)  # -8.33 to -8.83


def test_unknown_sensor_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="known presets: hdl32e, hdl64e, os1-128, vlp16"):
        sensor("hdl-32")
    assert set(sensors()) == {"hdl32e", "hdl64e", "os1-128", "vlp16"}


def _fields(**changes: object) -> dict[str, object]:
    base = sensor("vlp16").model_dump()
    base.update(changes)
    return base


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"min_range": 200.0}, "min_range must be below max_range"),
        ({"beam_blocks": [[-5.0, 5.0, 16]]}, "must run top >= bottom"),
        ({"beam_blocks": [[5.0, 5.0, 3]]}, "exactly one when top == bottom"),
        ({"driver": "hesai"}, "driver"),
        ({"azimuth_steps": 4}, "azimuth_steps"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_models_are_refused_naming_the_field(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SensorModel(**_fields(**changes))


def test_driver_layouts_are_the_drivers() -> None:
    assert VELODYNE_POINT.itemsize == 22  # velodyne_pointcloud PointXYZIRT, packed
    assert OUSTER_POINT.itemsize == 48 and OUSTER_POINT.fields["intensity"][1] == 16
    vlp = sensor("vlp16")
    ranges = np.zeros((vlp.beams, vlp.azimuth_steps), dtype=np.float32)
    ranges[0, 0] = 10.0  # top beam, first firing: behind the sensor, 15 deg up
    ranges[15, 900] = 5.0  # bottom beam, firing 900: straight ahead, 15 deg down
    intensity = np.full(ranges.shape, 7, dtype=np.uint8)
    cloud = vlp.cloud(ranges, intensity)
    assert cloud.shape == (2,)  # unorganized, returns only, in firing order
    first, second = cloud
    assert first["ring"] == 15 and second["ring"] == 0  # ring 0 is the lowest beam
    assert first["x"] == pytest.approx(-10 * np.cos(np.radians(15)), abs=1e-5)
    assert first["z"] == pytest.approx(10 * np.sin(np.radians(15)), abs=1e-5)
    assert second["x"] == pytest.approx(5 * np.cos(np.radians(15)), abs=1e-5)
    assert second["time"] == pytest.approx(900 / 1800 / 10)
    assert first["intensity"] == 7
    os1 = sensor("os1-128")
    organized = os1.cloud(
        np.ones((os1.beams, os1.azimuth_steps), np.float32),
        np.zeros((os1.beams, os1.azimuth_steps), np.uint8),
    )
    assert organized.shape == (128, 1024) and organized["ring"][5, 0] == 5
    assert organized["range"][0, 0] == 1000 and organized["t"][0, 512] == 50_000_000
