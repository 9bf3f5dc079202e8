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

Realism against the real image set (:func:`realism_against_real`). One real scan shows
direction, not a fit; ``shared/data/real/bevplace-kitti`` holds a bird's-eye density image of
every scan of KITTI 00, 02, 05 and 06 (13,064 real HDL-64E scans). Per world,
``--realism-sessions`` sessions of ``--realism-scans`` HDL-64E sweeps are written, read back,
rendered as those images were (:func:`cvtstream.synth.realism.render_bev_density`, the
height cut level in the sensor frame 0.53 m above the road at the sensor's true height, as
KITTI's were at 1.73 m; ``--ground fit``: against a plane fitted to each sweep) and
summarised as the real images are
(:func:`cvtstream.synth.realism.image_statistics`). The
yardstick is the real sequences' own spread: a world's mean is "within" when it lies between
the lowest and highest of the four sequences' means, else its miss is given. The real
sequences' statistics are cached in ``OUT/bevplace_kitti_statistics.json``, keyed by the
number of PNGs per sequence and the statistics' names.

Run ``.venv/bin/python benchmarks/bench_synth.py``; results go to ``--out`` (default
``benchmarks/out``): ``synth_results.md`` and ``synth_results.json``, and the part against the
real image set also to ``synth_vs_real_set.md`` and ``synth_vs_real_set.json``. For that part
alone (about two minutes with the cache): ``--realism-only [--worlds realistic
realistic-kitti00]
[--realism-sessions S] [--realism-scans N]``.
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
from typing import Any, Literal

import numpy as np

from cvtstream.synth.realism import ground_heights

REPO = Path(__file__).resolve().parent.parent

SENSORS = ("vlp16", "hdl32e", "hdl64e", "os1-128")
KITTI = REPO.parent / "shared" / "data" / "real" / "kitti00_sessionA_first_pass.mcap"
NCLT = REPO.parent / "shared" / "data" / "real" / "nclt" / "2012-01-15_1326652795280148.bin"
NCLT_SENSOR_Z = 1.05  # the sensor above the scan's frame origin (cvtstream.projection's note)
WORLDS = ("classic", "realistic")
ROUTE_WORLD = "realistic-kitti00"  # the realistic world around KITTI 00's own route
REAL_SET_WORLDS = (*WORLDS, ROUTE_WORLD)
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


BEVPLACE = REPO.parent / "shared" / "data" / "real" / "bevplace-kitti"
REAL_CACHE = "bevplace_kitti_statistics.json"


def real_set_statistics(out: Path, root: Path = BEVPLACE) -> dict[str, dict[str, Any]]:
    """Each real sequence's image count, mean and std per statistic; computed once (about 25 s
    for the 13,064 PNGs) and cached in ``out``, keyed by the PNGs per sequence and the
    statistics' names."""
    from cvtstream.synth.realism import real_statistics, sequence_images, statistic_names

    key = {
        "files": {name: len(files) for name, files in sequence_images(root).items()},
        "statistics": statistic_names(),
    }
    cache = out / REAL_CACHE
    if cache.exists():
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            seqs: dict[str, dict[str, Any]] = cached["sequences"]
            return seqs
    t0 = time.perf_counter()
    seqs = {
        name: {"images": st["images"], "mean": st["mean"], "std": st["std"]}
        for name, st in real_statistics(root).items()
    }
    out.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps({"key": key, "seconds": time.perf_counter() - t0,
                                 "sequences": seqs}, indent=1))  # fmt: skip
    return seqs


def _cut(scan: Any, ground: float | Literal["fit", "pose"]) -> float | Literal["fit"]:
    """The height cut of one simulated sweep: ``pose`` cuts level in the sensor frame at the
    sensor's true height above the road (its ground-truth z), as the real images were cut at
    KITTI's 1.73 m, so the mount's tilt lifts the far ground into the image as the real
    car's does; ``fit`` cuts against a plane fitted to the sweep."""
    if ground == "pose":
        return float(scan.pose[2, 3])
    return ground


def simulated_set_statistics(
    world: str,
    sessions: int,
    scans: int,
    seed: int,
    ground: float | Literal["fit", "pose"] = "pose",
) -> dict[str, Any]:
    """Write ``sessions`` HDL-64E sessions of ``scans`` sweeps in ``world``, render every sweep
    as the real images were and pool the statistics of all sessions (persistence within a
    session only)."""
    from cvtstream.sources.scans import read_scans
    from cvtstream.synth import FleetConfig, write_fleet
    from cvtstream.synth.realism import image_statistics, render_bev_density

    if world == ROUTE_WORLD:  # the realistic world around KITTI 00's own route
        span = 4541 // sessions
        frames = tuple(f"{k * span}-{k * span + scans - 1}" for k in range(sessions))
        config = FleetConfig(route=BEVPLACE / "00" / "pose.txt", frames=frames,
                             sensor="hdl64e", seed=seed, world="realistic")  # fmt: skip
    else:
        config = FleetConfig(
            sessions=sessions, scans_per_session=scans, sensor="hdl64e", seed=seed, world=world
        )
    per: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        logs = write_fleet(tmp, config)
        t1 = time.perf_counter()
        for log in logs:
            images = (render_bev_density(s.points, _cut(s, ground)) for s in read_scans(log.path))
            for name, values in image_statistics(images)["per_image"].items():
                per.setdefault(name, []).extend(values)
    t2 = time.perf_counter()
    mean, std = {}, {}
    for name, values in per.items():
        arr = np.asarray(values, dtype=np.float64)
        arr = arr[np.isfinite(arr)]
        mean[name], std[name] = float(arr.mean()), float(arr.std())
    return {
        "world": world,
        "sessions": sessions,
        "scans_per_session": scans,
        "seed": seed,
        "ground": ground,
        "images": len(per["occupied pixels"]),
        "mean": mean,
        "std": std,
        "write_s": t1 - t0,
        "render_s": t2 - t1,
    }


def _value(name: str, v: float) -> str:
    return f"{v:,.0f}" if name == "occupied pixels" else f"{v:.1%}"


def _delta(name: str, d: float) -> str:
    return f"{d:+,.0f}" if name == "occupied pixels" else f"{100 * d:+.1f} pp"


def _verdict(name: str, v: float, lo: float, hi: float) -> dict[str, Any]:
    """Whether ``v`` lies in the real spread [lo, hi]; else how far out, absolute and relative
    to the bound it misses."""
    if lo <= v <= hi:
        return {"within": True, "side": None, "miss": 0.0, "relative": 0.0, "text": "within"}
    side, bound = ("below min", lo) if v < lo else ("above max", hi)
    miss = abs(v - bound)
    rel = miss / abs(bound) if bound else math.inf
    digits = 2 if 100 * miss < 0.05 else 1  # "+0.0 pp above max" would read as within
    unit = f"{miss:,.0f}" if name == "occupied pixels" else f"{100 * miss:.{digits}f} pp"
    return {"within": False, "side": side, "miss": miss, "relative": rel,
            "text": f"+{unit} {side} (+{rel:.{0 if rel >= 0.01 else 1}%})"}  # fmt: skip


def realism_against_real(
    worlds: tuple[str, ...] | list[str] = REAL_SET_WORLDS,
    sessions: int = 3,
    scans: int = 60,
    seed: int = 1,
    out: Path = REPO / "benchmarks" / "out",
    ground: float | Literal["fit", "pose"] = "pose",
    info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Simulated HDL-64E sweeps of each world against the 13,064 real KITTI bird's-eye images.

    Returns the real sequences' statistics (``real``), their spread (``spread``: min and max
    of the sequences' means), 00 against 02, 05 and 06 (``real_00_minus``: differences of the
    means), each world's statistics (``simulated``), its verdict per statistic against the
    spread (``verdict``), the markdown table (``table``) and the sentence above it
    (``header``: when, where, what; ``info`` is :func:`common.machine`'s, taken here when not
    given). Empty when the real set is missing. Writes ``synth_vs_real_set.md`` and ``.json``
    to ``out``."""
    from cvtstream.synth.realism import statistic_names

    if not BEVPLACE.exists():
        print(f"skipping realism against the real set: {BEVPLACE} is missing")
        return {}
    t0 = time.perf_counter()
    real = real_set_statistics(out)
    t_real = time.perf_counter() - t0
    names = statistic_names()
    seqs = sorted(real)
    spread = {n: {"min": min(real[q]["mean"][n] for q in seqs),
                  "max": max(real[q]["mean"][n] for q in seqs)} for n in names}  # fmt: skip
    ref = seqs[0]
    minus = {q: {n: real[ref]["mean"][n] - real[q]["mean"][n] for n in names} for q in seqs[1:]}
    sim = {w: simulated_set_statistics(w, sessions, scans, seed, ground) for w in worlds}
    verdict = {
        w: {n: _verdict(n, sim[w]["mean"][n], spread[n]["min"], spread[n]["max"]) for n in names}
        for w in worlds
    }
    head = [
        "statistic",
        *(f"real {q}" for q in seqs),
        "real spread [min, max]",
        f"{ref} − " + " / ".join(seqs[1:]),
        *worlds,
        *(f"{w} against the spread" for w in worlds),
    ]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for n in names:
        cells = [n, *(_value(n, real[q]["mean"][n]) for q in seqs)]
        cells.append(f"[{_value(n, spread[n]['min'])}, {_value(n, spread[n]['max'])}]")
        cells.append(" / ".join(_delta(n, minus[q][n]) for q in seqs[1:]))
        cells += [_value(n, sim[w]["mean"][n]) for w in worlds]
        cells += [verdict[w][n]["text"] for w in worlds]
        lines.append("| " + " | ".join(cells) + " |")
    within = {w: sum(v["within"] for v in verdict[w].values()) for w in worlds}
    result = {
        "config": {"worlds": list(worlds), "sessions": sessions, "scans_per_session": scans,
                   "seed": seed, "ground": ground, "sensor": "hdl64e"},
        "real": real,
        "spread": spread,
        "real_00_minus": minus,
        "simulated": sim,
        "verdict": verdict,
        "within": within,
        "statistics": names,
        "table": lines,
        "real_s": t_real,
        "seconds": time.perf_counter() - t0,
    }  # fmt: skip
    if info is None:
        from common import machine

        info = machine("numpy", "mcap", "zstandard")
    result["machine"] = info
    result["header"] = real_set_header(result, info)
    out.mkdir(parents=True, exist_ok=True)
    (out / "synth_vs_real_set.md").write_text("\n".join([result["header"], "", *lines]) + "\n")
    (out / "synth_vs_real_set.json").write_text(json.dumps(result, indent=1))
    return result


def real_set_header(against: dict[str, Any], info: dict[str, Any]) -> str:
    """The sentence above the table against the real set: when, where, what was simulated."""
    c = against["config"]
    real = against["real"]
    counts = ", ".join(f"{q}: {real[q]['images']:,}" for q in sorted(real))
    sims = "; ".join(
        f"{w} {s['images']} sweeps (write {s['write_s']:.0f} s, render {s['render_s']:.0f} s)"
        for w, s in against["simulated"].items()
    )
    return (
        f"Against the real image set, measured {info['date_utc']} UTC on "
        f"`{info['cpu_model']}`, cvtstream `{info['git_head']}`: real bevplace-kitti images "
        f"({counts}); simulated HDL-64E, seed {c['seed']}, {c['sessions']} sessions x "
        f"{c['scans_per_session']} sweeps per world, ground {c['ground']!r}: {sims}; "
        f"{against['seconds']:.0f} s in all. Means over images; shares of pixels in %."
    )


def _shown(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def _against_real_set(args: argparse.Namespace, info: dict[str, Any]) -> dict[str, Any]:
    return realism_against_real(args.worlds, args.realism_sessions, args.realism_scans,
                                args.seed, args.out, ground=args.ground, info=info)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40, help="sweeps per measurement")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sensors", nargs="+", default=list(SENSORS), choices=SENSORS)
    parser.add_argument("--worlds", nargs="+", default=list(REAL_SET_WORLDS),
                        choices=REAL_SET_WORLDS,
                        help=f"{ROUTE_WORLD}: against the real image set only")  # fmt: skip
    parser.add_argument("--no-speed", action="store_true", help="the realism parts only")
    parser.add_argument(
        "--realism-only",
        action="store_true",
        help="only the realism against the real image set (no speed, no one-scan realism)",
    )
    parser.add_argument(
        "--no-real-set", action="store_true", help="skip the realism against the real image set"
    )
    parser.add_argument(
        "--realism-sessions", type=int, default=3, help="sessions per world against the real set"
    )
    parser.add_argument(
        "--realism-scans", type=int, default=60, help="sweeps per session against the real set"
    )
    parser.add_argument("--ground", choices=["pose", "fit"], default="pose",
                        help="cut sweeps level at the true sensor height, or against a "
                        "plane fitted to each")  # fmt: skip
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
    if args.realism_only:
        only = _against_real_set(args, info)
        if only:
            print(only["header"], "", *only["table"], sep="\n")
            print(f"({only['seconds']:.1f} s; {_shown(args.out / 'synth_vs_real_set.md')})")
        return 0
    keys = [(n, w) for n in args.sensors for w in args.worlds if w in WORLDS]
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
    against: dict[str, Any] = {}
    if not args.no_real_set:
        against = _against_real_set(args, info)
    if against:
        lines += ["", against["header"], "", *against["table"]]
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "synth_results.md").write_text(table + "\n")
    (args.out / "synth_results.json").write_text(
        json.dumps(
            {"machine": info, "runs": runs, "realism": columns, "real_set": against}, indent=1
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
