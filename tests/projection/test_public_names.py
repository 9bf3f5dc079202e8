"""The package is the public home: every public name imports from it, as the same object."""

from __future__ import annotations

import importlib

import cvtstream.projection as projection


def test_every_public_name_is_its_modules_own() -> None:
    homes = {
        "config": ["ProjectionConfig"],
        "presets": ["PresetGuess", "guess_log_preset", "guess_preset", "load_presets", "preset"],
        "riv_bev": ["CHUNK_POINTS", "project", "project_batch"],
        "scan_context": ["scan_context"],
    }
    assert sorted(projection.__all__) == sorted(n for names in homes.values() for n in names)
    for module, names in homes.items():
        home = importlib.import_module(f"cvtstream.projection.{module}")
        for name in names:
            assert getattr(projection, name) is getattr(home, name), name
            assert name in home.__all__, name
