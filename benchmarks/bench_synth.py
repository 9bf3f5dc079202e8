"""Simulator benchmark: scans per second on one core per sensor, and a synthetic scan next to a
real one.

Speed. Each measurement is a fresh ``python`` subprocess pinned to one CPU
(``sched_setaffinity``, BLAS/OpenMP threads 1) that times, for one sensor:

* ``end-to-end``: ``write_fleet`` of one session of ``--scans`` sweeps: town, route, ray
  casting, the driver's point layout, CDR, zstd chunks, fsync and rename; scans/s is
  ``--scans`` over the wall time;
* ``ray casting``: ``cast_sweep`` alone for the same number of sweeps along the same drive
  (with noise, dropout and porous foliage, as the writer casts them).

Sensors and repeats are interleaved (A B C D A B C D ...) and the median is reported with min
and max. The issue's target: at least 5 scans/s end-to-end for a 32-beam sensor on one core.

Realism. One HDL-64E sweep of a synthetic session and the first scan of the real KITTI 00
session in ``shared/data/real`` are projected with the same preset (``hdl64e``) and drawn one
above the other (``--figure``, default ``benchmarks/figures/synth_vs_kitti.png``), with the
statistics of both in the table: points per scan, filled pixels of the all-ranges range view
and of the all-heights bird's-eye view, median range and the share of points beyond 40 m.

Run ``.venv/bin/python benchmarks/bench_synth.py``; results go to ``--out`` (default
``benchmarks/out``): ``synth_results.md`` and ``synth_results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SENSORS = ("vlp16", "hdl32e", "hdl64e", "os1-128")
KITTI = REPO.parent / "shared" / "data" / "real" / "kitti00_sessionA_first_pass.mcap"
ONE_THREAD = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}


def child(sensor_name: str, scans: int, seed: int) -> dict[str, Any]:
    """One measurement, in this (pinned) process."""
    import numpy as np

    from cvtstream.synth import FleetConfig, write_fleet
    from cvtstream.synth.raycast import cast_sweep
    from cvtstream.synth.routes import plan_sessions
    from cvtstream.synth.town import generate_town

    config = FleetConfig(sessions=1, scans_per_session=scans, sensor=sensor_name, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        (log,) = write_fleet(tmp, config)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        size = log.path.stat().st_size
    model = config.sensor_model()
    blocks = config.town_blocks()
    town = generate_town(seed, blocks, blocks)
    (plan,) = plan_sessions(town.grid, seed, 1, scans / model.rate_hz)
    scene = town.scene(0)
    rng = np.random.default_rng(0)
    col_t = np.arange(model.azimuth_steps) / (model.azimuth_steps * model.rate_hz)
    returns = []
    cast0 = time.perf_counter()
    for k in range(scans):
        x, y, yaw = plan.drive.pose(k / model.rate_hz + col_t)
        sweep = cast_sweep(scene, model, np.stack([x, y], 1), yaw, config.mount_height, rng)
        returns.append(sweep.returns)
    cast = time.perf_counter() - cast0
    return {
        "sensor": sensor_name,
        "scans": scans,
        "wall_s": wall,
        "cpu_s": cpu,
        "cast_wall_s": cast,
        "bytes_per_scan": size / scans,
        "points_per_scan": float(np.mean(returns)),
        "rays_per_scan": model.beams * model.azimuth_steps,
        "cpu": sorted(os.sched_getaffinity(0)),
    }


def measure(sensor_name: str, scans: int, seed: int) -> dict[str, Any]:
    env = {**os.environ, **ONE_THREAD}
    proc = subprocess.run(
        [sys.executable, __file__, "--child", sensor_name, "--scans", str(scans), "--seed",
         str(seed)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"child {sensor_name} failed:\n{proc.stderr}")
    result: dict[str, Any] = json.loads(proc.stdout.splitlines()[-1])
    return result


def _stats(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"


def realism(figure: Path, seed: int) -> dict[str, Any]:
    """Project a synthetic HDL-64E sweep and a real KITTI scan alike; draw and measure both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from cvtstream.projection import preset, project
    from cvtstream.sources.scans import read_scans
    from cvtstream.synth import FleetConfig, write_fleet

    if not KITTI.exists():
        print(f"skipping the figure: {KITTI} is missing")
        return {}
    config = FleetConfig(sessions=1, scans_per_session=25, sensor="hdl64e", seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        (log,) = write_fleet(tmp, config)
        synthetic = list(read_scans(log.path))[20]
    real = next(iter(read_scans(KITTI)))
    cfg = preset("hdl64e")
    rows = {}
    fig, axes = plt.subplots(4, 1, figsize=(12, 7.2), constrained_layout=True)
    for i, (name, scan) in enumerate((("synthetic HDL-64E (cvtstream synth)", synthetic),
                                      ("real HDL-64E (KITTI 00)", real))):  # fmt: skip
        image = project(scan.points, cfg)
        riv, bev = image[0], image[cfg.riv_channels]
        r = np.linalg.norm(scan.points[:, :3], axis=1)
        rows[name] = {
            "points": int(scan.num_points),
            "riv_filled": float((riv > 0).mean()),
            "bev_filled": float((bev != 0).mean()),
            "median_range_m": float(np.median(r)),
            "beyond_40m": float((r > 40).mean()),
        }
        top = axes[2 * i].imshow(riv, cmap="viridis", aspect="auto", vmin=0, vmax=cfg.max_range)
        axes[2 * i].set_title(f"{name}: range view, all ranges (m)", fontsize=9)
        fig.colorbar(top, ax=axes[2 * i], pad=0.01)
        low = axes[2 * i + 1].imshow(bev, cmap="magma", aspect="auto", vmin=-1, vmax=5)
        axes[2 * i + 1].set_title(f"{name}: bird's-eye view, all heights (m)", fontsize=9)
        fig.colorbar(low, ax=axes[2 * i + 1], pad=0.01)
    for ax in axes:
        ax.set_yticks([0, 31])
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=80)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40, help="sweeps per measurement")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sensors", nargs="+", default=list(SENSORS), choices=SENSORS)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument(
        "--figure", type=Path, default=REPO / "benchmarks" / "figures" / "synth_vs_kitti.png"
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        print(json.dumps(child(args.child, args.scans, args.seed)))
        return 0

    from benchmarks.common import machine

    info = machine("numpy", "mcap", "zstandard")
    runs: dict[str, list[dict[str, Any]]] = {s: [] for s in args.sensors}
    for _ in range(args.repeat):
        for name in args.sensors:
            runs[name].append(measure(name, args.scans, args.seed))
            last = runs[name][-1]
            print(f"{name}: {last['scans'] / last['wall_s']:.1f} scans/s end-to-end")
    lines = [
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, one core per run "
        f"(of {info['cores']}), Python {info['python']}, numpy {info['numpy']}, "
        f"cvtstream `{info['git_head']}`; {args.scans} sweeps per run, {args.repeat} runs per "
        "sensor, median (min–max).",
        "",
        "| sensor | rays/sweep | returns/sweep | end-to-end scans/s | ray casting scans/s "
        "| ms/sweep casting | MB/scan in the log |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rs in runs.items():
        total = [r["scans"] / r["wall_s"] for r in rs]
        cast = [r["scans"] / r["cast_wall_s"] for r in rs]
        ms = [1e3 * r["cast_wall_s"] / r["scans"] for r in rs]
        returns = statistics.median(r["points_per_scan"] for r in rs)
        lines.append(
            f"| {name} | {rs[0]['rays_per_scan']:,} | {returns:,.0f} "
            f"| {_stats(total)} | {_stats(cast)} | {_stats(ms)} "
            f"| {statistics.median(r['bytes_per_scan'] for r in rs) / 1e6:.2f} |"
        )
    rows = realism(args.figure, args.seed)
    if rows:
        lines += [
            "",
            f"Figure: `{args.figure.relative_to(REPO)}`, preset `hdl64e` for both.",
            "",
            "| scan | points | range view filled | bird's-eye view filled | median range m "
            "| points beyond 40 m |",
            "|---|---|---|---|---|---|",
        ]
        for name, row in rows.items():
            lines.append(
                f"| {name} | {row['points']:,} | {row['riv_filled']:.1%} | {row['bev_filled']:.1%} "
                f"| {row['median_range_m']:.1f} | {row['beyond_40m']:.1%} |"
            )
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "synth_results.md").write_text(table + "\n")
    (args.out / "synth_results.json").write_text(
        json.dumps({"machine": info, "runs": runs, "realism": rows}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
