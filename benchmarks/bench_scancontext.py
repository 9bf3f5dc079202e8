"""Scan Context as published, on the demo's fleet: ring-key candidates re-scored by the
column-shift distance, each option measured, against the flat variant it replaced and the
authors' per-query loop.

**The fleet.** ``pipelines/demo.yaml``'s ``synth:`` section (3 VLP-16 sessions of 120 scans,
``00-base``, ``01-reverse``, ``02-lane``, seed 7, the classic world), written to
``OUT/fleet`` and indexed with ``IndexSpec(descriptor="scancontext")`` into ``OUT/index``: the
very descriptors the demo's Scan Context figures come from. The search index is built once,
before anything is timed.

**The options.** Every session against every other (six ordered pairs), top-25 as the demo
matches, by ``match_index`` (what ``cvtstream match`` runs, Parquet parts included) and then
``build_report`` (what the report shows): AR@1 per (database, query) pair and over all pairs,
and the match time, median of ``--repeat`` runs interleaved over the options. Options:
``--rerank-candidates`` 1, 5, 10, 20, 50 with every column shift, and 10 with the release's
fast alignment by sector key (search ratio 0.1).

**The flat variant** cvtstream had before: each image flattened, L2-normalised, FAISS's flat
L2 top-1 over the database session (computed here from the search index's descriptors). AR@1
here is counted as the report counts it (a top-1 within 15 m, over the queries with a database
scan within 15 m), checked against the report on the candidates-10 run.

**The per-query release path**, side by side in the same run: for each query scan and
database session, the release's ``detectLoopClosureID`` without its time window: the ring key
of the query, its 10 nearest ring keys by FAISS ``IndexFlatL2`` (one call per query, as the
release's k-d tree; one index per database session, as the tree is built once), then for each
candidate ``distanceBtnScanContext`` in numpy, one call of ``distDirectSC`` per candidate per
shift (sector-key alignment first and 7 shifts, or all 60 shifts), float64 as Eigen's
``MatrixXd``. Timed per query against cvtstream's batched search of the same (query,
database) pairs in memory (``run_task``, no Parquet), and compared top-1 by top-1. And
``column_shift_distance`` alone: one query with its 10 candidates a call, and 120 queries a
call.

Run ``PYTHONPATH=. .venv/bin/python benchmarks/bench_scancontext.py``; results in
``OUT/scancontext_results.json`` and ``.md`` (``OUT``: ``benchmarks/out/scancontext``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent

RADIUS_M = 15.0  # the demo's report protocol (nclt)
TOP_K = 25  # the demo's match stage
CANDIDATES = (1, 5, 10, 20, 50)
RELEASE_CANDIDATES = 10  # NUM_CANDIDATES_FROM_TREE
SEARCH_RATIO = 0.1  # SEARCH_RATIO


# ----------------------------------------------------------------------------- the fleet


def ensure_index(out: Path) -> Path:
    """The demo's fleet, simulated once, indexed once with Scan Context; its search index."""
    import yaml

    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs
    from cvtstream.retrieval import FleetIndex
    from cvtstream.synth import FleetConfig, write_fleet

    synth = yaml.safe_load((REPO / "pipelines" / "demo.yaml").read_text())["synth"]
    config = FleetConfig(**{k: v for k, v in synth.items() if k != "out"})
    fleet, index = out / "fleet", out / "index"
    if len(list(fleet.glob("*.mcap"))) != config.sessions:
        write_fleet(fleet, config)
    if not (index / "index.json").exists():
        index_logs([fleet], index, IndexSpec(descriptor="scancontext"))
    FleetIndex.open(index)  # the search index, built before anything is timed
    return index


def _option_name(candidates: int, shifts: str) -> str:
    return f"{candidates}/{shifts}"


def options() -> list[tuple[int, str]]:
    return [*((c, "all") for c in CANDIDATES), (RELEASE_CANDIDATES, "sector-key")]


# ----------------------------------------------------------------------------- the options


def match_and_report(index: Path, out: Path, candidates: int, shifts: str) -> dict[str, Any]:
    """One ``cvtstream match`` of every session against every other, then its report."""
    from cvtstream.evaluation.report import build_report
    from cvtstream.pipeline import MatchStage, match_index
    from cvtstream.retrieval.rerank import RerankSettings

    shutil.rmtree(out, ignore_errors=True)
    stage = MatchStage(
        out=out,
        queries=["*"],
        db=["*"],
        top_k=TOP_K,
        rerank=RerankSettings(
            candidates=candidates, shift_search=shifts, search_ratio=SEARCH_RATIO
        ),
    )
    clock = time.perf_counter()
    match_index(index, stage)
    seconds = time.perf_counter() - clock
    report = build_report(index, out, protocol="nclt")
    pairs = {
        f"{p.db}>{p.query}": {"ar1": p.ar1, "with_true_match": p.with_true_match}
        for p in report.pairs
    }
    return {
        "seconds": seconds,
        "pairs": pairs,
        "ar1": report.total.ar1,
        "with_true_match": report.total.with_true_match,
    }


def _truth(fleet: Any, q: Any, d: Any) -> tuple[Any, Any]:
    """[Q, N] geometric distance between the query and database session's scans, and which
    queries have a database scan within the radius."""
    import numpy as np

    a = np.asarray(fleet.rows["xyz"][q.start : q.stop])
    b = np.asarray(fleet.rows["xyz"][d.start : d.stop])
    gap = np.linalg.norm(a[:, None] - b[None], axis=2)
    return gap, (gap <= RADIUS_M).any(axis=1)


def flat_variant(index: Path) -> dict[str, Any]:
    """The flattened, L2-normalised image, FAISS flat L2 top-1: AR@1 per pair."""
    import faiss
    import numpy as np

    from cvtstream.retrieval import FleetIndex

    fleet = FleetIndex.open(index)
    pairs, hits, valid = {}, 0, 0
    for d in fleet.sessions:
        base = np.asarray(fleet.descriptors[d.start : d.stop], dtype=np.float32)
        norms = np.linalg.norm(base, axis=1, keepdims=True)
        base = np.divide(base, norms, out=np.zeros_like(base), where=norms > 0)
        flat = faiss.IndexFlatL2(base.shape[1])
        flat.add(base)
        for q in fleet.sessions:
            if q.name == d.name:
                continue
            query = np.asarray(fleet.descriptors[q.start : q.stop], dtype=np.float32)
            qn = np.linalg.norm(query, axis=1, keepdims=True)
            query = np.divide(query, qn, out=np.zeros_like(query), where=qn > 0)
            _, top = flat.search(query, 1)
            gap, has = _truth(fleet, q, d)
            true = gap[np.arange(len(top)), top[:, 0]] <= RADIUS_M
            pairs[f"{d.name}>{q.name}"] = {
                "ar1": float(true[has].mean()),
                "with_true_match": int(has.sum()),
            }
            hits += int(true[has].sum())
            valid += int(has.sum())
    return {"pairs": pairs, "ar1": hits / valid, "with_true_match": valid}


def _rows_of(fleet: Any, s: Any, seq: Any) -> Any:
    """Rows within session ``s`` of its scans ``seq``."""
    import numpy as np

    mine = np.asarray(fleet.rows["seq"][s.start : s.stop])
    rows = np.searchsorted(mine, seq)
    assert (mine[rows] == seq).all()
    return rows


def _ar1_of_tables(index: Path, tables: dict[str, Any]) -> dict[str, float]:
    """AR@1 per pair from in-memory match tables, counted as :func:`flat_variant` counts it."""
    import numpy as np

    from cvtstream.retrieval import FleetIndex

    fleet = FleetIndex.open(index)
    out = {}
    for qname, table in tables.items():
        q = fleet.session(qname)
        for d in fleet.sessions:
            if d.name == qname:
                continue
            t = table.filter(np.asarray(table.column("db_session").to_pylist()) == d.name)
            top = t.filter(np.asarray(t.column("rank").to_numpy()) == 0)
            qrow = _rows_of(fleet, q, top.column("query_seq").to_numpy())
            drow = _rows_of(fleet, d, top.column("db_seq").to_numpy())
            gap, has = _truth(fleet, q, d)
            true = np.zeros(q.count, dtype=bool)
            true[qrow] = gap[qrow, drow] <= RADIUS_M
            out[f"{d.name}>{qname}"] = float(true[has].mean())
    return out


# ----------------------------------------------------------------------------- the release


def _circshift(mat: Any, shift: int) -> Any:
    """``circshift``: columns moved right by ``shift`` (column j goes to j + shift)."""
    import numpy as np

    return np.roll(mat, shift, axis=1)


def dist_direct_sc(sc1: Any, sc2: Any) -> float:
    """``distDirectSC``: one minus the mean cosine of the columns both fill (NaN when none,
    as the release's 0 / 0)."""
    import numpy as np

    n1 = np.sqrt((sc1 * sc1).sum(axis=0))
    n2 = np.sqrt((sc2 * sc2).sum(axis=0))
    eff = (n1 != 0) & (n2 != 0)
    sim = (sc1[:, eff] * sc2[:, eff]).sum(axis=0) / (n1[eff] * n2[eff])
    with np.errstate(invalid="ignore", divide="ignore"):
        return float(1.0 - np.float64(sim.sum()) / np.float64(eff.sum()))


def fast_align_using_vkey(vkey1: Any, vkey2: Any) -> int:
    """``fastAlignUsingVkey``: the shift of the second sector key nearest the first."""
    import numpy as np

    best, best_norm = 0, 10_000_000.0
    for shift in range(vkey1.shape[0]):
        norm = float(np.linalg.norm(vkey1 - np.roll(vkey2, shift)))
        if norm < best_norm:
            best, best_norm = shift, norm
    return best


def distance_btn_scan_context(sc1: Any, sc2: Any, shifts: str) -> tuple[float, int]:
    """``distanceBtnScanContext`` (query ``sc1``, candidate ``sc2``): (distance, shift), the
    shift moving the candidate's columns right. ``shifts="all"``: every shift (IROS 2018)."""
    import math

    sectors = sc1.shape[1]
    if shifts == "all":
        space = list(range(sectors))
    else:
        start = fast_align_using_vkey(sc1.mean(axis=0), sc2.mean(axis=0))
        radius = math.floor(0.5 * SEARCH_RATIO * sectors + 0.5)  # C++ round
        space = [start]
        for i in range(1, radius + 1):
            space += [(start + i + sectors) % sectors, (start - i + sectors) % sectors]
        space.sort()
    best, best_dist = 0, 10_000_000.0
    for shift in space:
        dist = dist_direct_sc(sc1, _circshift(sc2, shift))
        if dist < best_dist:  # NaN never is
            best, best_dist = shift, dist
    return best_dist, best


def release_path(index: Path, shifts: str) -> tuple[float, dict[tuple[str, str, int], Any]]:
    """Every (query scan, database session) by the release's loop: seconds, and each one's
    (database row, distance, shift in cvtstream's sense)."""
    import faiss
    import numpy as np

    from cvtstream.retrieval import FleetIndex

    fleet = FleetIndex.open(index)
    sectors = 60
    images = np.asarray(fleet.descriptors, dtype=np.float64).reshape(fleet.size, -1, sectors)
    found = {}
    clock = time.perf_counter()
    for d in fleet.sessions:
        db = images[d.start : d.stop]
        tree = faiss.IndexFlatL2(db.shape[1])  # the ring-key tree, built once
        tree.add(np.ascontiguousarray(db.mean(axis=2), dtype=np.float32))
        for q in fleet.sessions:
            if q.name == d.name:
                continue
            for row in range(q.start, q.stop):
                query = images[row]
                key = query.mean(axis=1).astype(np.float32)[None]
                _, cand = tree.search(key, RELEASE_CANDIDATES)
                best_dist, best_row, best_shift = 10_000_000.0, -1, 0
                for c in cand[0].tolist():
                    dist, shift = distance_btn_scan_context(query, db[c], shifts)
                    if dist < best_dist:
                        best_dist, best_row, best_shift = dist, d.start + c, shift
                # the release turns the candidate right by ``shift``; cvtstream's shift s sets
                # candidate column j against query column j - s: s = -shift
                found[(q.name, d.name, row - q.start)] = (
                    best_row,
                    best_dist,
                    (-best_shift) % sectors,
                )
    return time.perf_counter() - clock, found


def batched_path(index: Path, shifts: str) -> tuple[float, dict[str, Any]]:
    """cvtstream's search of the same pairs in memory (no Parquet): seconds and tables."""
    from cvtstream.retrieval import MatchSettings, prepare, run_task
    from cvtstream.retrieval.rerank import RerankSettings

    settings = MatchSettings(
        queries=["*"],
        db=["*"],
        top_k=TOP_K,
        rerank=RerankSettings(
            candidates=RELEASE_CANDIDATES, shift_search=shifts, search_ratio=SEARCH_RATIO
        ),
    )
    run = prepare(index, settings)
    clock = time.perf_counter()
    tables = {
        t.query: run_task(run.fleet, t, settings, run.method, run.index).table for t in run.tasks
    }
    return time.perf_counter() - clock, tables


def compare(
    index: Path, release: dict[tuple[str, str, int], Any], tables: dict[str, Any]
) -> dict[str, Any]:
    """Top-1 by top-1: the same database scan, distances, and the yaw of the best shift."""
    import numpy as np

    from cvtstream.models.scancontext import shift_to_yaw
    from cvtstream.retrieval import FleetIndex

    fleet = FleetIndex.open(index)
    same = total = same_yaw = 0
    worst = 0.0
    differ = []
    for qname, table in tables.items():
        top = table.filter(np.asarray(table.column("rank").to_numpy()) == 0).to_pylist()
        q = fleet.session(qname)
        for r in top:
            key = (qname, r["db_session"], int(_rows_of(fleet, q, r["query_seq"])))
            row, dist, shift = release[key]
            d = fleet.session(r["db_session"])
            mine = d.start + int(_rows_of(fleet, d, r["db_seq"]))
            total += 1
            if mine == row:
                same += 1
                worst = max(worst, abs(dist - r["distance"]))
                gap = abs((float(shift_to_yaw(shift)) - r["yaw_deg"] + 180.0) % 360.0 - 180.0)
                same_yaw += int(gap < 1e-3)
            else:
                differ.append(
                    {
                        "pair": f"{r['db_session']}>{qname}",
                        "query": key[2],
                        "release": [row, dist],
                        "cvtstream": [mine, r["distance"]],
                    }
                )
    return {
        "top1": total,
        "same_top1": same,
        "same_yaw": same_yaw,
        "max_distance_diff": worst,
        "differ": differ[:20],
    }


def shift_distance_alone(index: Path, repeat: int) -> dict[str, Any]:
    """``column_shift_distance`` of 120 queries with their 10 ring-key candidates: one query a
    call, and all 120 in one call; microseconds per query, median of ``repeat``."""
    import numpy as np

    from cvtstream.models.scancontext import column_shift_distance
    from cvtstream.retrieval import FleetIndex, knn

    fleet = FleetIndex.open(index)
    q, d = fleet.sessions[1], fleet.sessions[0]
    queries = np.ascontiguousarray(fleet.descriptors[q.start : q.stop])
    ids = knn.exact(
        fleet,
        np.ascontiguousarray(fleet.keys[q.start : q.stop]),
        RELEASE_CANDIDATES,
        [(d.start, d.stop)],
    ).ids
    cands = np.asarray(fleet.descriptors[ids.reshape(-1)]).reshape(*ids.shape, -1)
    out: dict[str, Any] = {}
    for shifts in ("all", "sector-key"):
        one, many = [], []
        for _ in range(repeat):
            clock = time.perf_counter()
            for i in range(len(queries)):
                column_shift_distance(queries[i : i + 1], cands[i : i + 1], shifts=shifts)  # type: ignore[arg-type]
            one.append((time.perf_counter() - clock) / len(queries))
            clock = time.perf_counter()
            column_shift_distance(queries, cands, shifts=shifts)  # type: ignore[arg-type]
            many.append((time.perf_counter() - clock) / len(queries))
        out[shifts] = {
            "us_per_query_one_a_call": 1e6 * statistics.median(one),
            "us_per_query_120_a_call": 1e6 * statistics.median(many),
        }
    return out


# ----------------------------------------------------------------------------- the run


def run(args: argparse.Namespace) -> dict[str, Any]:
    from common import machine

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    index = ensure_index(out)
    results: dict[str, Any] = {
        "machine": machine("faiss-cpu", "numpy", "scipy", "pyarrow"),
        "repeat": args.repeat,
        "options": {},
    }
    runs: dict[str, list[dict[str, Any]]] = {_option_name(*o): [] for o in options()}
    for i in range(args.repeat):  # interleaved over the options
        for candidates, shifts in options():
            r = match_and_report(
                index, out / "matches" / f"{candidates}-{shifts}", candidates, shifts
            )
            runs[_option_name(candidates, shifts)].append(r)
            print(
                f"  repeat {i + 1}: {candidates} candidates, {shifts}: {r['seconds']:.2f} s, "
                f"AR@1 {100 * r['ar1']:.1f} %",
                flush=True,
            )
    for name, rs in runs.items():
        if any(json.dumps(r["pairs"]) != json.dumps(rs[0]["pairs"]) for r in rs):
            raise RuntimeError(f"{name}: AR@1 differs between repeats")
        results["options"][name] = {
            **{k: rs[0][k] for k in ("pairs", "ar1", "with_true_match")},
            "seconds": [r["seconds"] for r in rs],
            "median_s": statistics.median(r["seconds"] for r in rs),
        }
    results["flat"] = flat_variant(index)
    side: dict[str, Any] = {}
    for shifts in ("all", "sector-key"):
        old, new = [], []
        for _ in range(args.repeat):  # interleaved
            seconds, release = release_path(index, shifts)
            old.append(seconds)
            seconds, tables = batched_path(index, shifts)
            new.append(seconds)
        searches = len(release)
        side[shifts] = {
            "searches": searches,
            "release_s": old,
            "batched_s": new,
            "release_ms_per_query": 1e3 * statistics.median(old) / searches,
            "batched_ms_per_query": 1e3 * statistics.median(new) / searches,
            "ratio": statistics.median(old) / statistics.median(new),
            **compare(index, release, tables),
        }
        if shifts == "all":
            counted = _ar1_of_tables(index, tables)
            reported = results["options"][_option_name(RELEASE_CANDIDATES, "all")]["pairs"]
            side[shifts]["ar1_counted_as_report"] = all(
                abs(counted[p] - reported[p]["ar1"]) < 1e-12 for p in reported
            )
        print(
            f"  release path {shifts}: {side[shifts]['release_ms_per_query']:.2f} ms/query, "
            f"batched {side[shifts]['batched_ms_per_query']:.3f}, same top-1 "
            f"{side[shifts]['same_top1']}/{side[shifts]['top1']}",
            flush=True,
        )
    results["release_side_by_side"] = side
    results["column_shift_distance"] = shift_distance_alone(index, max(args.repeat, 5))
    (out / "scancontext_results.json").write_text(json.dumps(results, indent=1))
    return results


PAIR_ORDER = (
    "00-base>01-reverse",
    "00-base>02-lane",
    "01-reverse>00-base",
    "01-reverse>02-lane",
    "02-lane>00-base",
    "02-lane>01-reverse",
)


def markdown(results: dict[str, Any]) -> str:
    m = results["machine"]
    lines = [
        f"Machine: {m['cpu_model']}, {m['cores']} cores, {m['memory_gib']} GiB; faiss "
        f"{m['faiss-cpu']}, numpy {m['numpy']}, scipy {m['scipy']}; {m['date_utc']} UTC "
        f"(load {m['load_average_at_start'].split()[0]}); cvtstream {m['git_head']}"
        f"{' (changed)' if m['cvtstream_changed_vs_head'] else ''}.",
        "",
        "AR@1 % per (database > query) pair and over all six; match time: every session "
        f"against every other, top-{TOP_K}, median of {results['repeat']} (s)",
        "",
        "| option | " + " | ".join(PAIR_ORDER) + " | all pairs | match s |",
        "|---" * (len(PAIR_ORDER) + 3) + "|",
    ]

    def row(name: str, r: dict[str, Any], seconds: str) -> str:
        cells = [f"{100 * r['pairs'][p]['ar1']:.1f}" for p in PAIR_ORDER]
        return f"| {name} | " + " | ".join(cells) + f" | {100 * r['ar1']:.1f} | {seconds} |"

    for key, r in results["options"].items():
        candidates, shifts = key.split("/")
        what = "all shifts" if shifts == "all" else f"sector key, ratio {SEARCH_RATIO}"
        lines.append(
            row(
                f"{candidates} candidates, {what}",
                r,
                f"{r['median_s']:.2f} ({min(r['seconds']):.2f}-{max(r['seconds']):.2f})",
            )
        )
    lines.append(
        row("flat (before): flattened, L2-normalised, FAISS L2 top-1", results["flat"], "")
    )
    side = results["release_side_by_side"]
    lines += [
        "",
        "Per query (one query scan against one database session, 10 candidates): the "
        "release's loop against cvtstream's batched search, same run, interleaved",
        "",
        "| shifts | searches | release loop ms/query | batched ms/query | ratio | same "
        "top-1 | same yaw (of those) | max distance diff |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for shifts, s in side.items():
        lines.append(
            f"| {shifts} | {s['searches']} | {s['release_ms_per_query']:.2f} | "
            f"{s['batched_ms_per_query']:.3f} | {s['ratio']:.0f}x | {s['same_top1']} of "
            f"{s['top1']} | {s['same_yaw']} | {s['max_distance_diff']:.1e} |"
        )
    c = results["column_shift_distance"]
    lines += [
        "",
        "`column_shift_distance` alone, 10 candidates a query (microseconds per query)",
        "",
        "| shifts | one query a call | 120 queries a call |",
        "|---|---|---|",
    ]
    for shifts, s in c.items():
        lines.append(
            f"| {shifts} | {s['us_per_query_one_a_call']:.0f} | "
            f"{s['us_per_query_120_a_call']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "scancontext")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--markdown-only", action="store_true", help="table from the JSON")
    args = parser.parse_args(argv)
    if args.markdown_only:
        results = json.loads((args.out / "scancontext_results.json").read_text())
    else:
        results = run(args)
    text = markdown(results)
    (args.out / "scancontext_results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
