"""Choices whose values are data (the presets and sensors shipped as YAML, the descriptors'
names), as the Enums typer lists in ``--help``. Fixed choices are the Literal aliases of
:mod:`cvtstream.choices`, used as they are."""

from __future__ import annotations

from enum import Enum
from typing import get_args

from cvtstream.choices import DescriptorName


def _names_in(data_file: str) -> list[str]:
    """The entries of one of the package's preset files, read without importing numpy."""
    from importlib.resources import files

    import yaml

    loaded = yaml.safe_load((files("cvtstream") / "presets" / data_file).read_text())
    return sorted(loaded)


_PRESETS = {n.replace("-", "_"): n for n in _names_in("projection.yaml")}
Preset = Enum("Preset", {**_PRESETS, "auto": "auto"}, type=str)  # type: ignore[misc]
Sensor = Enum("Sensor", {n.replace("-", "_"): n for n in _names_in("sensors.yaml")}, type=str)  # type: ignore[misc]
Descriptor = Enum("Descriptor", {n: n for n in get_args(DescriptorName)}, type=str)  # type: ignore[misc]

OFFICIAL_NCLT = Preset("official-nclt")
HDL32E = Sensor("hdl32e")
CVTNET = Descriptor("cvtnet")
