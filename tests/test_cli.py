"""The command line as a user runs it: a real subprocess, real files, exit codes."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import copy_index, run_cli, shared_path, trained_like
from tests.tolerances import cvtnet_atol

_run = run_cli

REPO = Path(__file__).resolve().parents[1]


def test_help_lists_the_commands() -> None:
    result = _run("--help")
    assert result.returncode == 0
    for command in ("inspect", "scans", "convert", "synth", "index", "run", "export"):
        assert command in result.stdout


def test_inspect_json_on_real_recordings() -> None:
    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    ouster = shared_path("data", "real", "ouster_real_sensor_scans.mcap")
    result = _run("inspect", "--json", kitti, ouster)
    assert result.returncode == 0, result.stderr
    objects = [json.loads(line) for line in result.stdout.splitlines()]
    assert [o["path"] for o in objects] == [str(kitti), str(ouster)]
    first = objects[0]
    assert first["summary"] is True and first["damage"] is None
    assert first["messages"] == 30
    assert {t["topic"]: t["count"] for t in first["topics"]} == {
        "/ground_truth/pose": 10,
        "/tf": 10,
        "/velodyne_points": 10,
    }
    assert [c["topic"] for c in first["point_cloud_topics"]] == ["/velodyne_points"]
    assert {p["topic"] for p in first["pose_topics"]} == {"/tf", "/ground_truth/pose"}
    assert len(objects[1]["point_cloud_topics"]) == 6


def test_inspect_human_output_and_damage_exit_code(tmp_path: Path) -> None:
    kitti = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    result = _run("inspect", kitti)
    assert result.returncode == 0
    assert "/velodyne_points" in result.stdout and "map->velodyne" in result.stdout
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(kitti.read_bytes()[:300_000])
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    result = _run("inspect", "--json", cut, text, tmp_path / "missing.mcap")
    assert result.returncode == 1
    objects = [json.loads(line) for line in result.stdout.splitlines()]
    assert objects[0]["damage"] and "byte" in objects[0]["damage"]
    assert "not an MCAP file" in objects[1]["error"] and objects[1]["size_bytes"] == 5
    assert objects[2]["path"] == str(tmp_path / "missing.mcap") and objects[2]["error"]
    assert "missing.mcap" in result.stderr


def test_inspect_json_gives_a_missing_file_its_object_in_argument_order(tmp_path: Path) -> None:
    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    missing = tmp_path / "MISSING.mcap"
    result = _run("inspect", "--json", missing, kitti)
    assert result.returncode == 1
    objects = [json.loads(line) for line in result.stdout.splitlines()]
    assert [o["path"] for o in objects] == [str(missing), str(kitti)]
    gone, good = objects
    assert set(gone) == set(good)  # the good files' shape, so one reader handles both
    assert gone["error"] == "no such file or folder" and good["error"] is None
    assert gone["size_bytes"] is None and gone["messages"] == 0 and gone["topics"] == []
    assert "MISSING.mcap: no such file or folder" in result.stderr


def test_scans_command_prints_poses() -> None:
    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    result = _run("scans", kitti, "--limit", "3")
    assert result.returncode == 0, result.stderr
    assert "48.59" in result.stdout or "0.00" in result.stdout
    assert "kitti00_sessionA_first_pass" in result.stdout


def test_synth_writes_a_fleet_that_inspect_describes(tmp_path: Path) -> None:
    out = tmp_path / "fleet"
    result = _run(
        "synth", "--out", out, "--sessions", "3", "--scans-per-session", "5",
        "--sensor", "hdl32e", "--seed", "4", "--gnss",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    for kind in ("base", "reverse", "lane"):
        assert kind in result.stdout
    logs = sorted(out.glob("*.mcap"))
    assert [p.name for p in logs] == ["00-base.mcap", "01-reverse.mcap", "02-lane.mcap"]
    described = _run("inspect", "--json", *logs)
    assert described.returncode == 0, described.stderr
    for info in map(json.loads, described.stdout.splitlines()):
        assert info["summary"] and info["read_mode"] == "indexed" and not info["damage"]
        (cloud,) = info["point_cloud_topics"]
        assert cloud["topic"] == "/velodyne_points" and cloud["frame_id"] == "velodyne"
        assert cloud["scans"] == 5 and cloud["rate_hz"] == 10.0 and cloud["bad_scans"] == 0
        assert cloud["fields"] == ["x", "y", "z", "intensity", "ring", "time"]
        assert 0.4 * 32 * 2250 < cloud["points_mean"] <= 32 * 2250
        frames = {t["topic"]: t["frames"] for t in info["pose_topics"]}
        assert frames["/tf"] == ["map->odom", "odom->base_link"]
        assert frames["/tf_static"] == ["base_link->gnss", "base_link->velodyne"]
        assert set(frames) == {"/tf", "/tf_static", "/odom", "/ground_truth/pose", "/gnss/fix"}
        assert (info["end_ns"] - info["start_ns"]) / 1e9 == pytest.approx(0.5, abs=0.01)


def test_synth_refuses_an_unknown_sensor_as_a_usage_error(tmp_path: Path) -> None:
    result = _run("synth", "--out", tmp_path, "--sensor", "lidar9000")
    assert result.returncode == 2
    assert (
        "'lidar9000' is not one of 'hdl32e'" in result.stderr
        and len(result.stderr.splitlines()) == 1
    )
    assert not list(tmp_path.iterdir())


def test_synth_drives_a_real_route_cut_by_frames(tmp_path: Path) -> None:
    import numpy as np

    from cvtstream.sources.scans import read_scans

    route = shared_path("data", "real", "kitti08_gt_poses_with_times.txt")
    out = tmp_path / "fleet"
    result = _run("synth", "--out", out, "--route", route, "--frames", "720-724",
                  "--frames", "1498-1502", "--sensor", "vlp16", "--world", "realistic")  # fmt: skip
    assert result.returncode == 0, result.stderr
    logs = sorted(out.glob("*.mcap"))
    assert [p.name for p in logs] == ["00-frames-720-724.mcap", "01-frames-1498-1502.mcap"]
    assert "route" in result.stdout
    # KITTI 08 frames 720 and 1500 are one place driven both ways (the data README).
    first = [s.pose[:2, 3] for s in read_scans(logs[0])]
    again = [s.pose[:2, 3] for s in read_scans(logs[1])]
    assert min(float(np.hypot(*(a - b))) for a in first for b in again) < 4.0
    bad = _run("synth", "--out", tmp_path / "x", "--route", route, "--frames", "4000-5000")
    assert bad.returncode == 2  # a usage error: the frames asked for are not on the route
    assert bad.stderr.strip().splitlines() == [
        f"error: {route}: frame range 4000-5000 is past the route's last frame (4070)"
    ]
    assert not (tmp_path / "x").exists() or not list((tmp_path / "x").iterdir())


def test_unknown_command_is_a_usage_error() -> None:
    assert _run("frobnicate").returncode == 2


@pytest.mark.slow
def test_make_demo_s_pipeline_runs_and_a_second_run_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The demo pipeline as `make demo` runs it, shrunk (12 scans a session, one epoch of 2
    training steps), in this process (typer's runner) so that the CLI and the jobs it calls are
    measured by coverage."""
    import hashlib

    import pyarrow.dataset as ds
    import yaml
    from typer.testing import CliRunner

    from cvtstream.cli import app

    demo = Path(__file__).resolve().parents[1] / "pipelines" / "demo.yaml"
    config = yaml.safe_load(demo.read_text())
    config["synth"]["scans_per_session"] = 12
    config["train"].update(max_steps=2, epochs=1, positives=2, negatives=2)
    pipeline = tmp_path / "demo.yaml"
    pipeline.write_text(yaml.safe_dump(config))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["cvtstream", "run", str(pipeline)])  # the provenance's
    result = CliRunner().invoke(app, ["run", str(pipeline)])
    assert result.exit_code == 0, (result.output, result.exception)
    assert "writing the simulated fleet" in result.stdout
    assert "training CVTNet" in result.stdout and "epoch 1: loss" in result.stdout
    assert "from random weights" in result.stdout  # the start says what it is
    out = tmp_path / "demo-output"
    for model, dim in (("cvtnet", 768), ("scancontext", 1200)):
        table = ds.dataset(out / "index" / model / "descriptors").to_table()
        assert table.num_rows == 36 and table.schema.field("descriptor").type.list_size == dim
        assert f"{model}: demo-output/index/{model}" in result.stdout
        assert (out / "matches" / model / "matches").is_dir()
    cvt = json.loads((out / "index" / "cvtnet" / "index.json").read_text())
    assert cvt["descriptor"]["weights_sha256"]  # indexed with the trained checkpoint
    assert "report: demo-output/report/report.html" in result.stdout
    # Each model's provenance: in its report.json, and both in the side-by-side md and html.
    side = (out / "report" / "report.md").read_text()
    page = (out / "report" / "report.html").read_text()
    assert "| 01-reverse | 00-base |" in side  # query → database
    assert "| query | database | cvtnet | scancontext |" in side
    sha = hashlib.sha256((out / "model" / "cvtnet.pth.tar").read_bytes()).hexdigest()
    assert cvt["descriptor"]["weights_sha256"] == sha
    for model, weights, digest in (("cvtnet", "cvtnet.pth.tar", sha),
                                   ("scancontext", "none (handcrafted)", "–")):  # fmt: skip
        report = json.loads((out / "report" / model / "report.json").read_text())
        assert report["total"]["verification"]["candidates"] == 6 * 12  # every pair's top-1s
        prov = report["provenance"]  # what made it: the pipeline run as typed, the weights
        assert prov["command"] == shlex.join(["cvtstream", "run", str(pipeline)])
        assert prov["model"]["weights"] == weights
        assert Path(prov["index"]) == (out / "index" / model).resolve()
        assert prov["model"]["weights_sha256"] == (None if digest == "–" else digest)
        assert f"| {model} | {model} | {weights} | {digest} |" in side
        assert f"<td>{model}</td><td>{model}</td><td>{weights}</td><td>{digest}</td>" in page
    assert side.index("## Provenance") < side.index("| query | database |")
    assert "RANDOMLY" not in side
    again = CliRunner().invoke(app, ["run", str(pipeline)])
    assert again.exit_code == 0 and "writing the simulated fleet" not in again.stdout
    assert "epoch 1: loss" not in again.stdout  # training is done: nothing more to train
    assert again.stdout.count("0 indexed now") == 2  # both indexes: every unit already done
    assert again.stdout.count("0 searched now") == 2  # both models' matches: already written


def test_index_usage_errors_exit_2_with_one_line(tmp_path: Path) -> None:
    result = _run("index", tmp_path, "--out", tmp_path / "o", "--preset", "nope")
    assert result.returncode == 2
    assert "'nope' is not one of 'hdl32e', 'hdl64e'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    missing = _run("index", tmp_path, "--out", tmp_path / "o", "--weights", tmp_path / "w.pth")
    assert missing.returncode == 2 and "does not exist" in missing.stderr


@pytest.mark.parametrize("command", ["index", "train"])
def test_backend_openvino_without_openvino_is_one_line_naming_the_fix(
    tmp_path: Path, command: str
) -> None:
    blocker = tmp_path / "site" / "openvino"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('no openvino here')\n")
    log = str(shared_path("data", "real", "kitti00_sessionB_revisit.mcap"))
    env = {**os.environ, "PYTHONPATH": f"{tmp_path / 'site'}{os.pathsep}{REPO}"}
    args = {
        "index": [log, "--out", str(tmp_path / "o"), "--weights", "random"],
        "train": ["--sessions", log, "--val", log, "--out", str(tmp_path / "m.pth.tar")],
    }[command]
    result = subprocess.run(
        [sys.executable, "-m", "cvtstream", command, *args, "--backend", "openvino"],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert result.returncode != 0
    errors = [line for line in result.stderr.splitlines() if line.startswith("error")]
    assert len(errors) == 1, result.stderr
    assert "backend 'openvino' needs the openvino package: pip install openvino" in errors[0]


def test_scans_limit_stops_reading_and_plain_kitti_poses_are_refused() -> None:
    first = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")  # 10 scans
    peek = _run("scans", first, "--limit", "3")
    assert peek.returncode == 0, peek.stderr
    assert "stopped after 3 scans" in peek.stdout
    row = next(line for line in peek.stdout.splitlines() if "kitti00_sessionA" in line
               and "indexed" in line)  # fmt: skip
    assert row.split()[2] == "3"  # read 3 scans, not the log's 10
    revisit = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    plain = shared_path("data", "real", "kitti00_gt_poses.csv")
    refused = _run("scans", revisit, "--poses", plain)
    errors = [line for line in refused.stderr.splitlines() if line.startswith("error")]
    assert refused.returncode == 1 and len(errors) == 1 and "4541 poses without times" in errors[0]
    timed = shared_path("data", "real", "kitti00_gt_poses_with_times.txt")
    offset = "1317354000000000000"  # KITTI's times start at 0; the log's clock does not
    right = _run("scans", revisit, "--poses", timed, "--pose-time-offset", offset)
    assert right.returncode == 0, right.stderr
    assert "-3.10  -1.99  51.51" in right.stdout  # frame 4501's pose, not frame 0's


def test_convert_nclt_folder_on_the_command_line(tmp_path: Path) -> None:
    # It used to fail on every folder: the CLI passed start_ns, which NCLT does not take.
    scan = shared_path("data", "real", "nclt", "2012-01-15_1326652795280148.bin")
    src = tmp_path / "velodyne_sync"
    src.mkdir()
    (src / "1326652795280148.bin").write_bytes(scan.read_bytes())
    (tmp_path / "gt.csv").write_text(
        "1326652795230148,0.0,4.0,-1.0,0.0,0.0,0.2\n1326652795330148,10.0,4.0,-1.0,0.0,0.0,0.4\n"
    )
    out = tmp_path / "nclt.mcap"
    result = _run(
        "convert", "nclt", str(src), "--out", str(out), "--poses", str(tmp_path / "gt.csv")
    )
    assert result.returncode == 0, result.stderr
    assert "1 scan (1 with pose, 0 without, 0 skipped)" in result.stdout and out.exists()
    wrong = _run("convert", "nclt", str(src), "--out", str(out), "--start-ns", "5")
    errors = [line for line in wrong.stderr.splitlines() if line.startswith("error")]
    assert wrong.returncode == 2 and len(errors) == 1
    assert "start_ns: NCLT's times are in its file names" in errors[0]


def test_convert_kitti_folder_then_inspect(tmp_path: Path) -> None:
    import numpy as np

    from cvtstream.sources.scans import read_scans

    source = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    poses = shared_path("data", "real", "kitti00_gt_poses_with_times.txt")
    velodyne = tmp_path / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    frames = [0, 5, 15]
    originals = []
    for frame, scan in zip(frames, read_scans(source, poses="none"), strict=False):
        scan.points.astype(np.float32).tofile(velodyne / f"{frame:06d}.bin")
        originals.append(scan.points)
    out = tmp_path / "seq00.mcap"
    result = _run("convert", "kitti", velodyne, "--poses", poses, "--out", out)
    assert result.returncode == 0, result.stderr
    assert "3 scans (3 with pose" in result.stdout
    converted = list(read_scans(out))
    assert [s.num_points for s in converted] == [len(p) for p in originals]
    np.testing.assert_array_equal(converted[2].points, originals[2])
    assert all(s.pose is not None for s in converted)
    info = json.loads(_run("inspect", "--json", out).stdout)
    assert info["point_cloud_topics"][0]["scans"] == 3


def test_convert_reports_a_missing_folder_in_one_line(tmp_path: Path) -> None:
    result = _run("convert", "kitti", tmp_path / "nope", "--out", tmp_path / "x.mcap")
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "nope" in lines[0] and "error" in lines[0]
    assert not (tmp_path / "x.mcap").exists()


def test_export_torchscript_runs_like_the_eager_model(tmp_path: Path) -> None:
    import numpy as np
    import torch

    from cvtstream.models import load_model

    out = tmp_path / "cvtnet.pt"
    result = _run("export", "--out", out, "--format", "torchscript")
    assert result.returncode == 0, result.stderr
    assert "RANDOMLY INITIALISED" in result.stderr  # no weights: said loudly, once
    assert result.stderr.count("RANDOMLY INITIALISED") == 1
    images = np.random.default_rng(0).uniform(0, 30, (2, 10, 32, 900)).astype(np.float32)
    with warnings.catch_warnings():  # TorchScript is deprecated upstream, still what C++ loads
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.load(str(out))
    with torch.inference_mode():
        got = scripted(torch.from_numpy(images)).numpy()
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        model = load_model(None, precision="fp32")
    want = model.embed(images)
    assert got.shape == (2, 768)
    np.testing.assert_allclose(got, want, atol=cvtnet_atol(np.float32))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["index", ".", "--out", "o", "--split-mb", "abc"], "Invalid value for '--split-mb'"),
        (["index", ".", "--out", "o", "--batch-size", "0"], "batch_size: Input should be greater"),
        (
            ["index", ".", "--out", "o", "--precision", "fp8"],
            "'fp8' is not one of 'auto', 'fp32', 'bf16'",
        ),
        (["index", ".", "--out", "o", "--engine", "spark"], "Invalid value for '--engine'"),
        (["index", ".", "--out", "o", "--frobnicate"], "No such option: --frobnicate"),
        (["match", "--index", "i", "--out", "m"], "Missing option '--query'"),
        (["train", "--sessions", "gone.mcap", "--out", "c.pth"], "do not exist: gone.mcap"),
        (["run", "gone.yaml"], "gone.yaml: cannot read: No such file or directory"),
        (["synth", "--out", "s", "--sessions", "0"], "sessions: Input should be greater"),
        (["frobnicate"], "No such command 'frobnicate'"),
    ],
)
def test_bad_values_are_one_line_usage_errors(
    tmp_path: Path, args: list[str], message: str
) -> None:
    result = _run(*args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not list(tmp_path.iterdir())  # refused before anything was written


def _events(stdout: str) -> list[dict[str, object]]:
    """Every stdout line must be one JSON object with an event."""
    out = [json.loads(line) for line in stdout.splitlines()]
    assert all(isinstance(e, dict) and "event" in e for e in out), stdout
    return out


def test_version_short_help_and_shell_completion() -> None:
    from cvtstream import __version__

    version = _run("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"cvtstream {__version__}"
    short = _run("index", "-h")
    assert short.returncode == 0 and "--out" in short.stdout
    # The completion script is for the shell that runs the command (found from the process
    # tree, whatever shell runs the tests): run it from bash ("exit" keeps bash from exec-ing).
    completion = subprocess.run(
        ["bash", "-c", f"{shlex.quote(sys.executable)} -m cvtstream --show-completion; exit $?"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert completion.returncode == 0 and "complete" in completion.stdout, completion.stderr
    assert "_CVTSTREAM_COMPLETE" in completion.stdout


def test_json_lines_for_scans_index_match_and_report(tmp_path: Path) -> None:
    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    b = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    scans = _events(_run("scans", a, "--limit", "2", "--json").stdout)
    assert [e["event"] for e in scans] == ["scan", "scan", "summary"]
    assert scans[1]["seq"] == 1 and scans[-1]["exit_code"] == 0
    index = tmp_path / "idx"
    indexed = _run("index", a, b, "--out", index, "--descriptor", "scancontext", "--json")
    assert indexed.returncode == 0, indexed.stderr
    events = _events(indexed.stdout)
    assert sorted(e["session"] for e in events if e["event"] == "unit") == [
        "kitti00_sessionA_first_pass", "kitti00_sessionB_revisit"]  # fmt: skip
    assert events[-1]["event"] == "summary" and events[-1]["scans"] == 11
    query = ["--query", "kitti00_sessionB_revisit", "--db", "kitti00_sessionA_first_pass"]
    matched = _run("match", "--index", index, "--out", tmp_path / "m", *query, "--json")
    parts = _events(matched.stdout)
    assert [e["event"] for e in parts] == ["part", "summary"] and parts[0]["rows"] == 10
    reported = _run("report", "--index", index, "--matches", tmp_path / "m", "--out",
                    tmp_path / "r", "--json")  # fmt: skip
    (summary,) = _events(reported.stdout)
    assert summary["models"]["idx"]["ar1"] == 1.0  # type: ignore[index]  # 4501 finds 52
    assert all(Path(str(f)).is_file() for f in summary["files"])  # type: ignore[attr-defined]


def test_errors_are_json_too_and_choices_are_checked(tmp_path: Path) -> None:
    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    wrong = _run("index", a, "--out", tmp_path / "i", "--precision", "fp16", "--json")
    (error,) = _events(wrong.stdout)
    assert wrong.returncode == 2 and error["event"] == "error" and error["exit_code"] == 2
    assert "'fp16' is not one of 'auto', 'fp32', 'bf16'" in str(error["message"])
    missing = _run("match", "--index", tmp_path / "none", "--out", tmp_path / "m", "--query",
                   "a", "--db", "b", "--json")  # fmt: skip
    (gone,) = _events(missing.stdout)
    assert gone["event"] == "error" and missing.returncode == gone["exit_code"]
    env = {**os.environ, "CVTSTREAM_BACKEND": "bogus"}  # per-machine defaults are read
    bad = subprocess.run([sys.executable, "-m", "cvtstream", "index", str(a), "--out",
                          str(tmp_path / "j")], capture_output=True, text=True, env=env,
                         timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "CVTSTREAM_BACKEND" in bad.stderr


def test_train_json_gives_one_object_per_epoch(
    tmp_path: Path, training_fleet: Path, validation_log: Path
) -> None:
    log = training_fleet / "00-base.mcap"
    done = _run("train", "--sessions", log, "--val", validation_log, "--out",
                tmp_path / "m.pth.tar", "--epochs", "1", "--preset", "vlp16", "--anchors-every",
                "15", "--max-steps", "1", "--precision", "fp32", "--json")  # fmt: skip
    assert done.returncode == 0, done.stderr
    start, epoch, summary = _events(done.stdout)
    assert start["event"] == "epoch" and start["epoch"] == 0 and start["loss"] is None
    assert epoch["event"] == "epoch" and epoch["epoch"] == 1 and epoch["loss"] >= 0
    better = epoch["recall_at_1"] > start["recall_at_1"]  # else the start stays the best
    assert summary["event"] == "summary" and summary["best_epoch"] == (1 if better else 0)
    # The logs as arguments, as index takes them (--sessions is the older spelling).
    again = _run("train", log, "--out", tmp_path / "m.pth.tar", "--epochs", "1", "--preset",
                 "vlp16", "--val", validation_log, "--anchors-every", "15",
                 "--max-steps", "1", "--precision", "fp32", "--json")  # fmt: skip
    assert again.returncode == 0, again.stderr  # the same settings: found done
    assert _events(again.stdout)[-1]["epochs_run"] == 0
    none = _run("train", "--out", tmp_path / "n.pth.tar")
    assert none.returncode == 2 and "train needs training logs" in none.stderr


def test_index_preset_auto_says_what_it_chose_and_a_resume_keeps_it(tmp_path: Path) -> None:
    a = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    b = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    out = tmp_path / "idx"
    first = _run("index", a, "--out", out, "--weights", "random", "--preset", "auto",
                 "--precision", "fp32", "--json")  # fmt: skip
    assert first.returncode == 0, first.stderr
    chosen = [e for e in _events(first.stdout) if e["event"] == "preset"]
    assert len(chosen) == 1 and "preset auto: hdl64e (measured elevation" in str(chosen[0]["note"])
    assert json.loads((out / "index.json").read_text())["projection"]["preset"] == "hdl64e"
    again = _run("index", b, "--out", out, "--weights", "random", "--preset", "auto",
                 "--precision", "fp32")  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert f"preset auto: hdl64e, as the index in {out} was made" in again.stderr


def test_a_match_stage_file_gives_the_rare_settings_and_options_given_win(
    tmp_path: Path, context_index: Path
) -> None:
    stage = tmp_path / "match.yaml"
    stage.write_text("top_k: 3\nyaw_top: 2\nrerank:\n  candidates: 5\n  shift_search: sector-key\n")
    out = tmp_path / "m"
    base = ("match", "--index", context_index, "--query", "01-reverse", "--db", "00-base")
    done = _run(*base, "--out", out, "--top-k", "4", "--config", stage)
    assert done.returncode == 0, done.stderr
    settings = json.loads((out / "match.json").read_text())["settings"]
    assert settings["top_k"] == 4  # given on the command line: wins over the file
    assert settings["yaw_top"] == 2 and settings["radius"] == 15.0  # the file's; the default
    assert (settings["rerank"]["candidates"], settings["rerank"]["shift_search"]) == (
        5,
        "sector-key",
    )
    typo = tmp_path / "typo.yaml"
    typo.write_text("top_kk: 3\n")
    refused = _run(*base, "--out", tmp_path / "m2", "--config", typo)
    assert refused.returncode == 2, refused.stderr
    assert f"{typo}: invalid settings: top_kk" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


def test_match_verify_posegraph_and_foxglove_chain_on_the_command_line(
    tmp_path: Path, context_index: Path
) -> None:

    index = tmp_path / "index"
    copy_index(context_index, index)
    out = tmp_path / "run"
    matched = _run("match", "--index", index, "--out", out, "--db", "00-base", "--query",
                   "02-lane", "--verify", "--workers", "1", "--json")  # fmt: skip
    assert matched.returncode == 0, matched.stderr
    events = [json.loads(line) for line in matched.stdout.splitlines()]
    (part,) = [e for e in events if e["event"] == "part"]
    assert part["verified"] + part["rejected"] + part["unverifiable"] == 30 and part["verified"]
    graph = _run("posegraph", "--index", index, "--matches", out, "--out", out / "graph.g2o",
                 "--optimize", "--json")  # fmt: skip
    assert graph.returncode == 0, graph.stderr
    (summary,) = [json.loads(line) for line in graph.stdout.splitlines()]
    assert summary["loop_edges"] == part["verified"] and summary["vertices"] == 90
    assert summary["merged"][:1] == ["00-base"] and "02-lane" in summary["merged"]
    assert summary["outlier_loops"] == 0
    lines = (out / "graph.g2o").read_text().splitlines()
    assert sum(x.startswith("VERTEX_SE3:QUAT") for x in lines) == 90
    assert sum(x.startswith("EDGE_SE3:QUAT") for x in lines) == 87 + part["verified"]
    tum = (out / "graph-tum" / "02-lane.tum").read_text().splitlines()
    assert len(tum) == 30 and len(tum[0].split()) == 8
    view = _run("foxglove", "--index", index, "--matches", out, "--out", out / "view.mcap",
                "--json")  # fmt: skip
    assert view.returncode == 0, view.stderr
    (shown,) = [json.loads(line) for line in view.stdout.splitlines()]
    assert shown["lines"] == 30 and (out / "view.mcap").stat().st_size > 0
    text = _run("posegraph", "--index", index, "--matches", out, "--out", out / "plain.g2o")
    assert text.returncode == 0 and "loop edges" in text.stdout


def test_posegraph_gnss_puts_a_fleet_in_the_datums_frame(tmp_path: Path) -> None:
    pytest.importorskip("gtsam")
    import numpy as np

    from cvtstream.sources.pose_samples import PoseSample
    from cvtstream.sources.scans import iter_pose_samples

    fleet, index, run = tmp_path / "fleet", tmp_path / "idx", tmp_path / "run"
    made = _run("synth", "--out", fleet, "--sessions", "2", "--scans-per-session", "20",
                "--sensor", "vlp16", "--seed", "5", "--gnss")  # fmt: skip
    assert made.returncode == 0, made.stderr
    indexed = _run("index", fleet, "--out", index, "--descriptor", "scancontext",
                   "--poses", "topic:/odom")  # fmt: skip
    assert indexed.returncode == 0, indexed.stderr
    matched = _run("match", "--index", index, "--out", run, "--db", "00-base", "--query",
                   "01-reverse")  # fmt: skip
    assert matched.returncode == 0, matched.stderr
    graph = run / "graph.g2o"
    base = ("posegraph", "--index", index, "--matches", run, "--out", graph)
    refused = _run(*base, "--gnss", "/gnss/fix")
    assert refused.returncode == 2 and "gnss needs optimize" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and not graph.exists()
    bad = _run(*base, "--optimize", "--gnss", "/gnss/fix", "--datum", "48.1,11.5")
    assert bad.returncode == 2 and "LAT,LON,ALT" in bad.stderr
    solved = _run(*base, "--optimize", "--gnss", "/gnss/fix", "--datum", "48.1374,11.5755,520",
                  "--json")  # fmt: skip
    assert solved.returncode == 0, solved.stderr
    (summary,) = [json.loads(line) for line in solved.stdout.splitlines()]
    assert summary["gnss_sessions"] == ["00-base", "01-reverse"] and not summary["gnss_problems"]
    assert summary["gnss_priors_used"] == summary["gnss_priors"] == 4  # 2 s each, one a second
    assert summary["datum"] == [48.1374, 11.5755, 520.0] and summary["loop_edges"] == 0
    # The synthetic town's map frame starts at that datum: the TUM files are its coordinates.
    for name in ("00-base", "01-reverse"):
        tum = np.loadtxt(run / "graph-tum" / f"{name}.tum")
        truth = np.array([
            s.matrix[:3, 3] for s in iter_pose_samples(fleet / f"{name}.mcap")
            if isinstance(s, PoseSample) and s.source == "/ground_truth/pose"
        ])  # fmt: skip
        assert tum.shape == (20, 8) and len(truth) == 20
        assert np.linalg.norm(tum[:, 1:3] - truth[:, :2], axis=1).mean() < 1.5
        assert np.linalg.norm(truth[0, :2]) > 20  # far from the datum: not true by accident


# ------------------------------------------------------------------ cvtstream import
#: BEVPlace's own split (zjuluolun/BEVPlace, dataset.py): (database frames, query frames).
BEVPLACE_SPLITS = {
    "00": (range(0, 3000), range(3200, 4541)),
    "02": (range(0, 3400), range(3600, 4661)),
    "05": (range(0, 1000), range(1200, 2751)),
    "06": (range(0, 600), range(800, 1101)),
}


def _bev_descriptor(path: Path) -> Any:
    """A plain resampled image: the 150 x 150 bird's-eye density in 5 x 5 pixel (2 m) blocks,
    their means flattened. Not a good descriptor; the point is the evaluation."""
    import numpy as np
    from PIL import Image  # matplotlib's own PNG reader

    with Image.open(path) as image:
        pixels = np.asarray(image, dtype=np.float32)[:150, :150]
    return pixels.reshape(30, 5, 30, 5).mean(axis=(1, 3)).reshape(-1)


def _independent_recall(db: Any, q: Any, db_xyz: Any, q_xyz: Any) -> dict[str, Any]:
    """Recall@1/5/20 by FAISS exact search (squared L2 of the L2-normalised descriptors, as
    cosine ranks them) and a k-d tree radius search: a database scan within 5 m (3-D,
    inclusive, as the report judges) is a positive; queries with none are left out."""
    import faiss
    import numpy as np
    from scipy.spatial import cKDTree

    def unit(d: Any) -> Any:
        d = np.asarray(d, dtype=np.float64)
        return np.ascontiguousarray(d / np.linalg.norm(d, axis=1, keepdims=True), np.float32)

    flat = faiss.IndexFlatL2(db.shape[1])
    flat.add(unit(db))
    _, ids = flat.search(unit(q), 20)
    positives = cKDTree(db_xyz).query_ball_point(q_xyz, r=5.0)
    has = np.array([len(p) > 0 for p in positives])
    hits = np.array([np.isin(row, p) for row, p in zip(ids, positives, strict=True)])
    found = np.cumsum(hits[has], axis=1) > 0
    return {"with_true_match": int(has.sum()),
            **{f"ar{n}": float(found[:, n - 1].mean()) for n in (1, 5, 20)}}  # fmt: skip


def test_import_reports_the_recall_an_independent_computation_gives_on_real_kitti(
    tmp_path: Path,
) -> None:
    """Real revisits of KITTI 00, 02, 05 and 06 (BEVPlace's images and poses), two sessions a
    sequence on BEVPlace's split: import, match, report --radius 5 give the Recall@1/5/20 of
    FAISS plus a radius search of the positives."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = shared_path("data", "real", "bevplace-kitti")
    tables, expected = [], {}
    with ThreadPoolExecutor(2) as pool:  # PNG decoding releases the GIL
        for seq, (db, query) in BEVPLACE_SPLITS.items():
            xyz = np.loadtxt(root / seq / "pose.txt")[:, [3, 7, 11]]
            frames = np.r_[db, query]
            paths = [root / seq / "imgs" / f"{i:06d}.png" for i in frames]
            descriptors = np.stack(list(pool.map(_bev_descriptor, paths)))
            n = len(db)
            expected[seq] = _independent_recall(descriptors[:n], descriptors[n:], xyz[db],
                                                xyz[query])  # fmt: skip
            for part, chosen in (("db", slice(0, n)), ("query", slice(n, None))):
                picked = frames[chosen]
                tables.append(pa.table({
                    "session": [f"kitti{seq}-{part}"] * len(picked), "seq": picked,
                    "stamp_ns": picked * 100_000_000,  # KITTI's 10 Hz
                    "x": xyz[picked, 0], "y": xyz[picked, 1], "z": xyz[picked, 2],
                    "descriptor": pa.FixedSizeListArray.from_arrays(
                        pa.array(descriptors[chosen].reshape(-1)), descriptors.shape[1]),
                }))  # fmt: skip
    table = tmp_path / "bev.parquet"
    pq.write_table(pa.concat_tables(tables), table)
    index, run, report = tmp_path / "index", tmp_path / "run", tmp_path / "report"
    imported = _run("import", table, "--out", index, "--model", "bev-blocks", "--distance",
                    "cosine", "--json")  # fmt: skip
    assert imported.returncode == 0, imported.stderr
    (summary,) = [json.loads(line) for line in imported.stdout.splitlines()]
    assert (summary["sessions"]["kitti00-db"], summary["sessions"]["kitti00-query"]) == (3000, 1341)
    assert summary["dim"] == 900 and summary["distance"] == "cosine"
    matched = _run("match", "--index", index, "--out", run, "--query", "*-query", "--db", "*-db")
    assert matched.returncode == 0, matched.stderr
    reported = _run("report", "--index", index, "--matches", run, "--out", report, "--radius", "5")
    assert reported.returncode == 0, reported.stderr
    written = json.loads((report / "report.json").read_text())
    pairs = {(p["db"], p["query"]): p for p in written["pairs"]}
    got = {}
    for seq in BEVPLACE_SPLITS:
        pair = pairs[(f"kitti{seq}-db", f"kitti{seq}-query")]
        got[seq] = {k: pair[k] for k in ("with_true_match", "ar1", "ar5", "ar20")}
        assert pair["search"]["method"] == "exact"
        assert pair["queries"] == len(BEVPLACE_SPLITS[seq][1])
    assert got == expected
    # Real revisits, found: KITTI 00's 682 queries with a scan of the database within 5 m.
    assert expected["00"]["with_true_match"] == 682 and expected["00"]["ar1"] > 0.9
    assert all(e["with_true_match"] > 250 and e["ar1"] > 0.7 for e in expected.values())


def test_import_refuses_a_bad_table_in_one_line(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = tmp_path / "bad.parquet"
    pq.write_table(pa.table({"session": ["a"] * 2, "seq": [0, 0], "stamp_ns": [1, 2],
                             "x": [0.0] * 2, "y": [0.0] * 2, "z": [0.0] * 2,
                             "descriptor": [[1.0, 2.0], [3.0, 4.0]]}), table)  # fmt: skip
    result = _run("import", table, "--out", tmp_path / "idx", "--model", "mine")
    assert result.returncode == 1 and not (tmp_path / "idx").exists()
    assert result.stderr.strip().splitlines() == [
        f"error: {table}: duplicate (session, seq): 1 row(s), the first at row 1 (session a, "
        "seq 0) repeat an earlier row; each scan needs its own seq within its session"
    ]


def test_an_imported_index_verifies_and_builds_a_pose_graph_only_when_it_can(
    tmp_path: Path,
) -> None:
    """Real KITTI 00 frames 4501 and 52 under a "method" whose descriptor is the position:
    imported with their logs and orientations, verify and the pose graph work as on any index;
    imported bare, both refuse in one line saying why (the CLI prints that line)."""
    import numpy as np
    import pyarrow as pa

    from cvtstream import Index, read_scans
    from cvtstream.errors import ConfigError
    from cvtstream.geometry import matrix_to_quat
    from cvtstream.pipeline import MatchStage, match_index
    from cvtstream.posegraph import build_graph
    from cvtstream.verification import VerifySettings

    a, b = "kitti00_sessionA_first_pass", "kitti00_sessionB_revisit"
    scans = [s for name in (a, b) for s in read_scans(shared_path("data", "real", f"{name}.mcap"))]
    assert all(s.pose is not None for s in scans)
    quat = np.array([matrix_to_quat(s.pose)[0] for s in scans if s.pose is not None])
    xyz = np.array([s.pose[:3, 3] for s in scans if s.pose is not None])
    columns = {
        "session": [s.session for s in scans], "seq": [s.seq for s in scans],
        "stamp_ns": [s.stamp_ns for s in scans], "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
        "descriptor": xyz.tolist(),
    }  # fmt: skip
    where = {"log": [s.log for s in scans], "topic": [s.topic for s in scans],
             "log_time_ns": [s.log_time_ns for s in scans],
             **{c: quat[:, i] for i, c in enumerate(("qx", "qy", "qz", "qw"))}}  # fmt: skip
    full, bare = tmp_path / "full", tmp_path / "bare"
    Index.create(full).add_descriptors(pa.table({**columns, **where}), model="position")
    Index.create(bare).add_descriptors(pa.table(columns), model="position")
    matched = _run("match", "--index", full, "--out", tmp_path / "m", "--db", a, "--query", b,
                   "--verify", "--workers", "1", "--json")  # fmt: skip
    assert matched.returncode == 0, matched.stderr
    (part,) = [e for e in map(json.loads, matched.stdout.splitlines()) if e["event"] == "part"]
    assert part["verified"] == 1  # 4501 -> 52, read back from the logs the table names
    graph = build_graph(full, tmp_path / "m")  # what posegraph writes
    assert (graph.num_vertices, len(graph.loops)) == (11, 1)
    stage = MatchStage(out=tmp_path / "mb", queries=[b], db=[a], verify=VerifySettings())
    with pytest.raises(ConfigError) as refused:
        match_index(bare, stage)
    assert str(refused.value) == (
        f"{bare}: session {b} was imported without its logs (no log and topic columns): "
        "verification reads each scan back from its log; import them with log, topic and "
        "log_time_ns, or match without --verify"
    )
    assert not (tmp_path / "mb" / "matches").exists()
    with pytest.raises(ConfigError, match=r"import it with each scan's orientation \(qx, qy"):
        build_graph(bare, tmp_path / "m")


def test_index_takes_the_trained_preset_and_refuses_a_contradicting_one_unless_forced(
    tmp_path: Path, reference_weights: Path
) -> None:
    model = trained_like(tmp_path / "m.pth.tar")  # as training writes it: vlp16 recorded
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")

    def index(out: str, *args: str | Path) -> subprocess.CompletedProcess[str]:
        return _run("index", log, "--out", tmp_path / out, "--precision", "fp32", *args)

    def preset_of(out: str) -> str:
        return str(json.loads((tmp_path / out / "index.json").read_text())["projection"]["preset"])

    assert index("own", "--weights", model).returncode == 0
    assert preset_of("own") == "vlp16"  # the one it was trained with, not official-nclt
    refused = index("other", "--weights", model, "--preset", "hdl64e")
    assert refused.returncode == 2 and not (tmp_path / "other").exists()
    assert refused.stderr.strip() == (
        f"error: {model}: these weights were trained with preset 'vlp16', not the 'hdl64e' "
        "asked for, so 'hdl64e' images are not what they learnt; leave the preset out, or pass "
        "--force-preset (force_preset: true) to project with 'hdl64e' anyway"
    )
    forced = index("other", "--weights", model, "--preset", "hdl64e", "--force-preset")
    assert forced.returncode == 0, forced.stderr
    assert preset_of("other") == "hdl64e"
    released = index("released", "--weights", reference_weights)  # records no projection
    assert released.returncode == 0, released.stderr
    assert preset_of("released") == "official-nclt"


def test_cvtnet_without_weights_is_refused_and_random_must_be_asked_for(tmp_path: Path) -> None:
    log = shared_path("data", "real", "kitti00_sessionB_revisit.mcap")
    refused = _run("index", log, "--out", tmp_path / "none")
    assert refused.returncode == 2 and not (tmp_path / "none").exists()
    assert refused.stderr.strip() == (
        "error: CVTNet needs weights: train them (cvtstream train LOGS --out model.pth.tar), "
        "keep a file under a name (cvtstream weights add NAME FILE), or pass --weights random "
        "(weights: random) for an untrained baseline"
    )
    asked = _run("index", log, "--out", tmp_path / "random", "--weights", "random", "--preset",
                 "hdl64e", "--precision", "fp32", "--json")  # fmt: skip
    assert asked.returncode == 0, asked.stderr
    assert _events(asked.stdout)[-1]["exit_code"] == 0
    made = json.loads((tmp_path / "random" / "index.json").read_text())["descriptor"]
    assert made["random_seed"] == 0 and made["weights_sha256"] is None  # "random, seed 0"
    context = _run("index", log, "--out", tmp_path / "sc", "--descriptor", "scancontext")
    assert context.returncode == 0, context.stderr  # Scan Context needs no weights


def _commands() -> list[list[str]]:
    """Every command line that has a help page: the app, each command, each subcommand."""
    import typer

    from cvtstream.cli import app

    group = typer.main.get_command(app)
    found: list[list[str]] = [[]]
    for name, command in group.commands.items():  # type: ignore[attr-defined]
        found.append([name])
        found += [[name, sub] for sub in getattr(command, "commands", {})]
    return found


def test_help_keeps_square_brackets_rich_would_take_for_markup() -> None:
    shown = _run("posegraph", "--help")
    assert shown.returncode == 0, shown.stderr
    assert "pip install 'cvtstream[optimize]'" in " ".join(shown.stdout.split())


def test_no_help_shows_a_bool_metavar_for_a_flag() -> None:
    commands = _commands()
    assert ["weights", "list"] in commands and ["posegraph"] in commands
    for words in commands:
        shown = _run(*words, "--help")
        assert shown.returncode == 0, (words, shown.stderr)
        assert "--help" in shown.stdout and "<bool>" not in shown.stdout, words


def test_which_commands_take_json() -> None:
    """Exactly the list the README gives, in the order ``--help`` lists them."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    sentence = readme.split("`--json` (on ", 1)[1].split("):", 1)[0]
    listed = re.findall(r"`([^`]+)`", sentence)
    takes = [" ".join(w) for w in _commands() if w and "--json" in _run(*w, "--help").stdout]
    assert takes == listed
    assert takes == ["inspect", "scans", "index", "import", "run", "match", "posegraph", "poses",
                     "foxglove", "report", "train", "weights list", "weights add"]  # fmt: skip


def test_a_missing_query_session_is_named_before_any_setting(context_index: Path,
                                                             tmp_path: Path) -> None:  # fmt: skip
    refused = _run("match", "--index", context_index, "--out", tmp_path / "m", "--query",
                   "nosuch")  # fmt: skip
    assert refused.returncode == 2
    assert refused.stderr.strip() == (
        f"error: {context_index}: no session nosuch (sessions: 00-base, 01-reverse, 02-lane)"
    )
    settings = _run("match", "--index", context_index, "--out", tmp_path / "m", "--query",
                    "00-base")  # fmt: skip
    assert settings.returncode == 2 and "stage" not in settings.stderr
    assert settings.stderr.strip() == (
        "error: invalid settings: cross-session matching needs --db sessions (or --loop, or "
        "--against all-others)"
    )


def test_a_fleet_s_sessions_are_listed_a_few_only() -> None:
    from cvtstream.errors import ConfigError
    from cvtstream.retrieval.matching import select

    names = [f"s{i:03d}" for i in range(100)]
    with pytest.raises(ConfigError) as refused:
        select(names, ["nosuch"], "idx")
    assert str(refused.value) == (
        "idx: no session nosuch (sessions: s000, s001, s002, s003, s004, s005, s006, s007, "
        "... 100 in all)"
    )


def test_counts_of_one_are_singular(context_index: Path, tmp_path: Path) -> None:
    done = _run("match", "--index", context_index, "--out", tmp_path / "m", "--query",
                "01-reverse", "--db", "00-base", "--top-k", "1")  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "1 query session: 1 searched now" in done.stdout
    assert "1 query sessions" not in done.stdout


def test_scans_prints_no_negative_zero(tmp_path: Path) -> None:
    scan = shared_path("data", "real", "nclt", "2012-01-15_1326652795280148.bin")
    src = tmp_path / "velodyne_sync"
    src.mkdir()
    (src / "1326652795280148.bin").write_bytes(scan.read_bytes())
    (tmp_path / "gt.csv").write_text(  # a hair from the origin, below zero on every axis
        "1326652795230148,-0.001,-0.002,-0.003,0.0,0.0,0.0\n"
        "1326652795330148,-0.001,-0.002,-0.003,0.0,0.0,0.0\n"
    )
    out = tmp_path / "nclt.mcap"
    made = _run("convert", "nclt", src, "--out", out, "--poses", tmp_path / "gt.csv")
    assert made.returncode == 0, made.stderr
    shown = _run("scans", out)
    assert shown.returncode == 0, shown.stderr
    row = next(line for line in shown.stdout.splitlines() if "1326652795" in line)
    assert row.split()[-3:] == ["0.00", "0.00", "0.00"], row


def test_run_json_gives_events_then_a_summary(tmp_path: Path, small_fleet: Path) -> None:
    import yaml

    pipeline = tmp_path / "p.yaml"
    pipeline.write_text(yaml.safe_dump({
        "index": {"sources": [str(small_fleet / "02-lane.mcap")], "out": str(tmp_path / "idx"),
                  "models": {"sc": {"descriptor": "scancontext"}}},
        "match": {"out": str(tmp_path / "m"), "queries": ["*"], "loop": True, "top_k": 1},
    }))  # fmt: skip
    done = _run("run", pipeline, "--json")
    assert done.returncode == 0, done.stderr
    events = _events(done.stdout)
    assert [e["event"] for e in events] == ["unit", "match", "summary"]
    assert events[0]["model"] == "sc" and events[0]["rows"] == 30
    assert events[0]["log"] == str((small_fleet / "02-lane.mcap").resolve())  # as index --json
    summary = events[-1]
    assert summary["exit_code"] == 0 and summary["report"] is None
    assert summary["index"]["sc"]["scans"] == 30 and set(summary["matches"]) == {"sc"}
    helped = " ".join(_run("run", "--help").stdout.split())
    assert "simulate, then index" not in helped and "--json" in helped
    assert "synth:" in helped and "report:" in helped


def test_help_paragraphs_wrap_at_the_terminal_not_at_the_docstring_s_line_breaks() -> None:
    shown = _run("run", "--help").stdout.splitlines()
    text = [line.strip() for line in shown[: next(i for i, s in enumerate(shown) if "╭" in s)]]
    paragraphs: list[list[str]] = [[]]
    for line in text[text.index(next(t for t in text if t.startswith("Usage"))) + 1 :]:
        if line:
            paragraphs[-1].append(line)
        elif paragraphs[-1]:
            paragraphs.append([])
    assert len([p for p in paragraphs if p]) >= 3
    for paragraph in paragraphs:  # each line but a paragraph's last fills the width
        assert all(len(line) > 60 for line in paragraph[:-1]), paragraph


# ----------------------------------------------------------------- a fleet that moves
def _fleet_and_index(small_fleet: Path, root: Path) -> tuple[Path, Path]:
    """root/fleet (a copy of the small fleet) indexed with Scan Context into root/idx."""
    import shutil

    fleet = root / "fleet"
    shutil.copytree(small_fleet, fleet)
    made = run_cli("index", fleet, "--out", root / "idx", "--descriptor", "scancontext")
    assert made.returncode == 0, made.stderr
    return fleet, root / "idx"


def _verify_and_view(index: Path, out: Path, *extra: str | Path) -> tuple[list[Any], Any]:
    """match --verify (one query session) and foxglove --clouds of it: the verify columns and
    the view's summary."""
    from cvtstream.retrieval import read_matches

    found = run_cli("match", "--index", index, "--out", out / "m", "--query", "01-reverse",
                    "--db", "00-base", "--verify", *extra)  # fmt: skip
    assert found.returncode == 0, found.stderr
    table = read_matches(out / "m").sort_by([("query_seq", "ascending"), ("rank", "ascending")])
    cols = ["query_seq", "db_seq", "verify_status", "verify_reason", "rel_x", "rel_y", "rel_qz"]
    rows = [tuple(round(v, 6) if isinstance(v, float) else v for v in r.values())
            for r in table.select(cols).to_pylist()]  # fmt: skip
    view = run_cli("foxglove", "--index", index, "--matches", out / "m", "--out",
                   out / "view.mcap", "--clouds", "--json", *extra)  # fmt: skip
    assert view.returncode == 0, view.stderr
    summary = _events(view.stdout)[-1]
    return rows, {k: summary[k] for k in ("sessions", "lines", "clouds", "skipped_clouds")}


def test_a_fleet_moved_with_its_index_verifies_and_shows_its_clouds_as_before(
    small_fleet: Path, tmp_path: Path
) -> None:
    _, index = _fleet_and_index(small_fleet, tmp_path / "here")
    before = _verify_and_view(index, tmp_path / "before")
    assert sum(r[2] == "verified" for r in before[0]) > 20 and before[1]["clouds"] > 0
    assert before[1]["skipped_clouds"] == []
    (tmp_path / "here").rename(tmp_path / "there")  # logs and index together
    moved = tmp_path / "there" / "idx"
    assert _verify_and_view(moved, tmp_path / "after") == before
    again = run_cli("index", tmp_path / "there" / "fleet", "--out", moved,
                    "--descriptor", "scancontext", "--json")  # fmt: skip
    summary = _events(again.stdout)[-1]
    assert again.returncode == 0 and summary["indexed"] == 0, again.stdout
    assert summary["already_done"] == summary["units"] == 3  # the move re-indexes nothing


def test_logs_moved_alone_are_found_with_logs_and_refused_in_one_line_without(
    small_fleet: Path, tmp_path: Path
) -> None:
    _, index = _fleet_and_index(small_fleet, tmp_path)
    before = _verify_and_view(index, tmp_path / "before")
    (tmp_path / "disk2").mkdir()
    (tmp_path / "fleet").rename(tmp_path / "disk2" / "fleet")  # the logs alone, elsewhere
    new_root = tmp_path / "disk2" / "fleet"
    assert _verify_and_view(index, tmp_path / "after", "--logs", new_root) == before
    assert _verify_and_view(index, tmp_path / "above", "--logs", tmp_path / "disk2") == before
    resumed = run_cli("match", "--index", index, "--out", tmp_path / "before" / "m", "--query",
                      "01-reverse", "--db", "00-base", "--verify", "--logs", new_root,
                      "--json")  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr  # where the logs are is no match setting:
    assert _events(resumed.stdout)[-1]["already_done"] == 1  # the part made before is kept
    for command in (
        ["match", "--index", index, "--out", tmp_path / "m", "--query", "01-reverse",
         "--db", "00-base", "--verify"],
        ["foxglove", "--index", index, "--matches", tmp_path / "before" / "m",
         "--out", tmp_path / "v.mcap", "--clouds"],
    ):  # fmt: skip
        refused = run_cli(*command)
        assert refused.returncode == 1, refused.stdout
        (line,) = refused.stderr.strip().splitlines()
        assert line.startswith("error: ../fleet/") and "log not found" in line, line
        assert str(tmp_path / "fleet") in line and "--logs" in line, line
    assert not (tmp_path / "m" / "matches").exists() and not (tmp_path / "v.mcap").exists()
    wrong = run_cli("match", "--index", index, "--out", tmp_path / "m", "--query", "01-reverse",
                    "--db", "00-base", "--verify", "--logs", tmp_path / "nowhere")  # fmt: skip
    assert wrong.returncode == 1 and "is --logs the folder" in wrong.stderr, wrong.stderr
