"""Registration for verifying loop-closure candidates: small_gicp's GICP (through cvtstream's
wrapper, ``cvtstream/verification/registration.py``) against kiss-icp's point-to-point ICP.

cvtstream verifies a candidate (query scan against database scan) by registering the two
scans from the estimated relative yaw alone, no translation; this measures which library
gets the true pose back from such a guess, how well its own quality measure tells true
candidates from false ones, and what it costs.

**The pairs.** A simulated fleet (``cvtstream.synth``, 3 sessions x ``--scans`` scans,
``--sensor``, seed 5). Each of ``--pairs`` query scans of ``01-reverse`` and of ``02-lane``
(evenly spaced among those with a base scan within 10 m) is paired with its nearest
``00-base`` scan by ground-truth position; ``--pairs`` false pairs join a query scan with a
random base scan more than 50 m away. The simulated sweeps are not deskewed: every column is
cast from where the sensor was when it fired, so a cloud is centred on the sensor's pose in
the middle of the sweep, not at its stamp. The ground truth is therefore the relative pose
of the mid-sweep poses (halfway to the next scan's pose); at the stamps, reverse pairs would
be off by the distance driven in one sweep (about 0.9 m at 8.8 m/s) whatever the
registration does, so that count is printed too. The initial guess is the true relative yaw
plus a uniform error of +-5 deg (``--yaw-error``, seeded), no translation; false pairs get a
random yaw. Real: KITTI 08 frames 720 (database) and 1500 (query, driven the other way), from
``../shared/data/real`` when present, registered from ``--kitti-inits`` yaw guesses (true
yaw +-5 deg); its ground-truth translation is doubtful by about a metre (KITTI's poses are
the camera's), so success there is the rotation alone.

**The methods.** Both libraries see the same range band (cvtstream's 2-80 m) and downsample
with their own voxel grid. ``cvtstream``: the wrapper's ``prepare`` + ``register`` with the
default ``VerifySettings`` (as the wrapper stands when run: its sha256 is recorded), which
starts small_gicp from the yaw plus a translation found by bird's-eye correlation and runs a
wide GICP pass before the fine one. ``small_gicp, 1 pass``: the same wrapper with the offset
search and the wide pass off (``search_m=0``, ``coarse_m=inlier_m``): small_gicp's GICP alone
from the yaw-only guess (0.5 m voxels, 1 m correspondence distance, 30 iterations), the
library against the library. ``kiss-icp``: what its odometry does against its local map, with
the adaptive threshold replaced by a fixed one, as a verifier with no motion history must:
kiss-icp's voxel size for that range (max range / 100 = 0.8 m), the database scan into a
``VoxelHashMap`` at half a voxel (20 points per voxel), the query scan downsampled at half and
then 1.5 voxels, and ``Registration.align_points_to_map`` (500 iterations, convergence 1e-4)
with the correspondence distance 3 sigma and the Geman-McClure kernel sigma (as
``kiss_icp.KissICP.register_frame`` passes them), for sigma = 2 m (kiss-icp's initial
threshold) and sigma = 4 m (twice as wide, to give it a fair chance from a yaw-only guess).
kiss-icp reports no quality measure, so the wrapper's is computed for it: the share of
registered query points within 1 m of a database point (scipy's cKDTree over the map's
points, built when preparing) and the RMS distance of those.

**The figures.** Success on true pairs: rotation error <= 2 deg and translation error <=
0.5 m (KITTI: rotation only). Accepted: the wrapper's ``accepted`` on each method's result
and measure (kiss-icp counted as converged; it reports no such flag); "wrong": accepted true
pairs whose pose is not a success. Milliseconds per pair:
preparing both scans plus registering (with the quality measure), the median over pairs of
each pair's median over ``--repeat`` rounds, at 2 threads and at 1, and the process CPU time
at 1 thread (what load from other processes changes least). Each method and thread count
runs in a fresh process per round: kiss-icp fixes its thread count for the process at its
first registration (a static ``tbb::global_control``), and small_gicp's OpenMP threads and
kiss-icp's TBB threads in one process slow each other down (small_gicp at 2 threads by 4-6x
here). Accuracy is from the 2-thread runs (a difference at 1 thread is printed).

kiss-icp is not a cvtstream dependency: ``pip install kiss-icp``. Run
``.venv/bin/python benchmarks/bench_registration.py`` (about 5 min on 2 cores; ``--quick``
for a tiny run). Results: ``OUT/registration_results.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import pickle
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from common import machine

from cvtstream.sources.scans import Scan, read_scans
from cvtstream.synth import FleetConfig, sensors, write_fleet
from cvtstream.verification.registration import (
    Registration,
    VerifySettings,
    accepted,
    prepare,
    register,
    yaw_transform,
)

REPO = Path(__file__).resolve().parent.parent

SEED = 5
TRUE_WITHIN_M = 10.0
FALSE_BEYOND_M = 50.0
MAX_ROT_DEG = 2.0
MAX_TRANS_M = 0.5
KITTI = REPO.parent / "shared" / "data" / "real"
KITTI_DB, KITTI_QUERY = "kitti08_sessionA.mcap", "kitti08_sessionB_reverse_revisit.mcap"
KINDS = ("reverse", "lane", "false", "KITTI 08")

Matrix = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Pair:
    kind: str
    db: np.ndarray  # points, sensor frame
    query: np.ndarray
    truth: Matrix  # T_db_query; for false pairs unused
    init: Matrix
    stamp_truth: Matrix | None = None  # at the sweep stamps (simulated only)


@dataclass
class Outcome:
    """One method's result on one pair at one thread count."""

    transform: Matrix
    inlier_ratio: float
    fitness: float
    accepted: bool
    prepare_ms: list[float] = field(default_factory=list)
    register_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time, prepare + register
    sizes: tuple[int, int] = (0, 0)  # downsampled query, database points


# ----------------------------------------------------------------------------- the pairs


def _yaw_deg(t: Matrix) -> float:
    return math.degrees(math.atan2(t[1, 0], t[0, 0]))


def _mid_sweep(a: Matrix, b: Matrix) -> Matrix:
    """The pose halfway from ``a`` to ``b`` (planar motion: z and tilt kept from ``a``)."""
    ya, yb = math.radians(_yaw_deg(a)), math.radians(_yaw_deg(b))
    yaw = ya + math.remainder(yb - ya, 2 * math.pi) / 2
    pose = yaw_transform(math.degrees(yaw))
    pose[:3, 3] = (a[:3, 3] + b[:3, 3]) / 2
    pose[2, 3] = a[2, 3]
    return pose


def _errors(got: Matrix, want: Matrix) -> tuple[float, float]:
    """Rotation (deg) and translation (m) error of ``got`` against ``want``."""
    d = np.linalg.inv(want) @ got
    cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)
    return math.degrees(math.acos(cos)), float(np.linalg.norm(got[:3, 3] - want[:3, 3]))


def _evenly(items: list[int], count: int) -> list[int]:
    if len(items) <= count:
        return items
    return [items[round(i * (len(items) - 1) / (count - 1))] for i in range(count)]


def simulated_pairs(
    folder: Path, scans: int, sensor: str, pairs: int, yaw_error: float, rng: np.random.Generator
) -> tuple[list[Pair], dict[str, float]]:
    """True revisits of the reverse and lane sessions, and false pairs, from a fresh fleet."""
    t0 = time.perf_counter()
    write_fleet(folder, FleetConfig(sessions=3, scans_per_session=scans, sensor=sensor,
                                    seed=SEED))  # fmt: skip
    written = time.perf_counter() - t0
    logs: dict[str, list[Scan]] = {
        p.stem: [s for s in read_scans(p) if s.pose is not None]
        for p in sorted(folder.glob("*.mcap"))
    }
    mid = {name: [_mid_sweep(a.pose, b.pose) for a, b in itertools.pairwise(seq)]  # type: ignore[arg-type]
           for name, seq in logs.items()}  # fmt: skip
    base = logs["00-base"]
    base_xy = np.array([p[:2, 3] for p in mid["00-base"]])
    out: list[Pair] = []
    false_queries: list[Scan] = []
    for session, kind in (("01-reverse", "reverse"), ("02-lane", "lane")):
        queries = logs[session]
        gaps = [np.linalg.norm(base_xy - m[:2, 3], axis=1) for m in mid[session]]
        near = [i for i, g in enumerate(gaps) if g.min() <= TRUE_WITHIN_M]
        for i in _evenly(near, pairs):
            j = int(gaps[i].argmin())
            truth = np.linalg.inv(mid["00-base"][j]) @ mid[session][i]
            init = yaw_transform(_yaw_deg(truth) + rng.uniform(-yaw_error, yaw_error))
            stamp = np.linalg.inv(base[j].pose) @ queries[i].pose  # type: ignore[operator]
            out.append(Pair(kind, base[j].points, queries[i].points, truth, init, stamp))
        false_queries += [queries[i] for i in _evenly(list(range(len(gaps))), pairs)]
    for k in rng.choice(len(false_queries), min(pairs, len(false_queries)), replace=False):
        q = false_queries[int(k)]
        far = np.flatnonzero(np.linalg.norm(base_xy - q.pose[:2, 3], axis=1) > FALSE_BEYOND_M)
        if len(far):
            db = base[int(rng.choice(far))]
            out.append(Pair("false", db.points, q.points, np.eye(4),
                            yaw_transform(rng.uniform(-180, 180))))  # fmt: skip
    points = [len(p.query) for p in out] + [len(p.db) for p in out]
    return out, {"write_s": written, "points_median": float(np.median(points)),
                 "points_min": float(min(points)), "points_max": float(max(points))}  # fmt: skip


def kitti_pairs(inits: int, yaw_error: float, rng: np.random.Generator) -> list[Pair]:
    """The KITTI 08 reverse revisit from ``inits`` yaw guesses; none without ../shared."""
    db_path, q_path = KITTI / KITTI_DB, KITTI / KITTI_QUERY
    if not (db_path.exists() and q_path.exists()):
        print(f"note: {KITTI} not found, the KITTI 08 pair is skipped")
        return []
    db, q = next(iter(read_scans(db_path))), next(iter(read_scans(q_path)))
    truth = np.linalg.inv(db.pose) @ q.pose  # type: ignore[operator]
    out = []
    for _ in range(inits):
        init = yaw_transform(_yaw_deg(truth) + rng.uniform(-yaw_error, yaw_error))
        out.append(Pair("KITTI 08", db.points, q.points, truth, init))
    return out


# ----------------------------------------------------------------------------- the methods


def _crop(xyz: np.ndarray, settings: VerifySettings) -> np.ndarray:
    """cvtstream's range band, as ``prepare`` applies it."""
    pts = np.asarray(xyz, dtype=np.float64)[:, :3]
    r = np.sqrt(np.einsum("ij,ij->i", pts[:, :2], pts[:, :2]))
    keep = (r >= settings.min_range_m) & (r <= settings.max_range_m)
    return np.ascontiguousarray(pts[keep])


Method = Callable[[Pair, int], tuple[Outcome, float, float]]


def small_gicp_method(settings: VerifySettings) -> Method:
    def run(pair: Pair, threads: int) -> tuple[Outcome, float, float]:
        s = settings.model_copy(update={"threads": threads})
        t0 = time.perf_counter()
        target, source = prepare(pair.db, s), prepare(pair.query, s)
        t1 = time.perf_counter()
        reg = register(target, source, pair.init, s)
        t2 = time.perf_counter()
        out = Outcome(reg.transform, reg.inlier_ratio, reg.fitness, accepted(reg, s) is None,
                      sizes=(source.size, target.size))  # fmt: skip
        return out, 1e3 * (t1 - t0), 1e3 * (t2 - t1)

    return run


def kiss_method(settings: VerifySettings, sigma: float) -> Method:
    """kiss-icp's registration of a query scan against a database scan's voxel map, with
    kiss-icp's voxel size for the range and its threshold fixed at ``sigma``."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration as KissRegistration
    from kiss_icp.voxelization import voxel_down_sample
    from scipy.spatial import cKDTree

    voxel = settings.max_range_m / 100.0  # kiss_icp.config.parser.load_config's default

    def run(pair: Pair, threads: int) -> tuple[Outcome, float, float]:
        t0 = time.perf_counter()
        voxel_map = VoxelHashMap(voxel, settings.max_range_m, 20)
        voxel_map.update(voxel_down_sample(_crop(pair.db, settings), voxel * 0.5), np.eye(4))
        map_points = voxel_map.point_cloud()
        tree = cKDTree(map_points)
        source = voxel_down_sample(voxel_down_sample(_crop(pair.query, settings), voxel * 0.5),
                                   voxel * 1.5)  # fmt: skip
        t1 = time.perf_counter()
        icp = KissRegistration(max_num_iterations=500, convergence_criterion=1e-4,
                           max_num_threads=threads)  # fmt: skip
        transform = icp.align_points_to_map(source, voxel_map, pair.init, 3 * sigma, sigma)
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        dist, _ = tree.query(moved, distance_upper_bound=settings.inlier_m, workers=threads)
        t2 = time.perf_counter()
        inliers = np.isfinite(dist)
        ratio = float(inliers.mean())
        fitness = float(np.sqrt((dist[inliers] ** 2).mean())) if inliers.any() else math.inf
        transform = np.asarray(transform, dtype=np.float64)
        reg = Registration(transform, converged=True, iterations=0, fitness=fitness,
                           inlier_ratio=ratio)  # fmt: skip
        out = Outcome(transform, ratio, fitness, accepted(reg, settings) is None,
                      sizes=(len(source), len(map_points)))  # fmt: skip
        return out, 1e3 * (t1 - t0), 1e3 * (t2 - t1)

    return run


# ----------------------------------------------------------------------------- the run


def _wrapper_sha() -> str:
    """Which wrapper was measured (it is edited while benchmarks run)."""
    source = REPO / "cvtstream" / "verification" / "registration.py"
    return hashlib.sha256(source.read_bytes()).hexdigest()[:16]


METHODS: dict[str, Callable[[VerifySettings], Method]] = {
    "cvtstream (small_gicp)": small_gicp_method,
    "small_gicp, 1 pass": lambda s: small_gicp_method(
        s.model_copy(update={"search_m": 0.0, "coarse_m": s.inlier_m})
    ),
    "kiss-icp sigma 2 m": lambda s: kiss_method(s, 2.0),
    "kiss-icp sigma 4 m": lambda s: kiss_method(s, 4.0),
}


def measure(pairs_file: str, name: str, threads: int) -> list[Outcome]:
    """One method on every pair once, in a fresh process: kiss-icp fixes its thread count
    for the process at its first registration (a static ``tbb::global_control``), and
    small_gicp's OpenMP threads and kiss-icp's TBB threads in one process slow each other
    down (small_gicp at 2 threads by 4-6x here)."""
    with open(pairs_file, "rb") as f:
        pairs: list[Pair] = pickle.load(f)
    method = METHODS[name](VerifySettings())
    method(pairs[0], threads)  # warm-up: imports, thread pools
    results = []
    for pair in pairs:
        cpu = time.process_time()
        got, prep, reg = method(pair, threads)
        got.cpu_ms.append(1e3 * (time.process_time() - cpu))
        got.prepare_ms.append(prep)
        got.register_ms.append(reg)
        results.append(got)
    return results


def measure_all(
    pairs: list[Pair], threads: list[int], repeat: int, tmp: Path
) -> dict[tuple[str, int], list[Outcome]]:
    """Every method at every thread count, each run in its own process, ``repeat`` rounds
    of them (so that a change of the machine's load falls on all alike)."""
    pairs_file = tmp / "pairs.pickle"
    with open(pairs_file, "wb") as f:
        pickle.dump(pairs, f, protocol=pickle.HIGHEST_PROTOCOL)
    results: dict[tuple[str, int], list[Outcome]] = {}
    context = multiprocessing.get_context("spawn")
    for _ in range(repeat):
        for name in METHODS:
            for t in threads:
                with context.Pool(1) as pool:
                    got = pool.apply(measure, (str(pairs_file), name, t))
                kept = results.setdefault((name, t), got)
                if kept is got:
                    continue
                for old, new in zip(kept, got, strict=True):
                    old.prepare_ms += new.prepare_ms
                    old.register_ms += new.register_ms
                    old.cpu_ms += new.cpu_ms
    return results


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan


def summarise(
    pairs: list[Pair], results: dict[tuple[str, int], list[Outcome]], threads: list[int]
) -> list[dict[str, Any]]:
    rows = []
    methods = list(dict.fromkeys(name for name, _ in results))
    for kind in KINDS:
        idx = [i for i, p in enumerate(pairs) if p.kind == kind]
        if not idx:
            continue
        for name in methods:
            main = results[(name, threads[0])]
            row: dict[str, Any] = {"kind": kind, "method": name, "pairs": len(idx)}
            success, rot, trans, stamp_ok = [], [], [], 0
            for i in idx:
                r, t = _errors(main[i].transform, pairs[i].truth)
                ok = r <= MAX_ROT_DEG and (kind == "KITTI 08" or t <= MAX_TRANS_M)
                success.append(ok)
                if ok:
                    rot.append(r)
                    trans.append(t)
                if pairs[i].stamp_truth is not None:
                    rs, ts = _errors(main[i].transform, pairs[i].stamp_truth)  # type: ignore[arg-type]
                    stamp_ok += rs <= MAX_ROT_DEG and ts <= MAX_TRANS_M
            if kind != "false":
                wrong = sum(main[i].accepted and not ok for i, ok in zip(idx, success, strict=True))
                row |= {"success": sum(success), "rot_deg": _median(rot), "trans_m": _median(trans),
                        "accepted_wrong": wrong}  # fmt: skip
                if kind != "KITTI 08":
                    row["success_at_stamps"] = stamp_ok
            inl = [main[i].inlier_ratio for i in idx]
            row |= {
                "inlier_median": _median(inl), "inlier_min": min(inl), "inlier_max": max(inl),
                "fitness_median": _median([main[i].fitness for i in idx]),
                "accepted": sum(main[i].accepted for i in idx),
                "points_query": _median([float(main[i].sizes[0]) for i in idx]),
                "points_db": _median([float(main[i].sizes[1]) for i in idx]),
            }  # fmt: skip
            for t in threads:
                outs = results[(name, t)]
                prep = _median([_median(outs[i].prepare_ms) for i in idx])
                reg = _median([_median(outs[i].register_ms) for i in idx])
                total = _median([_median(list(np.add(outs[i].prepare_ms, outs[i].register_ms)))
                                 for i in idx])  # fmt: skip
                cpu = _median([_median(outs[i].cpu_ms) for i in idx])
                row[f"ms_{t}"] = {"total": total, "prepare": prep, "register": reg, "cpu": cpu}
                if t != threads[0]:
                    differ = sum(
                        _errors(outs[i].transform, main[i].transform)[1] > 0.01 for i in idx
                    )
                    row[f"differ_at_{t}"] = differ
            rows.append(row)
    return rows


def table(rows: list[dict[str, Any]], threads: list[int]) -> str:
    head = ["pairs", "method", "n", "success", "rot err deg", "trans err m",
            "inlier ratio med [min-max]", "fitness m", "accepted"]  # fmt: skip
    head += [f"ms/pair {t} thr (prep + reg)" for t in threads]
    head += ["CPU ms/pair 1 thr"] if 1 in threads else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        true = r["kind"] != "false"
        cells = [
            r["kind"], r["method"], str(r["pairs"]),
            f"{r['success']}/{r['pairs']}" if true else "-",
            f"{r['rot_deg']:.2f}" if true and r["success"] else "-",
            f"{r['trans_m']:.2f}" if true and r["success"] else "-",
            f"{r['inlier_median']:.2f} [{r['inlier_min']:.2f}-{r['inlier_max']:.2f}]",
            f"{r['fitness_median']:.2f}",
            f"{r['accepted']}/{r['pairs']}"
            + (f" ({r['accepted_wrong']} wrong)" if r.get("accepted_wrong") else ""),
        ]  # fmt: skip
        for t in threads:
            ms = r[f"ms_{t}"]
            cells.append(f"{ms['total']:.1f} ({ms['prepare']:.1f} + {ms['register']:.1f})")
        cells += [f"{r['ms_1']['cpu']:.1f}"] if 1 in threads else []
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--sensor", default="vlp16", choices=sorted(sensors()))
    parser.add_argument("--scans", type=int, default=300, help="scans per simulated session")
    parser.add_argument("--pairs", type=int, default=40, help="pairs per simulated kind")
    parser.add_argument("--kitti-inits", type=int, default=10)
    parser.add_argument("--yaw-error", type=float, default=5.0,
                        help="initial yaw error, uniform in +-this, deg")  # fmt: skip
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--quick", action="store_true", help="a tiny run: 4 pairs a kind")
    args = parser.parse_args()
    if args.quick:
        args.scans, args.pairs, args.kitti_inits, args.repeat = 120, 4, 2, 3
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        sys.exit("bench_registration.py needs kiss-icp, which cvtstream does not depend on: "
                 "pip install kiss-icp")  # fmt: skip

    start = time.perf_counter()
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    wrapper = _wrapper_sha()
    rng = np.random.default_rng(SEED)
    with tempfile.TemporaryDirectory() as tmp:
        pairs, fleet = simulated_pairs(Path(tmp) / "fleet", args.scans, args.sensor,
                                       args.pairs, args.yaw_error, rng)  # fmt: skip
        pairs += kitti_pairs(args.kitti_inits, args.yaw_error, rng)
        results = measure_all(pairs, args.threads, args.repeat, Path(tmp))
    rows = summarise(pairs, results, args.threads)
    info = machine("small_gicp", "kiss-icp", "scipy", "numpy", sensor=args.sensor,
                   scans_per_session=args.scans, repeat=args.repeat, seed=SEED,
                   yaw_error_deg=args.yaw_error,
                   fleet=fleet)  # fmt: skip
    info["load_average_at_end"] = info.pop("load_average_at_start")
    info["load_average_at_start"] = load
    info["run_s"] = round(time.perf_counter() - start, 1)
    info["registration_py_sha256"] = wrapper
    if _wrapper_sha() != wrapper:
        print("warning: cvtstream/verification/registration.py changed during the run: rerun")
        info["registration_py_changed_during_run"] = True
    text = table(rows, args.threads)
    notes = [
        f"Machine: {info['cpu_model']}, {info['cores']} cores; small_gicp {info['small_gicp']}, "
        f"kiss-icp {info['kiss-icp']}; {info['date_utc']} UTC; run {info['run_s']} s; load "
        f"average {info['load_average_at_start']} at the start, "
        f"{info['load_average_at_end']} at the end; cvtstream {info['git_head']}, "
        f"registration.py sha256 {wrapper}.",
        f"Simulated {args.sensor} scans: {fleet['points_median']:.0f} points median "
        f"({fleet['points_min']:.0f}-{fleet['points_max']:.0f}); fleet written in "
        f"{fleet['write_s']:.1f} s.",
    ]
    for kind in ("lane", "KITTI 08"):
        sizes = [f"{r['method']} {r['points_query']:.0f} / {r['points_db']:.0f}"
                 for r in rows if r["kind"] == kind]  # fmt: skip
        if sizes:
            notes.append(f"Points after downsampling, query / database ({kind}, median): "
                         + "; ".join(sizes) + ".")  # fmt: skip
    for kind in ("reverse", "lane"):
        stamps = [f"{r['method']} {r['success_at_stamps']}/{r['pairs']}"
                  for r in rows if r["kind"] == kind]  # fmt: skip
        notes.append(f"Success against the ground truth at the sweep stamps ({kind}): "
                     + "; ".join(stamps) + ".")  # fmt: skip
    notes += [f"{r['kind']}, {r['method']}: {r[k]} pairs differ by > 1 cm at "
              f"{k.split('_')[-1]} thread(s)."
              for r in rows for k in r if k.startswith("differ_at_") and r[k]]  # fmt: skip
    report = text + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"
    print(report)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "registration_results.md").write_text(report)
    (args.out / "registration_results.json").write_text(
        json.dumps({"machine": info, "rows": rows}, indent=1, default=float) + "\n"
    )


if __name__ == "__main__":
    main()
