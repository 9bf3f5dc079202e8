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
session against every other on its own, top-20; up to ``--pairs-up-to`` sessions; with its
report ``--repeat`` times, the run whose sum is the median kept), ``report`` (of each), and
``one-vs-rest``: session ``s0000`` against the 39 (or 9) others, exact, by the per-query loop
and by the batched search, interleaved ``--repeat`` times, with the matches compared.
``grid``: the compressed index's search parameters (nprobe, candidates) timed on ten query
sessions and checked against exact search.

**Scan Context** (``--descriptor scancontext``, into ``benchmarks/out/match-scancontext``): the
source index is made with Scan Context and the fleets clone its images. The noise goes on the
filled bins only, clipped at 0, so a clone is still a Scan Context image (empty bins stay
empty); its sigma is chosen by the method's own distance instead of L2: the median
column-shift distance between two clones of a base scan equals the median distance of a lane
scan to the base scan nearest by position (bisection on 500 base scans). Matching re-ranks the
ring-key candidates as ``cvtstream match`` does by default (10 candidates, every shift); the
search index's keys are the ring keys, and its compressed index is searched with the ring
keys' defaults (nprobe 32, 100 candidates). ``one-vs-rest`` compares CVTNet's old per-query loop and
is not run (``bench_scancontext.py`` has the release's per-query loop), and ``final-recall``
checks, on the same sampled queries as ``match.json``'s recall, the re-ranked top-1 of the
compressed index against the re-ranked top-1 of exact ring-key search.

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

SCANS = 1000
ALL = 1000  # yaw_top that gives every match of one-vs-rest a yaw, as the per-query loop did
POSITION_SIGMA_M = 0.5
SEED = 5
MB = 2**20
SC_SIGMA_SAMPLE = 500  # base scans whose clones set the Scan Context noise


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


def ensure_source(out: Path, descriptor: str = "cvtnet") -> Path:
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
    model = (["--weights", "random", "--preset", "vlp16"] if descriptor == "cvtnet"
             else ["--descriptor", descriptor])  # fmt: skip
    subprocess.run([*cli, "index", str(fleet), "--out", str(index), *model], check=True)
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


def _sc_noise(flat: Any, sigma: float, rng: Any) -> Any:
    """Scan Context images with noise on the filled bins, clipped at 0; empty bins stay 0."""
    import numpy as np

    filled = flat != 0
    noisy = np.where(filled, flat + rng.normal(0, sigma, flat.shape), 0.0)
    return np.maximum(noisy, 0.0).astype(np.float32)


def _sc_sigma(source: Path) -> dict[str, float]:
    """Scan Context's analogue: the sigma at which two noisy clones of a base scan are, by the
    median column-shift distance, as far apart as a lane scan is from the base scan nearest
    by position (bisection); with the L2 rule's value over filled bins, for reference."""
    import numpy as np

    from cvtstream.models.scancontext import column_shift_distance
    from cvtstream.retrieval import load_sessions

    base, lane = load_sessions(source, ["00-base", "02-lane"])
    gap = np.linalg.norm(lane.position[:, None] - base.position[None], axis=2)
    nearest = gap.argmin(axis=1)
    target_d, _ = column_shift_distance(lane.descriptors, base.descriptors[nearest][:, None])
    target = float(np.median(target_d))
    d2 = ((lane.descriptors - base.descriptors[nearest]) ** 2).sum(axis=1)
    filled = float((base.descriptors != 0).sum(axis=1).mean())
    pick = np.linspace(0, len(base.descriptors) - 1, SC_SIGMA_SAMPLE).astype(int)
    sample = base.descriptors[pick]

    def median_distance(sigma: float) -> float:
        rng = np.random.default_rng(SEED)
        a, b = _sc_noise(sample, sigma, rng), _sc_noise(sample, sigma, rng)
        return float(np.median(column_shift_distance(a, b[:, None])[0]))

    lo, hi = 0.0, 1.0
    while median_distance(hi) < target:
        lo, hi = hi, 2 * hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if median_distance(mid) < target else (lo, mid)
    sigma = 0.5 * (lo + hi)
    return {"sigma": sigma, "target_distance": target, "clone_distance": median_distance(sigma),
            "l2_rule_sigma": float(np.sqrt(np.median(d2) / (2 * filled))),
            "clipped_fraction": float(np.mean(_sc_noise(sample, sigma, np.random.default_rng(
                SEED))[sample != 0] == 0))}  # fmt: skip


def ensure_fleet(out: Path, source: Path, sessions: int, descriptor: str = "cvtnet") -> Path:
    """A descriptor fleet of ``sessions`` x 1000 scans cloned from ``source``."""
    import numpy as np
    import pyarrow as pa

    from cvtstream.store.descriptors import read_session
    from cvtstream.store.index_dir import IndexDir
    from cvtstream.store.parquet import PartWriter, part_metadata

    folder = out / f"fleet-{sessions}"
    parts = IndexDir(source).sessions()
    sc = _sc_sigma(source) if descriptor == "scancontext" else None
    sigma = sc["sigma"] if sc else _jitter_sigma(source)
    params = {
        "sessions": sessions,
        "scans": SCANS,
        "sigma": sigma,
        "position_sigma_m": POSITION_SIGMA_M,
        "source": str(source),
        "seed": SEED,
    }
    if sc:
        params.update(descriptor=descriptor, sigma_rule=sc)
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
        if sc:
            noisy = _sc_noise(flat, sigma, rng)
        else:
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
        from cvtstream.retrieval import IvfPqSettings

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
                ivfpq=IvfPqSettings(nprobe=extra.get("nprobe"), candidates=extra.get("candidates")),
            ),
        )
        out.update(method=result.method, rows=result.rows, recall=result.recall,
                   queries=len(result.queries))  # fmt: skip
    elif stage == "report":
        from cvtstream.pipeline import ReportStage, report_models

        target = work / f"report-{extra['of']}"
        shutil.rmtree(target, ignore_errors=True)
        name = extra.get("descriptor", "cvtnet")
        reports = report_models(
            {name: (fleet, work / extra["of"])}, ReportStage(out=target)
        ).reports
        report = reports[name]
        out.update(pairs=len(report.pairs), sessions=len(report.sessions),
                   ar1=report.total.ar1, f1max=report.total.pr.f1_max,
                   html_mb=(target / "report.html").stat().st_size / MB,
                   json_mb=(target / "report.json").stat().st_size / MB)  # fmt: skip
    elif stage in ("one-old", "one-new"):
        import faiss  # noqa: F401  (both paths use it: imported before the clock)
        import pyarrow.parquet as pq
        import scipy.fft  # noqa: F401

        from cvtstream.retrieval import FleetIndex, search
        from cvtstream.testing.per_query_search import per_query_search

        names = FleetIndex.open(fleet).names
        query, dbs = names[0], names[1 : 1 + int(extra["against"])]
        for call in ("first", "second"):  # the first in a fresh process, then again, warm
            clock = time.perf_counter()
            if stage == "one-old":
                table = per_query_search(fleet, queries=[query], db=dbs, top_k=20)[query]
            else:
                table = search(fleet, queries=[query], db=dbs, top_k=20, method="exact",
                               yaw_top=int(extra["yaw_top"]))[query].table  # fmt: skip
            out[f"seconds_{call}"] = time.perf_counter() - clock
            if stage == "one-old":
                break  # 55 s: its second call is no different
        out["seconds_search"] = out["seconds_first"]
        pq.write_table(table, work / f"{stage}-{extra.get('yaw_top', 'all')}.parquet")
    elif stage == "grid":
        out.update(_grid(fleet, extra))
    elif stage == "final-recall":
        out.update(_final_recall(fleet, work / "all-others"))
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
        q = np.ascontiguousarray(index.keys[s.start : s.stop])
        truth[i] = knn.exact(index, q, 20, [(0, s.start), (s.stop, index.size)])
    rows = []
    for nprobe in extra["nprobe"]:
        for candidates in extra["candidates"]:
            sample, seconds = RecallSample(), []
            for i in picks.tolist():
                s = index.sessions[i]
                q = np.ascontiguousarray(index.keys[s.start : s.stop])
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


def _final_recall(fleet: Path, matches: Path) -> dict[str, Any]:
    """A re-ranked method's top-1 from ``matches`` (all-others) against the one exact search
    of its keys gives after the same re-ranking, on ``match.json``'s sampled queries."""
    import numpy as np
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from cvtstream.retrieval import FleetIndex, MatchSettings, part_path, plan, sample_rows
    from cvtstream.retrieval.matching import nearest

    index = FleetIndex.open(fleet)
    settings = MatchSettings(queries=["*"], against="all-others")
    tasks = plan(index, settings)
    sample = sample_rows(index, tasks)
    same = total = 0
    for task in tasks:
        rows = sample.get(task.query)
        if rows is None:
            continue
        q = index.session(task.query)
        found, _ = nearest(index, np.ascontiguousarray(index.descriptors[q.start + rows]), 1,
                           index.ranges(task.dbs), settings.rerank)  # fmt: skip
        table = pq.read_table(part_path(matches, task.query),
                              columns=["query_seq", "db_session", "db_seq", "rank"])  # fmt: skip
        table = table.filter(pc.equal(table["rank"], 0))
        seq = np.asarray(index.rows["seq"][q.start + rows])
        pairs = zip(table["db_session"].to_pylist(), table["db_seq"].to_pylist(), strict=True)
        got = dict(zip(table["query_seq"].to_pylist(), pairs, strict=True))
        ids = found.ids[:, 0]
        names = np.array(index.names)[index.session_of(ids)]
        for s, name, row in zip(seq.tolist(), names.tolist(), ids.tolist(), strict=True):
            total += 1
            same += int(got.get(s) == (name, int(index.rows["seq"][row])))
        index.release()
    return {"final_top1_same": same, "final_sample": total,
            "final_recall_at_1_vs_exact": same / total if total else None}  # fmt: skip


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
    from common import machine

    from cvtstream.retrieval import EXACT_LIMIT

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    descriptor = args.descriptor
    source = ensure_source(out, descriptor)
    path = out / "match_results.json"
    earlier = json.loads(path.read_text()) if path.exists() and args.keep else {}
    results: dict[str, Any] = {"machine": machine("faiss-cpu", "numpy", "pyarrow", "scipy"),
                               "descriptor": descriptor,
                               "fleets": earlier.get("fleets", {})}  # fmt: skip
    for sessions in args.sessions:
        clock = time.perf_counter()
        fleet = ensure_fleet(out, source, sessions, descriptor)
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
        if descriptor != "cvtnet" and r["all-others"]["method"] == "ivfpq":
            r["final-recall"] = measure("final-recall", fleet, work)
        r["report-all-others"] = measure("report", fleet, work, of="all-others",
                                         descriptor=descriptor)  # fmt: skip
        if sessions <= args.pairs_up_to:  # the 60 s goal: match plus report, --repeat times
            runs = [(measure("pairs", fleet, work),
                     measure("report", fleet, work, of="pairs", descriptor=descriptor))
                    for _ in range(args.repeat)]  # fmt: skip
            runs.sort(key=lambda run: run[0]["wall_s"] + run[1]["wall_s"])
            r["pairs"], r["report-pairs"] = runs[len(runs) // 2]  # the median by their sum
            r["pairs-repeats"] = [[a["wall_s"], b["wall_s"]] for a, b in runs]
        if sessions <= args.one_up_to and descriptor == "cvtnet":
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
                    sc = results.get("descriptor") == "scancontext"
                    k = "top-10 ring-key" if sc else "top-20"
                    note += (f", Recall@1 vs exact {x['recall']['recall_at_1_vs_exact']:.3f}, "
                             f"{k} overlap {x['recall']['recall_vs_exact']:.3f} "
                             f"({x['recall']['recall_sample']} queries)")  # fmt: skip
                if stage == "all-others" and "final-recall" in r:
                    f = r["final-recall"]
                    note += (f"; re-ranked top-1 same as exact's: {f['final_top1_same']} of "
                             f"{f['final_sample']} ({f['final_recall_at_1_vs_exact']:.3f}, "
                             f"{f['wall_s']:.0f} s to check)")  # fmt: skip
            elif stage.startswith("report"):
                note = (f"{x['pairs']} pairs, HTML {x['html_mb']:.2f} MB, JSON "
                        f"{x['json_mb']:.1f} MB, AR@1 {100 * (x['ar1'] or 0):.1f} %, "
                        f"F1max {x['f1max']:.3f}")  # fmt: skip
            if stage == "report-pairs" and len(r.get("pairs-repeats", [])) > 1:
                sums = ", ".join(f"{a:.1f} + {b:.1f}" for a, b in r["pairs-repeats"])
                note += f"; match + report, the median of {len(r['pairs-repeats'])} runs: {sums}"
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
            what = " of the ring keys" if results.get("descriptor") == "scancontext" else ""
            lines += ["", f"{int(sessions)} x {SCANS}, {g['factory']}: search settings{what} (10 "
                      "query sessions, all-others, top-20)", "",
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
    parser.add_argument("--descriptor", choices=["cvtnet", "scancontext"], default="cvtnet",
                        help="the source index's model, which the fleets clone")  # fmt: skip
    parser.add_argument("--out", type=Path, default=None, help="default: benchmarks/out/match "
                        "(cvtnet), benchmarks/out/match-scancontext")  # fmt: skip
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
    if args.out is None:
        suffix = "" if args.descriptor == "cvtnet" else f"-{args.descriptor}"
        args.out = REPO / "benchmarks" / "out" / f"match{suffix}"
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
