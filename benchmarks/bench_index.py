"""Indexing benchmark: end-to-end scans per second and peak RSS, cvtstream against the released
serial loop, on the same simulated fleet in the same run.

* ``cvtstream``: ``cvtstream index FLEET --out NEW`` as a user runs it (defaults: one worker,
  every core's threads, precision auto, batch 8, a reader thread one batch ahead), preset
  ``official-nclt`` and the deterministic reference weights. Measured from the command's
  start to its exit: imports, model load, reading, projection, CVTNet, Parquet, manifest.
* ``released-equivalent``: what the released code does per scan, in one loop: decode the
  cloud (``read_scans``: the released code has no MCAP reader, so ours stands in), the
  released per-scan projection (``bench_projection.released_equivalent``: 16 projection calls,
  float64), the released-structure model (``bench_model.ReleasedCVTNet``) at fp32 batch 1,
  the same weights, and the descriptors written to Parquet at the end. It runs on the first
  ``--released-scans`` scans only (it is slow); scans/s is over those.

Each measurement is a fresh process; its peak RSS is its own ``VmHWM``. Runs alternate
(cvtstream, released, cvtstream, ...) and medians are reported. Peak RSS is also measured for
cvtstream on a fleet ``--scale`` times longer, to show it does not grow with the log.

Run ``.venv/bin/python benchmarks/bench_index.py``; results go to ``--out`` (default
``benchmarks/out``): ``index_results.md`` and ``index_results.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent


def _hwm_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


def child_ours(fleet: Path, weights: Path, workers: int, backend: str = "auto") -> dict[str, Any]:
    """``cvtstream index`` as the CLI runs it, timed from the start of the process's work (the
    imports included) and, for the steady rate, from when the model is loaded and the work
    planned (the ``planned`` event)."""
    start = time.perf_counter()
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import EngineSettings, IndexEvents, index_logs

    planned: list[float] = []
    events = IndexEvents(planned=lambda *_: planned.append(time.perf_counter()))
    with tempfile.TemporaryDirectory() as tmp:
        result = index_logs(
            [fleet],
            Path(tmp) / "idx",
            IndexSpec(weights=weights, preset="official-nclt", backend=backend),
            engine=EngineSettings(workers=workers),
            events=events,
        )
        end = time.perf_counter()
        if result.exit_code:
            raise SystemExit(f"index failed: {result.failed}")
    return {
        "wall_s": end - start,
        "steady_s": end - planned[0],
        "scans": result.rows_written,
        "peak_rss_bytes": _hwm_bytes() + _children_hwm(),
    }


def _children_hwm() -> int:
    """Peak RSS of the largest worker process (the local engine's pool), if there were any."""
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024


def child_released(fleet: Path, weights: Path, limit: int) -> dict[str, Any]:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch
    from bench_model import ReleasedCVTNet
    from bench_projection import released_equivalent

    from cvtstream.projection import preset
    from cvtstream.sources.scans import read_scans

    start = time.perf_counter()
    torch.set_num_threads(2)
    model = ReleasedCVTNet().eval()
    state = torch.load(weights, map_location="cpu", weights_only=True)["state_dict"]
    model.load_state_dict(state, strict=True)
    cfg = preset("official-nclt")
    out = []
    for n, scan in enumerate(read_scans(fleet)):
        if n == limit:
            break
        image = released_equivalent(scan.points, cfg).astype(np.float32)
        with torch.no_grad():
            out.append(model(torch.from_numpy(image[None])).numpy()[0])
    with tempfile.TemporaryDirectory() as tmp:
        pq.write_table(pa.table({"descriptor": list(np.stack(out))}), Path(tmp) / "d.parquet")
    return {
        "wall_s": time.perf_counter() - start,
        "scans": len(out),
        "peak_rss_bytes": _hwm_bytes(),
    }


def _run(*args: str) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise SystemExit(f"child {args} failed:\n{proc.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def _fleet(root: Path, sessions: int, scans: int, seed: int) -> Path:
    from cvtstream.synth import FleetConfig, write_fleet

    folder = root / f"index_fleet_{sessions}x{scans}"
    if len(list(folder.glob("*.mcap"))) != sessions:
        shutil.rmtree(folder, ignore_errors=True)
        write_fleet(folder, FleetConfig(sessions=sessions, scans_per_session=scans,
                                        sensor="hdl32e", seed=seed))  # fmt: skip
    return folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=2)
    parser.add_argument("--scans", type=int, default=150, help="scans per session")
    parser.add_argument("--scale", type=int, default=4, help="longer fleet for the RSS check")
    parser.add_argument("--released-scans", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        kind, fleet, weights, *rest = args.child
        if kind == "ours":
            print(json.dumps(child_ours(Path(fleet), Path(weights), int(rest[0]), *rest[1:])))
        else:
            print(json.dumps(child_released(Path(fleet), Path(weights), int(rest[0]))))
        return 0

    from bench_model import reference_weights
    from common import machine

    info = machine("numpy", "torch", "openvino", "pyarrow", "mcap")
    args.out.mkdir(parents=True, exist_ok=True)
    weights = reference_weights(args.out)
    fleet = _fleet(args.out, args.sessions, args.scans, args.seed)
    big = _fleet(args.out, args.sessions, args.scans * args.scale, args.seed)
    names = ("cvtstream", "cvtstream-torch", "cvtstream-2w", "released")
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in (*names, "cvtstream-big")}
    for _ in range(args.repeat):
        runs["cvtstream"].append(_run("--child", "ours", str(fleet), str(weights), "1"))
        runs["cvtstream-torch"].append(
            _run("--child", "ours", str(fleet), str(weights), "1", "torch")
        )
        runs["cvtstream-2w"].append(_run("--child", "ours", str(fleet), str(weights), "2"))
        runs["released"].append(
            _run("--child", "released", str(fleet), str(weights), str(args.released_scans))
        )
        print({k: v[-1] for k, v in runs.items() if v})
    runs["cvtstream-big"].append(_run("--child", "ours", str(big), str(weights), "1"))

    def med(values: list[float]) -> str:
        return f"{statistics.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"

    def rate(rs: list[dict[str, Any]], key: str = "wall_s") -> list[float]:
        return [r["scans"] / r[key] for r in rs]

    def rss(rs: list[dict[str, Any]]) -> float:
        return max(r["peak_rss_bytes"] for r in rs) / 1e6

    base = statistics.median(rate(runs["released"]))
    rows = [
        ("released-equivalent serial loop (fp32, batch 1)", runs["released"]),
        (
            "`cvtstream index` (1 worker, 2 threads, auto backend and precision, batch 8)",
            runs["cvtstream"],
        ),
        ("`cvtstream index --backend torch` (the same on torch)", runs["cvtstream-torch"]),
        ("`cvtstream index --workers 2` (1 thread each)", runs["cvtstream-2w"]),
        (f"`cvtstream index`, fleet {args.scale}x longer", runs["cvtstream-big"]),
    ]
    lines = [
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}` (AMX: {info['amx']}, "
        f"AVX512-BF16: {info['avx512_bf16']}), {info['cores']} cores, torch {info['torch']}, "
        f"OpenVINO {info['openvino']}, "
        f"cvtstream `{info['git_head']}`. Fleet: {args.sessions} simulated HDL-32E sessions x "
        f"{args.scans} scans (about 68k points each), preset `official-nclt`, reference "
        f"weights; {args.repeat} runs each (the long fleet once), median (min–max).",
        "",
        "| path | scans | scans/s, whole run | × released | scans/s after start-up | peak RSS MB |",
        "|---|---|---|---|---|---|",
    ]
    for label, rs in rows:
        whole = rate(rs)
        steady = med(rate(rs, "steady_s")) if "steady_s" in rs[0] else "–"
        lines.append(
            f"| {label} | {rs[0]['scans']} | {med(whole)} "
            f"| {statistics.median(whole) / base:.1f} | {steady} | {rss(rs):.0f} |"
        )
    table = "\n".join(lines)
    print(table)
    (args.out / "index_results.md").write_text(table + "\n")
    (args.out / "index_results.json").write_text(
        json.dumps({"machine": info, "runs": runs}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
