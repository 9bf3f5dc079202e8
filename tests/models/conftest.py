"""Fixtures for the model tests: the manifest and shared models (the reference weights and
the released inputs and outputs are in tests/conftest.py, the pipeline tests use them too)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import shared_path


@pytest.fixture(scope="session")
def manifest() -> dict[str, list[int]]:
    """The released state_dict's keys, in order, with shapes."""
    path = shared_path("reference", "cvtnet_state_dict_shapes.json")
    data: dict[str, list[int]] = json.loads(path.read_text())
    return data


@pytest.fixture(scope="session")
def fp32_model(reference_weights: Path) -> Any:
    from cvtstream.models import load_model

    return load_model(reference_weights, precision="fp32")


@pytest.fixture(scope="session")
def fp32_descriptors(fp32_model: Any, reference_io: dict[str, Any]) -> np.ndarray:
    """Our fp32 descriptors of the five reference inputs (one batch of 5)."""
    out: np.ndarray = fp32_model.embed(reference_io["inputs"])
    return out
