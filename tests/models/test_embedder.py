"""load_model and the PlaceModel interface: validation, metadata, precision choice, threads."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cvtstream import hardware
from cvtstream.errors import InvalidArgumentError, ModelError
from cvtstream.models import CVTNetModel, PlaceModel, ScanContextModel, load_model
from cvtstream.models.embedder import resolve_precision
from tests.tolerances import cvtnet_atol


def _cpu(
    *, avx512_bf16: bool = False, amx_tile: bool = False, amx_bf16: bool = False
) -> hardware.CpuFeatures:
    return hardware.CpuFeatures(
        model_name="test cpu",
        logical_cpus=2,
        avx2=True,
        avx512f=True,
        avx512_bf16=avx512_bf16,
        amx_tile=amx_tile,
        amx_bf16=amx_bf16,
        source="proc-cpuinfo",
    )


def test_public_api_and_interface(fp32_model: CVTNetModel, reference_weights: Path) -> None:
    import cvtstream.models as models

    assert models.load_model is load_model
    assert isinstance(fp32_model, PlaceModel) and isinstance(ScanContextModel(), PlaceModel)
    assert fp32_model.name == "cvtnet" and fp32_model.dim == 768
    assert fp32_model.input_shape == (10, 32, 900)
    assert fp32_model.precision == "fp32" and not fp32_model.random_init


def test_metadata(fp32_model: CVTNetModel, reference_weights: Path) -> None:
    meta = fp32_model.metadata
    json.dumps(meta)  # storable as it is
    assert meta["model"] == "cvtnet" and meta["weights"] == str(reference_weights.resolve())
    assert meta["weights_sha256"] == hashlib.sha256(reference_weights.read_bytes()).hexdigest()
    assert meta["bev_head"] == "released" and meta["precision"] == "fp32"
    assert meta["random_init"] is False and meta["torch_version"] == torch.__version__
    assert "amx" in meta["cpu_features"]


@pytest.mark.parametrize(
    ("shape", "dtype", "match"),
    [
        ((10, 32, 900), np.float32, r"\[B, 10, 32, 900\]"),
        ((1, 5, 32, 900), np.float32, "got shape"),
        ((1, 10, 64, 900), np.float32, "got shape"),
        ((1, 10, 32, 900), np.int32, "floating"),
    ],
)
def test_embed_validates_its_input(
    fp32_model: CVTNetModel, shape: tuple[int, ...], dtype: Any, match: str
) -> None:
    with pytest.raises(InvalidArgumentError, match=match):
        fp32_model.embed(np.zeros(shape, dtype=dtype))


def test_embed_refuses_nan_and_non_arrays(fp32_model: CVTNetModel) -> None:
    images = np.zeros((1, 10, 32, 900), dtype=np.float32)
    images[0, 3, 2, 1] = np.nan
    with pytest.raises(InvalidArgumentError, match="NaN"):
        fp32_model.embed(images)
    with pytest.raises(InvalidArgumentError, match="numpy array"):
        fp32_model.embed([[0.0]])  # type: ignore[arg-type]


def test_embed_edge_batches(
    fp32_model: CVTNetModel, fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    assert fp32_model.embed(np.zeros((0, 10, 32, 900), np.float32)).shape == (0, 768)
    # float64 (what the released projection saves) is accepted; chunking changes nothing
    fp32_model.max_batch = 2
    try:
        out = fp32_model.embed(reference_io["inputs"].astype(np.float64))
    finally:
        fp32_model.max_batch = 16
    assert out.dtype == np.float32
    assert np.abs(out - fp32_descriptors).max() <= cvtnet_atol(np.float32)


def test_random_init_warns_loudly() -> None:
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        model = load_model(precision="fp32")
    assert model.random_init and model.metadata["random_init"] is True
    assert model.metadata["weights"] is None
    with pytest.warns(UserWarning):
        again = load_model(precision="fp32")  # seeded: the same random model
    x = np.random.default_rng(0).uniform(0, 50, (1, 10, 32, 900)).astype(np.float32)
    assert np.array_equal(model.embed(x), again.embed(x))


def test_random_init_warning_names_the_command_line_option() -> None:
    from cvtstream.models.embedder import build_network

    # Library callers pass weights=..., command-line users --weights: the warning names both.
    said = re.escape("pass weights=... (--weights on the command line)")
    with pytest.warns(UserWarning, match=f"RANDOMLY INITIALISED.*{said}"):
        build_network(None)


def test_training_from_a_random_start_is_not_warned_about() -> None:
    import warnings

    from cvtstream.models.embedder import build_network

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # training starts from random weights on purpose
        quiet, _ = build_network(None, warn_random=False)
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        loud, _ = build_network(None)
    pairs = zip(quiet.state_dict().values(), loud.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)


def test_precision_choice() -> None:
    amx, avx512, cooper = _cpu(amx_tile=True, amx_bf16=True), _cpu(), _cpu(avx512_bf16=True)
    assert resolve_precision("auto", amx) == "bf16"
    assert resolve_precision("auto", cooper) == "bf16"
    assert resolve_precision("auto", avx512) == "fp32"
    assert resolve_precision("fp32", amx) == "fp32"
    with pytest.raises(ModelError, match="AMX or AVX512-BF16"):
        resolve_precision("bf16", avx512)
    with pytest.raises(InvalidArgumentError, match="precision"):
        resolve_precision("fp16", amx)


def test_load_model_without_bf16_hardware(
    monkeypatch: pytest.MonkeyPatch, reference_weights: Path
) -> None:
    monkeypatch.setattr(hardware, "detect", lambda: _cpu())
    assert load_model(reference_weights).precision == "fp32"  # auto falls back
    with pytest.raises(ModelError):
        load_model(reference_weights, precision="bf16")


def test_threads_and_bad_arguments(reference_weights: Path) -> None:
    before = torch.get_num_threads()
    try:
        model = load_model(reference_weights, precision="fp32", threads=1)
        assert torch.get_num_threads() == 1 and model.metadata["threads"] == 1
    finally:
        torch.set_num_threads(before)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(InvalidArgumentError, match="threads"):
            load_model(reference_weights, threads=bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="bev_head"):
        load_model(reference_weights, bev_head="sideways")


def test_cpu_features_dataclass_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        _cpu().amx_tile = True  # type: ignore[misc]
