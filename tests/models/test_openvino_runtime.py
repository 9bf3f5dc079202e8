"""The OpenVINO backend against the torch model: parity, its cache, the choice and its errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream import hardware
from cvtstream.errors import ModelError
from cvtstream.models import load_model
from cvtstream.models import openvino_runtime as ovr
from cvtstream.models.embedder import resolve_backend
from tests.conftest import shared_path
from tests.tolerances import cvtnet_atol

pytest.importorskip("openvino")
NATIVE_BF16 = hardware.detect().native_bf16
COSINE_BOUND = 0.9999


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out: np.ndarray = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return out


@pytest.fixture(scope="module")
def kitti_images() -> dict[str, np.ndarray]:
    """The real KITTI scans (00: 10 first-pass scans and the revisit of frame 52; 08: the
    reverse revisit pair), projected as the reference weights expect."""
    from cvtstream.projection import preset, project_batch
    from cvtstream.sources.scans import read_scans

    real = shared_path("data", "real")
    config = preset("official-nclt")
    names = ["kitti00_sessionA_first_pass", "kitti00_sessionB_revisit", "kitti08_sessionA",
             "kitti08_sessionB_reverse_revisit"]  # fmt: skip
    out = {}
    for name in names:
        clouds = [scan.points for scan in read_scans(real / f"{name}.mcap")]
        out[name] = project_batch(clouds, config)
    return out


@pytest.fixture(scope="module")
def torch_fp32(reference_weights: Path) -> Any:
    return load_model(reference_weights, precision="fp32", backend="torch")


def test_f32_equals_torch_fp32(
    reference_weights: Path,
    reference_io: dict[str, Any],
    torch_fp32: Any,
    kitti_images: dict[str, np.ndarray],
) -> None:
    model = load_model(reference_weights, precision="fp32", backend="openvino")
    assert model.backend == "openvino" and model.precision == "fp32"
    for images in [reference_io["inputs"], *kitti_images.values()]:
        np.testing.assert_allclose(
            model.embed(images), torch_fp32.embed(images), atol=cvtnet_atol(np.float32)
        )


@pytest.mark.skipif(not NATIVE_BF16, reason="this CPU has neither AMX nor AVX512-BF16")
def test_bf16_within_the_bound_and_the_same_top1_on_real_revisits(
    reference_weights: Path,
    reference_io: dict[str, Any],
    torch_fp32: Any,
    kitti_images: dict[str, np.ndarray],
) -> None:
    model = load_model(reference_weights, precision="bf16", backend="openvino")
    got = {name: model.embed(images) for name, images in kitti_images.items()}
    want = {name: torch_fp32.embed(images) for name, images in kitti_images.items()}
    reference = reference_io["inputs"]
    assert _cosine(model.embed(reference), torch_fp32.embed(reference)).min() >= COSINE_BOUND
    for name in got:
        assert _cosine(got[name], want[name]).min() >= COSINE_BOUND, name
    for db, query in [("kitti00_sessionA_first_pass", "kitti00_sessionB_revisit"),
                      ("kitti08_sessionA", "kitti08_sessionB_reverse_revisit")]:  # fmt: skip
        ours = np.linalg.norm(got[db] - got[query][:1], axis=1)
        theirs = np.linalg.norm(want[db] - want[query][:1], axis=1)
        assert ours.argmin() == theirs.argmin(), (db, query)
    assert (
        np.linalg.norm(
            want["kitti00_sessionA_first_pass"] - want["kitti00_sessionB_revisit"], axis=1
        ).argmin()
        == 3
    )  # fmt: skip  (frame 52, as the index finds)


def test_a_second_load_reads_the_cache_and_metadata_names_the_backend(
    reference_weights: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv(ovr.CACHE_ENV, str(tmp_path))
    first = load_model(reference_weights, precision="fp32", backend="openvino")
    folders = list((tmp_path / "openvino").glob("cvtnet-*"))
    assert len(folders) == 1 and {p.name for p in folders[0].iterdir()} == {
        "columns.xml", "columns.bin", "head.xml", "head.bin"}  # fmt: skip
    assert list((tmp_path / "openvino" / "compiled" / "f32").glob("*.blob"))

    def no_conversion(*_: Any) -> None:
        raise AssertionError("converted again")

    monkeypatch.setattr(ovr, "_convert", no_conversion)
    second = load_model(reference_weights, precision="fp32", backend="openvino")
    meta = second.metadata
    assert meta["backend"] == "openvino" and meta["backend_version"] == ovr.openvino_version()
    x = np.zeros((1, *second.input_shape), dtype=np.float32)
    np.testing.assert_array_equal(first.embed(x), second.embed(x))


def test_auto_takes_openvino_only_where_bf16_is_native(monkeypatch: pytest.MonkeyPatch) -> None:
    feats = hardware.detect()
    without = hardware.CpuFeatures(**{**feats.__dict__, "avx512_bf16": False, "amx_bf16": False})
    assert resolve_backend("auto", without) == "torch"
    with_bf16 = hardware.CpuFeatures(**{**feats.__dict__, "avx512_bf16": True})
    assert resolve_backend("auto", with_bf16) == "openvino"
    assert resolve_backend("torch", with_bf16) == "torch"
    monkeypatch.setattr(ovr, "openvino_version", lambda: None)
    assert resolve_backend("auto", with_bf16) == "torch"


def test_errors_name_the_fix(
    reference_weights: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    with pytest.raises(Exception, match="backend must be one of"):
        load_model(reference_weights, backend="tensorrt")
    monkeypatch.setenv(ovr.CACHE_ENV, str(tmp_path))

    def broken(*_: Any) -> Any:
        raise RuntimeError("Exception from src/inference/src/cpp/core.cpp:112:\nno CPU plugin")

    monkeypatch.setattr(ovr, "_compiled", broken)
    with pytest.raises(ModelError, match=r"^OpenVINO could not compile CVTNet \(Exception from "
                                         r"src/inference/src/cpp/core.cpp:112:\); use backend "
                                         r"'torch'$"):  # fmt: skip
        load_model(reference_weights, precision="fp32", backend="openvino")
    monkeypatch.setattr(ovr, "openvino_version", lambda: None)
    with pytest.raises(ModelError, match="needs the openvino package: pip install openvino"):
        load_model(reference_weights, backend="openvino")


def test_an_unwritable_cache_is_an_output_error_naming_the_setting(
    reference_weights: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from cvtstream.errors import OutputError

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(ovr.CACHE_ENV, str(blocker / "cache"))
    with pytest.raises(OutputError, match=r"cannot write: .*; set CVTSTREAM_CACHE to a writable"):
        load_model(reference_weights, precision="fp32", backend="openvino")
