"""Quality benchmark: trained CVTNet against Scan Context and the random-initialised CVTNet, on
sessions and on a whole fleet that training never saw.

A simulated fleet (``--world``, ``--scans`` per session, VLP-16, ``--seed``) of five sessions:
``00-base``, ``01-reverse`` (the other way), ``02-lane`` (a lane over), ``03-partial`` (joins
the base route half-way) and ``04-repeat`` (same way, another day). CVTNet is trained on
``00-base`` and ``03-partial`` with ``02-lane`` held out for validation (the best epoch by its
Recall@1 is kept, the start included), once per ``--variants`` entry (``random``: released
random negatives; ``hard``: half the hardest; ``+augment``: augmentation; ``@RATE``: this Adam
rate instead of ``--lr``, as in ``hard+augment@2e-5``). Then every model indexes the fleet and
a second fleet of another seed (``--unseen-seed``, another town), the queries ``01-reverse``,
``02-lane`` and ``04-repeat`` are matched against each fleet's ``00-base``, and the report gives
AR@1/5/20 per pair and, on the home fleet, Recall@1 with the queries turned by each of
``--angles`` (the paper's yaw study). Scan Context is the baseline to beat on every pair.

Run ``.venv/bin/python benchmarks/bench_quality.py``; everything is written under ``--out``
(default ``benchmarks/out/quality-<world>``); the table goes to ``quality_results.md``.

``--routes``: the same models on fleets driven along real KITTI routes (``synth --route``),
realistic world, VLP-16. Training route: KITTI 05 (its frames 0-1279 and 1566-2760 train, its
revisit 1280-1565 validates). Test routes, cut as place-recognition benchmarks cut them: KITTI
00 (database 0-2999, queries 3200-4540: its loops) and KITTI 08 (database 0-1299, queries
1300-1899: its reverse passes). A query counts where a database scan lies within ``--radius``
metres; written under ``benchmarks/out/quality-routes``, table in ``quality_results.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent

QUERIES = ("01-reverse", "02-lane", "04-repeat")
REAL = REPO.parent / "shared" / "data" / "real"
#: name: (pose file, database frames, query frames)
TEST_ROUTES = {
    "kitti00": (REAL / "bevplace-kitti" / "00" / "pose.txt", "0-2999", "3200-4540"),
    "kitti08": (REAL / "kitti08_gt_poses_with_times.txt", "0-1299", "1300-1899"),
}
TRAIN_ROUTE = (REAL / "bevplace-kitti" / "05" / "pose.txt", ("0-1279", "1566-2760"), "1280-1565")


def _fleet(folder: Path, world: str, scans: int, seed: int) -> None:
    from cvtstream.synth import FleetConfig, write_fleet

    if len(list(folder.glob("*.mcap"))) != 5:
        write_fleet(folder, FleetConfig(sessions=5, scans_per_session=scans, sensor="vlp16",
                                        seed=seed, world=world))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=["classic", "realistic"], default="classic")
    parser.add_argument("--scans", type=int, default=150)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--anchors-every", type=int, default=3)
    parser.add_argument("--lr", type=float, default=5e-5, help="Adam rate (paper: 5e-6)")
    parser.add_argument("--variants", default="random,hard+augment")
    parser.add_argument("--angles", default="0:360:90")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--unseen-seed", type=int, default=23)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--models", default="trained,random-init,scancontext",
                        help="which of trained, random-init, scancontext to run (scancontext "
                        "alone trains nothing)")  # fmt: skip
    parser.add_argument("--routes", action="store_true", help="real KITTI routes (see above)")
    parser.add_argument("--radius", type=float, default=None,
                        help="true match within this many m (default 15; --routes 5)")  # fmt: skip
    args = parser.parse_args(argv)
    models = set(args.models.split(","))
    if args.routes:
        return routes(args, models)

    from common import machine

    from cvtstream.evaluation.cells import pct
    from cvtstream.evaluation.markdown import side_by_side
    from cvtstream.evaluation.report import build_report, write_report
    from cvtstream.evaluation.types import Report
    from cvtstream.pipeline import index_logs
    from cvtstream.retrieval import search, write_matches
    from cvtstream.studies import parse_angles, with_yaw_study

    info = machine("torch", "numpy")
    out = args.out or REPO / "benchmarks" / "out" / f"quality-{args.world}"
    fleets = {"home": out / "fleet", "unseen": out / "fleet-unseen"}
    _fleet(fleets["home"], args.world, args.scans, args.seed)
    _fleet(fleets["unseen"], args.world, args.scans, args.unseen_seed)
    home = fleets["home"]
    specs, training = _models(args, models, [home / "00-base.mcap", home / "03-partial.mcap"],
                              [home / "02-lane.mcap"], out)  # fmt: skip
    angles = parse_angles(args.angles)
    reports: dict[str, Report] = {}
    for name, spec in specs.items():
        for where, fleet in fleets.items():
            index = out / "index" / where / name
            assert index_logs([fleet], index, spec).exit_code == 0
            found = search(index, queries=list(QUERIES), db=["00-base"], top_k=25)
            write_matches(out / "matches" / where / name, found, {})
            report = build_report(index, out / "matches" / where / name, radius=15.0)
            if where == "home":
                report = with_yaw_study(report, index, angles)
            write_report(report, out / "report" / where / name, name)
            reports[f"{where}/{name}"] = report
            print(name, where, "done", flush=True)
    head = (
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, {info['cores']} cores, "
        f"torch {info['torch']}, cvtstream `{info['git_head']}`. Fleets: 5 simulated VLP-16 "
        f"sessions x {args.scans} scans, world `{args.world}`, seed {args.seed} (home) and "
        f"{args.unseen_seed} (unseen). Trained on home 00-base + 03-partial for {args.epochs} "
        f"epoch(s), every {args.anchors_every}rd scan an anchor, validated on home 02-lane "
        "(epoch 0: the start); "
        + "; ".join(
            f"{v}: lr {t['lr']:g}, best epoch {t['best_epoch']} (validation Recall@1 "
            f"{100 * (t['best_recall'] or 0):.1f} %), {t['minutes']:.0f} min"
            for v, t in training.items()
        )
        + ". True match within 15 m."
    )
    lines = [head, "", "| fleet | query | " + " | ".join(specs) + " |",
             "|---|---|" + "---|" * len(specs)]  # fmt: skip
    for where in fleets:
        for query in QUERIES:
            cells = []
            for name in specs:
                pair = next(p for p in reports[f"{where}/{name}"].pairs if p.query == query)
                cells.append(f"{pct(pair.ar1)} / {pct(pair.ar5)} / {pct(pair.ar20)}")
            lines.append(f"| {where} | {query} | " + " | ".join(cells) + " |")
    turns = ", ".join(f"{a:g}°" for a in angles)
    lines += ["", f"AR@1 / AR@5 / AR@20 %. Yaw study (home fleet), Recall@1 % at {turns}:", ""]
    lines += ["| model | " + " | ".join(QUERIES) + " |", "|---|" + "---|" * len(QUERIES)]
    for name in specs:
        rots = []
        for query in QUERIES:
            pair = next(p for p in reports[f"home/{name}"].pairs if p.query == query)
            assert pair.rotation is not None
            rots.append(" / ".join("–" if v is None else f"{100 * v:.0f}"
                                   for v in pair.rotation.recall_at_1))  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(rots) + " |")
    table = "\n".join(lines)
    print(table)
    (out / "quality_results.md").write_text(
        table + "\n\n" + side_by_side({k: v for k, v in reports.items() if k.startswith("home/")})
    )
    (out / "quality_results.json").write_text(json.dumps(
        {"machine": info, "training": training,
         "reports": {k: v.to_json() for k, v in reports.items()}}, indent=1,
        default=str))  # fmt: skip
    return 0


def _models(
    args: argparse.Namespace, models: set[str], sessions: list[Path], val: list[Path], out: Path
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The index specs of the models compared (CVTNet trained once per variant on
    ``sessions``, validated on ``val``; its random start; Scan Context as published) and how
    each training went."""
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.training.augment import Augmentation
    from cvtstream.training.trainer import TrainConfig, train

    specs: dict[str, Any] = {}
    training: dict[str, Any] = {}
    for variant in args.variants.split(",") if "trained" in models else []:
        recipe, _, rate = variant.partition("@")
        mining, _, extra = recipe.partition("+")
        lr = float(rate) if rate else args.lr
        model = out / "model" / variant / "cvtnet.pth.tar"
        clock = time.perf_counter()
        done = train(
            TrainConfig(sessions=sessions, val=val, out=model, epochs=args.epochs,
                        preset="vlp16", anchors_every=args.anchors_every, lr=lr,
                        mining=mining, augment=Augmentation() if extra == "augment" else None),
            on_epoch=lambda r: print("epoch", r, flush=True),
        )  # fmt: skip
        training[variant] = {"lr": lr, "best_epoch": done.best_epoch,
                             "best_recall": done.best_recall,
                             "minutes": (time.perf_counter() - clock) / 60,
                             "history": done.history}  # fmt: skip
        specs[f"cvtnet-{variant}"] = IndexSpec(weights=model, preset="vlp16")
    if "random-init" in models:
        specs["cvtnet-random-init"] = IndexSpec(weights="random", preset="vlp16")
    if "scancontext" in models:  # as published: 10 ring-key candidates, so AR@20 is AR@10
        specs["scancontext"] = IndexSpec(descriptor="scancontext")
    return specs, training


def _route_fleet(folder: Path, route: Path, frames: tuple[str, ...], seed: int) -> list[str]:
    """A realistic VLP-16 fleet on ``route`` (written once); its session names."""
    from cvtstream.synth import FleetConfig, write_fleet

    config = FleetConfig(route=route, frames=frames, sensor="vlp16", seed=seed,
                         world="realistic")  # fmt: skip
    names = [f"{i:02d}-frames-{f}" for i, f in enumerate(frames)]
    if not all((folder / f"{n}.mcap").is_file() for n in names):
        clock = time.perf_counter()
        write_fleet(folder, config)
        print(f"fleet {folder.name}: {time.perf_counter() - clock:.0f} s", flush=True)
    return names


def routes(args: argparse.Namespace, models: set[str]) -> int:
    """Train on one real route, test on two others (the module's ``--routes``)."""
    from common import machine

    from cvtstream.evaluation.cells import pct
    from cvtstream.evaluation.report import build_report, write_report
    from cvtstream.pipeline import index_logs
    from cvtstream.retrieval import search, write_matches

    info = machine("torch", "numpy")
    radius = args.radius or 5.0
    out = args.out or REPO / "benchmarks" / "out" / "quality-routes"
    pose_file, train_frames, val_frames = TRAIN_ROUTE
    home = out / "fleet-kitti05"
    names = _route_fleet(home, pose_file, (*train_frames, val_frames), args.seed)
    tests = {}
    for name, (route, db, queries) in TEST_ROUTES.items():
        tests[name] = (out / f"fleet-{name}", _route_fleet(out / f"fleet-{name}", route,
                                                           (db, queries), args.seed))  # fmt: skip
    specs, training = _models(args, models, [home / f"{n}.mcap" for n in names[:2]],
                              [home / f"{names[2]}.mcap"], out)  # fmt: skip
    rows: dict[str, dict[str, Any]] = {}
    for model_name, spec in specs.items():
        for where, (fleet, (db, query)) in tests.items():
            index = out / "index" / where / model_name
            clock = time.perf_counter()
            assert index_logs([fleet], index, spec).exit_code == 0
            found = search(index, queries=[query], db=[db], top_k=25)
            write_matches(out / "matches" / where / model_name, found, {})
            report = build_report(index, out / "matches" / where / model_name, radius=radius)
            write_report(report, out / "report" / where / model_name, model_name)
            (pair,) = report.pairs
            rows.setdefault(where, {})[model_name] = {
                "ar1": pair.ar1, "ar5": pair.ar5, "ar20": pair.ar20, "f1max": pair.pr.f1_max,
                "queries": pair.with_true_match, "seconds": time.perf_counter() - clock,
            }  # fmt: skip
            print(model_name, where, rows[where][model_name], flush=True)
    head = (
        f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, {info['cores']} cores, "
        f"torch {info['torch']}, cvtstream `{info['git_head']}`. Realistic VLP-16 fleets on "
        f"real KITTI routes, seed {args.seed}; trained on KITTI 05 frames "
        f"{' + '.join(train_frames)}, validated on 05 {val_frames}, {args.epochs} epoch(s), "
        f"every {args.anchors_every}th scan an anchor; "
        + "; ".join(
            f"{v}: lr {t['lr']:g}, best epoch {t['best_epoch']} (validation Recall@1 "
            f"{100 * (t['best_recall'] or 0):.1f} %), {t['minutes']:.0f} min"
            for v, t in training.items()
        )
        + f". True match within {radius:g} m."
    )
    lines = [head, "", "| route | database / queries | queries with a true match | "
             + " | ".join(specs) + " |", "|---|---|---|" + "---|" * len(specs)]  # fmt: skip
    for where, (_, (db, query)) in tests.items():
        cells = [f"{pct(r['ar1'])} / {pct(r['ar5'])} / {pct(r['ar20'])}"
                 for r in rows[where].values()]  # fmt: skip
        n = next(iter(rows[where].values()))["queries"]
        lines.append(f"| {where} | {db} / {query} | {n} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    (out / "quality_results.md").write_text(table + "\n")
    (out / "quality_results.json").write_text(json.dumps(
        {"machine": info, "training": training, "rows": rows}, indent=1, default=str))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
