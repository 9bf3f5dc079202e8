"""Quality benchmark: trained CVTNet against Scan Context and the random-initialised CVTNet.

A simulated fleet (``--scans`` per session, VLP-16): a database session (``00-base``), a query
session driven the other way (``01-reverse``) and one a lane over (``02-lane``). CVTNet is
trained on the database session for ``--epochs`` (validated on the lane session), then the
three models index every session, the queries are matched against the database, and the
report gives AR@1/5/20 per pair and Recall@1 with the queries turned by each of ``--angles``
(the paper's yaw study). The paper's claims to check: CVTNet above Scan Context on AR@1, and
Recall@1 flat under rotation.

Run ``.venv/bin/python benchmarks/bench_quality.py``; everything is written under ``--out``
(default ``benchmarks/out/quality``); the table goes to ``quality_results.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=300)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--anchors-every", type=int, default=3)
    parser.add_argument("--lr", type=float, default=5e-5, help="Adam rate (paper: 5e-6)")
    parser.add_argument("--angles", default="0:360:60")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--mining", choices=["random", "hard"], default="random")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "quality")
    args = parser.parse_args(argv)

    from benchmarks.common import machine
    from cvtstream.evaluation.report import build_report, side_by_side, write_report
    from cvtstream.indexing.worker import IndexSpec
    from cvtstream.pipeline import index_logs
    from cvtstream.retrieval import search, write_matches
    from cvtstream.studies import parse_angles, rotation_study
    from cvtstream.synth import FleetConfig, write_fleet
    from cvtstream.training.trainer import TrainConfig, train

    info = machine("torch", "numpy")
    out = args.out
    fleet = out / "fleet"
    clock = time.perf_counter()
    if len(list(fleet.glob("*.mcap"))) != 3:
        write_fleet(fleet, FleetConfig(sessions=3, scans_per_session=args.scans,
                                       sensor="vlp16", seed=args.seed))  # fmt: skip
    base, _, lane = (fleet / f"{n}.mcap" for n in ("00-base", "01-reverse", "02-lane"))
    model = out / "model" / "cvtnet.pth.tar"
    trained = train(
        TrainConfig(sessions=[base], val=[lane], out=model, epochs=args.epochs,
                    preset="vlp16", anchors_every=args.anchors_every, lr=args.lr,
                    mining=args.mining),
        on_epoch=lambda r: print("epoch", r),
    )  # fmt: skip
    train_s = time.perf_counter() - clock
    specs = {
        "cvtnet-trained": IndexSpec(weights=model, preset="vlp16"),
        "cvtnet-random": IndexSpec(preset="vlp16"),
        "scancontext": IndexSpec(descriptor="scancontext"),
    }
    angles = parse_angles(args.angles)
    reports = {}
    for name, spec in specs.items():
        index = out / "index" / name
        assert index_logs([fleet], index, spec).exit_code == 0
        found = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], k=25)
        write_matches(out / "matches" / name, found, {})
        report = build_report(index, out / "matches" / name, radius=15.0)
        for pair in report["pairs"]:
            pair["rotation"] = rotation_study(index, db=pair["db"], query=pair["query"],
                                              angles=angles, radius=15.0)  # fmt: skip
        write_report(report, out / "report" / name, name)
        reports[name] = report
        print(name, "done", round(time.perf_counter() - clock), "s")
    lines = [
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, {info['cores']} cores, "
        f"torch {info['torch']}, cvtstream `{info['git_head']}`. Fleet: 3 simulated VLP-16 "
        f"sessions x {args.scans} scans (seed {args.seed}); CVTNet trained on 00-base for "
        f"{args.epochs} epoch(s) at lr {args.lr:g}, {args.mining} negatives (every "
        f"{args.anchors_every}rd scan an anchor, "
        f"{train_s / 60:.0f} min); best epoch {trained.best_epoch}, validation Recall@1 "
        f"{trained.best_recall}. True match within 15 m.",
        "",
        "| model | query | AR@1 % | AR@5 % | AR@20 % | Recall@1 % at "
        + ", ".join(f"{a:g}°" for a in angles)
        + " |",
        "|---|---|---|---|---|---|",
    ]
    for name, report in reports.items():
        for p in report["pairs"]:
            rot = " / ".join(
                "–" if v is None else f"{100 * v:.0f}" for v in p["rotation"]["recall_at_1"]
            )
            lines.append(
                f"| {name} | {p['query']} | {100 * p['ar1']:.1f} | {100 * p['ar5']:.1f} "
                f"| {100 * p['ar20']:.1f} | {rot} |"
            )
    table = "\n".join(lines)
    print(table)
    (out / "quality_results.md").write_text(table + "\n\n" + side_by_side(reports))
    (out / "quality_results.json").write_text(json.dumps(
        {"machine": info, "training": trained.history,
         "reports": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")}
                     for k, v in reports.items()}}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
