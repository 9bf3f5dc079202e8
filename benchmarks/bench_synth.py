"""Simulator benchmark: scans per second on one core per sensor and world, and synthetic scans
measured against real ones.

Speed. Each measurement is a fresh ``python`` subprocess pinned to one CPU
(``sched_setaffinity``, BLAS/OpenMP threads 1) that times, for one sensor and one world
(``classic`` or ``realistic``, ``FleetConfig.world``):

* ``end-to-end``: ``write_fleet`` of one session of ``--scans`` sweeps: town, route, ray
  casting, the driver's point layout, CDR, zstd chunks, fsync and rename; scans/s is
  ``--scans`` over the wall time;
* ``ray casting``: ``cast_sweep`` alone for the same number of sweeps along the same drive
  (with noise, dropout and porous foliage, as the writer casts them; in the realistic world
  into that sweep's town and traffic).

Sensors, worlds and repeats are interleaved (A B C D A B C D ...) and the median is reported
with min and max. The target: at least 5 scans/s end-to-end for a 32-beam sensor on one core.

Realism, judged against real recordings only. For each world, one session of 50 sweeps is
written per sensor and the statistics of :func:`scan_statistics` are averaged over sweeps
``SWEEPS``; the HDL-64E ones are set beside the first scan of the real KITTI 00 session
(preset ``hdl64e`` for all three), the HDL-32E ones beside the real NCLT scan (preset
``hdl32e``; NCLT's sensor hangs upside down, so its scan is projected with the same grid and
the FOV turned over, +30.67 to -10.67 degrees). Statistics: points, filled pixels of the
all-ranges range view and of the all-heights bird's-eye view, the share of points per range
band and per height band above the ground (a plane fitted to each scan alike), and the share
of no-return pixels in the top, middle and bottom third of the range view's rows. One sweep of
each HDL-64E scan is drawn, range view above bird's-eye view (``--figure``, default
``benchmarks/figures/synth_vs_kitti.png``).

Run ``.venv/bin/python benchmarks/bench_synth.py``; results go to ``--out`` (default
``benchmarks/out``): ``synth_results.md`` and ``synth_results.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent

SENSORS = ("vlp16", "hdl32e", "hdl64e", "os1-128")
KITTI = REPO.parent / "shared" / "data" / "real" / "kitti00_sessionA_first_pass.mcap"
NCLT = REPO.parent / "shared" / "data" / "real" / "nclt" / "2012-01-15_1326652795280148.bin"
NCLT_SENSOR_Z = 1.05  # the sensor above the scan's frame origin (cvtstream.projection's note)
WORLDS = ("classic", "realistic")
SWEEPS = (5, 15, 25, 35, 45)  # the sweeps of a session averaged per world
RANGE_EDGES = (0.0, 5.0, 10.0, 20.0, 40.0, math.inf)
HEIGHT_EDGES = (-math.inf, 0.3, 1.0, 2.0, 4.0, 8.0, math.inf)
ROW_BANDS = ("top", "middle", "bottom")
ONE_THREAD = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}


def child(sensor_name: str, world: str, scans: int, seed: int) -> dict[str, Any]:
    """One measurement, in this (pinned) process."""
    import numpy as np

    from cvtstream.synth import FleetConfig, write_fleet
    from cvtstream.synth.fleet import _merge
    from cvtstream.synth.raycast import cast_sweep
    from cvtstream.synth.routes import plan_sessions
    from cvtstream.synth.streetscape import generate_streetscape
    from cvtstream.synth.town import generate_town
    from cvtstream.synth.traffic import generate_traffic

    config = FleetConfig(
        sessions=1, scans_per_session=scans, sensor=sensor_name, seed=seed, world=world
    )
    with tempfile.TemporaryDirectory() as tmp:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        (log,) = write_fleet(tmp, config)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        size = log.path.stat().st_size
    model = config.sensor_model()
    blocks = config.town_blocks()
    town = generate_town(seed, blocks, blocks)
    (plan,) = plan_sessions(town.grid, seed, 1, scans / model.rate_hz)
    realistic = world == "realistic"
    scene = generate_streetscape(town).scene(0) if realistic else town.scene(0)
    traffic = generate_traffic(town.grid, seed, plan)
    rng = np.random.default_rng(0)
    col_t = np.arange(model.azimuth_steps) / (model.azimuth_steps * model.rate_hz)
    returns = []
    cast0 = time.perf_counter()
    for k in range(scans):
        x, y, yaw = plan.drive.pose(k / model.rate_hz + col_t)
        live = scene
        if realistic:
            reach = model.max_range + 20.0
            mid = k / model.rate_hz + 0.5 / model.rate_hz
            near = scene.near(float(x.mean()), float(y.mean()), reach)
            live = _merge(near, traffic.at(mid, reach))
        sweep = cast_sweep(live, model, np.stack([x, y], 1), yaw, config.mount_height, rng)
        returns.append(sweep.returns)
    cast = time.perf_counter() - cast0
    return {
        "sensor": sensor_name,
        "world": world,
        "scans": scans,
        "wall_s": wall,
        "cpu_s": cpu,
        "cast_wall_s": cast,
        "bytes_per_scan": size / scans,
        "points_per_scan": float(np.mean(returns)),
        "rays_per_scan": model.beams * model.azimuth_steps,
        "cpu": sorted(os.sched_getaffinity(0)),
    }


def measure(sensor_name: str, world: str, scans: int, seed: int) -> dict[str, Any]:
    env = {**os.environ, **ONE_THREAD}
    proc = subprocess.run(
        [sys.executable, __file__, "--child", sensor_name, "--world", world, "--scans",
         str(scans), "--seed", str(seed)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"child {sensor_name} failed:\n{proc.stderr}")
    result: dict[str, Any] = json.loads(proc.stdout.splitlines()[-1])
    return result


def _stats(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"


def _edges_label(edges: tuple[float, ...], i: int) -> str:
    lo, hi = edges[i], edges[i + 1]
    if math.isinf(lo):
        return f"<{hi:g}"
    if math.isinf(hi):
        return f">{lo:g}"
    return f"{lo:g}-{hi:g}"


def ground_heights(xyz: Any) -> Any:
    """Height of every point above the ground plane, fitted to the scan itself (RANSAC on the
    points below the sensor, then least squares on the inliers): the same rule for real and
    synthetic scans, whatever the mount height and tilt."""
    rng = np.random.default_rng(0)
    h = np.hypot(xyz[:, 0], xyz[:, 1])
    low = xyz[(xyz[:, 2] < -0.4) & (h > 3.0) & (h < 30.0)]
    if len(low) < 50:
        return xyz[:, 2] - float(np.min(xyz[:, 2]))
    pool = low[rng.choice(len(low), min(len(low), 5000), replace=False)]
    best, best_count = None, -1
    for _ in range(300):
        a, b, c = pool[rng.choice(len(pool), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(normal))
        if norm < 1e-9 or abs(normal[2]) / norm < math.cos(math.radians(10.0)):
            continue
        normal = normal / norm
        count = int((np.abs((pool - a) @ normal) < 0.12).sum())
        if count > best_count:
            best, best_count = (a, normal), count
    if best is None:
        return xyz[:, 2] - float(np.percentile(low[:, 2], 50))
    a, normal = best
    inl = pool[np.abs((pool - a) @ normal) < 0.12]
    design = np.c_[inl[:, 0], inl[:, 1], np.ones(len(inl))]
    coef, *_ = np.linalg.lstsq(design, inl[:, 2], rcond=None)
    return xyz[:, 2] - (coef[0] * xyz[:, 0] + coef[1] * xyz[:, 1] + coef[2])


def scan_statistics(points: Any, cfg: Any) -> dict[str, float]:
    """The realism statistics of one scan ([N, >=3] sensor-frame points) under projection
    ``cfg``: points, range-view and bird's-eye-view fill, range and height histograms (shares
    of the points) and the no-return share of each third of the range image's rows."""
    from cvtstream.projection import project

    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    image = project(np.asarray(points, dtype=np.float32), cfg)
    riv, bev = image[0], image[cfg.riv_channels]
    out: dict[str, float] = {
        "points": float(len(xyz)),
        "riv_filled": float((riv > 0).mean()),
        "bev_filled": float((bev != 0).mean()),
    }
    r = np.linalg.norm(xyz, axis=1)
    counts, _ = np.histogram(r, bins=np.array(RANGE_EDGES))
    for i, c in enumerate(counts):
        out[f"range {_edges_label(RANGE_EDGES, i)} m"] = float(c / max(len(r), 1))
    z = ground_heights(xyz)
    counts, _ = np.histogram(z, bins=np.array(HEIGHT_EDGES))
    for i, c in enumerate(counts):
        out[f"height {_edges_label(HEIGHT_EDGES, i)} m"] = float(c / max(len(z), 1))
    rows = np.array_split(np.arange(cfg.height), len(ROW_BANDS))
    for name, band in zip(ROW_BANDS, rows, strict=True):
        out[f"no return, {name} rows"] = float((riv[band] <= 0).mean())
    return out


def _synthetic(sensor_name: str, world: str, seed: int) -> list[Any]:
    from cvtstream.sources.scans import read_scans
    from cvtstream.synth import FleetConfig, write_fleet

    config = FleetConfig(
        sessions=1, scans_per_session=max(SWEEPS) + 5, sensor=sensor_name, seed=seed, world=world
    )
    with tempfile.TemporaryDirectory() as tmp:
        (log,) = write_fleet(tmp, config)
        scans = list(read_scans(log.path))
    return [scans[i].points for i in SWEEPS]


def _nclt_points() -> Any:
    """The NCLT scan in the sensor's frame, z up (NCLT stores z down, 1.05 m below it)."""
    from cvtstream.sources.datasets.nclt import AXES, read_velodyne_sync

    points = read_velodyne_sync(NCLT)
    points[:, :3] = points[:, :3] @ AXES["flu"].T.astype(np.float32)
    points[:, 2] -= NCLT_SENSOR_Z
    return points


def realism(figure: Path, seed: int) -> dict[str, dict[str, float]]:
    """Measure synthetic scans of both worlds and the real scans alike; draw the HDL-64E ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cvtstream.projection import preset, project
    from cvtstream.sources.scans import read_scans

    if not KITTI.exists() or not NCLT.exists():
        print(f"skipping realism: {KITTI} or {NCLT} is missing")
        return {}
    hdl64, hdl32 = preset("hdl64e"), preset("hdl32e")
    nclt_cfg = hdl32.model_copy(update={"fov_up_deg": 30.67, "fov_down_deg": -10.67})
    columns: dict[str, dict[str, float]] = {}
    drawn: list[tuple[str, Any]] = []
    for sensor_name, cfg in (("hdl64e", hdl64), ("hdl32e", hdl32)):
        for world in WORLDS:
            clouds = _synthetic(sensor_name, world, seed)
            per = [scan_statistics(c, cfg) for c in clouds]
            columns[f"{world} {sensor_name}"] = {k: float(np.mean([p[k] for p in per]))
                                                  for k in per[0]}  # fmt: skip
            if sensor_name == "hdl64e":
                drawn.append((f"synthetic HDL-64E, {world} world (sweep {SWEEPS[2]})", clouds[2]))
        if sensor_name == "hdl64e":
            real = next(iter(read_scans(KITTI))).points
            columns["real KITTI 00 (HDL-64E)"] = scan_statistics(real, cfg)
            drawn.append(("real HDL-64E (KITTI 00)", real))
        else:
            columns["real NCLT (HDL-32E)"] = scan_statistics(_nclt_points(), nclt_cfg)
    fig, axes = plt.subplots(2 * len(drawn), 1, figsize=(12, 3.6 * len(drawn)),
                             constrained_layout=True)  # fmt: skip
    for i, (name, points) in enumerate(drawn):
        image = project(points, hdl64)
        riv, bev = image[0], image[hdl64.riv_channels]
        top = axes[2 * i].imshow(riv, cmap="viridis", aspect="auto", vmin=0, vmax=hdl64.max_range)
        axes[2 * i].set_title(f"{name}: range view, all ranges (m)", fontsize=9)
        fig.colorbar(top, ax=axes[2 * i], pad=0.01)
        low = axes[2 * i + 1].imshow(bev, cmap="magma", aspect="auto", vmin=-1, vmax=5)
        axes[2 * i + 1].set_title(f"{name}: bird's-eye view, all heights (m)", fontsize=9)
        fig.colorbar(low, ax=axes[2 * i + 1], pad=0.01)
    for ax in axes:
        ax.set_yticks([0, 31])
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=80)
    return columns


def realism_table(columns: dict[str, dict[str, float]]) -> list[str]:
    """One row per statistic, one column per scan."""
    names = list(columns)
    lines = [
        "| statistic | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for key in columns[names[0]]:
        cells = []
        for name in names:
            v = columns[name][key]
            cells.append(f"{v:,.0f}" if key == "points" else f"{v:.1%}")
        label = {"riv_filled": "range view filled", "bev_filled": "bird's-eye view filled"}
        lines.append(f"| {label.get(key, key)} | " + " | ".join(cells) + " |")
    return lines


def _shown(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40, help="sweeps per measurement")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sensors", nargs="+", default=list(SENSORS), choices=SENSORS)
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=WORLDS)
    parser.add_argument("--no-speed", action="store_true", help="the realism part only")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument(
        "--figure", type=Path, default=REPO / "benchmarks" / "figures" / "synth_vs_kitti.png"
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--world", default="classic", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        print(json.dumps(child(args.child, args.world, args.scans, args.seed)))
        return 0

    from common import machine

    info = machine("numpy", "mcap", "zstandard")
    keys = [(n, w) for n in args.sensors for w in args.worlds]
    runs: dict[str, list[dict[str, Any]]] = {f"{n} {w}": [] for n, w in keys}
    for _ in range(0 if args.no_speed else args.repeat):
        for name, world in keys:
            runs[f"{name} {world}"].append(measure(name, world, args.scans, args.seed))
            last = runs[f"{name} {world}"][-1]
            print(f"{name} {world}: {last['scans'] / last['wall_s']:.1f} scans/s end-to-end")
    lines = []
    if not args.no_speed:
        lines += [
            f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, one core per run "
            f"(of {info['cores']}), Python {info['python']}, numpy {info['numpy']}, "
            f"cvtstream `{info['git_head']}`; {args.scans} sweeps per run, {args.repeat} runs "
            "per sensor and world, median (min–max).",
            "",
            "| sensor | world | rays/sweep | returns/sweep | end-to-end scans/s "
            "| ray casting scans/s | ms/sweep casting | MB/scan in the log |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for key, rs in runs.items():
            total = [r["scans"] / r["wall_s"] for r in rs]
            cast = [r["scans"] / r["cast_wall_s"] for r in rs]
            ms = [1e3 * r["cast_wall_s"] / r["scans"] for r in rs]
            returns = statistics.median(r["points_per_scan"] for r in rs)
            name, world = key.split(" ")
            lines.append(
                f"| {name} | {world} | {rs[0]['rays_per_scan']:,} | {returns:,.0f} "
                f"| {_stats(total)} | {_stats(cast)} | {_stats(ms)} "
                f"| {statistics.median(r['bytes_per_scan'] for r in rs) / 1e6:.2f} |"
            )
    columns = realism(args.figure, args.seed)
    if columns:
        lines += [
            "",
            f"Realism measured {info['date_utc']} UTC on `{info['cpu_model']}`; synthetic: "
            f"seed {args.seed}, mean of sweeps {', '.join(map(str, SWEEPS))}. Figure: "
            f"`{_shown(args.figure)}`.",
            "",
            *realism_table(columns),
        ]
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "synth_results.md").write_text(table + "\n")
    (args.out / "synth_results.json").write_text(
        json.dumps({"machine": info, "runs": runs, "realism": columns}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
