"""Model benchmark: CVTNet ms per scan, the released forward against cvtstream's, one process.

Everything runs in one process on the same machine with the same torch thread count
(``--threads``, default 2), on the deterministic reference weights (rebuilt once into
``--out`` with the authors' manifest) and the five reference scans of
``shared/reference/cvtnet_reference_io.npz`` (tiled to the batch size).

* ``released``: :class:`ReleasedCVTNet` below, a faithful re-implementation of the authors'
  ``modules/cvtnet.py`` / ``modules/netvlad.py`` forward: NCHW convolutions, the manual
  ``matmul -> softmax -> matmul`` attention, ``nn.TransformerEncoderLayer`` as they configure it,
  ``Norm`` with ``x.std``, NetVLAD's transposes and copies, BEV through ``net_vlad_ri``. It
  loads the same state_dict and is checked against the released descriptors before timing.
* ``released + autocast``: the same under ``torch.autocast("cpu", torch.bfloat16)``: the naive
  way to bf16 (weights re-cast on every call).
* ``cvtstream fp32 / bf16 / auto``: :func:`cvtstream.models.load_model` on torch.
* ``cvtstream openvino f32 / bf16``: the same network on OpenVINO (``backend="openvino"``:
  the column convolutions in f32, the rest in the given precision), and as an ablation every
  layer in bf16 (why the columns stay f32); ``cvtstream auto`` is the default backend.
* ablations (bf16 machines): cvtstream's fp32 weights under autocast instead of pre-cast bf16
  weights; every layer in bf16 (the column convolutions too); plain ops instead of oneDNN's
  fused linear/conv + ReLU; ``--compile`` adds ``torch.compile`` (inductor, freezing).

Timing: every variant is warmed up, then the variants run interleaved (A B C ... A B C ...)
for ``--rounds`` rounds; one forward per round and variant; the table gives the median
(min-max) ms per scan and the speed-up against the released forward at batch 1. The machine
is shared and noisy: compare medians measured in the same run only.

Run ``.venv/bin/python benchmarks/bench_model.py``; results go to ``--out`` (default
``benchmarks/out``): ``model_results.md`` (the table) and ``model_results.json`` (every time).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cvtstream import hardware
from cvtstream.models import load_model
from cvtstream.models.cvtnet import prepare_for_inference
from cvtstream.models.embedder import CVTNetModel, build_network
from cvtstream.models.openvino_runtime import openvino_version

REPO = Path(__file__).resolve().parent.parent

SHARED = REPO.parent / "shared" / "reference"


# --------------------------------------------------------------------------- released forward
class _ReleasedNorm(nn.Module):
    def __init__(self, d_model: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(d_model))
        self.bias = nn.Parameter(torch.zeros(d_model))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        mean = x.mean(dim=-1, keepdim=True)
        return self.alpha * (x - mean) / (x.std(dim=-1, keepdim=True) + self.eps) + self.bias


class _ReleasedMHA(nn.Module):
    def __init__(self, heads: int, d_model: int) -> None:
        super().__init__()
        self.d_model, self.d_k, self.h = d_model, d_model // heads, heads
        self.q_linear = nn.Linear(d_model, d_model)
        self.v_linear = nn.Linear(d_model, d_model)
        self.k_linear = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        bs = q.size(0)
        k = self.k_linear(k).view(bs, -1, self.h, self.d_k).transpose(1, 2)
        q = self.q_linear(q).view(bs, -1, self.h, self.d_k).transpose(1, 2)
        v = self.v_linear(v).view(bs, -1, self.h, self.d_k).transpose(1, 2)
        scores = torch.matmul(q, k.transpose(-2, -1)) / math.sqrt(self.d_k)
        scores = F.softmax(scores, dim=-1)
        out = torch.matmul(scores, v).transpose(1, 2).contiguous().view(bs, -1, self.d_model)
        result: Tensor = self.out(out)
        return result


class _ReleasedFF(nn.Module):
    def __init__(self, d_model: int, d_ff: int = 1024) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(d_model, d_ff)
        self.linear_2 = nn.Linear(d_ff, d_model)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.linear_2(F.relu(self.linear_1(x)))
        return out


class _ReleasedGating(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.gating_biases = nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: Tensor) -> Tensor:
        gates = torch.matmul(x, self.gating_weights) + self.gating_biases
        return x * torch.sigmoid(gates)


class _ReleasedNetVLAD(nn.Module):
    def __init__(self, feature_size: int, max_samples: int, cluster_size: int = 64) -> None:
        super().__init__()
        self.feature_size, self.max_samples, self.cluster_size = (
            feature_size,
            max_samples,
            cluster_size,
        )
        s = 1 / math.sqrt(feature_size)
        self.cluster_weights = nn.Parameter(torch.randn(feature_size, cluster_size) * s)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_size, cluster_size) * s)
        self.hidden1_weights = nn.Parameter(torch.randn(cluster_size * feature_size, 256) * s)
        self.cluster_biases = nn.Parameter(torch.randn(cluster_size) * s)
        self.bn2 = nn.BatchNorm1d(256)
        self.context_gating = _ReleasedGating(256)

    def forward(self, x: Tensor) -> Tensor:
        x = x.transpose(1, 3).contiguous().view((-1, self.max_samples, self.feature_size))
        activation = torch.matmul(x, self.cluster_weights) + self.cluster_biases
        activation = F.softmax(activation, dim=-1)
        a = activation.sum(-2, keepdim=True) * self.cluster_weights2
        vlad = torch.matmul(torch.transpose(activation, 2, 1), x)
        vlad = torch.transpose(vlad, 2, 1) - a
        vlad = F.normalize(vlad, dim=1, p=2)
        vlad = vlad.reshape((-1, self.cluster_size * self.feature_size))
        vlad = F.normalize(vlad, dim=1, p=2)
        gated: Tensor = self.context_gating(torch.matmul(vlad, self.hidden1_weights))
        return gated


class _ReleasedBranch(nn.Module):
    def __init__(self, channels: int = 5) -> None:
        super().__init__()

        def conv(cin: int, cout: int, k: int, s: int = 1) -> nn.Conv2d:
            return nn.Conv2d(cin, cout, kernel_size=(k, 1), stride=(s, 1), bias=False)

        self.conv1 = conv(channels, 16, 2, 2)
        self.conv1_add = conv(16, 16, 5)
        self.conv2 = conv(16, 32, 3)
        self.conv3 = conv(32, 64, 3)
        self.conv4 = conv(64, 64, 3)
        self.conv5 = conv(64, 128, 3)
        self.conv6 = conv(128, 128, 3)
        self.conv7 = conv(128, 128, 1, 2)
        layer = nn.TransformerEncoderLayer(
            d_model=128, nhead=4, dim_feedforward=1024, activation="relu", dropout=0.0
        )
        self.transformer_encoder = nn.TransformerEncoder(layer, num_layers=1)
        self.convLast1 = nn.Conv2d(128, 128, kernel_size=(1, 1), bias=False)
        self.convLast2 = nn.Conv2d(256, 256, kernel_size=(1, 1), bias=False)

    def forward(self, x: Tensor) -> Tensor:
        for conv in (
            self.conv1,
            self.conv1_add,
            self.conv2,
            self.conv3,
            self.conv4,
            self.conv5,
            self.conv6,
            self.conv7,
        ):
            x = F.relu(conv(x))
        out_1 = F.relu(self.convLast1(x.permute(0, 1, 3, 2)))
        seq = out_1.squeeze(3).permute(2, 0, 1)
        enc = self.transformer_encoder(seq).permute(1, 2, 0).unsqueeze(3)
        return F.relu(self.convLast2(torch.cat((out_1, enc), dim=1)))


class ReleasedCVTNet(nn.Module):
    """The authors' forward, structure for structure (same state_dict keys, order, shapes)."""

    def __init__(self) -> None:
        super().__init__()
        self.featureExtracter_RI = _ReleasedBranch()
        self.featureExtracter_BEV = _ReleasedBranch()
        self.convLast2 = nn.Conv2d(256, 256, kernel_size=(1, 1), bias=False)
        self.net_vlad = _ReleasedNetVLAD(512, 1800)
        self.net_vlad_ri = _ReleasedNetVLAD(256, 900)
        self.net_vlad_bev = _ReleasedNetVLAD(256, 900)
        self.norm_1 = _ReleasedNorm(256)
        self.norm_2 = _ReleasedNorm(256)
        self.norm_3 = _ReleasedNorm(256)
        self.norm_2_ext = _ReleasedNorm(256)
        self.norm_3_ext = _ReleasedNorm(256)
        self.attn1 = _ReleasedMHA(4, 256)
        self.attn2 = _ReleasedMHA(4, 256)
        self.ff1 = _ReleasedFF(256)
        self.ff2 = _ReleasedFF(256)
        self.attn1_ext = _ReleasedMHA(4, 256)
        self.attn2_ext = _ReleasedMHA(4, 256)
        self.ff1_ext = _ReleasedFF(256)
        self.ff2_ext = _ReleasedFF(256)

    def forward(self, x: Tensor) -> Tensor:
        ri = self.featureExtracter_RI(x[:, 0:5]).squeeze(-1).permute(0, 2, 1)
        bev = self.featureExtracter_BEV(x[:, 5:10]).squeeze(-1).permute(0, 2, 1)
        ri = self.norm_1(F.normalize(ri, dim=-1))
        bev = self.norm_1(F.normalize(bev, dim=-1))
        f1 = self.norm_2(bev + self.attn1(bev, ri, ri))
        f1 = f1 + self.ff1(f1)
        f2 = self.norm_3(ri + self.attn2(ri, bev, bev))
        f2 = f2 + self.ff2(f2)
        f1e = self.norm_2_ext(f1 + self.attn1_ext(f1, ri, ri))
        f1e = f1e + self.ff1_ext(f1e)
        f2e = self.norm_3_ext(f2 + self.attn2_ext(f2, bev, bev))
        f2e = f2e + self.ff2_ext(f2e)
        fuse = torch.cat((torch.cat((f1e, f2e), dim=-2), torch.cat((bev, ri), dim=-2)), dim=-1)
        com = F.normalize(fuse.permute(0, 2, 1).unsqueeze(3), dim=1)
        com = F.normalize(self.net_vlad(com), dim=1)
        g_ri = F.normalize(self.net_vlad_ri(ri.permute(0, 2, 1).unsqueeze(-1)), dim=1)
        g_bev = F.normalize(self.net_vlad_ri(bev.permute(0, 2, 1).unsqueeze(-1)), dim=1)
        return torch.cat((torch.cat((g_ri, com), dim=1), g_bev), dim=1)


# --------------------------------------------------------------------------- variants
@dataclass
class Variant:
    name: str
    precision: str
    batch: int
    run: Callable[[np.ndarray], np.ndarray]
    cosine: float | None = None  # min cosine to cvtstream fp32 on the reference inputs
    top1_same: bool | None = None
    times_ms: list[float] = field(default_factory=list)


def _torch_runner(
    module: nn.Module, *, autocast: bool = False, grad_mode: str = "no_grad"
) -> Callable[[np.ndarray], np.ndarray]:
    def run(images: np.ndarray) -> np.ndarray:
        ctx = torch.inference_mode() if grad_mode == "inference" else torch.no_grad()
        with ctx, torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out: np.ndarray = module(torch.from_numpy(images)).float().numpy()
        return out

    return run


def _top1(desc: np.ndarray, places: list[str]) -> list[str]:
    """The place each scan's nearest other scan shows. Frame 52 and its 90-degree copy are one
    place with equal descriptors (to 1e-7), so which of the two wins a tie is not a change."""
    dist = ((desc[:, None, :] - desc[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(dist, np.inf)
    return [places[i] for i in dist.argmin(axis=1)]


def _cosine_min(a: np.ndarray, b: np.ndarray) -> float:
    cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(cos.min())


def reference_weights(out: Path) -> Path:
    path = out / "reference_weights.pth.tar"
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [
                sys.executable,
                str(SHARED / "make_reference_weights.py"),
                str(SHARED / "cvtnet_state_dict_shapes.json"),
                str(path),
            ],
            check=True,
        )
    return path


def machine_info(threads: int) -> dict[str, Any]:
    feats = hardware.detect()
    return {
        "cpu_model": feats.model_name,
        "amx": feats.amx,
        "avx512_bf16": feats.avx512_bf16,
        "cores": os.cpu_count(),
        "threads": threads,
        "torch": torch.__version__,
        "openvino": openvino_version(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
    }


def _openvino_all_bf16(model: CVTNetModel) -> Callable[[np.ndarray], np.ndarray]:
    """``model``'s OpenVINO graph with the column convolutions compiled in bf16 as well."""
    import openvino as ov

    folder = model._runtime.folder
    config = {"INFERENCE_PRECISION_HINT": "bf16", "PERFORMANCE_HINT": "LATENCY",
              "INFERENCE_NUM_THREADS": torch.get_num_threads()}  # fmt: skip
    core = ov.Core()
    columns = core.compile_model(str(folder / "columns.xml"), "CPU", config)
    head = core.compile_model(str(folder / "head.xml"), "CPU", config)

    def run(images: np.ndarray) -> np.ndarray:
        out = []
        for start in range(0, len(images), 16):
            cols = columns(np.ascontiguousarray(images[start : start + 16], dtype=np.float32))
            out.append(np.array(head([cols[0], cols[1]])[0]))
        return np.concatenate(out)

    return run


def build_variants(
    weights: Path, inputs: np.ndarray, places: list[str], batches: list[int], compile_too: bool
) -> tuple[list[Variant], dict[str, Any]]:
    state = torch.load(weights, map_location="cpu", weights_only=True)["state_dict"]
    with warnings.catch_warnings():  # the release's TransformerEncoder warns about nested tensors
        warnings.simplefilter("ignore")
        released = ReleasedCVTNet().eval()
    released.load_state_dict(state, strict=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours: dict[str, CVTNetModel] = {
            "fp32": load_model(weights, precision="fp32", backend="torch")
        }
        if hardware.detect().native_bf16:
            ours["bf16"] = load_model(weights, precision="bf16", backend="torch")
        auto = load_model(weights, precision="auto", threads=torch.get_num_threads())
        openvino: dict[str, CVTNetModel] = {}
        if openvino_version() is not None:
            for prec in ("fp32", "bf16") if hardware.detect().native_bf16 else ("fp32",):
                openvino[prec] = load_model(weights, precision=prec, backend="openvino",
                                            threads=torch.get_num_threads())  # fmt: skip

    run_released = _torch_runner(released)
    fp32 = ours["fp32"].embed(inputs)
    checks: dict[str, Any] = {}
    variants = [Variant("released", "fp32", b, run_released) for b in (1, max(batches))]
    if hardware.detect().native_bf16:
        variants.append(
            Variant("released + autocast", "bf16", 1, _torch_runner(released, autocast=True))
        )
    for prec, model in ours.items():
        for b in batches:
            variants.append(Variant("cvtstream", prec, b, model.embed))
    for prec, model in openvino.items():
        for b in batches:
            variants.append(Variant("cvtstream openvino", prec, b, model.embed))
    if "bf16" in openvino:
        every_bf16 = _openvino_all_bf16(openvino["bf16"])
        for b in (1, max(batches)):
            variants.append(Variant("ablation: openvino, columns in bf16 too", "bf16", b,
                                    every_bf16))  # fmt: skip
    for b in (1, max(batches)):
        label = f"cvtstream auto (= {auto.backend} {auto.precision})"
        variants.append(Variant(label, "auto", b, auto.embed))

    if hardware.detect().native_bf16:
        big = max(batches)
        net, _ = build_network(weights)
        prepare_for_inference(net, torch.float32)
        autocast = _torch_runner(net, autocast=True, grad_mode="inference")
        net_all, _ = build_network(weights)
        prepare_for_inference(net_all, torch.bfloat16)
        for conv in [*net_all.featureExtracter_RI._convs(), *net_all.featureExtracter_BEV._convs()]:
            conv.weight.data = conv.weight.data.bfloat16()
        every = _torch_runner(net_all, grad_mode="inference")
        net_plain, _ = build_network(weights)
        prepare_for_inference(net_plain, torch.bfloat16, fused=False)
        plain = _torch_runner(net_plain, grad_mode="inference")
        for b in (1, big):
            variants.append(Variant("ablation: fp32 weights + autocast", "bf16", b, autocast))
            variants.append(Variant("ablation: convs in bf16 too", "bf16", b, every))
            variants.append(Variant("ablation: plain ops, no oneDNN fusion", "bf16", b, plain))
        if compile_too:
            import torch._inductor.config as inductor_config

            inductor_config.freezing = True
            net_c, _ = build_network(weights)
            prepare_for_inference(net_c, torch.bfloat16, fused=False)
            compiled = torch.compile(net_c, dynamic=False)
            runner = _torch_runner(compiled, grad_mode="inference")  # type: ignore[arg-type]
            start = time.perf_counter()
            for b in sorted({1, big, len(inputs)}):
                runner(np.ascontiguousarray(np.resize(inputs, (b, *inputs.shape[1:]))))
            checks["compile_seconds"] = round(time.perf_counter() - start, 1)
            for b in (1, big):
                variants.append(Variant("ablation: torch.compile (inductor)", "bf16", b, runner))

    for v in variants:
        got = v.run(inputs)
        v.cosine = _cosine_min(got, fp32)
        v.top1_same = _top1(got, places) == _top1(fp32, places)
    checks["released_vs_reference"] = run_released(inputs)
    checks["cvtstream_fp32"] = fp32
    return variants, checks


def measure(variants: list[Variant], inputs: np.ndarray, rounds: int, warmup: int) -> None:
    tiled = {
        b: np.ascontiguousarray(np.resize(inputs, (b, *inputs.shape[1:])))
        for b in {v.batch for v in variants}
    }
    for v in variants:
        for _ in range(warmup):
            v.run(tiled[v.batch])
    for _ in range(rounds):
        for v in variants:
            start = time.perf_counter()
            v.run(tiled[v.batch])
            v.times_ms.append((time.perf_counter() - start) * 1000.0 / v.batch)


def render(variants: list[Variant], machine: dict[str, Any], checks: dict[str, Any]) -> str:
    released = {v.batch: statistics.median(v.times_ms) for v in variants if v.name == "released"}
    base_ms = released[1]
    lines = [
        f"Model benchmark, {machine['date_utc']} UTC: `{machine['cpu_model']}`, "
        f"AMX {'yes' if machine['amx'] else 'no'}, AVX512-BF16 "
        f"{'yes' if machine['avx512_bf16'] else 'no'}, {machine['cores']} cores, "
        f"torch {machine['torch']}, OpenVINO {machine['openvino'] or 'not installed'}, "
        f"{machine['threads']} threads, Python {machine['python']}.",
        "",
        f"Parity (reference weights, 5 reference scans, batch 5): released re-implementation vs "
        f"released descriptors max abs {checks['released_max_abs']:.2g}; cvtstream fp32 vs "
        f"released descriptors max abs {checks['ours_max_abs']:.2g}.",
        "",
        "| variant | precision | batch | ms/scan, median (min–max) | × released b1 "
        "| × released same batch | cosine to fp32 (min) | top-1 same |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in variants:
        med = statistics.median(v.times_ms)
        same = f"{released[v.batch] / med:.2f}" if v.batch in released else "–"
        lines.append(
            f"| {v.name} | {v.precision} | {v.batch} | {med:.1f} ({min(v.times_ms):.1f}–"
            f"{max(v.times_ms):.1f}) | {base_ms / med:.2f} | {same} | {v.cosine:.6f} | "
            f"{'yes' if v.top1_same else 'no'} |"
        )
    if "compile_seconds" in checks:
        lines += ["", f"torch.compile: {checks['compile_seconds']} s to compile the batch sizes."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batches", default="1,4,16", help="cvtstream batch sizes")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    batches = sorted({int(b) for b in args.batches.split(",")})
    with np.load(SHARED / "cvtnet_reference_io.npz") as data:
        inputs, expected = data["inputs"], data["descriptors"]
        places = [str(n).removesuffix("_yaw90") for n in data["names"]]
    weights = reference_weights(args.out)
    variants, checks = build_variants(weights, inputs, places, batches, args.compile)
    released_max = float(np.abs(checks.pop("released_vs_reference") - expected).max())
    ours_max = float(np.abs(checks.pop("cvtstream_fp32") - expected).max())
    checks.update(released_max_abs=released_max, ours_max_abs=ours_max)
    if released_max > 2e-5 or ours_max > 2e-5:
        print(f"FAIL: parity (released {released_max:.3g}, cvtstream {ours_max:.3g})")
        return 1
    measure(variants, inputs, args.rounds, args.warmup)
    machine = machine_info(torch.get_num_threads())
    table = render(variants, machine, checks)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "model_results.md").write_text(table)
    record = {
        "machine": machine,
        "checks": checks,
        "variants": [
            {
                "name": v.name,
                "precision": v.precision,
                "batch": v.batch,
                "ms_per_scan": v.times_ms,
                "cosine_min": v.cosine,
                "top1_same": v.top1_same,
            }
            for v in variants
        ],
    }
    (args.out / "model_results.json").write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
