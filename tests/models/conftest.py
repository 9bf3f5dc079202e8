"""Fixtures for the model tests: the deterministic reference weights (rebuilt once per session
with the authors' manifest), the released model's inputs and outputs, and shared models."""

from __future__ import annotations

import json
import subprocess
import sys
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
def reference_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``make_reference_weights.py`` run into a temporary folder (released checkpoint layout)."""
    script = shared_path("reference", "make_reference_weights.py")
    shapes = shared_path("reference", "cvtnet_state_dict_shapes.json")
    out = tmp_path_factory.mktemp("weights") / "reference.pth.tar"
    subprocess.run([sys.executable, str(script), str(shapes), str(out)], check=True, timeout=300)
    return out


@pytest.fixture(scope="session")
def reference_io() -> dict[str, Any]:
    """``names``, ``inputs`` [5, 10, 32, 900] and the released model's ``descriptors`` [5, 768]."""
    with np.load(shared_path("reference", "cvtnet_reference_io.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def fp32_model(reference_weights: Path) -> Any:
    from cvtstream.models import load_model

    return load_model(reference_weights, precision="fp32")


@pytest.fixture(scope="session")
def fp32_descriptors(fp32_model: Any, reference_io: dict[str, Any]) -> np.ndarray:
    """Our fp32 descriptors of the five reference inputs (one batch of 5)."""
    out: np.ndarray = fp32_model.embed(reference_io["inputs"])
    return out
