"""CVTNet against the released model: same state_dict, same descriptors, the same invariances,
and bf16 close enough that retrieval does not notice."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cvtstream import hardware
from cvtstream.models.cvtnet import CVTNet, prepare_for_inference
from cvtstream.models.embedder import build_network
from tests.tolerances import cvtnet_atol, network_terms, reordered_sum_atol

#: Rounding alone separates two fp32 runs of the network (measured 4.9e-7 against the
#: fixtures on one machine); the bound comes from the dtype and the network's sums.
ATOL = cvtnet_atol(np.float32)
#: A norm of 256 values, computed twice (by the network, then here).
NORM_ATOL = reordered_sum_atol(np.float32, 2 * 256)


def test_state_dict_is_the_released_one(manifest: dict[str, list[int]]) -> None:
    state = CVTNet().state_dict()
    assert list(state) == list(manifest)  # same 136 keys, same order
    assert {k: list(v.shape) for k, v in state.items()} == manifest
    assert len(state) == 136
    assert sum(v.numel() for k, v in state.items() if "num_batches" not in k) == 21_377_024 + 1536


def test_parameter_count_matches_the_paper_code() -> None:
    assert sum(p.numel() for p in CVTNet().parameters()) == 21_377_024


def test_64_row_variant_adds_conv0() -> None:
    state = CVTNet(input_height=64).state_dict()
    assert list(state["featureExtracter_RI.conv0.weight"].shape) == [8, 5, 2, 1]
    assert list(state["featureExtracter_RI.conv1.weight"].shape) == [16, 8, 2, 1]
    assert len(state) == 138
    with torch.inference_mode():
        out = prepare_for_inference(CVTNet(input_height=64))(torch.rand(1, 10, 64, 900))
    assert out.shape == (1, 768)


def test_fp32_matches_the_released_descriptors(
    fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    diff = np.abs(fp32_descriptors - reference_io["descriptors"]).max()
    assert diff <= ATOL, f"max abs diff {diff:.3g}"


def test_yaw_turned_scan_gives_the_same_descriptor(
    fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    names = list(reference_io["names"])
    a, b = names.index("kitti00_000052"), names.index("kitti00_000052_yaw90")
    assert np.abs(fp32_descriptors[a] - fp32_descriptors[b]).max() <= ATOL


def test_each_block_has_unit_norm(fp32_descriptors: np.ndarray) -> None:
    blocks = fp32_descriptors.reshape(5, 3, 256)
    np.testing.assert_allclose(np.linalg.norm(blocks, axis=2), 1.0, atol=NORM_ATOL)
    assert fp32_descriptors.dtype == np.float32 and fp32_descriptors.shape == (5, 768)


def test_batch_and_single_scan_agree(
    fp32_model: Any, fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    single = np.concatenate([fp32_model.embed(reference_io["inputs"][i : i + 1]) for i in (0, 3)])
    assert np.abs(single - fp32_descriptors[[0, 3]]).max() <= ATOL


def test_plain_ops_match_fused_ops(
    reference_weights: Path, fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    """The exportable path (no oneDNN-private ops) computes the same numbers."""
    net, _ = build_network(reference_weights)
    prepare_for_inference(net, torch.float32, fused=False)
    with torch.inference_mode():
        plain = net(torch.from_numpy(reference_io["inputs"])).numpy()
    assert np.abs(plain - fp32_descriptors).max() <= ATOL


def test_untouched_module_in_eval_mode_matches_too(
    reference_weights: Path, reference_io: dict[str, Any]
) -> None:
    """No prepare step at all: a freshly loaded module, as a trainer would hold it."""
    net, _ = build_network(reference_weights)
    net.eval()
    with torch.no_grad():
        out = net(torch.from_numpy(reference_io["inputs"][:2])).numpy()
    assert np.abs(out - reference_io["descriptors"][:2]).max() <= ATOL


def _top1(desc: np.ndarray, names: np.ndarray) -> list[str]:
    """The place of each scan's nearest other scan (argmin of squared L2, itself excluded).
    Frame 52 and its 90-degree copy are one place with equal descriptors (to 1e-7): which of
    the two wins that tie is no change of match."""
    places = [str(n).removesuffix("_yaw90") for n in names]
    dist = ((desc[:, None, :] - desc[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(dist, np.inf)
    return [places[i] for i in dist.argmin(axis=1)]


@pytest.mark.skipif(not hardware.detect().native_bf16, reason="this CPU has no native bf16")
def test_bf16_keeps_cosine_and_top1(
    reference_weights: Path, fp32_descriptors: np.ndarray, reference_io: dict[str, Any]
) -> None:
    from cvtstream.models import load_model

    bf16 = load_model(reference_weights, precision="bf16")
    assert bf16.precision == "bf16"
    got = bf16.embed(reference_io["inputs"])
    cos = (got * fp32_descriptors).sum(1) / (
        np.linalg.norm(got, axis=1) * np.linalg.norm(fp32_descriptors, axis=1)
    )
    assert cos.min() >= 0.9999, f"cosine {cos.min():.6f}"  # measured here: 0.99994
    names = reference_io["names"]
    assert _top1(got, names) == _top1(fp32_descriptors, names)
    assert _top1(fp32_descriptors, names) == _top1(reference_io["descriptors"], names)
    np.testing.assert_allclose(np.linalg.norm(got.reshape(5, 3, 256), axis=2), 1.0, atol=NORM_ATOL)


def test_released_bev_head_uses_net_vlad_ri(
    reference_weights: Path, reference_io: dict[str, Any]
) -> None:
    """The release's quirk: BEV pooled by net_vlad_ri; 'corrected' uses net_vlad_bev."""
    x = torch.from_numpy(reference_io["inputs"][:1])
    with pytest.warns(UserWarning, match="bev_head"):
        corrected, _ = build_network(reference_weights, bev_head="corrected")
    released, _ = build_network(reference_weights)
    prepare_for_inference(corrected)
    prepare_for_inference(released)
    with torch.inference_mode():
        a, b = released(x), corrected(x)
    assert torch.allclose(a[:, :512], b[:, :512], atol=ATOL)  # RIV and fused blocks
    assert not torch.allclose(a[:, 512:], b[:, 512:], atol=1e-3)  # BEV block differs
    # corrected = net_vlad_bev applied where the release applies net_vlad_ri
    swapped = CVTNet(bev_head="released")
    swapped.load_state_dict(corrected.state_dict())
    swapped.net_vlad_ri.load_state_dict(corrected.net_vlad_bev.state_dict())
    prepare_for_inference(swapped)
    with torch.inference_mode():
        assert torch.allclose(swapped(x)[:, 512:], b[:, 512:], atol=ATOL)


def test_the_last_two_rows_never_reach_the_output(reference_io: dict[str, Any]) -> None:
    """conv7 keeps row 0 of conv6's two, so input rows 30 and 31 feed nothing: the released
    conv stack gives the same columns on 30 rows as on 32, which is why ours crops them."""
    torch.manual_seed(0)
    fe = CVTNet().featureExtracter_RI.eval()
    assert fe.rows_used() == 30
    x = torch.from_numpy(reference_io["inputs"][:1, :5])

    def stack(h: torch.Tensor) -> torch.Tensor:
        for conv in fe._convs():
            h = torch.relu(conv(h))
        return h

    changed = x.clone()
    changed[:, :, 30:] = 55.0
    with torch.no_grad():
        full, cropped = stack(x), stack(x[:, :, :30])
        assert torch.equal(stack(changed), full)
    assert full.shape == cropped.shape == (1, 128, 1, 900)
    # Other GEMM blocking on 30 rows: rounding of the stack's sums, at the size of its outputs.
    bound = reordered_sum_atol(np.float32, network_terms(fe, 0), scale=float(full.abs().max()))
    torch.testing.assert_close(cropped, full, rtol=0, atol=bound)


@pytest.mark.parametrize("head", ["released", "corrected"])
def test_the_network_trains_and_only_the_corrected_head_uses_net_vlad_bev(head: str) -> None:
    torch.manual_seed(0)
    net = CVTNet(bev_head=head)
    net.train()
    out = net(torch.rand(2, 10, 32, 900) * 30)
    out.sum().backward()
    bev_grad = net.net_vlad_bev.cluster_weights.grad
    assert net.net_vlad_ri.cluster_weights.grad is not None
    assert float(net.net_vlad_ri.cluster_weights.grad.abs().sum()) > 0
    if head == "released":
        assert bev_grad is None  # as released: net_vlad_bev never reaches the output
    else:
        assert bev_grad is not None and float(bev_grad.abs().sum()) > 0
