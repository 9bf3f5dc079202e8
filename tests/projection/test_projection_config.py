"""ProjectionConfig: the sensor rule, validation naming the field, frozen and hashable."""

from __future__ import annotations

from typing import Any

import pytest

from cvtstream.errors import ConfigError
from cvtstream.projection import ProjectionConfig, preset
from tests.projection.cases import official


def test_for_sensor_produces_sane_configs() -> None:
    cfg = ProjectionConfig.for_sensor(fov_up_deg=7.0, fov_down_deg=-16.0, beams=128, max_range=100)
    assert cfg.height == 32 and cfg.width == 900 and cfg.channels == 10
    assert cfg.range_bands == (0, 25, 50, 75, 100) and cfg.max_range == 100
    assert (cfg.fov_up_deg - cfg.fov_down_deg) / cfg.height == pytest.approx(23.0 / 32)
    high = ProjectionConfig.for_sensor(fov_up_deg=15, fov_down_deg=-15, beams=16, sensor_height=3)
    assert high.height_bands == (-4.25, -2.75, 0, 1.5, 5) and high.bev_height_offset == 3
    kitti_like = ProjectionConfig.for_sensor(fov_up_deg=2, fov_down_deg=-24.8, beams=64)
    assert kitti_like.height_bands == preset("hdl64e").height_bands
    assert ProjectionConfig.for_sensor(
        fov_up_deg=2, fov_down_deg=-24.8, beams=64, height=64
    ).shape == (10, 64, 900)
    for bad in ({"beams": 0}, {"beams": 2.5}, {"max_range": -1.0}, {"sensor_height": 0.1}):
        args: dict[str, Any] = {"fov_up_deg": 10.0, "fov_down_deg": -10.0, "beams": 32} | bad
        with pytest.raises(ConfigError):
            ProjectionConfig.for_sensor(**args)
    with pytest.raises(ConfigError, match="fov_up_deg"):
        ProjectionConfig.for_sensor(fov_up_deg=-20, fov_down_deg=-10, beams=32)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"range_bands": [0, 30, 15, 60]}, "range_bands must increase strictly"),
        ({"height_bands": [-4, 0, 0, 8]}, "height_bands must increase strictly"),
        ({"range_bands": [60]}, "range_bands needs at least 2 edges"),
        ({"range_bands": [-5, 15, 30]}, "range_bands must start at 0 or above"),
        ({"fov_up_deg": -10.67}, "fov_up_deg .* must be above fov_down_deg"),
        ({"fov_up_deg": 95.0}, "fov_up_deg"),
        ({"height": 0}, "height"),
        ({"width": -900}, "width"),
        ({"height": 32.0}, "height"),
        ({"height": True}, "height"),
        ({"max_range": 0}, "max_range"),
        ({"max_range": float("inf")}, "max_range"),
        ({"bev_height_offset": float("nan")}, "bev_height_offset"),
        ({"fov_up": 30.0}, "fov_up: Extra inputs are not permitted"),
        ({"include_all_layers": "yes"}, "include_all_layers"),
    ],
)
def test_invalid_configs_raise_config_error(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        official(**changes)


def test_configs_are_frozen_and_hashable() -> None:
    cfg = preset("official-nclt")
    with pytest.raises(Exception, match="frozen"):
        cfg.height = 64
    assert hash(cfg) == hash(official())
    assert cfg == official() and cfg != official(width=1024)
