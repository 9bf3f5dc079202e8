"""The shipped presets: the released one, the sensor ones by the for_sensor rule, lookup by name,
and the preset that fits a real sensor's scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cvtstream
from cvtstream.errors import ConfigError
from cvtstream.projection import ProjectionConfig, load_presets, preset, project
from tests.projection.cases import SENSOR_PRESETS


def test_official_preset_is_the_released_configuration() -> None:
    cfg = preset("official-nclt")
    assert (cfg.fov_up_deg, cfg.fov_down_deg, cfg.height, cfg.width) == (30.67, -10.67, 32, 900)
    assert cfg.range_bands == (0, 15, 30, 45, 60)
    assert cfg.height_bands == (-4, 0, 4, 8, 12)
    assert (cfg.max_range, cfg.bev_height_offset, cfg.include_all_layers) == (60, 2.0, True)
    assert cfg.channels == 10 and cfg.shape == (10, 32, 900)


def test_every_preset_loads_and_is_sane() -> None:
    presets = load_presets()
    assert set(presets) == {"official-nclt", "hdl64e", *SENSOR_PRESETS}
    for name, cfg in presets.items():
        assert preset(name) is cfg
        assert cfg.height == 32 and cfg.width == 900 and cfg.channels == 10, name
        assert cfg.range_bands[-1] == cfg.max_range, name
        assert cfg.fov_up_deg > cfg.fov_down_deg, name
    load_presets().clear()  # a fresh dict: clearing it does not lose the presets
    assert "vlp16" in load_presets()


@pytest.mark.parametrize("name", sorted(SENSOR_PRESETS))
def test_sensor_presets_are_the_for_sensor_rule(name: str) -> None:
    up, down, beams = SENSOR_PRESETS[name]
    rule = ProjectionConfig.for_sensor(fov_up_deg=up, fov_down_deg=down, beams=beams)
    assert preset(name) == rule
    assert rule.fov_up_deg > 0 > rule.fov_down_deg  # z up, datasheet FOV, not mirrored


def test_hdl64e_is_the_papers_kitti_setup() -> None:
    cfg = preset("hdl64e")
    assert (cfg.fov_up_deg, cfg.fov_down_deg) == (2.0, -24.8)
    assert cfg.range_bands == (0, 15, 30, 45, 80) and cfg.max_range == 80
    assert cfg.height_bands == (-3, -1.5, 0, 1.5, 5)


def test_unknown_preset_names_the_known_ones() -> None:
    with pytest.raises(ConfigError) as info:
        preset("hdl-32e")
    text = str(info.value)
    assert "'hdl-32e'" in text
    for name in load_presets():
        assert name in text
    with pytest.raises(ConfigError, match="known presets"):
        project(np.zeros((1, 3)), "nclt")


def test_presets_file_ships_with_the_package() -> None:
    import importlib.resources

    resource = importlib.resources.files("cvtstream").joinpath("presets/projection.yaml")
    assert resource.is_file()
    assert "official-nclt:" in resource.read_text("utf-8")
    assert Path(cvtstream.__file__).parent.joinpath("presets", "projection.yaml").is_file()


@pytest.mark.parametrize(
    ("log", "topic", "want"),
    [
        ("kitti00_sessionA_first_pass.mcap", "/velodyne_points", "hdl64e"),
        ("ouster_real_sensor_scans.mcap", "/ouster/os_1_128/points", "os1-128"),
        ("nebula_real_sensor_scans.mcap", "/hesai/xt32/points", "hesai-xt32"),
        ("nebula_real_sensor_scans.mcap", "/hesai/xt16/points", "vlp16"),  # +-15 deg, as VLP-16
        ("ouster_real_sensor_scans.mcap", "/ouster/os_0_32_u1/points", None),  # 90 deg: none
    ],
)
def test_preset_auto_fits_the_real_sensors(log: str, topic: str, want: str | None) -> None:
    import itertools

    from cvtstream.errors import ConfigError
    from cvtstream.projection import guess_preset
    from cvtstream.sources.scans import read_scans
    from tests.conftest import shared_path

    path = shared_path("data", "real", log)
    clouds = [s.points for s in itertools.islice(read_scans(path, topic=topic, poses="none"), 5)]
    if want is None:
        with pytest.raises(ConfigError, match="no preset fits the measured elevation"):
            guess_preset(clouds)
        return
    guess = guess_preset(clouds)
    assert guess.name == want and guess.miss_deg < 3.0, guess.note
