"""Typed settings: one-line errors naming the field, presets loaded as data."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import ClassVar, Literal

import pytest
from pydantic import Field, field_validator

from cvtstream.config import Settings, load_presets, pick
from cvtstream.errors import ConfigError, SettingsError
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


class _Union(Settings):
    what: ClassVar[str] = "union config"
    weights: Literal["random"] | Path | None = None
    size: int | Literal["auto"] = "auto"

    @field_validator("size")
    @classmethod
    def _even(cls, size: int | str) -> int | str:
        if isinstance(size, int) and size % 2:
            raise ValueError(f"size {size} is odd")
        return size


def test_union_fields_and_validators_leak_no_pydantic_wording() -> None:
    """No "Value error, " before a validator's message, and no union member's schema tag
    ("lax-or-strict[...]", "literal['random']") in the location: one problem per field."""
    with pytest.raises(SettingsError) as info:
        _Union(weights=5, size=3)  # type: ignore[arg-type]
    assert str(info.value) == (
        "invalid union config: weights: Input should be 'random' or Input is not a valid path "
        "for <class 'pathlib.Path'>; size: size 3 is odd"
    )
    assert (info.value.what, info.value.problems) == ("union config", str(info.value)[22:])
    again = pickle.loads(pickle.dumps(info.value))  # crosses process boundaries whole
    assert (type(again), str(again)) == (SettingsError, str(info.value))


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
