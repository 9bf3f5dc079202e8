"""Weights files: every layout users have, strict fit with readable errors, safe loading."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cvtstream.errors import CheckpointError, ConfigError, ModelError
from cvtstream.models.checkpoints import (
    load_weights,
    preset_for,
    read_checkpoint,
    save_checkpoint,
)
from cvtstream.models.cvtnet import CVTNet, prepare_for_inference
from tests.conftest import trained_like
from tests.faults import EXAMPLES, Mutation, mutate, mutations, one_example


@pytest.fixture(scope="module")
def reference_state(reference_weights: Path) -> dict[str, torch.Tensor]:
    state: dict[str, torch.Tensor] = torch.load(
        reference_weights, map_location="cpu", weights_only=True
    )["state_dict"]
    return state


def _same_weights(model: CVTNet, state: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(model.state_dict()[k], v) for k, v in state.items())


def test_reference_file_without_optimizer_loads(
    reference_weights: Path, reference_state: dict[str, torch.Tensor]
) -> None:
    ckpt = read_checkpoint(reference_weights)
    assert ckpt.epoch == 0 and ckpt.bev_head == "released" and ckpt.input_height == 32
    assert ckpt.released_format and len(ckpt.sha256) == 64
    assert _same_weights(load_weights(CVTNet(), ckpt), reference_state)


@pytest.mark.parametrize("layout", ["released", "bare", "dataparallel"])
def test_other_layouts_load(
    layout: str, tmp_path: Path, reference_state: dict[str, torch.Tensor]
) -> None:
    if layout == "released":  # what the authors' train script writes
        optimizer = torch.optim.Adam(torch.nn.Linear(2, 2).parameters())
        payload: object = {
            "epoch": 7,
            "state_dict": reference_state,
            "optimizer": optimizer.state_dict(),
        }
    elif layout == "bare":
        payload = reference_state
    else:
        payload = {"state_dict": {f"module.{k}": v for k, v in reference_state.items()}}
    path = tmp_path / "w.pth.tar"
    torch.save(payload, path)
    ckpt = read_checkpoint(path)
    assert _same_weights(load_weights(CVTNet(), ckpt), reference_state)
    assert ckpt.epoch == (7 if layout == "released" else None)


def test_wrong_keys_and_shapes_are_named(
    tmp_path: Path, reference_state: dict[str, torch.Tensor]
) -> None:
    state = dict(reference_state)
    for key in list(state)[:7]:
        del state[key]
    state["extra.weight"] = torch.zeros(3)
    state["attn1.out.bias"] = torch.zeros(7)
    path = tmp_path / "wrong.pth.tar"
    torch.save({"epoch": 0, "state_dict": state}, path)
    with pytest.raises(CheckpointError) as info:
        load_weights(CVTNet(), read_checkpoint(path))
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert "7 missing keys: featureExtracter_RI.conv1.weight" in message
    assert "(+2 more)" in message
    assert "1 unexpected keys: extra.weight" in message
    assert "1 shape mismatches: attn1.out.bias (file [7], model [256])" in message


def test_truncated_file_is_a_checkpoint_error(tmp_path: Path, reference_weights: Path) -> None:
    path = tmp_path / "cut.pth.tar"
    path.write_bytes(reference_weights.read_bytes()[:1_000_000])
    with pytest.raises(CheckpointError, match="truncated"):
        read_checkpoint(path)


@pytest.mark.parametrize("content", [b"", b"hello, not a checkpoint\n", b"\x80\x04K\x01."])
def test_non_checkpoints_are_refused(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.pth.tar"
    path.write_bytes(content)
    with pytest.raises(CheckpointError) as info:
        read_checkpoint(path)
    assert str(info.value).startswith(str(path))


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such file"):
        read_checkpoint(tmp_path / "absent.pth.tar")
    with pytest.raises(CheckpointError, match="directory"):
        read_checkpoint(tmp_path)


class _Payload:
    """Unpickling this runs code (os.system here would be the attack)."""

    def __reduce__(self) -> tuple[object, tuple[()]]:
        return (os.getcwd, ())  # harmless, but still code the loader must not run


def test_pickled_code_is_never_run(tmp_path: Path) -> None:
    path = tmp_path / "evil.pth.tar"
    torch.save({"state_dict": {}, "extra": _Payload()}, path)
    with pytest.raises(CheckpointError, match="weights_only=True"):
        read_checkpoint(path)
    path.write_bytes(pickle.dumps({"state_dict": _Payload()}))
    with pytest.raises(CheckpointError):
        read_checkpoint(path)


def test_save_round_trip_records_the_bev_head(
    tmp_path: Path, reference_state: dict[str, torch.Tensor]
) -> None:
    model = CVTNet(bev_head="corrected")
    model.load_state_dict(reference_state)
    path = save_checkpoint(model, tmp_path / "sub" / "mine.pth.tar", epoch=3)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert set(raw) == {"epoch", "state_dict", "optimizer", "cvtstream"}
    assert raw["cvtstream"]["bev_head"] == "corrected" and raw["cvtstream"]["input_height"] == 32
    assert list(raw["state_dict"]) == list(reference_state)
    ckpt = read_checkpoint(path)
    assert ckpt.bev_head == "corrected" and ckpt.epoch == 3 and not ckpt.released_format
    assert _same_weights(load_weights(CVTNet(bev_head="corrected"), ckpt), reference_state)
    assert not list(path.parent.glob(".*.tmp"))  # the atomic writer left nothing behind


def test_bf16_prepared_model_is_not_saved(tmp_path: Path) -> None:
    model = prepare_for_inference(CVTNet(), torch.bfloat16)
    with pytest.raises(ModelError, match="fp32"):
        save_checkpoint(model, tmp_path / "x.pth.tar")
    assert not (tmp_path / "x.pth.tar").exists()


def test_64_row_checkpoint_is_recognised(tmp_path: Path) -> None:
    path = save_checkpoint(CVTNet(input_height=64), tmp_path / "kitti.pth.tar")
    ckpt = read_checkpoint(path)
    assert ckpt.input_height == 64
    with pytest.raises(CheckpointError, match=r"unexpected keys: featureExtracter_RI\.conv0"):
        # a 32-row model does not take 64-row weights (conv0 is extra, conv1 differs)
        load_weights(CVTNet(), ckpt)


@pytest.fixture(scope="module")
def saved_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    torch.manual_seed(0)
    path = save_checkpoint(CVTNet(), tmp_path_factory.mktemp("ckpt") / "c.pth.tar", epoch=3)
    return path.read_bytes()


@settings(
    max_examples=max(20, EXAMPLES // 10),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(region=st.sampled_from(["zip header", "zip directory", "anywhere"]), changes=mutations)
def test_mutated_checkpoints_load_or_say_what_is_wrong(
    saved_checkpoint: bytes, bounded: None, tmp_path: Path, region: str, changes: list[Mutation]
) -> None:
    """A damaged file from elsewhere loads (its tensors may differ) or is a CheckpointError
    naming the file; nothing else escapes, nothing hangs, nothing huge is allocated."""
    data = saved_checkpoint
    if region == "zip header":
        data = mutate(data[:4096], changes) + data[4096:]
    elif region == "zip directory":
        data = data[:-8192] + mutate(data[-8192:], changes)
    else:
        data = mutate(data, changes)
    path = tmp_path / "mutated.pth.tar"
    path.write_bytes(data)
    with one_example("checkpoint"):
        try:
            load_weights(CVTNet(), read_checkpoint(path))
        except CheckpointError as exc:
            assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc).strip()


def test_a_recorded_projection_decides_the_preset_and_a_contradicting_one_is_refused(
    tmp_path: Path, reference_weights: Path
) -> None:
    path = trained_like(tmp_path / "m.pth.tar")
    recorded = read_checkpoint(path).projection
    assert recorded is not None and recorded["preset"] == "vlp16"
    assert read_checkpoint(reference_weights).projection is None  # the released layout
    assert preset_for(path, None) == preset_for(path, "auto") == preset_for(path, "vlp16")
    assert preset_for(path, None) == "vlp16"
    assert preset_for(reference_weights, None) is None  # the caller's default: official-nclt
    assert preset_for(reference_weights, "hdl64e") == "hdl64e"
    with pytest.raises(ConfigError, match=r"trained with preset 'vlp16', not the 'hdl64e' asked "
                       r"for, .* or pass --force-preset") as err:  # fmt: skip
        preset_for(path, "hdl64e")
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)
    assert preset_for(path, "hdl64e", force=True) == "hdl64e"
    older = trained_like(tmp_path / "older.pth.tar", max_range=50.0)
    with pytest.raises(ConfigError, match=r"preset 'vlp16' has changed since .* \(max_range "):
        preset_for(older, None)
    assert preset_for(older, None, force=True) == "vlp16"
