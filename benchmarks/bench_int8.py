"""Int8 probe: would NNCF post-training quantisation of CVTNet's head on OpenVINO pay?

cvtstream offers a precision only when it keeps descriptors within its bound; for int8 the
bound is cosine >= 0.999 to fp32 on the reference scans (and unchanged top-1s). This script
measures both sides of that trade on the deterministic reference weights (rebuilt into
``--out`` with the authors' manifest), in one process:

* calibration: the column outputs (always f32, as cvtstream runs them) of ``--calibration``
  projected scans of a simulated VLP-16 session (``cvtstream.synth``, preset ``vlp16``);
* variants of the head (everything after the column convolutions): OpenVINO bf16 (what
  cvtstream runs) against ``nncf.quantize`` with the mixed, performance and transformer
  presets, and the transformer preset with NetVLAD left unquantised;
* for each: the lowest cosine to torch fp32 per 256-block (range view, fused, BEV) on the five
  reference scans, and the head's ms per scan at batch 16, interleaved over ``--rounds``
  rounds (median, min-max), plus OpenVINO's per-node counters by kernel.

It needs ``nncf`` (``pip install nncf``), which is not a cvtstream dependency: int8 is not
offered. Run ``.venv/bin/python benchmarks/bench_int8.py``; results go to ``--out`` (default
``benchmarks/out``): ``int8_results.md`` and ``int8_results.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvtstream import hardware
from cvtstream.models.cvtnet import prepare_for_inference
from cvtstream.models.embedder import build_network
from cvtstream.models.openvino_runtime import _parts
from cvtstream.projection import preset
from cvtstream.synth import FleetConfig, write_fleet
from cvtstream.training.data import build_cache

REPO = Path(__file__).resolve().parent.parent

SHARED = REPO.parent / "shared" / "reference"
BLOCKS = ("range view", "fused", "BEV")


def _weights(out: Path) -> Path:
    path = out / "reference_weights.pth.tar"
    if not path.exists():
        script, shapes = (
            SHARED / "make_reference_weights.py",
            SHARED / "cvtnet_state_dict_shapes.json",
        )
        subprocess.run([sys.executable, str(script), str(shapes), str(path)], check=True)
    return path


def _calibration_scans(count: int) -> np.ndarray:
    with tempfile.TemporaryDirectory() as tmp:
        logs = write_fleet(tmp, FleetConfig(sessions=1, scans_per_session=count, sensor="vlp16",
                                            seed=5))  # fmt: skip
        cache = build_cache([log.path for log in logs], Path(tmp) / "cache", preset("vlp16"))
        return cache.batch(range(len(cache)))


def _cosines(got: np.ndarray, want: np.ndarray) -> list[float]:
    out = []
    for i in range(3):
        a, b = got[:, 256 * i : 256 * (i + 1)], want[:, 256 * i : 256 * (i + 1)]
        cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        out.append(float(cos.min()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calibration", type=int, default=64)
    args = parser.parse_args()
    try:
        import nncf
    except ImportError:
        sys.exit("bench_int8.py needs nncf: pip install nncf")
    import openvino as ov

    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    ref = np.load(SHARED / "cvtnet_reference_io.npz")
    x5 = ref["inputs"].astype(np.float32)
    net, _ = build_network(_weights(args.out))
    prepare_for_inference(net, torch.float32, fused=False)
    with torch.no_grad():
        fp32 = net(torch.from_numpy(x5)).numpy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parts = _parts(net)
    core = ov.Core()

    def config(hint: str) -> dict[str, Any]:
        return {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": hint,
                "INFERENCE_NUM_THREADS": args.threads, "ENABLE_CPU_PINNING": False,
                "PERF_COUNT": True}  # fmt: skip

    columns = core.compile_model(parts["columns"], "CPU", config("f32")).create_infer_request()
    calib = _calibration_scans(args.calibration)
    head_inputs = []
    for start in range(0, len(calib), 4):
        out = columns.infer([calib[start : start + 4]])
        head_inputs.append((out[0].copy(), out[1].copy()))
    dataset = nncf.Dataset(head_inputs, lambda d: [d[0], d[1]])
    transformer = {"model_type": nncf.ModelType.TRANSFORMER}
    recipes: dict[str, dict[str, Any] | None] = {
        "bf16 (cvtstream)": None,
        "int8, mixed preset": {"preset": nncf.QuantizationPreset.MIXED},
        "int8, performance preset": {"preset": nncf.QuantizationPreset.PERFORMANCE},
        "int8, transformer preset": transformer,
        "int8, transformer preset, NetVLAD in bf16": {
            **transformer, "ignored_scope": nncf.IgnoredScope(patterns=[".*net_vlad.*"]),
        },
    }  # fmt: skip
    heads: dict[str, Any] = {}
    quantise_s: dict[str, float] = {}
    for name, recipe in recipes.items():
        model = parts["head"]
        if recipe is not None:
            clock = time.perf_counter()
            model = nncf.quantize(model, dataset, subset_size=len(head_inputs), **recipe)
            quantise_s[name] = time.perf_counter() - clock
        heads[name] = core.compile_model(model, "CPU", config("bf16")).create_infer_request()
    ri5, bev5 = (a.copy() for a in columns.infer([x5]).values())
    batch = np.tile(x5, (4, 1, 1, 1))[:16]
    ri16, bev16 = (a.copy() for a in columns.infer([batch]).values())
    cosines = {n: _cosines(h.infer([ri5, bev5])[0], fp32) for n, h in heads.items()}
    times: dict[str, list[float]] = {n: [] for n in heads}
    for head in heads.values():
        for _ in range(3):
            head.infer([ri16, bev16])
    for _ in range(args.rounds):
        for name, head in heads.items():
            clock = time.perf_counter()
            head.infer([ri16, bev16])
            times[name].append((time.perf_counter() - clock) * 1000 / 16)
    kernels = {}
    for name, head in heads.items():
        agg: collections.Counter[str] = collections.Counter()
        for node in head.profiling_info:
            agg[f"{node.node_type} ({node.exec_type})"] += node.real_time.total_seconds() * 1e3 / 16
        kernels[name] = {k: round(v, 2) for k, v in agg.most_common(4)}

    feats = hardware.detect()
    ov_version = ov.get_version().split("-")[0]
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"Measured {when} on `{feats.model_name}` ({platform.machine()}, AMX "
        f"{'yes' if feats.amx else 'no'}), {args.threads} threads, OpenVINO {ov_version}, "
        f"NNCF {nncf.__version__}; calibration: {len(calib)} simulated VLP-16 scans.",
        "",
        "| head | ms per scan, batch 16 (median, min-max) | lowest cosine to fp32 "
        "(range view / fused / BEV) | within 0.999 | top kernels, ms per scan |",
        "|---|---|---|---|---|",
    ]
    for name in heads:
        t = times[name]
        cos = cosines[name]
        top = "; ".join(f"{k} {v}" for k, v in list(kernels[name].items())[:2])
        lines.append(
            f"| {name} | {statistics.median(t):.1f} ({min(t):.1f}-{max(t):.1f}) | "
            f"{' / '.join(f'{c:.5f}' for c in cos)} | {'yes' if min(cos) >= 0.999 else 'no'} | "
            f"{top} |"
        )
    table = "\n".join(lines) + "\n"
    (args.out / "int8_results.md").write_text(table)
    record = {"when": when, "times_ms": times, "cosines": cosines, "kernels": kernels,
              "quantise_s": quantise_s, "cpu": feats.as_dict()}  # fmt: skip
    (args.out / "int8_results.json").write_text(json.dumps(record, indent=1))
    print(table)


if __name__ == "__main__":
    main()
