"""Indexing under faults: damaged logs, unreadable folders, a full disk, two runs at once.

Each test checks the promise of the tool: every intact scan is indexed, each problem is
reported once with its file (and byte offset for damage), the exit code says so, and nothing
half-written is ever left in the index.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pytest

from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import IndexResult, index_logs
from cvtstream.store.parquet import read_table
from cvtstream.testing.damage import damaged_copies
from tests.conftest import unprivileged

CONTEXT = IndexSpec(descriptor="scancontext")
TOPIC = "/velodyne_points"


def _table(out: Path) -> pa.Table:
    return read_table(out / "descriptors").sort_by([("session", "ascending"), ("seq", "ascending")])


def _session(table: pa.Table, name: str) -> pa.Table:
    return table.filter(pc.equal(table.column("session"), name))


def _report_lines(result: IndexResult, name: str) -> list[str]:
    return [line for line in [*result.failed, *result.damaged] if f"/{name}.mcap" in line]


@pytest.mark.parametrize("seed", [1, 2])
def test_damaged_logs_lose_only_their_damage_and_each_problem_is_reported_once(
    tmp_path: Path, small_fleet: Path, seed: int
) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(small_fleet / "01-reverse.mcap", logs / "intact.mcap")
    expect = damaged_copies(small_fleet / "00-base.mcap", logs, seed)
    (logs / "empty.mcap").write_bytes(b"")
    (logs / "notes.mcap").write_text("not a log\n")
    clean = tmp_path / "clean"
    index_logs([small_fleet / "00-base.mcap", small_fleet / "01-reverse.mcap"], clean, CONTEXT)
    reference = _table(clean)

    result = index_logs([logs], tmp_path / "idx", CONTEXT)
    assert result.exit_code == 1
    table = _table(tmp_path / "idx")
    base = _session(reference, "00-base")
    for name, (survivors, offset) in expect.items():
        rows = _session(table, name)
        assert rows.num_rows == survivors, name
        # What survives is exactly what a clean run made of those scans.
        kept = base.filter(pc.is_in(base.column("stamp_ns"), rows.column("stamp_ns")))
        assert kept.num_rows == survivors, name
        assert rows.column("descriptor").equals(kept.column("descriptor")), name
        lines = _report_lines(result, name)
        assert len(lines) == 1, (name, lines)
        assert re.search(r": byte \d+: ", lines[0]), lines[0]
        if offset is not None:
            assert f": byte {offset}: " in lines[0], lines[0]
    intact, ref = _session(table, "intact"), _session(reference, "01-reverse")
    assert intact.num_rows == 30 and intact.column("descriptor").equals(ref.column("descriptor"))
    assert _report_lines(result, "intact") == []
    assert [len(_report_lines(result, n)) for n in ("empty", "notes")] == [1, 1]
    assert any("empty file" in line for line in _report_lines(result, "empty"))
    assert any("not an MCAP file" in line for line in _report_lines(result, "notes"))
    # The command line says the same, each problem on one line, once (not also as it happens).
    proc = subprocess.run(
        [sys.executable, "-m", "cvtstream", "index", str(logs), "--out", str(tmp_path / "cli"),
         "--descriptor", "scancontext"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 1
    said = (proc.stdout + proc.stderr).splitlines()
    for name in [*expect, "empty", "notes"]:
        mine = [line for line in said if f"/{name}.mcap: " in line]
        assert len(mine) == 1 and mine[0].strip() in _report_lines(result, name), (name, mine)


def test_an_unreadable_folder_is_reported_and_the_rest_is_indexed(
    world_tmp: Path, small_fleet: Path
) -> None:
    logs = world_tmp / "logs"
    (logs / "locked").mkdir(parents=True)
    shutil.copy(small_fleet / "02-lane.mcap", logs / "02-lane.mcap")
    shutil.copy(small_fleet / "00-base.mcap", logs / "locked" / "00-base.mcap")
    shutil.copy(small_fleet / "01-reverse.mcap", logs / "secret.mcap")
    (logs / "secret.mcap").chmod(0o000)
    (logs / "locked").chmod(0o000)
    # Once as ourselves first: the unprivileged child may not read the interpreter's own
    # files, so whatever the run imports on first use must be imported already.
    index_logs([logs / "02-lane.mcap"], world_tmp / "warm-up", CONTEXT)
    out = world_tmp / "idx"
    result = unprivileged(lambda: index_logs([logs], out, CONTEXT))
    assert result.exit_code == 1
    assert result.failed == [
        f"{logs / 'locked'}: cannot list folder: Permission denied",
        f"{logs / 'secret.mcap'}: cannot read: Permission denied",
    ]
    assert set(result.logs) == {str(logs / "02-lane.mcap")}
    assert _table(out).num_rows == 30


def _index_cli(
    logs: Path, out: Path, *extra: str, fsize: int | None = None
) -> subprocess.Popen[str]:
    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, resource.RLIM_INFINITY))

    return subprocess.Popen(
        [sys.executable, "-m", "cvtstream", "index", str(logs), "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit,
    )


def test_a_full_disk_fails_clearly_leaves_no_partial_part_and_the_next_run_continues(
    tmp_path: Path, small_fleet: Path
) -> None:
    from cvtstream.synth import FleetConfig, write_fleet

    logs = tmp_path / "logs"
    logs.mkdir()
    (short,) = write_fleet(tmp_path / "short", FleetConfig(sessions=1, scans_per_session=3,
                                                           sensor="vlp16", seed=2))  # fmt: skip
    shutil.copy(short.path, logs / "00-aaa.mcap")  # indexed first; its part fits the limit
    for name in ("00-base", "01-reverse"):
        shutil.copy(small_fleet / f"{name}.mcap", logs / f"{name}.mcap")
    args = ["--descriptor", "scancontext"]
    out = tmp_path / "idx"
    # Every file this run writes may hold 50 kB: a 3-scan part fits, a 30-scan part does not.
    proc = _index_cli(logs, out, *args, fsize=50_000)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    assert re.fullmatch(
        r"error: \S+/descriptors/00-base/part-\w+\.parquet: cannot write: File too "
        r"large \(disk full or over a file size limit\); nothing partial was left, a re-run "
        r"continues",
        lines[0],
    ), lines[0]
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert not [f for f in files if f.endswith(".tmp") or "/." in f], files
    assert [f for f in files if f.endswith(".parquet")] == [
        f for f in files if f.startswith("descriptors/00-aaa/")
    ]
    assert _table(out).num_rows == 3  # what was written before the disk filled is whole
    proc = _index_cli(logs, out, *args)
    stdout, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "1 already done" in stdout
    clean = tmp_path / "clean"
    index_logs([logs], clean, CONTEXT)
    assert _table(out).equals(_table(clean))


def test_a_second_run_on_the_same_index_is_refused_not_interleaved(
    tmp_path: Path, small_fleet: Path
) -> None:
    out = tmp_path / "idx"
    log = small_fleet / "02-lane.mcap"  # one log: the first run need only outlast the second
    first = _index_cli(log, out, "--weights", "random", "--preset", "vlp16",
                       "--precision", "fp32", "--threads", "1")  # fmt: skip
    lock = out / ".lock"
    deadline = time.monotonic() + 120
    while not (lock.exists() and lock.read_text() == f"pid {first.pid}"):
        assert first.poll() is None and time.monotonic() < deadline, "first run never locked"
        time.sleep(0.05)
    os.kill(first.pid, signal.SIGSTOP)  # hold it mid-run, lock taken
    try:
        second = _index_cli(log, out, "--descriptor", "scancontext")
        _, err = second.communicate(timeout=300)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert second.returncode == 2
    assert err.strip() == (
        f"error: {out}: another run is writing this index (pid {first.pid}); wait for it or "
        "use another --out"
    )
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    table = _table(out)
    assert table.num_rows == 30
    assert len(list((out / "manifest").glob("*.json"))) == 1  # the second run wrote nothing
