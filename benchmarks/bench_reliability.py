"""Reliability benchmark: kills survived, damaged files tried, full disks, fuzz cases, rows lost.

The same faults as the tests (``tests/test_pipeline_faults.py``, ``tests/sources/test_fuzz.py``),
many more of them:

* **SIGKILL**: ``cvtstream index`` (CVTNet) killed at random moments, several times per output
  folder, then run again; the table must equal a clean run's, with no temporary file left.
* **Damaged logs**: for each seed, damaged copies of a log (:mod:`cvtstream.testing.damage`:
  three random cuts, flipped bits in chunk data, a flipped bit in a chunk header, a corrupt
  record length without summary, a summary with wrong offsets and a valid CRC), plus an empty
  file and a text file; every scan outside the damage must be indexed, each problem reported once.
* **Full disk**: the index run under a random per-file size limit (RLIMIT_FSIZE), then again
  without; no partial part may be left, and the second run must end with the clean table.
* **Fuzzing**: the hypothesis fuzz tests with ``--fuzz-examples`` examples each.

Rows lost counts scans a clean run indexes that the faulted one (after its re-run) does not,
plus any row it has that a clean run does not. Run
``.venv/bin/python benchmarks/bench_reliability.py``; results go under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent

CVTNET_ARGS = ["--weights", "random", "--preset", "vlp16", "--precision", "fp32", "--threads",
               "1", "--batch-size", "4", "--split-mb", "1"]  # fmt: skip


def _cli(*args: str | Path, fsize: int | None = None) -> subprocess.Popen[str]:
    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, resource.RLIM_INFINITY))

    return subprocess.Popen(
        [sys.executable, "-m", "cvtstream", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit,
        cwd=REPO,
    )


def _rows(out: Path) -> dict[tuple[str, int], bytes]:
    """(session, seq) -> the row's descriptor bytes, for exact comparison."""
    from cvtstream.store.parquet import read_table

    table = read_table(out / "descriptors")
    if not table.num_rows:
        return {}
    desc = table.column("descriptor").combine_chunks().flatten().to_numpy()
    desc = desc.reshape(table.num_rows, -1)
    keys = zip(table.column("session").to_pylist(), table.column("seq").to_pylist(), strict=True)
    return {k: desc[i].tobytes() for i, k in enumerate(keys)}


def _lost(expected: dict[Any, bytes], got: dict[Any, bytes]) -> int:
    missing = sum(1 for k, v in expected.items() if got.get(k) != v)
    return missing + sum(1 for k in got if k not in expected)


def _leftovers(out: Path) -> int:
    return sum(1 for p in out.rglob("*") if p.is_file() and p.name.endswith(".tmp"))


def kills(fleet: Path, work: Path, seeds: int, per_seed: int) -> dict[str, Any]:
    clean = work / "clean-cvtnet"
    proc = _cli("index", fleet, "--out", clean, *CVTNET_ARGS)
    _, err = proc.communicate()
    assert proc.returncode == 0, err
    expected = _rows(clean)
    rng = random.Random(7)
    landed = lost = leftovers = reruns_failed = 0
    for seed in range(seeds):
        out = work / f"killed{seed}"
        for _ in range(per_seed):
            proc = _cli("index", fleet, "--out", out, *CVTNET_ARGS)
            time.sleep(rng.uniform(1.5, 9.0))
            landed += proc.poll() is None
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate()
        leftovers_now = _leftovers(out)  # the next run sweeps these: count before it does
        proc = _cli("index", fleet, "--out", out, *CVTNET_ARGS)
        _, err = proc.communicate()
        reruns_failed += proc.returncode != 0
        lost += _lost(expected, _rows(out))
        leftovers += _leftovers(out)
        print(f"kills seed {seed}: landed so far {landed}, temporaries swept {leftovers_now}")
        shutil.rmtree(out)
    return {"kills": seeds * per_seed, "kills_during_a_run": landed, "reruns_failed": reruns_failed,
            "rows_expected": len(expected) * seeds, "rows_lost": lost,
            "temporaries_left": leftovers}  # fmt: skip


def damaged(fleet: Path, work: Path, seeds: int) -> dict[str, Any]:
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs
    from cvtstream.testing.damage import damaged_copies

    spec = IndexSpec(descriptor="scancontext")
    clean = work / "clean-context"
    index_logs([fleet / "00-base.mcap"], clean, spec)
    clean_descriptors = set(_rows(clean).values())
    files = lost = extra = misreported = exit_wrong = 0
    for seed in range(seeds):
        logs = work / f"damaged{seed}"
        logs.mkdir()
        expect = damaged_copies(fleet / "00-base.mcap", logs, seed)
        (logs / "empty.mcap").write_bytes(b"")
        (logs / "notes.mcap").write_text("not a log\n")
        result = index_logs([logs], work / f"damaged{seed}-idx", spec)
        exit_wrong += result.exit_code != 1
        rows = _rows(work / f"damaged{seed}-idx")
        lines = [*result.failed, *result.damaged]
        for name, (survivors, offset) in [*expect.items(), ("empty", (0, None)),
                                          ("notes", (0, None))]:  # fmt: skip
            files += 1
            got = [v for (session, _), v in rows.items() if session == name]
            # A scan lost mid-log shifts the seq of those after it: compare descriptors.
            kept = sum(1 for v in got if v in clean_descriptors)
            lost += max(0, survivors - kept)
            extra += len(got) - kept
            mine = [line for line in lines if f"/{name}.mcap:" in line]
            ok = len(mine) == 1 and (offset is None or f"byte {offset}:" in mine[0])
            misreported += not ok
        shutil.rmtree(logs)
    return {"damaged_files": files, "rows_lost": lost, "rows_not_in_a_clean_run": extra,
            "problems_not_reported_exactly_once": misreported,
            "runs_with_wrong_exit_code": exit_wrong}  # fmt: skip


def full_disk(fleet: Path, work: Path, runs: int) -> dict[str, Any]:
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs

    index_logs([fleet], work / "clean-fleet", IndexSpec(descriptor="scancontext"))
    expected = _rows(work / "clean-fleet")
    rng = random.Random(3)
    partial = lost = unclear = 0
    for k in range(runs):
        out = work / f"full{k}"
        limit = rng.randrange(2_000, 120_000)
        proc = _cli("index", fleet, "--out", out, "--descriptor", "scancontext", fsize=limit)
        _, err = proc.communicate()
        errors = [line for line in err.splitlines() if line.startswith("error:")]
        if proc.returncode != 0 and not (
            len(errors) == 1 and "cannot write" in errors[0] and "a re-run continues" in errors[0]
        ):
            unclear += 1
            print("unclear:", err[-500:])
        partial += sum(
            1 for p in out.rglob("*") if p.is_file() and (p.name.startswith(".") and
                                                          p.name != ".lock")
        )  # fmt: skip
        proc = _cli("index", fleet, "--out", out, "--descriptor", "scancontext")
        proc.communicate()
        lost += _lost(expected, _rows(out))
        shutil.rmtree(out)
    return {"full_disk_runs": runs, "partial_files_left": partial, "unclear_failures": unclear,
            "rows_lost": lost}  # fmt: skip


def fuzz(examples: int) -> dict[str, Any]:
    env = {**os.environ, "CVTSTREAM_FUZZ_EXAMPLES": str(examples)}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider",
         "--hypothesis-show-statistics", "-n", "0", "tests/sources/test_fuzz.py",
         "tests/models/test_model_checkpoints.py", "tests/sources/test_pointcloud.py",
         "-k", "mutated or garbage"],
        cwd=REPO, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    counts: dict[str, list[int]] = {}
    current = None
    for line in proc.stdout.splitlines():
        name = re.match(r"^\S+::(test_\w+):", line)
        if name:
            current = name.group(1)
        stat = re.search(r"- (\d+) passing, (\d+) failing", line)
        if stat and current:
            counts[current] = [int(stat.group(1)), int(stat.group(2))]
    return {"cases": counts, "pytest_exit": proc.returncode, "tail": proc.stdout[-300:]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kill-seeds", type=int, default=8)
    parser.add_argument("--kills-per-seed", type=int, default=3)
    parser.add_argument("--damage-seeds", type=int, default=10)
    parser.add_argument("--full-disk-runs", type=int, default=10)
    parser.add_argument("--fuzz-examples", type=int, default=5000)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "reliability")
    args = parser.parse_args(argv)

    from common import machine

    from cvtstream.synth import FleetConfig, write_fleet

    info = machine("torch", "hypothesis")
    shutil.rmtree(args.out, ignore_errors=True)
    fleet, work = args.out / "fleet", args.out / "work"
    work.mkdir(parents=True)
    write_fleet(fleet, FleetConfig(sessions=3, scans_per_session=30, sensor="vlp16", seed=2))
    clock = time.perf_counter()
    results = {
        "damaged": damaged(fleet, work, args.damage_seeds),
        "full_disk": full_disk(fleet, work, args.full_disk_runs),
        "kills": kills(fleet, work, args.kill_seeds, args.kills_per_seed),
        "fuzz": fuzz(args.fuzz_examples),
    }
    results["seconds"] = round(time.perf_counter() - clock)
    k, d, f, z = (results[n] for n in ("kills", "damaged", "full_disk", "fuzz"))
    fuzz_cases = sum(p for p, _ in z["cases"].values())
    fuzz_failed = sum(q for _, q in z["cases"].values())
    table = "\n".join(
        [
            f"Measured {info['date_utc']} UTC on `{info['cpu_model']}`, {info['cores']} cores, "
            f"cvtstream `{info['git_head']}`; {results['seconds']} s. Fleet: 3 simulated VLP-16 "
            "sessions x 30 scans.",
            "",
            "| fault | tried | outcome | rows lost |",
            "|---|---|---|---|",
            f"| SIGKILL of `cvtstream index` (CVTNet), then a re-run | {k['kills']} kills "
            f"({k['kills_during_a_run']} mid-run) on {args.kill_seeds} folders | re-runs failed "
            f"{k['reruns_failed']}, temporaries left {k['temporaries_left']} | {k['rows_lost']} of "
            f"{k['rows_expected']} |",
            f"| damaged logs (cuts, bit flips, bad lengths, lying summaries, empty, not MCAP) | "
            f"{d['damaged_files']} files | not reported exactly once: "
            f"{d['problems_not_reported_exactly_once']}; wrong exit code: "
            f"{d['runs_with_wrong_exit_code']}; rows a clean run lacks: "
            f"{d['rows_not_in_a_clean_run']} | {d['rows_lost']} |",
            f"| full disk (random RLIMIT_FSIZE), then a re-run | {f['full_disk_runs']} runs | "
            f"partial files left {f['partial_files_left']}, unclear failures "
            f"{f['unclear_failures']} | {f['rows_lost']} |",
            f"| fuzzing (hypothesis: MCAP container, PointCloud2 CDR and layouts, checkpoints) | "
            f"{fuzz_cases} cases | failures {fuzz_failed} (pytest exit {z['pytest_exit']}) | - |",
        ]
    )
    print(table)
    (args.out / "reliability_results.md").write_text(table + "\n")
    (args.out / "reliability_results.json").write_text(
        json.dumps({"machine": info, **results}, indent=1)
    )
    shutil.rmtree(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
