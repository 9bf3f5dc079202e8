"""Ingest benchmark: how fast scans come out of a ROS 2 MCAP log, and at what memory cost.

Generates (once, reused while the parameters match) a zstd-chunked session log of at least
``--gb`` GB of synthetic 120k-point LiDAR clouds at 10 Hz with a pose per scan, written with
:class:`cvtstream.sources.session_writer.SessionWriter`. Then measures four ways of reading it,
each run in a fresh subprocess (so peak RSS belongs to one measurement), ``--repeat`` times,
interleaved (A B C D A B C D ...), and reports medians:

* ``decompress``: read every chunk named by the summary's chunk indexes and zstd-decompress it.
  Nothing else (no CRC, no record parsing): the floor any reader of this file pays.
* ``messages``: ``McapLog(path).messages()``, touching ``len(m.data)`` of every message.
* ``read_scans``: ``read_scans(path)`` with ``poses="auto"``: points decoded to float32 [N, 4]
  and a pose interpolated for every scan.
* ``mcap-package``: what a user would write with the plain mcap packages:
  ``make_reader(...).iter_decoded_messages(log_time_order=True)`` with the ROS 2 decoder, and
  ``np.frombuffer(...).reshape(N, 4)`` on each PointCloud2's data.

Run ``python benchmarks/bench_ingest.py`` (or ``make bench``). Results go to ``--out``:
``ingest_results.md`` (the table) and ``ingest_results.json`` (every run, the machine).
``--profile N`` instead profiles ``read_scans`` over the first N scans with cProfile.

Units: GB and MB are 10^9 and 10^6 bytes; RSS is ``ru_maxrss`` (KiB on Linux) in MB.
This is a benchmark, not a test: the RSS budget check only prints PASS or FAIL.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import itertools
import json
import os
import platform
import pstats
import resource
import statistics
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from cvtstream import hardware

REPO = Path(__file__).resolve().parent.parent

#: Bump when the generated data changes, so an old log is not reused.
GENERATOR_VERSION = 1
LOG_NAME = "ingest.mcap"
SIDECAR_NAME = "ingest.json"
BENCHMARKS = ("decompress", "messages", "read_scans", "mcap-package")
RSS_BUDGET_MB = 300.0
RATE_HZ = 10
BEAMS = 64
START_NS = 1_700_000_000_000_000_000
SPEED_MPS = 8.0
SENSOR_HEIGHT_M = 1.8
MAX_RANGE_M = 120.0
BASE_IMAGES = 6
BASE_SPACING_M = 12.0

MB = 1e6
GB = 1e9


# --------------------------------------------------------------------------- synthetic scene
def _street_boxes(rng: np.random.Generator, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes of a street along +x: building blocks, parked cars, poles.

    Returns (boxes [K, 2, 3] of min/max corners, reflectivity [K]).
    """
    boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
    refl: list[float] = []
    for side in (-1.0, 1.0):
        x = -60.0
        while x < length_m + 60.0:  # building blocks with varying setback, width and height
            width = float(rng.uniform(12.0, 30.0))
            setback = float(rng.uniform(9.0, 13.0))
            depth = float(rng.uniform(10.0, 20.0))
            height = float(rng.uniform(6.0, 25.0))
            y0, y1 = sorted((side * setback, side * (setback + depth)))
            boxes.append(((x, y0, 0.0), (x + width - rng.uniform(0.0, 3.0), y1, height)))
            refl.append(float(rng.uniform(0.25, 0.6)))
            x += width
        x = -50.0
        while x < length_m + 50.0:  # parked cars, some gaps
            x += float(rng.uniform(5.5, 12.0))
            if rng.random() < 0.3:
                continue
            y = side * float(rng.uniform(5.8, 6.6))
            boxes.append(((x, y - 0.9, 0.15), (x + 4.5, y + 0.9, 1.5)))
            refl.append(float(rng.uniform(0.1, 0.9)))
        for x in np.arange(-40.0, length_m + 40.0, 25.0):  # poles
            y = side * 7.6
            boxes.append(((x, y - 0.15, 0.0), (x + 0.3, y + 0.15, 6.0)))
            refl.append(0.7)
    return np.asarray(boxes, dtype=np.float64), np.asarray(refl, dtype=np.float64)


def _beam_directions(points: int) -> tuple[np.ndarray, int]:
    """Unit ray directions [points, 3] of a 64-beam spinning LiDAR, azimuth-major order."""
    azimuths = -(-points // BEAMS)
    elevation = np.deg2rad(np.linspace(2.0, -24.8, BEAMS))
    azimuth = np.linspace(0.0, 2.0 * np.pi, azimuths, endpoint=False)
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # [azimuths, beams]
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return dirs.reshape(-1, 3)[:points], azimuths


def _range_image(
    origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, refl: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene (ground plane z=0 plus boxes) from ``origin``: (range, intensity).

    Range is 0 for no return (beyond MAX_RANGE_M or into the sky), as organized drivers do.
    """
    n = dirs.shape[0]
    best = np.full(n, np.inf)
    surface_refl = np.zeros(n)
    cos_inc = np.ones(n)
    down = dirs[:, 2] < -1e-9
    t_ground = np.where(down, -origin[2] / np.where(down, dirs[:, 2], -1.0), np.inf)
    hit = t_ground < best
    best[hit] = t_ground[hit]
    surface_refl[hit] = 0.12
    cos_inc[hit] = -dirs[hit, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
    for (lo, hi), r in zip(boxes, refl, strict=True):
        with np.errstate(invalid="ignore"):
            t0 = (lo - origin) * inv
            t1 = (hi - origin) * inv
        t_near = np.nanmax(np.minimum(t0, t1), axis=1)
        t_far = np.nanmin(np.maximum(t0, t1), axis=1)
        hit = (t_near <= t_far) & (t_near > 0.0) & (t_near < best)
        if not hit.any():
            continue
        best[hit] = t_near[hit]
        surface_refl[hit] = r
        # The face hit is the axis whose slab entry is latest: its normal is that axis.
        entry = np.minimum(t0[hit], t1[hit])
        axis = np.nanargmax(entry, axis=1)
        cos_inc[hit] = np.abs(dirs[hit][np.arange(axis.size), axis])
    valid = np.isfinite(best) & (best <= MAX_RANGE_M)
    rng_m = np.where(valid, best, 0.0)
    intensity = np.where(
        valid, 255.0 * surface_refl * (0.3 + 0.7 * cos_inc) / (1.0 + rng_m / 60.0), 0.0
    )
    return rng_m, intensity


def _yaw_matrix(yaw: float, tx: float, ty: float, tz: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [tx, ty, tz]
    return m


class _CloudMaker:
    """A handful of precomputed range images; each scan perturbs one slightly."""

    def __init__(self, points: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        scene_rng = np.random.default_rng(seed + 1)
        self.dirs, _ = _beam_directions(points)
        boxes, refl = _street_boxes(scene_rng, BASE_IMAGES * BASE_SPACING_M)
        self.images = [
            _range_image(
                np.array([i * BASE_SPACING_M, 0.0, SENSOR_HEIGHT_M]), self.dirs, boxes, refl
            )
            for i in range(BASE_IMAGES)
        ]

    def cloud(self, scan: int) -> np.ndarray:
        """float32 [points, 4]: x, y, z, intensity of scan number ``scan``."""
        rng = self.rng
        ranges, intensity = self.images[(scan // RATE_HZ) % len(self.images)]
        valid = ranges > 0.0
        valid &= rng.random(ranges.size) > 0.005  # random dropouts
        r = np.where(valid, ranges + rng.normal(0.0, 0.015, ranges.size), 0.0)
        yaw = float(rng.normal(0.0, np.deg2rad(0.3)))
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shift = rng.normal(0.0, 0.03, 3)
        xyz = (self.dirs * r[:, None]) @ rot.T + np.where(valid[:, None], shift, 0.0)
        inten = np.where(
            valid, np.clip(np.rint(intensity + rng.normal(0.0, 1.5, r.size)), 0, 255), 0
        )
        out = np.empty((r.size, 4), dtype=np.float32)
        out[:, :3] = xyz
        out[:, 3] = inten
        return out


def _pose(scan: int) -> np.ndarray:
    """world_from_lidar: driving along +x at SPEED_MPS, weaving a little."""
    t = scan / RATE_HZ
    return _yaw_matrix(
        0.05 * np.sin(0.2 * t),
        SPEED_MPS * t,
        0.8 * np.sin(0.1 * t),
        SENSOR_HEIGHT_M + 0.02 * np.sin(1.3 * t),
    )


def _log_params(gb: float, points: int, seed: int) -> dict[str, Any]:
    return {
        "generator_version": GENERATOR_VERSION,
        "gb": gb,
        "points": points,
        "seed": seed,
        "rate_hz": RATE_HZ,
        "beams": BEAMS,
        "point_step": 16,
        "compression": "zstd",
        "chunk_size": 4 * 1024 * 1024,
    }


def _chunk_stats(path: Path) -> dict[str, int]:
    from cvtstream.sources.mcap_log import McapLog

    log = McapLog(path)
    assert log.summary is not None and log.mode == "indexed", log.summary_problem
    idx = log.summary.chunk_indexes
    stats = log.summary.statistics
    return {
        "chunks": len(idx),
        "compressed_bytes": sum(c.compressed_size for c in idx),
        "uncompressed_bytes": sum(c.uncompressed_size for c in idx),
        "messages": stats.message_count if stats is not None else -1,
    }


def reusable_log(out: Path, params: dict[str, Any]) -> dict[str, Any] | None:
    """The sidecar of a log already in ``out`` generated with ``params``, else None."""
    path, sidecar = out / LOG_NAME, out / SIDECAR_NAME
    if not (path.is_file() and sidecar.is_file()):
        return None
    try:
        meta: dict[str, Any] = json.loads(sidecar.read_text())
    except (OSError, ValueError):
        return None
    if meta.get("params") != params or meta.get("file_bytes") != path.stat().st_size:
        return None
    return meta


def generate_log(out: Path, gb: float, points: int, seed: int) -> None:
    """Write the benchmark log and its sidecar (run in a subprocess: see ``ensure_log``)."""
    from cvtstream.sources.session_writer import SessionWriter

    path, sidecar = out / LOG_NAME, out / SIDECAR_NAME
    sidecar.unlink(missing_ok=True)
    target = int(gb * GB)
    print(f"generating {path}: >= {target / GB:.3f} GB of {points}-point clouds at {RATE_HZ} Hz")
    t0 = time.perf_counter()
    maker = _CloudMaker(points, seed)
    t_scene = time.perf_counter() - t0
    scans = 0
    with SessionWriter(path, lidar_topic="/lidar/points", frame_id="lidar") as writer:
        while writer.temp_path.stat().st_size < target:
            stamp = START_NS + scans * 1_000_000_000 // RATE_HZ
            writer.write_scan(stamp, maker.cloud(scans), _pose(scans))
            scans += 1
            if scans % 100 == 0:
                size = writer.temp_path.stat().st_size
                print(f"  {scans} scans, {size / GB:.3f} GB, {time.perf_counter() - t0:.0f} s")
    elapsed = time.perf_counter() - t0
    chunks = _chunk_stats(path)
    meta = {
        "params": _log_params(gb, points, seed),
        "file_bytes": path.stat().st_size,
        "scans": scans,
        "duration_s": scans / RATE_HZ,
        "cloud_payload_bytes": scans * points * 16,
        "generate_s": round(elapsed, 1),
        "scene_s": round(t_scene, 1),
        **chunks,
        "zstd_ratio": chunks["uncompressed_bytes"] / chunks["compressed_bytes"],
    }
    sidecar.write_text(json.dumps(meta, indent=2) + "\n")
    print(f"generated in {elapsed:.0f} s (scene {t_scene:.1f} s)")


def ensure_log(out: Path, gb: float, points: int, seed: int) -> tuple[Path, dict[str, Any]]:
    """The benchmark log, generated unless one with the same parameters is already there.

    Generation runs in a subprocess so this process stays small: on Linux a child's
    ``ru_maxrss`` starts from its parent's peak RSS (it survives fork/vfork + exec).
    """
    params = _log_params(gb, points, seed)
    meta = reusable_log(out, params)
    if meta is not None:
        print(f"reusing {out / LOG_NAME} ({meta['file_bytes'] / GB:.3f} GB, {meta['scans']} scans)")
        return out / LOG_NAME, meta
    cmd = [sys.executable, str(Path(__file__).resolve()), "--generate", "--out", str(out)]
    cmd += ["--gb", repr(gb), "--points", str(points), "--seed", str(seed)]
    subprocess.run(cmd, check=True)
    meta = reusable_log(out, params)
    if meta is None:
        raise RuntimeError(f"generation did not leave a usable {out / LOG_NAME}")
    return out / LOG_NAME, meta


# --------------------------------------------------------------------------- measurements
def _bench_decompress(path: Path) -> dict[str, int]:
    """Read and zstd-decompress every chunk the summary indexes; nothing more."""
    import zstandard

    from cvtstream.sources.mcap_log import McapLog

    log = McapLog(path)
    assert log.summary is not None
    chunks = sorted(log.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    decompressor = zstandard.ZstdDecompressor()
    total = 0
    with path.open("rb") as f:
        for index in chunks:
            f.seek(index.chunk_start_offset + 9)  # opcode + record length
            body = memoryview(f.read(index.chunk_length - 9))
            _start, _end, usize, _crc, name_len = struct.unpack_from("<QQQII", body, 0)
            pos = 32 + name_len
            compression = bytes(body[32:pos]).decode()
            assert compression == "zstd", compression
            (records_len,) = struct.unpack_from("<Q", body, pos)
            data = decompressor.decompress(body[pos + 8 : pos + 8 + records_len], usize)
            total += len(data)
    return {"chunks": len(chunks), "uncompressed_bytes": total}


def _bench_messages(path: Path) -> dict[str, int]:
    from cvtstream.sources.mcap_log import McapLog

    messages = clouds = payload = 0
    for m in McapLog(path).messages():
        messages += 1
        payload += len(m.data)
        if m.schema is not None and m.schema.name == "sensor_msgs/msg/PointCloud2":
            clouds += 1
    return {"messages": messages, "scans": clouds, "payload_bytes": payload}


def _bench_read_scans(path: Path) -> dict[str, int]:
    from cvtstream.sources.scans import read_scans

    reader = read_scans(path, poses="auto")
    scans = points = with_pose = 0
    for scan in reader:
        scans += 1
        points += scan.points.shape[0]
        with_pose += scan.pose is not None
    report = reader.report.logs[0]
    return {
        "scans": scans,
        "points": points,
        "with_pose": with_pose,
        "messages": report.messages,
        "report_scans": report.scans,
        "damage": len(report.damage),
    }


def _bench_mcap_package(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    messages = scans = points = 0
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _channel, _message, decoded in reader.iter_decoded_messages(
            log_time_order=True
        ):
            messages += 1
            if schema is not None and schema.name == "sensor_msgs/msg/PointCloud2":
                pts = np.frombuffer(decoded.data, dtype="<f4").reshape(
                    decoded.width * decoded.height, decoded.point_step // 4
                )[:, :4]
                scans += 1
                points += pts.shape[0]
    return {"messages": messages, "scans": scans, "points": points}


_BENCH: dict[str, Callable[[Path], dict[str, int]]] = {
    "decompress": _bench_decompress,
    "messages": _bench_messages,
    "read_scans": _bench_read_scans,
    "mcap-package": _bench_mcap_package,
}


def _maxrss_bytes() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024


#: What each measurement imports before its clock starts (what a process doing only that
#: would have loaded); their memory is in its peak RSS, and is reported as rss_start_mb.
_IMPORTS: dict[str, tuple[str, ...]] = {
    "decompress": ("zstandard", "cvtstream.sources.mcap_log"),
    "messages": ("zstandard", "cvtstream.sources.mcap_log"),
    "read_scans": ("zstandard", "cvtstream.sources.scans"),
    "mcap-package": ("mcap.reader", "mcap_ros2.decoder"),
}


def _proc_status_bytes(key: str) -> int:
    """A memory line of /proc/self/status (Linux) in bytes, -1 where there is none.

    ``VmHWM`` is the peak RSS of this process's own address space: unlike ``ru_maxrss`` it does
    not start from the parent's peak, so it cross-checks the number reported.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return -1


def run_child(name: str, path: Path) -> None:
    """Inside the fresh subprocess: import, then time one measurement; JSON on stdout."""
    import importlib

    for module in _IMPORTS[name]:
        importlib.import_module(module)
    rss_start = _proc_status_bytes("VmRSS")
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    counts = _BENCH[name](path)
    wall = time.perf_counter() - t0
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    result = {
        "name": name,
        "wall_s": wall,
        "cpu_s": cpu,
        "peak_rss_mb": _maxrss_bytes() / MB,
        "vm_hwm_mb": _proc_status_bytes("VmHWM") / MB,
        "rss_start_mb": rss_start / MB,
        "counts": counts,
    }
    print(json.dumps(result))


def measure(name: str, path: Path) -> dict[str, Any]:
    load = os.getloadavg()[0]
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", name, str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    result["loadavg_1m_before"] = load
    return result


# --------------------------------------------------------------------------- reporting
def _version(dist: str) -> str:
    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def code_version() -> dict[str, Any]:
    """Which code was measured: git HEAD, whether the reader's sources differ from it, a hash."""
    import hashlib

    def git(*args: str) -> str:
        try:
            proc = subprocess.run(
                ["git", *args], cwd=REPO, capture_output=True, text=True, check=False
            )
        except OSError:
            return ""
        return proc.stdout.strip() if proc.returncode == 0 else ""

    digest = hashlib.sha256()
    for source in sorted((REPO / "cvtstream").rglob("*.py")):
        digest.update(source.relative_to(REPO).as_posix().encode() + b"\0" + source.read_bytes())
    return {
        "git_head": git("rev-parse", "--short", "HEAD") or "unknown",
        "cvtstream_changed_vs_head": bool(git("status", "--porcelain", "--", "cvtstream")),
        "cvtstream_sha256": digest.hexdigest()[:16],
    }


def machine_info() -> dict[str, Any]:
    model = hardware.detect().model_name
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / GB
    except (ValueError, OSError):
        mem_gb = float("nan")
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gb": round(mem_gb, 1),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "mcap": _version("mcap"),
        "mcap-ros2-support": _version("mcap-ros2-support"),
        "zstandard": _version("zstandard"),
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
    }


def summarise(runs: list[dict[str, Any]], file_bytes: int, scans: int) -> dict[str, Any]:
    walls = [r["wall_s"] for r in runs]
    wall = statistics.median(walls)
    return {
        "runs": len(runs),
        "wall_s_median": wall,
        "wall_s_min": min(walls),
        "wall_s_max": max(walls),
        "cpu_s_median": statistics.median(r["cpu_s"] for r in runs),
        "mb_per_s": file_bytes / MB / wall,
        "scans_per_s": scans / wall,
        "peak_rss_mb_max": max(r["peak_rss_mb"] for r in runs),
        "peak_rss_mb_median": statistics.median(r["peak_rss_mb"] for r in runs),
        "rss_start_mb_median": statistics.median(r["rss_start_mb"] for r in runs),
    }


def markdown_table(summary: dict[str, dict[str, Any]]) -> str:
    floor = summary["decompress"]["wall_s_median"]
    lines = [
        "| benchmark | wall s, median (min–max) | CPU s, median | MB/s of file | scans/s "
        "| peak RSS MB (max) | RSS after imports MB | × decompress |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in BENCHMARKS:
        s = summary[name]
        lines.append(
            f"| {name} | {s['wall_s_median']:.2f} ({s['wall_s_min']:.2f}–{s['wall_s_max']:.2f}) "
            f"| {s['cpu_s_median']:.2f} | {s['mb_per_s']:.0f} | {s['scans_per_s']:.0f} "
            f"| {s['peak_rss_mb_max']:.0f} | {s['rss_start_mb_median']:.0f} "
            f"| {s['wall_s_median'] / floor:.2f} |"
        )
    return "\n".join(lines)


def _check_counts(name: str, counts: dict[str, int], meta: dict[str, Any]) -> None:
    """A benchmark that read less than the log holds measures nothing: fail loudly."""
    expect_scans = meta["scans"]
    if name == "decompress":
        ok = counts["uncompressed_bytes"] == meta["uncompressed_bytes"]
    elif name == "messages":
        ok = counts["scans"] == expect_scans and counts["messages"] == meta["messages"]
    elif name == "read_scans":
        ok = (
            counts["scans"] == expect_scans
            and counts["with_pose"] == expect_scans
            and counts["points"] == expect_scans * meta["params"]["points"]
        )
    else:
        ok = counts["scans"] == expect_scans and counts["messages"] == meta["messages"]
    if not ok:
        raise RuntimeError(f"{name} read an unexpected amount: {counts} (log: {meta})")


def warm_page_cache(path: Path) -> float:
    """Read the file once so every measurement sees the same (cached) state."""
    t0 = time.perf_counter()
    buf = bytearray(1 << 20)  # small: this process's peak RSS is inherited by the children
    with path.open("rb", buffering=0) as f:
        while f.readinto(buf):
            pass
    return time.perf_counter() - t0


def profile_read_scans(path: Path, scans: int, out: Path) -> None:
    from cvtstream.sources.scans import read_scans

    profiler = cProfile.Profile()
    t0 = time.perf_counter()
    profiler.enable()
    n = sum(1 for _ in itertools.islice(read_scans(path, poses="auto"), scans))
    profiler.disable()
    wall = time.perf_counter() - t0
    buf = io.StringIO()
    stats = pstats.Stats(profiler, stream=buf)
    buf.write(f"read_scans, first {n} scans of {path}: {wall:.2f} s under cProfile\n")
    stats.sort_stats("tottime").print_stats(20)
    stats.sort_stats("cumulative").print_stats(25)
    text = buf.getvalue()
    print(text)
    (out / "profile_read_scans.txt").write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--gb", type=float, default=1.05, help="target log size in GB (10^9 B)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each measurement")
    parser.add_argument("--points", type=int, default=120_000, help="points per cloud")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--only", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS), help="a subset"
    )
    parser.add_argument(
        "--profile", type=int, metavar="N", help="cProfile read_scans over N scans and stop"
    )
    parser.add_argument("--generate", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child", nargs=2, metavar=("NAME", "LOG"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child:
        run_child(args.child[0], Path(args.child[1]))
        return 0
    if args.repeat < 1 or args.points < 1 or args.gb <= 0:
        parser.error("--repeat and --points must be >= 1, --gb > 0")

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.generate:
        generate_log(out, args.gb, args.points, args.seed)
        return 0
    machine = machine_info()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in machine.items()))
    code = code_version()
    print("code: " + ", ".join(f"{k}={v}" for k, v in code.items()))
    path, meta = ensure_log(out, args.gb, args.points, args.seed)
    file_bytes = meta["file_bytes"]
    print(
        f"log: {path} {file_bytes / GB:.3f} GB, {meta['scans']} scans ({meta['duration_s']:.0f} s "
        f"at {RATE_HZ} Hz), {meta['messages']} messages, {meta['chunks']} chunks; "
        f"zstd ratio {meta['zstd_ratio']:.2f} "
        f"({meta['uncompressed_bytes'] / GB:.3f} GB of records in chunks)"
    )
    if args.profile:
        profile_read_scans(path, args.profile, out)
        return 0

    print(f"page cache warm-up read: {warm_page_cache(path):.1f} s")
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in args.only}
    for rep in range(args.repeat):
        for name in args.only:
            result = measure(name, path)
            _check_counts(name, result["counts"], meta)
            runs[name].append(result)
            print(
                f"  [{rep + 1}/{args.repeat}] {name:13s} {result['wall_s']:7.2f} s wall "
                f"{result['cpu_s']:7.2f} s cpu  peak RSS {result['peak_rss_mb']:6.0f} MB "
                f"(load {result['loadavg_1m_before']:.2f})",
                flush=True,
            )

    parent_peak = _maxrss_bytes() / MB
    inherited = [
        f"{r['name']}#{i + 1}"
        for rs in runs.values()
        for i, r in enumerate(rs)
        if r["vm_hwm_mb"] > 0 and r["peak_rss_mb"] > r["vm_hwm_mb"] * 1.02
    ]
    if inherited:
        print(f"warning: ru_maxrss above the child's own VmHWM (inherited?): {inherited}")
    summary = {name: summarise(r, file_bytes, meta["scans"]) for name, r in runs.items()}
    ratios: dict[str, float] = {}
    if {"read_scans", "decompress"} <= summary.keys():
        ratios["read_scans / decompress"] = (
            summary["read_scans"]["wall_s_median"] / summary["decompress"]["wall_s_median"]
        )
    if {"read_scans", "mcap-package"} <= summary.keys():
        ratios["read_scans / mcap-package"] = (
            summary["read_scans"]["wall_s_median"] / summary["mcap-package"]["wall_s_median"]
        )
    budget: dict[str, Any] = {}
    if "read_scans" in summary:
        peak = summary["read_scans"]["peak_rss_mb_max"]
        budget = {"limit_mb": RSS_BUDGET_MB, "peak_mb": peak, "pass": peak < RSS_BUDGET_MB}

    heading = (
        f"Ingest benchmark, {machine['date_utc']} UTC: {machine['cpu_model']}, "
        f"{machine['cores']} cores, Python {machine['python']}, numpy {machine['numpy']}, "
        f"mcap {machine['mcap']}, mcap-ros2-support {machine['mcap-ros2-support']}, "
        f"zstandard {machine['zstandard']}; cvtstream at {code['git_head']}"
        f"{' (+ uncommitted changes)' if code['cvtstream_changed_vs_head'] else ''}.\n\n"
        f"Log: {file_bytes / GB:.3f} GB, {meta['scans']} scans of {args.points} points at "
        f"{RATE_HZ} Hz with a pose each, {meta['chunks']} zstd chunks, "
        f"compression ratio {meta['zstd_ratio']:.2f}. {args.repeat} runs each, interleaved, "
        "each in a fresh process, page cache warm.\n"
    )
    text = heading + "\n"
    if set(BENCHMARKS) <= summary.keys():
        text += markdown_table(summary) + "\n"
    text += "".join(f"\n{k}: {v:.2f}" for k, v in ratios.items())
    if budget:
        verdict = "PASS" if budget["pass"] else "FAIL"
        text += (
            f"\n\nread_scans peak RSS {budget['peak_mb']:.0f} MB vs budget "
            f"{RSS_BUDGET_MB:.0f} MB: {verdict}"
        )
    print("\n" + text)
    (out / "ingest_results.md").write_text(text + "\n")
    raw = {
        "machine": machine,
        "code": code,
        "log": meta,
        "repeat": args.repeat,
        "summary": summary,
        "ratios": ratios,
        "rss_budget": budget,
        "parent_peak_rss_mb": parent_peak,
        "runs": runs,
    }
    (out / "ingest_results.json").write_text(json.dumps(raw, indent=2) + "\n")
    print(f"\nwrote {out / 'ingest_results.md'} and {out / 'ingest_results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
