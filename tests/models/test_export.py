"""Exported TorchScript and ONNX files compute what the eager fp32 model computes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cvtstream.errors import InvalidArgumentError
from cvtstream.models import export_model

#: Measured here: 4.9e-7 (TorchScript) and 3.9e-7 (onnxruntime) on the reference inputs.
EXPORT_ATOL = 1e-4


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_torchscript(
    tmp_path: Path,
    reference_weights: Path,
    fp32_descriptors: np.ndarray,
    reference_io: dict[str, Any],
) -> None:
    out = export_model(reference_weights, "torchscript", tmp_path / "cvtnet.pt")
    module = torch.jit.load(str(out))  # type: ignore[no-untyped-call]
    with torch.inference_mode():
        got = module(torch.from_numpy(reference_io["inputs"])).numpy()
        single = module(torch.from_numpy(reference_io["inputs"][:1])).numpy()
    assert np.abs(got - fp32_descriptors).max() <= EXPORT_ATOL
    assert np.abs(got - reference_io["descriptors"]).max() <= EXPORT_ATOL
    assert np.abs(single - fp32_descriptors[:1]).max() <= EXPORT_ATOL  # batch axis is free


@pytest.mark.ci  # slow and narrow: run by .ci/run (make test-ci), not make test
def test_onnx_with_dynamic_batch(
    tmp_path: Path,
    reference_weights: Path,
    fp32_descriptors: np.ndarray,
    reference_io: dict[str, Any],
) -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    out = export_model(reference_weights, "onnx", tmp_path / "cvtnet.onnx")
    assert [p.name for p in tmp_path.iterdir()] == ["cvtnet.onnx"]  # one file, nothing staged
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["images"]
    got = session.run(None, {"images": reference_io["inputs"]})[0]
    single = session.run(None, {"images": reference_io["inputs"][3:4]})[0]
    assert got.shape == (5, 768)
    assert np.abs(got - fp32_descriptors).max() <= EXPORT_ATOL
    assert np.abs(single - fp32_descriptors[3:4]).max() <= EXPORT_ATOL


def test_bad_arguments(tmp_path: Path, reference_weights: Path) -> None:
    with pytest.raises(InvalidArgumentError, match="format"):
        export_model(reference_weights, "tflite", tmp_path / "x")
    with pytest.raises(InvalidArgumentError, match="batch"):
        export_model(reference_weights, "onnx", tmp_path / "x", batch=0)
    assert not list(tmp_path.iterdir())
