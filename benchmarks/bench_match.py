"""Fleet-scale matching benchmark: the search index, matching (all-others, all pairs) and the
report, on descriptor fleets of 10, 40, 100 and 1000 sessions x 1000 scans, with the
per-query loop cvtstream had before (``per_query_search.py``) side by side in the same run.

**The fleets.** A real index first: three simulated VLP-16 sessions of 1000 scans (``00-base``,
``01-reverse``, ``02-lane``, seed 5) indexed with CVTNet (``--weights random --preset vlp16``:
no trained checkpoint is assumed) into ``OUT/source-index``. A fleet of S sessions clones them:
session i copies source session i mod 3 row by row, with Gaussian noise on every descriptor
value (sigma chosen so that two clones of a scan are as far apart as a real revisit: the
median squared distance of a lane scan to its nearest base scan by position, measured on the
source index) and on every position (0.5 m per axis), its yaw signatures unchanged, and its
stamps a day later than the session before. Written as a cvtstream index (Parquet parts) into
``OUT/fleet-S``; reused while ``fleet.json`` records the same parameters.

**The measurements.** Each one is a fresh process (peak RSS is its own ``VmHWM``): ``open``
(the search index built from the table), ``ivfpq`` (the compressed index trained and filled),
``all-others`` (every session against all others, top-20, method auto), ``pairs`` (every
session against every other on its own, top-20; up to ``--pairs-up-to`` sessions), ``report``
(of each), and ``one-vs-rest``: session ``s0000`` against the 39 (or 9) others, exact, by the
per-query loop and by the batched search, interleaved ``--repeat`` times, with the matches
compared. ``grid``: the compressed index's search parameters (nprobe, candidates) timed on ten
query sessions and checked against exact search.

Run ``.venv/bin/python benchmarks/bench_match.py``; ``--sessions 10 40`` for a quick run.
Results: ``OUT/match_results.json`` and ``OUT/match_results.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SCANS = 1000
ALL = 1000  # yaw_top that gives every match of one-vs-rest a yaw, as the per-query loop did
POSITION_SIGMA_M = 0.5
SEED = 5
MB = 2**20


def _status_mb(*keys: str) -> dict[str, float]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key = line.split(":")[0]
        if key in keys:
            out[key] = int(line.split()[1]) / 1024
    return out


class _PeakMemory(threading.Thread):
    """Peak anonymous and file-backed resident memory, sampled every 20 ms: memory-mapped
    files count in RSS as the pages read, though the kernel may drop them at any time."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak = {"RssAnon": 0.0, "RssFile": 0.0}
        self.running = True

    def run(self) -> None:
        while self.running:
            for key, value in _status_mb("RssAnon", "RssFile").items():
                self.peak[key] = max(self.peak[key], value)
            time.sleep(0.02)


# ----------------------------------------------------------------------------- the fleets


def ensure_source(out: Path) -> Path:
    """The real index the fleets are cloned from (simulated, then indexed, once)."""
    index = out / "source-index"
    if (index / "index.json").exists():
        return index
    cli = [sys.executable, "-m", "cvtstream"]
    fleet = out / "source-fleet"
    if len(list(fleet.glob("*.mcap"))) != 3:
        subprocess.run([*cli, "synth", "--out", str(fleet), "--sessions", "3",
                        "--scans-per-session", str(SCANS), "--sensor", "vlp16", "--seed",
                        str(SEED)], check=True)  # fmt: skip
    subprocess.run([*cli, "index", str(fleet), "--out", str(index), "--weights", "random",
                    "--preset", "vlp16"], check=True)  # fmt: skip
    return index


def _jitter_sigma(source: Path) -> float:
    """Per-value noise making two clones of a scan as far apart as a real revisit."""
    import numpy as np

    from cvtstream.retrieval import load_sessions

    base, lane = load_sessions(source, ["00-base", "02-lane"])
    gap = np.linalg.norm(lane.position[:, None] - base.position[None], axis=2)
    nearest = gap.argmin(axis=1)
    d2 = ((lane.descriptors - base.descriptors[nearest]) ** 2).sum(axis=1)
    return float(np.sqrt(np.median(d2) / (2 * base.descriptors.shape[1])))


def ensure_fleet(out: Path, source: Path, sessions: int) -> Path:
    """A descriptor fleet of ``sessions`` x 1000 scans cloned from ``source``."""
    import numpy as np
    import pyarrow as pa

    from cvtstream.store.descriptors import read_session
    from cvtstream.store.index_dir import IndexDir
    from cvtstream.store.parquet import PartWriter, part_metadata

    folder = out / f"fleet-{sessions}"
    parts = IndexDir(source).sessions()
    sigma = _jitter_sigma(source)
    params = {
        "sessions": sessions,
        "scans": SCANS,
        "sigma": sigma,
        "position_sigma_m": POSITION_SIGMA_M,
        "source": str(source),
        "seed": SEED,
    }
    marker = folder / "fleet.json"
    if marker.exists() and json.loads(marker.read_text()) == params:
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    shutil.copy(source / "index.json", folder / "index.json")
    tables = [read_session(p) for p in parts.values()]
    meta = part_metadata(next(iter(parts.values()))[0])
    schema = tables[0].schema
    rng = np.random.default_rng(SEED)
    day = 86_400 * 10**9
    for i in range(sessions):
        name = f"s{i:04d}"
        t = tables[i % len(tables)]
        flat = t.column("descriptor").combine_chunks().flatten().to_numpy()
        noisy = (flat + rng.normal(0, sigma, flat.shape)).astype(np.float32)
        cols = {c: t.column(c) for c in t.column_names}
        cols["session"] = pa.array([name] * len(t))
        cols["descriptor"] = pa.FixedSizeListArray.from_arrays(
            pa.array(noisy), t.schema.field("descriptor").type.list_size
        )
        cols["stamp_ns"] = pa.array(t.column("stamp_ns").to_numpy() + i * day)
        for c in "xyz":
            v = t.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
            cols[c] = pa.array(v + rng.normal(0, POSITION_SIGMA_M, len(v)))
        table = pa.Table.from_pydict(cols, schema=schema)
        path = IndexDir(folder).part_path(name, "bench")
        with PartWriter(path, schema, {**meta, "unit": {"id": "bench", "session": name}}) as w:
            w.write(table)
    marker.write_text(json.dumps(params))
    return folder


# ----------------------------------------------------------------------------- children


def child(stage: str, fleet: Path, work: Path, extra: dict[str, Any]) -> dict[str, Any]:
    """One measurement, inside a fresh process."""
    start = time.perf_counter()
    cpu = time.process_time()
    memory = _PeakMemory()
    memory.start()
    out: dict[str, Any] = {}
    if stage == "open":
        from cvtstream.retrieval import FleetIndex

        shutil.rmtree(fleet / "search", ignore_errors=True)
        index = FleetIndex.open(fleet)
        out.update(rows=index.size, sessions=len(index.sessions))
    elif stage == "ivfpq":
        from cvtstream.retrieval import FleetIndex, IvfPqSettings

        index = FleetIndex.open(fleet)
        catalog = json.loads((fleet / "search" / "catalog.json").read_text())
        catalog["ivfpq"] = None  # train afresh
        (fleet / "search" / "catalog.json").write_text(json.dumps(catalog))
        built = FleetIndex.open(fleet).ivfpq(IvfPqSettings())
        out.update(ntotal=int(built.ntotal), entry=FleetIndex.open(fleet).catalog["ivfpq"])
    elif stage in ("all-others", "pairs"):
        from cvtstream.pipeline import MatchStage, match_index

        target = work / stage
        shutil.rmtree(target, ignore_errors=True)
        db = [] if stage == "all-others" else ["*"]
        against = "all-others" if stage == "all-others" else "each"
        result = match_index(
            fleet,
            MatchStage(
                out=target,
                queries=["*"],
                db=db,
                against=against,
                top_k=20,
                method=extra.get("method", "auto"),
            ),
        )
        out.update(method=result.method, rows=result.rows, recall=result.recall,
                   queries=len(result.queries))  # fmt: skip
    elif stage == "report":
        from cvtstream.pipeline import ReportStage, report_models

        target = work / f"report-{extra['of']}"
        shutil.rmtree(target, ignore_errors=True)
        reports = report_models({"cvtnet": (fleet, work / extra["of"])}, ReportStage(out=target))
        report = reports["cvtnet"]
        out.update(pairs=len(report["pairs"]), sessions=len(report["sessions"]),
                   ar1=report["total"].get("ar1"), f1max=report["total"]["pr"]["f1_max"],
                   html_mb=(target / "report.html").stat().st_size / MB,
                   json_mb=(target / "report.json").stat().st_size / MB)  # fmt: skip
    elif stage in ("one-old", "one-new"):
        import faiss  # noqa: F401  (both paths use it: imported before the clock)
        import pyarrow.parquet as pq
        import scipy.fft  # noqa: F401

        from benchmarks.per_query_search import per_query_search
        from cvtstream.retrieval import FleetIndex, search

        names = FleetIndex.open(fleet).names
        query, dbs = names[0], names[1 : 1 + int(extra["against"])]
        for call in ("first", "second"):  # the first in a fresh process, then again, warm
            clock = time.perf_counter()
            if stage == "one-old":
                table = per_query_search(fleet, queries=[query], db=dbs, k=20)[query]
            else:
                table = search(fleet, queries=[query], db=dbs, k=20, method="exact",
                               yaw_top=int(extra["yaw_top"]))[query].table  # fmt: skip
            out[f"seconds_{call}"] = time.perf_counter() - clock
            if stage == "one-old":
                break  # 55 s: its second call is no different
        out["seconds_search"] = out["seconds_first"]
        pq.write_table(table, work / f"{stage}-{extra.get('yaw_top', 'all')}.parquet")
    elif stage == "grid":
        out.update(_grid(fleet, extra))
    memory.running = False
    out.update(wall_s=time.perf_counter() - start, cpu_s=time.process_time() - cpu,
               peak_rss_mb=_status_mb("VmHWM")["VmHWM"],
               peak_anon_mb=memory.peak["RssAnon"], peak_file_mb=memory.peak["RssFile"],
               maxrss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # fmt: skip
    return out


def _grid(fleet: Path, extra: dict[str, Any]) -> dict[str, Any]:
    """The compressed index's search settings: time and agreement with exact search."""
    import numpy as np

    from cvtstream.retrieval import FleetIndex, IvfPqSettings, knn
    from cvtstream.retrieval.matching import RecallSample

    index = FleetIndex.open(fleet)
    ivf = index.ivfpq(IvfPqSettings())
    picks = np.linspace(0, len(index.sessions) - 1, 10).astype(int)
    truth = {}
    for i in picks.tolist():
        s = index.sessions[i]
        q = np.ascontiguousarray(index.descriptors[s.start : s.stop])
        truth[i] = knn.exact(index, q, 20, [(0, s.start), (s.stop, index.size)])
    rows = []
    for nprobe in extra["nprobe"]:
        for candidates in extra["candidates"]:
            sample, seconds = RecallSample(), []
            for i in picks.tolist():
                s = index.sessions[i]
                q = np.ascontiguousarray(index.descriptors[s.start : s.stop])
                t0 = time.perf_counter()
                found = knn.compressed(index, ivf, q, 20, [(0, s.start), (s.stop, index.size)],
                                       nprobe=nprobe, candidates=candidates)  # fmt: skip
                seconds.append(time.perf_counter() - t0)
                index.release()
                sample.add(found, truth[i])
            rows.append(
                {
                    "nprobe": nprobe,
                    "candidates": candidates,
                    "ms_per_session": 1000 * statistics.median(seconds),
                    **sample.as_dict(),
                }
            )
    return {"grid": rows, "factory": index.catalog["ivfpq"]["factory"]}


def measure(stage: str, fleet: Path, work: Path, **extra: Any) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--child", stage, "--fleet", str(fleet), "--work", str(work),
           "--extra", json.dumps(extra)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{stage} on {fleet.name} failed:\n{proc.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    print(
        f"  {fleet.name} {stage} {extra or ''}: {result['wall_s']:.2f} s, "
        f"peak RSS {result['peak_rss_mb']:.0f} MB",
        flush=True,
    )
    return result


def _same(work: Path, yaw_top: int) -> dict[str, Any]:
    """The per-query loop's matches against the batched ones, and where both give yaws, how many
    agree: float32 FFTs may pick the neighbouring column on a near-tie."""
    import numpy as np
    import pyarrow.parquet as pq

    old = pq.read_table(work / "one-old-all.parquet")
    new = pq.read_table(work / f"one-new-{yaw_top}.parquet")
    keys = ["query_seq", "db_session", "db_seq", "rank", "distance"]
    same: dict[str, Any] = {"matches": all(old.column(k).equals(new.column(k)) for k in keys)}
    if yaw_top == ALL and same["matches"]:
        a, b = (t.column("yaw_deg").to_numpy() for t in (old, new))
        diff = np.abs((a - b + 180.0) % 360.0 - 180.0)
        same.update(yaws=len(a), yaws_equal=int((diff == 0).sum()),
                    max_yaw_diff_deg=float(diff.max()))  # fmt: skip
    return same


def _same_text(same: bool | dict[str, Any]) -> str:
    if isinstance(same, bool):  # results written before yaws were counted
        return f"identical matches: {same}"
    text = f"identical matches: {same['matches']}"
    if "yaws" in same:
        text += (
            f"; yaws equal for {same['yaws_equal']:,} of {same['yaws']:,} (the rest within "
            f"{same['max_yaw_diff_deg']:.1f} deg)"
        )
    return text


# ----------------------------------------------------------------------------- the run


def run(args: argparse.Namespace) -> dict[str, Any]:
    from benchmarks.common import machine
    from cvtstream.retrieval import EXACT_LIMIT

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    source = ensure_source(out)
    path = out / "match_results.json"
    earlier = json.loads(path.read_text()) if path.exists() and args.keep else {}
    results: dict[str, Any] = {"machine": machine("faiss-cpu", "numpy", "pyarrow", "scipy"),
                               "fleets": earlier.get("fleets", {})}  # fmt: skip
    for sessions in args.sessions:
        clock = time.perf_counter()
        fleet = ensure_fleet(out, source, sessions)
        work = out / f"work-{sessions}"
        work.mkdir(exist_ok=True)
        r: dict[str, Any] = {"machine": machine("faiss-cpu"),
                             "generate_s": time.perf_counter() - clock,
                             "params": json.loads((fleet / "fleet.json").read_text())}  # fmt: skip
        print(f"fleet of {sessions} sessions ready", flush=True)
        r["open"] = measure("open", fleet, work)
        if sessions * SCANS >= 100_000 or args.ivfpq_everywhere:
            r["ivfpq"] = measure("ivfpq", fleet, work)
            r["grid"] = measure("grid", fleet, work, nprobe=args.nprobe,
                                candidates=args.candidates)  # fmt: skip
        if sessions <= args.exact_up_to and sessions * SCANS > EXACT_LIMIT:
            r["all-others-exact"] = measure("all-others", fleet, work, method="exact")
        r["all-others"] = measure("all-others", fleet, work)
        r["report-all-others"] = measure("report", fleet, work, of="all-others")
        if sessions <= args.pairs_up_to:
            r["pairs"] = measure("pairs", fleet, work)
            r["report-pairs"] = measure("report", fleet, work, of="pairs")
        if sessions <= args.one_up_to:
            against = min(39, sessions - 1)
            tops = (0, 1, ALL)
            runs: dict[str, list[dict[str, Any]]] = {"old": [], **{f"new-{t}": [] for t in tops}}
            for _ in range(args.repeat):  # interleaved: old, new, new, new, old, ...
                runs["old"].append(measure("one-old", fleet, work, against=against))
                for top in tops:
                    runs[f"new-{top}"].append(measure("one-new", fleet, work, against=against,
                                                      yaw_top=top))  # fmt: skip
            med = {k: statistics.median(x["seconds_first"] for x in v) for k, v in runs.items()}
            warm = {k: statistics.median(x.get("seconds_second", x["seconds_first"]) for x in v)
                    for k, v in runs.items()}  # fmt: skip
            r["one-vs-rest"] = {"against": against, "runs": runs, "median_s": med,
                                "median_warm_s": warm,
                                "speedup": {str(t): med["old"] / med[f"new-{t}"] for t in tops},
                                "speedup_warm": {str(t): med["old"] / warm[f"new-{t}"]
                                                 for t in tops},
                                "identical": {str(t): _same(work, t) for t in tops}}  # fmt: skip
        results["fleets"][str(sessions)] = r
        (out / "match_results.json").write_text(json.dumps(results, indent=1))
    return results


def markdown(results: dict[str, Any]) -> str:
    m = results["machine"]
    lines = [f"Machine: {m['cpu_model']}, {m['cores']} cores, {m['memory_gib']} GiB; faiss "
             f"{m['faiss-cpu']}, numpy {m['numpy']}; {m['date_utc']} UTC; cvtstream "
             f"{m['git_head']}{' (changed)' if m['cvtstream_changed_vs_head'] else ''}.",
             "Each fleet measured at: " + ", ".join(
                 f"{s} sessions cvtstream {r['machine']['git_head']} ({r['machine']['date_utc']}"
                 f" UTC, load {r['machine']['load_average_at_start'].split()[0]})"
                 for s, r in results["fleets"].items()) + ".", "",
             "| sessions x scans | stage | wall s | peak RSS MB (anon + files) | notes |",
             "|---|---|---|---|---|"]  # fmt: skip
    for sessions, r in results["fleets"].items():
        size = f"{int(sessions)} x {SCANS}"
        stages = ("open", "ivfpq", "all-others-exact", "all-others", "report-all-others",
                  "pairs", "report-pairs")  # fmt: skip
        for stage in stages:
            if stage not in r:
                continue
            x = r[stage]
            note = ""
            if stage in ("all-others", "all-others-exact", "pairs"):
                note = f"{x['method']}, {x['rows']:,} matches"
                if x["recall"].get("recall_sample"):
                    note += (f", Recall@1 vs exact {x['recall']['recall_at_1_vs_exact']:.3f}, "
                             f"top-20 overlap {x['recall']['recall_vs_exact']:.3f} "
                             f"({x['recall']['recall_sample']} queries)")  # fmt: skip
            elif stage.startswith("report"):
                note = (f"{x['pairs']} pairs, HTML {x['html_mb']:.2f} MB, JSON "
                        f"{x['json_mb']:.1f} MB, AR@1 {100 * (x['ar1'] or 0):.1f} %, "
                        f"F1max {x['f1max']:.3f}")  # fmt: skip
            elif stage == "ivfpq":
                e = x["entry"]
                note = (
                    f"{e['factory']}: trained on {e['trained_rows']:,} rows in "
                    f"{e['train_seconds']} s, {e['rows']:,} added in {e['add_seconds']} s"
                )
            rss = f"{x['peak_rss_mb']:.0f} ({x['peak_anon_mb']:.0f} + {x['peak_file_mb']:.0f})"
            lines.append(f"| {size} | {stage} | {x['wall_s']:.1f} | {rss} | {note} |")
        one = r.get("one-vs-rest")
        if one:
            med, warm, same = one["median_s"], one["median_warm_s"], one["identical"]
            for top, what in (("0", "no yaw"), ("1", "yaw for each query's best match"),
                              (str(ALL), "a yaw for every match, as the loop")):  # fmt: skip
                lines.append(
                    f"| {size} | one session vs {one['against']}, exact, {what} | per-query "
                    f"{med['old']:.2f}; batched {med['new-' + top]:.3f} (first call), "
                    f"{warm['new-' + top]:.3f} (again) | | {one['speedup'][top]:.0f}x / "
                    f"{one['speedup_warm'][top]:.0f}x faster; {_same_text(same[top])} |"
                )
    for sessions, r in results["fleets"].items():
        if "grid" in r:
            g = r["grid"]
            lines += ["", f"{int(sessions)} x {SCANS}, {g['factory']}: search settings (10 query "
                      "sessions, all-others, top-20)", "",
                      "| nprobe | candidates | ms / query session | Recall@1 vs exact | top-20 "
                      "overlap |", "|---|---|---|---|---|"]  # fmt: skip
            for row in g["grid"]:
                lines.append(f"| {row['nprobe']} | {row['candidates']} | "
                             f"{row['ms_per_session']:.0f} | {row['recall_at_1_vs_exact']:.3f} | "
                             f"{row['recall_vs_exact']:.3f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, nargs="+", default=[10, 40, 100, 1000])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "match")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--pairs-up-to", type=int, default=40)
    parser.add_argument("--one-up-to", type=int, default=40)
    parser.add_argument("--ivfpq-everywhere", action="store_true")
    parser.add_argument("--keep", action="store_true", help="keep other fleets' results")
    parser.add_argument("--exact-up-to", type=int, default=100, help="exact all-others too")
    parser.add_argument("--nprobe", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--candidates", type=int, nargs="+", default=[100, 200, 400, 800])
    parser.add_argument("--markdown-only", action="store_true", help="table from the JSON")
    parser.add_argument("--child")
    parser.add_argument("--fleet", type=Path)
    parser.add_argument("--work", type=Path)
    parser.add_argument("--extra", default="{}")
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.fleet, args.work, json.loads(args.extra))))
        return 0
    if args.markdown_only:
        results = json.loads((args.out / "match_results.json").read_text())
        for sessions, r in results["fleets"].items():  # identity from the outputs kept on disk
            work = args.out / f"work-{sessions}"
            if "one-vs-rest" in r and (work / "one-old-all.parquet").exists():
                r["one-vs-rest"]["identical"] = {str(t): _same(work, t) for t in (0, 1, ALL)}
        text = markdown(results)
        (args.out / "match_results.md").write_text(text)
        print(text)
        return 0
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    results = run(args)
    text = markdown(results)
    (args.out / "match_results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
