"""The match job: resumable, never half-written when killed, the same on a multi-node Ray
cluster as here, and one-line usage errors on the command line."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import EngineSettings, MatchStage, index_logs, match_index
from cvtstream.retrieval import read_matches
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import part_metadata
from tests.conftest import copy_index, run_cli

CLI = [sys.executable, "-m", "cvtstream"]
ORDER = [("query_session", "ascending"), ("db_session", "ascending"),
         ("query_seq", "ascending"), ("rank", "ascending")]  # fmt: skip


def _matches(out: Path) -> pa.Table:
    return read_matches(out).sort_by(ORDER)


def test_a_rerun_skips_finished_sessions_and_other_settings_redo_them_when_asked(
    context_index: Path, tmp_path: Path
) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    stage = MatchStage(out=tmp_path / "m", queries=["*"], db=["*"], top_k=4)
    first = match_index(index, stage)
    assert (first.searched, first.already_done, first.method) == (3, 0, "exact")
    assert first.rows == 3 * 2 * 30 * 4  # every session against each of the other two
    again = match_index(index, stage)
    assert (again.searched, again.already_done) == (0, 3)
    with pytest.raises(ConfigError, match=r"other settings \(top_k: 4 then, 5 now\)"):
        match_index(index, stage.model_copy(update={"top_k": 5}))
    other = match_index(index, stage.model_copy(update={"top_k": 5, "overwrite": True}))
    assert other.searched == 3 and _matches(tmp_path / "m").num_rows == 3 * 2 * 30 * 5
    summary = json.loads((tmp_path / "m" / "match.json").read_text())
    assert summary["method"] == "exact" and summary["settings"]["top_k"] == 5
    assert summary["queries"] == ["00-base", "01-reverse", "02-lane"]
    meta = part_metadata(tmp_path / "m" / "matches" / "02-lane" / "part-0.parquet")
    assert meta["index"]["identity"]["descriptor"]["model"] == "scancontext"
    assert meta["db_sessions"] == ["00-base", "01-reverse"] and meta["mode"] == "cross"


def _parts(out: Path) -> list[Path]:
    return sorted((out / "matches").glob("*/part-0.parquet"))


def test_a_killed_run_leaves_whole_parts_only_and_a_rerun_gives_a_clean_run_s_output(
    wide_index: Path, tmp_path: Path
) -> None:
    every_rank = tmp_path / "yaw.yaml"
    every_rank.write_text("yaw_top: 10\n")
    args = ["match", "--index", str(wide_index), "--query", "*", "--db", "*", "--top-k", "10",
            "--config", str(every_rank)]  # fmt: skip
    clean = tmp_path / "clean"
    done = subprocess.run([*CLI, *args, "--out", str(clean)], capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*CLI, *args, "--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 300
    while not _parts(killed) and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    written = _parts(killed)
    assert 1 <= len(written) < 40  # killed part-way
    for part in written:  # every part under its name is whole: readable, with its metadata
        assert pq.read_table(part).num_rows == 39 * 30 * 10
        assert part_metadata(part)["run_key"]
    again = subprocess.run([*CLI, *args, "--out", str(killed)], capture_output=True, text=True,
                           timeout=600)  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert f"{len(written)} already done" in again.stdout
    assert not list(killed.rglob(".*.tmp"))  # what the kill left half-written is swept
    assert _matches(killed).equals(_matches(clean))


@pytest.fixture
def cluster() -> Iterator[str]:
    """A real Ray cluster of three nodes (one CPU each) on loopback."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1,
                                                          "include_dashboard": False})  # fmt: skip
    try:
        nodes.add_node(num_cpus=1)
        nodes.add_node(num_cpus=1)
        nodes.wait_for_nodes()
        yield str(nodes.address)
    finally:
        nodes.shutdown()


def test_indexing_and_matching_on_a_multi_node_ray_cluster_give_the_local_result(
    cluster: str, small_fleet: Path, context_index: Path, tmp_path: Path
) -> None:
    ray_engine = EngineSettings(kind="ray", address=cluster)
    spec = IndexSpec(descriptor="scancontext")
    indexed = index_logs([small_fleet], tmp_path / "ray-idx", spec, engine=ray_engine)
    assert indexed.exit_code == 0 and indexed.scans == 90
    here = read_session(IndexDir(context_index).sessions()["01-reverse"])
    there = read_session(IndexDir(tmp_path / "ray-idx").sessions()["01-reverse"])
    assert there.select(["seq", "descriptor"]).equals(here.select(["seq", "descriptor"]))
    # CVTNet in the actors, one log split into parts spread over the nodes
    cvtnet = IndexSpec(descriptor="cvtnet", weights="random", preset="vlp16", precision="fp32",
                       threads=1, batch_size=4)  # fmt: skip
    lane = [small_fleet / "02-lane.mcap"]
    alone = index_logs(lane, tmp_path / "cvt-local", cvtnet, split_bytes=2**20)
    spread = index_logs(lane, tmp_path / "cvt-ray", cvtnet, split_bytes=2**20, engine=ray_engine)
    assert alone.exit_code == spread.exit_code == 0 and spread.units > 3
    rows = [read_session(IndexDir(tmp_path / name).sessions()["02-lane"])
            for name in ("cvt-local", "cvt-ray")]  # fmt: skip
    rows = [r.select(["seq", "descriptor"]) for r in rows]
    assert rows[0].num_rows == 30 and rows[1].equals(rows[0])

    index = copy_index(context_index, tmp_path / "idx")
    stage = MatchStage(out=tmp_path / "local", queries=["*"], against="all-others", top_k=5)
    local = match_index(index, stage)
    remote = match_index(index, stage.model_copy(update={"out": tmp_path / "ray",
                                                         "engine": ray_engine}))  # fmt: skip
    assert remote.searched == 3 and len(remote.nodes) >= 2  # the query sessions spread out
    assert local.nodes == set()
    assert _matches(tmp_path / "ray").equals(_matches(tmp_path / "local"))


def _cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return run_cli(*args)


def test_usage_errors_are_one_line_with_exit_code_2(context_index: Path, tmp_path: Path) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    base = ["match", "--index", index, "--out", tmp_path / "m"]
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text("exact_limit_gb: 0.000001\n")
    cases = {
        ("--query", "00-base", "--db", "00-base"): "query session 00-base has no database "
        "session but itself",
        ("--query", "x*", "--db", "00-base"): "no session x* (sessions: 00-base, 01-reverse, "
        "02-lane)",
        ("--query", "00-base", "--against", "all-others", "--method", "exact",
         "--config", str(tiny)): "would hold 0.0 GiB of descriptors in memory, over "
        "the exact limit of 1e-06 GiB",
        ("--query", "00-base", "--loop", "--against", "all-others"): "cannot be combined",
    }  # fmt: skip
    for args, message in cases.items():
        done = _cli(*base, *args)
        assert done.returncode == 2, (args, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, done.stderr)
    assert not (tmp_path / "m" / "matches").exists()  # nothing written


def test_a_second_run_with_other_settings_into_the_same_out_is_refused_not_mixed(
    context_index: Path, tmp_path: Path
) -> None:
    index, out = copy_index(context_index, tmp_path / "idx"), tmp_path / "m"
    base = ["match", "--index", index, "--out", out, "--query", "01-reverse"]
    first = _cli(*base, "--db", "00-base")
    assert first.returncode == 0, first.stderr
    (part,) = _parts(out)
    before = pq.read_table(part)
    other = _cli(*base, "--db", "02-lane")  # it used to replace the first run's part silently
    lines = other.stderr.strip().splitlines()
    assert other.returncode == 2 and len(lines) == 1, other.stderr
    assert "already holds matches of query session 01-reverse made with other settings" in lines[0]
    assert "db: ['00-base'] then, ['02-lane'] now" in lines[0] and "--overwrite" in lines[0]
    assert pq.read_table(part).equals(before)
    same = _cli(*base, "--db", "00-base")
    assert same.returncode == 0 and "1 already done" in same.stdout
    replaced = _cli(*base, "--db", "02-lane", "--overwrite")
    assert replaced.returncode == 0, replaced.stderr
    assert part_metadata(part)["db_sessions"] == ["02-lane"]


def test_the_fleet_question_on_the_command_line(context_index: Path, tmp_path: Path) -> None:
    index = copy_index(context_index, tmp_path / "idx")
    done = _cli("match", "--index", index, "--out", tmp_path / "m", "--query", "0*",
                "--against", "all-others", "--top-k", "3")  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "01-reverse: 90 matches against 00-base, 02-lane (exact)" in done.stdout
    report = _cli("report", "--index", index, "--matches", tmp_path / "m", "--out",
                  tmp_path / "r")  # fmt: skip
    assert report.returncode == 0, report.stderr
    data = json.loads((tmp_path / "r" / "report.json").read_text())
    assert [p["db"] for p in data["pairs"]] == ["(all others)"] * 3
    assert all(p["mode"] == "all-others" and p["databases"] == 2 for p in data["pairs"])
