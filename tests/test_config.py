"""Typed settings: one-line errors naming the field, presets loaded as data."""

from __future__ import annotations

from typing import ClassVar

import pytest
from pydantic import Field

from cvtstream.config import Settings, load_presets, pick
from cvtstream.errors import ConfigError
from cvtstream.projection import ProjectionConfig


class _Example(Settings):
    what: ClassVar[str] = "example config"
    count: int = Field(strict=True, ge=1)
    name: str = "x"


def test_errors_name_the_kind_and_every_field_on_one_line() -> None:
    with pytest.raises(ConfigError) as info:
        _Example(count=0, colour="red")  # type: ignore[call-arg]
    message = str(info.value)
    assert message.startswith("invalid example config: ")
    assert "count: Input should be greater than or equal to 1" in message
    assert "colour: Extra inputs are not permitted" in message
    assert "\n" not in message


def test_settings_are_frozen() -> None:
    example = _Example(count=2)
    with pytest.raises(Exception, match="frozen"):
        example.count = 3  # type: ignore[misc]


def test_presets_load_from_the_package_and_unknown_names_list_the_known() -> None:
    presets = load_presets("projection.yaml", ProjectionConfig)
    assert "official-nclt" in presets and all(
        isinstance(p, ProjectionConfig) for p in presets.values()
    )
    with pytest.raises(ConfigError, match="unknown thing 'nope'; known presets: a, b"):
        pick({"b": 1, "a": 2}, "nope", "thing")  # type: ignore[type-var]


def test_a_preset_file_that_does_not_fit_its_model_names_file_and_preset() -> None:
    with pytest.raises(ConfigError, match=r"presets/sensors.yaml: preset 'hdl32e': invalid"):
        load_presets("sensors.yaml", ProjectionConfig)
