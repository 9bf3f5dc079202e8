"""Indexing end to end: resumable, exactly-once under SIGKILL, engines agree, real data checks."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import EngineSettings, index_logs, load_pipeline
from cvtstream.store.parquet import part_metadata, read_table
from tests.conftest import shared_path
from tests.tolerances import cvtnet_atol

REPO = Path(__file__).resolve().parents[1]
CONTEXT = IndexSpec(descriptor="scancontext")
CVTNET = IndexSpec(descriptor="cvtnet", weights="random", preset="vlp16", precision="fp32",
                   threads=1, batch_size=4)  # fmt: skip


def _table(out: Path) -> pa.Table:
    return read_table(out / "descriptors").sort_by([("session", "ascending"), ("seq", "ascending")])


def _copy(src: Path, dst: Path, names: list[str] | None = None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for log in sorted(src.glob("*.mcap")):
        if names is None or log.stem in names:
            shutil.copy(log, dst / log.name)
    return dst


def _cli(*args: str | Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "cvtstream", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_index_then_again_skips_what_is_done(tmp_path: Path, small_fleet: Path) -> None:
    out = tmp_path / "idx"
    first = index_logs([small_fleet], out, CONTEXT)
    assert first.exit_code == 0 and first.indexed == 3 and first.rows_written == 90
    table = _table(out)
    assert table.num_rows == 90 and table.column("seq").to_pylist()[:3] == [0, 1, 2]
    assert set(table.column("session").to_pylist()) == {"00-base", "01-reverse", "02-lane"}
    assert table.column("x").null_count == 0  # every simulated scan has its pose
    again = index_logs([small_fleet], out, CONTEXT)
    assert again.indexed == 0 and again.already_done == 3 and again.scans == 90
    assert _table(out).equals(table)
    meta = part_metadata(next((out / "descriptors").rglob("*.parquet")))
    assert meta["descriptor"]["model"] == "scancontext" and meta["schema"]["version"] == 1
    assert meta["unit"]["topic"] == "/velodyne_points"


def test_new_logs_are_indexed_alone_and_changed_logs_replace_their_rows(
    tmp_path: Path, small_fleet: Path
) -> None:
    logs = _copy(small_fleet, tmp_path / "logs", ["00-base"])
    out = tmp_path / "idx"
    assert index_logs([logs], out, CONTEXT).indexed == 1
    _copy(small_fleet, logs, ["01-reverse"])
    second = index_logs([logs], out, CONTEXT)
    assert (second.indexed, second.already_done, second.scans) == (1, 1, 60)
    # The base log is rewritten shorter (a recorder's new version): its old rows go.
    from cvtstream.synth import FleetConfig, write_fleet

    (short,) = write_fleet(tmp_path / "short", FleetConfig(sessions=1, scans_per_session=7,
                                                           sensor="vlp16", seed=2))  # fmt: skip
    shutil.copy(short.path, logs / "00-base.mcap")
    third = index_logs([logs], out, CONTEXT)
    assert third.indexed == 1 and third.scans == 37
    names, counts = np.unique(_table(out).column("session").to_numpy(), return_counts=True)
    assert dict(zip(names.tolist(), counts.tolist(), strict=True)) == {
        "00-base": 7,
        "01-reverse": 30,
    }


def test_an_index_never_mixes_models(tmp_path: Path, small_fleet: Path) -> None:
    logs = _copy(small_fleet, tmp_path / "logs", ["02-lane"])
    index_logs([logs], tmp_path / "idx", CONTEXT)
    with pytest.raises(ConfigError, match=r'descriptor\.model: index has "scancontext"'):
        index_logs([logs], tmp_path / "idx", CVTNET)


def test_bad_inputs_are_reported_and_the_rest_is_indexed(tmp_path: Path, small_fleet: Path) -> None:
    logs = _copy(small_fleet, tmp_path / "logs", ["00-base", "01-reverse"])
    data = (logs / "01-reverse.mcap").read_bytes()
    (logs / "01-reverse.mcap").write_bytes(data[: len(data) * 2 // 3])  # a copy cut short
    (logs / "readme.mcap").write_text("these are not the logs you are looking for")
    result = index_logs([logs], tmp_path / "idx", CONTEXT)
    assert result.exit_code == 1
    assert any("readme.mcap" in f and "not an MCAP file" in f for f in result.failed)
    assert any("01-reverse.mcap" in d and "byte" in d for d in result.damaged)
    rows = _table(tmp_path / "idx")
    salvaged = rows.filter(pa.compute.equal(rows.column("session"), "01-reverse")).num_rows
    assert 5 < salvaged < 30  # every intact scan, not more
    assert rows.num_rows == 30 + salvaged
    # The CLI says the same: exit code 1 and the list.
    proc = _cli("index", logs, "--out", tmp_path / "idx", "--descriptor", "scancontext")
    stdout, _ = proc.communicate(timeout=300)
    assert proc.returncode == 1 and "readme.mcap" in stdout and "01-reverse.mcap" in stdout


@pytest.fixture(scope="module")
def killed_reference(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> pa.Table:
    """The table a clean CLI run makes with :data:`KILLED_ARGS`, for every seed to equal."""
    clean = tmp_path_factory.mktemp("clean") / "idx"
    proc = _cli("index", small_fleet, "--out", clean, *KILLED_ARGS)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return _table(clean)


KILLED_ARGS = ["--weights", "random", "--preset", "vlp16", "--precision", "fp32", "--threads",
               "1", "--batch-size", "4", "--split-mb", "1"]  # fmt: skip


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.ci),
                                  pytest.param(2, marks=pytest.mark.ci)])  # fmt: skip
def test_sigkill_at_random_moments_then_a_rerun_gives_the_clean_table(
    tmp_path: Path, small_fleet: Path, killed_reference: pa.Table, seed: int
) -> None:
    assert killed_reference.num_rows == 90
    rng = random.Random(7 + seed)
    killed_while_running = 0
    out = tmp_path / "killed"
    for _ in range(2):  # two kills, at random moments
        proc = _cli("index", small_fleet, "--out", out, *KILLED_ARGS)
        time.sleep(rng.uniform(2.0, 9.0))
        if proc.poll() is None:
            killed_while_running += 1
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate()
    proc = _cli("index", small_fleet, "--out", out, *KILLED_ARGS)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert _table(out).equals(killed_reference)
    assert not list(out.rglob("*.tmp"))
    assert killed_while_running >= 1  # a kill did land during a run


@pytest.mark.slow
def test_one_worker_and_two_workers_give_the_same_rows(tmp_path: Path, small_fleet: Path) -> None:
    # Ray's workers give the same rows too: tests/pipeline/test_match_job.py, on a cluster
    log = [small_fleet / "02-lane.mcap"]  # one log split into many parts: enough to interleave
    one = index_logs(log, tmp_path / "one", CVTNET, split_bytes=2**20)
    two = index_logs(
        log, tmp_path / "two", CVTNET, split_bytes=2**20,
        engine=EngineSettings(kind="local", workers=2),
    )  # fmt: skip
    assert one.exit_code == two.exit_code == 0
    reference = _table(tmp_path / "one")
    assert reference.num_rows == 30 and one.units > 3  # the log was split into parts
    assert _table(tmp_path / "two").equals(reference)
    descriptor = reference.schema.field("descriptor").type
    assert pa.types.is_fixed_size_list(descriptor) and descriptor.list_size == 768


def test_kitti_real_logs_give_the_released_descriptors(
    tmp_path: Path, reference_weights: Path, reference_io: dict[str, Any]
) -> None:
    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    b = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    spec = IndexSpec(weights=reference_weights, preset="official-nclt", precision="fp32")
    result = index_logs([a, b], tmp_path / "kitti", spec)
    assert result.exit_code == 0 and result.scans == 11
    table = _table(tmp_path / "kitti").to_pylist()
    rows = {(r["session"], r["seq"]): r for r in table}
    names = list(reference_io["names"])
    # Session A holds frames 0, 5, 15, 52, 88, ... (seq 3 is frame 52, seq 4 frame 88).
    for key, frame in ((("kitti00_sessionA_first_pass", 3), "kitti00_000052"),
                       (("kitti00_sessionA_first_pass", 4), "kitti00_000088"),
                       (("kitti00_sessionB_revisit", 0), "kitti00_004501")):  # fmt: skip
        released = reference_io["descriptors"][names.index(frame)]
        ours = np.asarray(rows[key]["descriptor"], dtype=np.float32)
        np.testing.assert_allclose(ours, released, atol=cvtnet_atol(np.float32))
        assert rows[key]["x"] is not None


def test_shipped_pipelines_validate(tmp_path: Path) -> None:
    demo = load_pipeline(REPO / "pipelines" / "demo.yaml")
    assert demo.synth is not None and set(demo.index.models) == {"cvtnet", "scancontext"}
    for name in ("nclt-official", "kitti"):
        with pytest.raises(ConfigError, match=r"weights file weights/pretrained_model\.pth\.tar"):
            load_pipeline(REPO / "pipelines" / f"{name}.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("index:\n  sources: [x]\n  out: y\n  enigne: {kind: ray}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: invalid pipeline: index.enigne: Extra"):
        load_pipeline(bad)
    bad.write_text("index:\n  sources: [x]\n  out: y\n  models: {m: {descriptor: vgg}}\n")
    with pytest.raises(ConfigError, match=r"index\.models\.m\.descriptor"):
        load_pipeline(bad)
    bad.write_text("index: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_pipeline(bad)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "index: {sources: [x], out: y, split_mb: many}",
            r"index\.split_mb: Input should be a "
            "valid integer",
        ),
        ("index: {sources: [GONE], out: y}", r"index\.sources: GONE does not exist$"),
        (
            "index: {sources: [x], out: y}\ntrain: {sessions: [GONE], out: m}",
            r"train\.sessions: GONE does not exist$",
        ),
        (
            "index: {sources: [x], out: y}\nmatch: {out: m, db: [a], queries: b, top_k: 0}",
            r"match\.queries: Input should be a valid list; match\.top_k: Input should be greater",
        ),
        (
            "index: {sources: [x], out: y}\nreport: {out: r, protocol: oxfrd}",
            r"report\.protocol: Input should be 'nclt', 'oxford' or 'kitti'",
        ),
        (
            "index: {sources: [x], out: y}\nmatch: {out: m, queries: ['*'], method: hnsw}",
            r"match\.method: Input should be 'auto', 'exact' or 'ivfpq'",
        ),
        (
            "index: {sources: [x], out: y}\n"
            "match: {out: m, queries: ['*'], against: all-others, loop: true}",
            r"match: loop closure searches a session's own past; it cannot be combined",
        ),
        (
            "index: {sources: [x], out: y}\nmatch: {out: m, queries: [a]}",
            r"match: cross-session matching needs --db sessions",
        ),
        (
            "index: {sources: [x], out: y}\nreport: {out: r}",
            r"report: a report judges matches; add a match stage",
        ),
        (
            "synth: {out: f, sessions: 2}\nindex: {sources: [x], out: y}\nsynth: {out: g}",
            "not valid YAML",
        ),  # a repeated section is an error, not a silent override
        ("- index", "a pipeline is a mapping"),
    ],
)
def test_pipeline_mistakes_are_one_line_errors_naming_the_field(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str, message: str
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x").mkdir()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text + "\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_pipeline(bad)
    assert str(info.value).startswith(f"{bad}: ") and "\n" not in str(info.value)


def test_inputs_the_synth_stage_will_write_need_not_exist_yet(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    ok = tmp_path / "ok.yaml"
    ok.write_text("synth: {out: fleet, sessions: 1}\ntrain: {sessions: [fleet/00-base.mcap], "
                  "out: m}\nindex: {sources: [fleet, 'more/*.mcap'], out: y}\n")  # fmt: skip
    config = load_pipeline(ok)
    assert config.train is not None and config.train.sessions == [Path("fleet/00-base.mcap")]
