"""Verification of loop-closure candidates: precision kept, relative-pose error, cost.

A simulated fleet of a seed the tests never use (00-base, 01-reverse driven back the other
way, 02-lane a lane over) is indexed with Scan Context and, when weights are given (or the
demo's trained checkpoint is there), CVTNet. ``match --verify`` registers every query's top-1
against its database scan; the report's numbers before and after are printed per pair and
pooled, with the median relative-pose error of verified true matches and the cost per
candidate (verifying minus searching, reading included). The thresholds are then swept over
the rank-0 registrations, which is how the defaults were chosen. The real KITTI 08 reverse
revisit is verified too when ../shared is there.

    .venv/bin/python benchmarks/bench_verify.py [--seed 13] [--scans 120] [--weights W]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from cvtstream.evaluation.direction import pair_label
from cvtstream.evaluation.report import build_report
from cvtstream.evaluation.types import Verification
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline.index import index_logs
from cvtstream.pipeline.match import MatchStage, match_index
from cvtstream.retrieval import iter_parts, read_matches
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.synth import FleetConfig, write_fleet
from cvtstream.verification import VerifySettings
from cvtstream.verification.verify import Verifier

REPO = Path(__file__).resolve().parents[1]
DEMO_WEIGHTS = REPO / "demo-output" / "model" / "cvtnet.pth.tar"
KITTI = REPO.parent / "shared" / "data" / "real"


def _cost(index: Path, plain: Path, workers: int, repeats: int = 3) -> tuple[float, int]:
    """Median seconds to verify every query session's candidates from the plain matches, log
    to pose (reading, preparing, registering, the pool's start included), and how many."""
    tables = [t for _, t in iter_parts(plain)]
    times = []
    for _ in range(repeats):
        clock = time.perf_counter()
        with Verifier(index, VerifySettings(), workers) as verify:
            for t in tables:
                verify(t)
        times.append(time.perf_counter() - clock)
    n = sum(int(pc.sum(pc.equal(t.column("rank"), 0)).as_py()) for t in tables)
    return statistics.median(times), n


def _points(index: Path) -> int:
    parts = IndexDir(index).sessions()
    counts = np.concatenate([read_session(p, ["num_points"]).column("num_points").to_numpy()
                             for p in parts.values()])  # fmt: skip
    return int(np.median(counts))


def _specs(weights: Path | None, preset: str) -> dict[str, IndexSpec]:
    specs = {"scancontext": IndexSpec(descriptor="scancontext")}
    if weights is not None:
        specs["cvtnet"] = IndexSpec(descriptor="cvtnet", weights=str(weights), preset=preset)
    return specs


def _match(index: Path, out: Path, verify: bool, queries: list[str], db: list[str]) -> float:
    clock = time.perf_counter()
    match_index(index, MatchStage(queries=queries, db=db, out=out, overwrite=True,
                                  verify=VerifySettings() if verify else None))  # fmt: skip
    return time.perf_counter() - clock


def _row(name: str, pair: str, v: Verification) -> str:
    b, a, e = v.before, v.after, v.pose_error

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.1f}"

    err = "–" if e.median_m is None else f"{e.median_m:.3f} m / {e.median_deg:.2f}°"
    return (f"| {name} | {pair} | {v.candidates} | {v.verified} | {pct(b.precision)} → "
            f"{pct(a.precision)} | {pct(v.kept_of_true_top1)} | {err} |")  # fmt: skip


def _sweep(matches: Path) -> list[str]:
    """Verified precision and true top-1s kept, had the inlier-ratio bound been another."""
    t = read_matches(matches).filter(pc.equal(pc.field("rank"), 0)).to_pydict()
    ratio = np.array([np.nan if x is None else x for x in t["inlier_ratio"]])
    fit = np.array([np.inf if x is None else x for x in t["fitness"]])
    conv = np.array([bool(x) for x in t["converged"]])
    true = np.array([bool(x) for x in t["is_true"]])
    lines = []
    for bound in (0.4, 0.5, 0.6, 0.7, 0.8):
        ok = conv & (ratio >= bound) & (fit <= VerifySettings().max_fitness_m)
        precision = (ok & true).sum() / max(ok.sum(), 1)
        kept = (ok & true).sum() / max(true.sum(), 1)
        lines.append(f"| {bound:.1f} | {ok.sum()} | {100 * precision:.1f} | {100 * kept:.1f} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--scans", type=int, default=120)
    parser.add_argument("--sensor", default="vlp16")
    parser.add_argument("--weights", type=Path, default=DEMO_WEIGHTS if DEMO_WEIGHTS.is_file()
                        else None)  # fmt: skip
    args = parser.parse_args()
    from common import machine

    root = Path(tempfile.mkdtemp(prefix="bench-verify-"))
    try:
        write_fleet(root / "fleet", FleetConfig(sessions=3, scans_per_session=args.scans,
                                                sensor=args.sensor, seed=args.seed))  # fmt: skip
        logs = sorted((root / "fleet").glob("*.mcap"))
        print(machine("small_gicp", "faiss-cpu"))
        print(f"fleet seed {args.seed}, {args.scans} {args.sensor} scans a session; weights "
              f"{args.weights}")  # fmt: skip
        print("\n| model | pair | top-1s | verified | precision % before → after | true kept % "
              "| pose error median |\n|---|---|---|---|---|---|---|")  # fmt: skip
        sweeps = {}
        for name, spec in _specs(args.weights, args.sensor).items():
            index = root / "index" / name
            index_logs(logs, index, spec)
            queries, db = ["01-reverse", "02-lane"], ["00-base"]
            plain = _match(index, root / "plain" / name, False, queries, db)
            checked = _match(index, root / "verified" / name, True, queries, db)
            report = build_report(index, root / "verified" / name)
            for p in report.pairs:
                assert p.verification is not None
                print(_row(name, pair_label(p.query, p.db), p.verification))
            total = report.total.verification
            assert total is not None
            print(_row(name, "all pairs", total))
            whole = (checked - plain) / max(total.candidates, 1) * 1e3
            costs = {w: _cost(index, root / "plain" / name, w) for w in (1, 2)}
            said = ", ".join(f"{w} worker{'s' * (w > 1)} {s / n * 1e3:.1f}"
                             for w, (s, n) in costs.items())  # fmt: skip
            print(f"|  | cost, ms a candidate (median of 3, {_points(index)} points a scan): "
                  f"{said}; in the match run {whole:.1f} | | | | | |")  # fmt: skip
            sweeps[name] = _sweep(root / "verified" / name)
        print("\nInlier-ratio bound swept (rank-0 registrations; fitness bound kept):")
        for name, lines in sweeps.items():
            print(f"\n{name}\n\n| min inlier ratio | verified | precision % | kept % |"
                  "\n|---|---|---|---|")  # fmt: skip
            print("\n".join(lines))
        if (KITTI / "kitti08_sessionA.mcap").is_file():
            logs = [
                KITTI / "kitti08_sessionA.mcap",
                KITTI / "kitti08_sessionB_reverse_revisit.mcap",
            ]
            for name, spec in _specs(args.weights, "hdl64e").items():
                index = root / "kitti" / name
                index_logs(logs, index, spec)
                _match(index, root / "kitti-m" / name, True,
                       ["kitti08_sessionB_reverse_revisit"], ["kitti08_sessionA"])  # fmt: skip
                t = read_matches(root / "kitti-m" / name).filter(pc.equal(pc.field("rank"), 0))
                r = t.to_pylist()[0]
                print(f"\nKITTI 08 reverse revisit, {name}: {r['verify_status']}, yaw estimate "
                      f"{r['yaw_deg']}, rotation error {r['pose_error_deg']:.2f}°, translation "
                      f"error {r['pose_error_m']:.2f} m, inlier ratio "
                      f"{r['inlier_ratio']:.2f}")  # fmt: skip
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
