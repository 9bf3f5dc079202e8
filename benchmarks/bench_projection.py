"""Projection benchmark: the released CVTNet RIV/BEV generation against cvtstream.projection.

Paths, all on the same clouds in one process, ``official-nclt`` settings:

* ``released-equivalent``: the baseline. A re-implementation of the released per-scan loop
  (BIT-MJY/CVTNet ``tools/gen_ri_bev.py`` with ``tools/utils/utils.py``) that keeps its structure
  and cost: the points become a float64 ``[N, 4]`` vertex array as ``load_vertex`` does, then
  4 iterations each make one range projection and one BEV projection for a band plus, again, the
  all-points range and BEV projections (16 calls per scan, 6 of them redundant); each call
  recomputes ``np.linalg.norm``, the mask, ``atan2``/``asin`` (and ``cos`` for BEV) on its own
  subset, sorts it, and the range call also fills the ``proj_vertex`` and ``proj_idx`` images
  the script throws away; the image is float64, as the script saves it.
* ``one-pass numpy``: a reference for "the obvious fast version": trig once per point, one
  argsort per view, one fancy assignment per channel.
* ``project``: :func:`cvtstream.projection.project`, one scan per call.
* ``project_batch``: :func:`cvtstream.projection.project_batch`, ``--batch`` scans per call.

Clouds are real KITTI 00 HDL-64E scans (the three fixtures in
``shared/reference/projection``), each benchmark cloud drawn from one of them at random (without
replacement below its size, with replacement above) and jittered by 5 mm (normal, per
coordinate) so no two are alike; float32 ``[N, 4]`` like a KITTI ``.bin``. Before timing, every
path's output is checked bit-exact against the released-equivalent (float64 cast to float32)
for every cloud; a mismatch stops the run.

Timing: per size, one warm-up of each path, then ``--repeat`` rounds, interleaved (released,
one-pass, project, project_batch, ...). A round of ``released-equivalent`` and ``one-pass``
projects one scan; a round of ``project`` projects all ``--batch`` clouds one call each and a
round of ``project_batch`` one batch, both divided by the number of scans. Reported: ms per scan,
median (min-max) over the rounds, and the released-equivalent median divided by each median.

Run ``.venv/bin/python benchmarks/bench_projection.py``; the table is printed and written to
``--out``/projection_results.md, every round to projection_results.json. A benchmark, not a
test: it asserts only that the outputs agree.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream import hardware
from cvtstream.projection import ProjectionConfig, preset, project, project_batch

REPO = Path(__file__).resolve().parent.parent

FIXTURES = REPO.parent / "shared" / "reference" / "projection"
KITTI = ("kitti00_000052.npz", "kitti00_000088.npz", "kitti00_004501.npz")
DATE = "2026-12-13"
JITTER_M = 0.005
Cloud = npt.NDArray[np.float32]
Image = npt.NDArray[Any]


# --- released-equivalent baseline -----------------------------------------------------------


def released_range_projection(
    vertex: npt.NDArray[np.float64],
    fov_up: float,
    fov_down: float,
    proj_h: int,
    proj_w: int,
    lower: float,
    upper: float,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.int32]]:
    """The released ``range_projection(..., cut_range=True)``: one band, all its work kept."""
    fov_up_r = fov_up / 180.0 * np.pi
    fov_down_r = fov_down / 180.0 * np.pi
    fov = abs(fov_down_r) + abs(fov_up_r)
    depth = np.linalg.norm(vertex[:, :3], 2, axis=1)
    inside = (depth > lower) & (depth < upper)
    vertex = vertex[inside]
    depth = depth[(depth > lower) & (depth < upper)]
    sx, sy, sz = vertex[:, 0], vertex[:, 1], vertex[:, 2]
    yaw = -np.arctan2(sy, sx)
    pitch = np.arcsin(sz / depth)
    col = 0.5 * (yaw / np.pi + 1.0)
    row = 1.0 - (pitch + abs(fov_down_r)) / fov
    col *= proj_w
    row *= proj_h
    col_i = np.maximum(0, np.minimum(proj_w - 1, np.floor(col))).astype(np.int32)
    row_i = np.maximum(0, np.minimum(proj_h - 1, np.floor(row))).astype(np.int32)
    order = np.argsort(depth)[::-1]
    depth, row_i, col_i = depth[order], row_i[order], col_i[order]
    sx, sy, sz = sx[order], sy[order], sz[order]
    indices = np.arange(depth.shape[0])[order]
    proj_range = np.full((proj_h, proj_w), -1, dtype=np.float32)
    proj_vertex = np.full((proj_h, proj_w, 4), -1, dtype=np.float32)
    proj_idx = np.full((proj_h, proj_w), -1, dtype=np.int32)
    proj_range[row_i, col_i] = depth
    proj_vertex[row_i, col_i] = np.array([sx, sy, sz, np.ones(len(sx))]).T
    proj_idx[row_i, col_i] = indices
    return proj_range, proj_vertex, proj_idx


def released_bev_projection(
    vertex: npt.NDArray[np.float64],
    proj_h: int,
    proj_w: int,
    max_range: float,
    lower: float,
    upper: float,
) -> npt.NDArray[np.float32]:
    """The released ``bev_projection(..., cut_height=True)`` for one height band."""
    depth = np.linalg.norm(vertex[:, :3], 2, axis=1)
    z_all = vertex[:, 2]
    inside = (depth > 0) & (depth < max_range) & (z_all > lower) & (z_all < upper)
    vertex = vertex[inside]
    depth = depth[(depth > 0) & (depth < max_range) & (z_all > lower) & (z_all < upper)]
    sx, sy, sz = vertex[:, 0], vertex[:, 1], vertex[:, 2]
    if sz.shape[0] == 0:
        return np.full((proj_h, proj_w), 0, dtype=np.float32)
    yaw = -np.arctan2(sy, sx)
    pitch = np.arcsin(sz / depth)
    radius = depth * np.cos(pitch)
    col = 0.5 * (yaw / np.pi + 1.0)
    row = radius / max_range
    col = col * proj_w
    row = row * proj_h
    col_i = np.maximum(0, np.minimum(proj_w - 1, np.floor(col))).astype(np.int32)
    row_i = np.maximum(0, np.minimum(proj_h - 1, np.floor(row))).astype(np.int32)
    order = np.argsort(sz)
    sz, row_i, col_i = sz[order], row_i[order], col_i[order]
    sensor_height = 2
    proj_bev = np.full((proj_h, proj_w), 0, dtype=np.float32)
    proj_bev[row_i, col_i] = sz + abs(sensor_height)
    return proj_bev


def released_equivalent(points: Cloud, cfg: ProjectionConfig) -> npt.NDArray[np.float64]:
    """One scan the released way: load_vertex's float64 copy, then the 16-call loop."""
    vertex = np.ones((points.shape[0], 4))
    vertex[:, :3] = points[:, :3]
    ranges, heights = list(cfg.range_bands), list(cfg.height_bands)
    h, w = cfg.height, cfg.width
    max_range = max(ranges)
    out = np.zeros((len(ranges) + len(heights), h, w))
    for i in range(len(ranges) - 1):
        up, down = cfg.fov_up_deg, cfg.fov_down_deg
        out[i + 1] = released_range_projection(vertex, up, down, h, w, ranges[i], ranges[i + 1])[0]
        out[i + 1 + len(ranges)] = released_bev_projection(
            vertex, h, w, max_range, heights[i], heights[i + 1]
        )
        out[0] = released_range_projection(vertex, up, down, h, w, min(ranges), max_range)[0]
        out[len(ranges)] = released_bev_projection(
            vertex, h, w, max_range, min(heights), max(heights)
        )
    return out


# --- one-pass reference -----------------------------------------------------------------------


def one_pass(points: Cloud, cfg: ProjectionConfig) -> npt.NDArray[np.float32]:
    """Trig once, one sort per view, one fancy assignment per channel (same arithmetic)."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    d = np.linalg.norm(xyz, 2, axis=1)
    h, w = cfg.height, cfg.width
    fov_up = cfg.fov_up_deg / 180.0 * np.pi
    fov_down = cfg.fov_down_deg / 180.0 * np.pi
    fov = abs(fov_down) + abs(fov_up)
    with np.errstate(invalid="ignore", divide="ignore"):
        col = np.floor(0.5 * (-np.arctan2(y, x) / np.pi + 1.0) * w)
        pitch = np.arcsin(z / d)
        row_r = np.floor((1.0 - (pitch + abs(fov_down)) / fov) * h)
        row_b = np.floor(d * np.cos(pitch) / cfg.max_range * h)
    col_i = np.clip(np.nan_to_num(col), 0, w - 1).astype(np.intp)
    row_r_i = np.clip(np.nan_to_num(row_r), 0, h - 1).astype(np.intp)
    row_b_i = np.clip(np.nan_to_num(row_b), 0, h - 1).astype(np.intp)
    ranges, heights = cfg.range_bands, cfg.height_bands
    riv_bands = [(0.0, cfg.max_range), *itertools.pairwise(ranges)]
    bev_bands = [(heights[0], heights[-1]), *itertools.pairwise(heights)]
    out = np.empty((len(riv_bands) + len(bev_bands), h, w), dtype=np.float32)
    order = np.argsort(d)[::-1]
    for c, (lo, hi) in enumerate(riv_bands):
        sel = order[(d[order] > lo) & (d[order] < hi)]
        img = np.full((h, w), -1.0, dtype=np.float32)
        img[row_r_i[sel], col_i[sel]] = d[sel]
        out[c] = img
    order = np.argsort(z)
    in_range = (d > 0) & (d < cfg.max_range)
    for c, (lo, hi) in enumerate(bev_bands, start=len(riv_bands)):
        keep = in_range[order] & (z[order] > lo) & (z[order] < hi)
        sel = order[keep]
        img = np.zeros((h, w), dtype=np.float32)
        img[row_b_i[sel], col_i[sel]] = z[sel] + cfg.bev_height_offset
        out[c] = img
    return out


# --- data, timing, report ---------------------------------------------------------------------


def make_clouds(size: int, count: int, seed: int) -> list[Cloud]:
    """``count`` real KITTI clouds of ``size`` points, resampled and jittered so each differs."""
    rng = np.random.default_rng(seed)
    sources = [np.load(FIXTURES / name)["points"] for name in KITTI]
    clouds = []
    for i in range(count):
        src = sources[i % len(sources)]
        pick = rng.choice(src.shape[0], size=size, replace=size > src.shape[0])
        cloud = src[pick].astype(np.float64)
        cloud[:, :3] += rng.normal(0.0, JITTER_M, size=(size, 3))
        clouds.append(cloud.astype(np.float32))
    return clouds


def verify(clouds: Sequence[Cloud], cfg: ProjectionConfig, batch: int) -> None:
    """Every path must give the released image exactly, or the numbers mean nothing."""
    ours = project_batch(clouds[:batch], cfg)
    for i, cloud in enumerate(clouds[:batch]):
        released = released_equivalent(cloud, cfg).astype(np.float32)
        for name, image in (
            ("project", project(cloud, cfg)),
            ("project_batch", ours[i]),
            ("one-pass numpy", one_pass(cloud, cfg)),
        ):
            if not np.array_equal(image, released):
                bad = int(np.count_nonzero(image != released))
                raise SystemExit(f"{name} differs from released-equivalent on cloud {i}: {bad} px")


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_size(
    size: int, cfg: ProjectionConfig, batch: int, repeat: int, seed: int
) -> dict[str, list[float]]:
    clouds = make_clouds(size, batch, seed)
    verify(clouds, cfg, batch)
    paths: dict[str, Callable[[int], float]] = {
        "released-equivalent": lambda r: timed(lambda: released_equivalent(clouds[r % batch], cfg)),
        "one-pass numpy": lambda r: timed(lambda: one_pass(clouds[r % batch], cfg)),
        "project": lambda r: timed(lambda: [project(c, cfg) for c in clouds]) / batch,
        f"project_batch ({batch})": lambda r: timed(lambda: project_batch(clouds, cfg)) / batch,
    }
    for run in paths.values():
        run(0)
    rounds: dict[str, list[float]] = {name: [] for name in paths}
    for r in range(repeat):
        for name, run in paths.items():
            rounds[name].append(run(r) * 1e3)
    return rounds


def machine() -> dict[str, Any]:
    model = hardware.detect().model_name
    try:
        head = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        head = "unknown"
    try:
        load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        load = "unknown"
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "git_head": head,
        "load_average_at_start": load,
        "date": DATE,
    }


def report(info: dict[str, Any], results: dict[int, dict[str, list[float]]], args: Any) -> str:
    lines = [
        "## Projection: released-equivalent vs cvtstream.projection",
        "",
        f"Measured {info['date']} on `{info['cpu_model']}`, {info['cores']} cores, "
        f"Python {info['python']}, numpy {info['numpy']} (single-threaded), "
        f"cvtstream at `{info['git_head']}` plus uncommitted work; load average at start "
        f"{info['load_average_at_start']}. Preset `official-nclt`; real KITTI 00 clouds "
        f"resampled to the size and jittered 5 mm; {args.repeat} rounds after a warm-up, "
        f"batch {args.batch}. Every path was checked bit-exact against the released-equivalent "
        "on every cloud first.",
        "",
        "| points/scan | path | ms/scan, median (min–max) | × released-equivalent |",
        "|---|---|---|---|",
    ]
    for size, rounds in results.items():
        base = statistics.median(rounds["released-equivalent"])
        for name, values in rounds.items():
            med = statistics.median(values)
            lines.append(
                f"| {size:,} | {name} | {med:.2f} ({min(values):.2f}–{max(values):.2f}) "
                f"| {base / med:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--sizes", type=int, nargs="+", default=[30_000, 120_000])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    args = parser.parse_args(argv)
    if args.repeat < 1 or args.batch < 1:
        parser.error("--repeat and --batch must be at least 1")
    if not FIXTURES.is_dir():
        print(f"fixtures missing: {FIXTURES}", file=sys.stderr)
        return 2
    cfg = preset("official-nclt")
    info = machine()
    results = {
        size: bench_size(size, cfg, args.batch, args.repeat, args.seed) for size in args.sizes
    }
    table = report(info, results, args)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "projection_results.md").write_text(table, encoding="utf-8")
    payload = {"machine": info, "args": vars(args) | {"out": str(args.out)}, "rounds_ms": results}
    (args.out / "projection_results.json").write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
