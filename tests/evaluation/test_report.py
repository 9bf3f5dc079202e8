"""Reports over every session pair of a match run."""

from __future__ import annotations

import hashlib
import json
import shlex
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import ConfigError, SourceError
from cvtstream.evaluation.html import render_html
from cvtstream.evaluation.markdown import render_markdown, side_by_side
from cvtstream.evaluation.report import build_report, write_report
from cvtstream.evaluation.types import PR, Outcome, PoseError, RecallAtOnePercent, Verification
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.retrieval import load_sessions, search, write_matches
from cvtstream.store.parquet import part_metadata
from tests import scancontext_reference as ref
from tests.conftest import copy_index, run_cli
from tests.evaluation import made


@pytest.fixture(scope="module")
def matched(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("report")
    index = copy_index(context_index, root / "idx")
    cross = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], top_k=25)
    loop = search(index, queries=["00-base"], loop=True, top_k=5, exclude_frames=10)
    write_matches(root / "m", {**cross, **loop}, {})
    return index, root / "m"


@pytest.fixture(scope="module")
def unposed(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> tuple[Path, Path]:
    """The small fleet indexed without poses: no scan has a position, so no ground truth."""
    root = tmp_path_factory.mktemp("unposed")
    index = root / "idx"
    spec = IndexSpec(descriptor="scancontext", poses="none")
    assert index_logs([small_fleet], index, spec).exit_code == 0
    cross = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], top_k=5)
    loop = search(index, queries=["00-base"], loop=True, top_k=5, exclude_frames=10)
    write_matches(root / "m", {**cross, **loop}, {})
    return index, root / "m"


def _strict_json(text: str) -> Any:
    """JSON as other tools read it: NaN and Infinity are not JSON."""

    def refuse(name: str) -> None:
        raise ValueError(f"{name} in report.json")

    return json.loads(text, parse_constant=refuse)


def test_without_ground_truth_metrics_are_null_and_shown_as_na(
    unposed: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = unposed
    report = build_report(index, matches)
    write_report(report, tmp_path / "r", "ctx")
    data = _strict_json((tmp_path / "r" / "report.json").read_text())
    assert len(data["pairs"]) == 3 and len(data["sessions"]) == 3
    for row in [*data["pairs"], *data["sessions"], data["total"]]:
        assert row["with_true_match"] == 0 and row["ar1"] is None
        pr = row["pr"]
        assert pr["f1_max"] is None and pr["auc"] is None and pr["threshold"] is None, row
    for curve in [*(p["pr"] for p in data["pairs"]), data["total"]["pr"]]:
        assert curve["recall"] and all(r is None for r in curve["recall"])
        assert curve["precision"] and all(p == 0.0 for p in curve["precision"])  # all false
    md = (tmp_path / "r" / "report.md").read_text()
    assert "| 02-lane | 00-base | cross | 30 | 0 | n/a | n/a | n/a | n/a (1) | n/a | n/a |" in md
    assert "| **all pairs** | | | 90 | 0 | n/a | n/a | n/a | | n/a | n/a |" in md
    assert "0.000" not in md
    page = (tmp_path / "r" / "report.html").read_text()
    assert "<td>n/a</td><td>n/a</td></tr>" in page and "<td>0.000</td>" not in page
    assert render_html({"ctx": report}).count("<td>n/a</td>") >= 7 * 5  # 3 pairs, 1 total,
    # 3 sessions: each with AR@1, AR@5, AR@20, F1max and AUC n/a
    both = side_by_side({"a": report, "b": report})
    assert "| **all pairs, F1max** | | n/a | n/a |" in both
    assert "| **all pairs, AR@1** | | n/a | n/a |" in both
    assert "| 02-lane | 00-base | n/a | n/a |" in both and "0.000" not in both


def test_without_ground_truth_the_terminal_says_na(
    unposed: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = unposed
    run = ["report", "--index", str(index), "--matches",
           str(matches)]  # fmt: skip
    one = run_cli(*run, "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr
    assert "| **all pairs** | | | 90 | 0 | n/a | n/a | n/a | | n/a | n/a |" in one.stdout
    assert "0.000" not in one.stdout
    two = run_cli(
        *run, "--index", str(index), "--matches", str(matches), "--out", str(tmp_path / "two")
    )
    assert two.returncode == 0, two.stderr
    assert "| **all pairs, F1max** | | n/a | n/a |" in two.stdout and "0.000" not in two.stdout


def test_pairs_total_and_matrix(matched: tuple[Path, Path]) -> None:
    index, matches = matched
    report = build_report(index, matches, radius=15.0)
    pairs = {(p.db, p.query): p for p in report.pairs}
    assert set(pairs) == {("00-base", "01-reverse"), ("00-base", "02-lane"), ("00-base", "00-base")}
    lane = pairs[("00-base", "02-lane")]
    assert lane.mode == "cross" and lane.queries == 30 and lane.with_true_match == 30
    assert len(lane.recall_at_n) == 25 and lane.ar1 == lane.recall_at_n[0]
    assert all(a <= b for a, b in zip(lane.recall_at_n, lane.recall_at_n[1:], strict=False))
    assert lane.recall_at_1pct == RecallAtOnePercent(lane.ar1, 1)  # 30 scans: k = 1
    loop = pairs[("00-base", "00-base")]
    assert loop.mode == "loop" and loop.ar20 is None  # top-5 only
    assert loop.with_true_match == 19  # scans 11..29 have a scan > 10 frames older nearby
    assert loop.pr.auc is not None and 0.0 <= loop.pr.auc <= 1.0
    assert loop.pr.thresholds == sorted(loop.pr.thresholds)
    total = report.total
    assert total.queries == 90 and total.pairs == 3
    matrix = report.ar1_matrix
    assert matrix.db == ["00-base"] and matrix.query == ["00-base", "01-reverse", "02-lane"]
    assert matrix.values[2][0] == lane.ar1  # rows: queries


def test_recall_is_checked_against_a_direct_computation(matched: tuple[Path, Path]) -> None:
    index, matches = matched
    report = build_report(index, matches, radius=8.0)
    pair = next(p for p in report.pairs if p.query == "01-reverse")
    base, rev = load_sessions(index, ["00-base", "01-reverse"])
    database = list(base.descriptors.reshape(-1, 20, 60))  # Scan Context, as the paper ranks
    top1 = np.array([ref.retrieve(d.reshape(20, 60), database)[0] for d in rev.descriptors])
    geo = np.linalg.norm(rev.position[:, None] - base.position[None], axis=2)
    has = (geo <= 8.0).any(axis=1)
    expected = (geo[np.arange(len(rev)), top1] <= 8.0)[has].mean()
    assert pair.with_true_match == int(has.sum())
    assert pair.ar1 == pytest.approx(expected)


def test_files_and_errors(matched: tuple[Path, Path], tmp_path: Path) -> None:
    index, matches = matched
    json_path, md_path = write_report(build_report(index, matches, protocol="oxford"), tmp_path)
    data = json.loads(json_path.read_text())
    assert data["radius_m"] == 25.0 and data["protocol"] == "oxford"
    text = md_path.read_text()
    assert "| 02-lane | 00-base | cross | 30 |" in text and "AR@1 %" in text
    with pytest.raises(ConfigError, match="protocol"):
        build_report(index, matches, protocol="mars")  # type: ignore[arg-type]
    with pytest.raises(SourceError):
        build_report(index, tmp_path / "nothing")


def test_match_and_report_on_the_command_line(matched: tuple[Path, Path], tmp_path: Path) -> None:
    index, _ = matched
    run: list[str] = []
    m = run_cli(
        *run,
        "match",
        "--index",
        str(index),
        "--out",
        str(tmp_path),
        "--query",
        "02-lane",
        "--db",
        "00-base",
        "--top-k",
        "5",
    )
    assert m.returncode == 0, m.stderr
    assert "02-lane: 150 matches against 00-base (exact)" in m.stdout
    r = run_cli(
        *run,
        "report",
        "--index",
        str(index),
        "--matches",
        str(tmp_path),
        "--out",
        str(tmp_path / "r"),
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "r" / "report.json").exists() and "| 02-lane | 00-base |" in r.stdout


def test_the_logg3d_rule_leaves_out_top1s_between_3_and_20_m(matched: tuple[Path, Path]) -> None:
    index, matches = matched
    plain = build_report(index, matches, radius=15.0)
    rule = build_report(index, matches, radius=15.0, logg3d=True)
    loop_plain = next(p for p in plain.pairs if p.mode == "loop")
    loop_rule = next(p for p in rule.pairs if p.mode == "loop")
    assert loop_rule.pr.rule == "logg3d 3 m / 20 m"
    assert loop_plain.pr.rule == "within 15 m"
    assert loop_rule.recall_at_n == loop_plain.recall_at_n  # Recall@N keeps the radius
    # Scans 1 m apart, top-1s more than 10 scans back: no loop within 3 m, so every top-1
    # is either left out (3-20 m) or false (beyond 20 m); with no loop to find, recall, F1max
    # and AUC are undefined (null), not 0.
    pr = loop_rule.pr
    assert pr.f1_max is None and pr.auc is None and pr.threshold is None
    assert all(r is None for r in pr.recall)  # (every top-1 may be left out: no curve)
    assert loop_rule.with_true_match == 19  # within 15 m there are: recall is measured
    row = next(line for line in render_markdown(rule).splitlines() if "| loop |" in line)
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[5] != "n/a" and cells[-2:] == ["n/a", "n/a"]  # AR@1 a number, F1max and AUC not


def test_several_indexes_make_one_report_side_by_side(
    matched: tuple[Path, Path], tmp_path: Path, small_fleet: Path
) -> None:
    index, matches = matched
    other = tmp_path / "ctx2"
    spec = IndexSpec(descriptor="scancontext")
    assert index_logs([small_fleet / "00-base.mcap", small_fleet / "02-lane.mcap"], other,
                      spec).exit_code == 0  # fmt: skip
    write_matches(tmp_path / "m2", search(other, queries=["02-lane"], db=["00-base"], top_k=5), {})
    run = ["report", "--index", str(index), "--matches",
           str(matches), "--index", str(other), "--matches", str(tmp_path / "m2"), "--out",
           str(tmp_path / "r")]  # fmt: skip
    done = run_cli(*run)
    assert done.returncode == 0, done.stderr
    text = (tmp_path / "r" / "report.md").read_text()
    assert f"| query | database | {index.name} | ctx2 |" in text
    assert "| 01-reverse | 00-base |" in text and "–" in text  # ctx2 has no reverse session
    assert (tmp_path / "r" / "report.html").exists()
    assert (tmp_path / "r" / "ctx2" / "report.json").exists()


def _made_just_now(prov: dict[str, Any]) -> None:
    """The version and the date: this cvtstream, now (UTC, ISO 8601)."""
    from cvtstream import __version__

    made = datetime.strptime(prov["created_utc"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
    assert abs((datetime.now(timezone.utc) - made).total_seconds()) < 3600
    assert prov["cvtstream_version"] == __version__


def _head(text: str, first_table: str) -> str:
    """What a report says before its first table of numbers."""
    return text[: text.index(first_table)]


def test_a_random_model_s_report_says_so_with_its_seed_in_md_html_json_and_terminal(
    random_run: tuple[Path, Path], tmp_path: Path
) -> None:
    from cvtstream.models.embedder import RANDOM_SEED

    index, matches = random_run
    run = ["cvtstream", "report", "--index", str(index), "--matches", str(matches), "--out",
           str(tmp_path / "r")]  # fmt: skip
    done = subprocess.run([sys.executable, "-m", *run], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    data = _strict_json((tmp_path / "r" / "report.json").read_text())
    assert next(iter(data)) == "provenance"  # the first thing report.json says
    prov = data["provenance"]
    _made_just_now(prov)
    assert prov["command"] == shlex.join(run)  # the argv as run
    assert Path(prov["index"]) == index.resolve() and Path(prov["matches"]) == matches.resolve()
    part = next((index / "descriptors").rglob("part-*.parquet"))
    backend = part_metadata(part)["descriptor"]["backend"]
    model = prov["model"]
    assert {k: model[k] for k in ("name", "weights", "weights_sha256", "random_init",
                                  "random_seed", "projection", "backend", "precision")} == {
        "name": "cvtnet", "weights": f"random, seed {RANDOM_SEED}", "weights_sha256": None,
        "random_init": True, "random_seed": RANDOM_SEED, "projection": "vlp16",
        "backend": backend, "precision": "fp32",
    }  # fmt: skip
    warning = "idx is a RANDOMLY INITIALISED (untrained) model"
    md = _head((tmp_path / "r" / "report.md").read_text(), "| query | database | mode |")
    assert md.startswith("# Place recognition report\n\n## Provenance\n")
    assert f"> **Warning: {warning} (random, seed {RANDOM_SEED})" in md
    assert (f"| idx | cvtnet | random, seed {RANDOM_SEED} (untrained) | – | vlp16 | "
            f"{backend} (fp32) | `{index.resolve()}` | `{matches.resolve()}` |") in md  # fmt: skip
    assert f"`{shlex.join(run)}`" in md and prov["created_utc"] in md
    page = _head((tmp_path / "r" / "report.html").read_text(), "<h2>Summary</h2>")
    assert f"<p class='warning'><b>Warning: {warning}" in page
    assert f"<td>random, seed {RANDOM_SEED} (untrained)</td>" in page
    terminal = _head(done.stdout, "| query | database | mode |")
    assert warning in terminal and f"random, seed {RANDOM_SEED} (untrained)" in terminal


def test_a_checkpoint_s_report_names_it_with_its_sha256(
    trained_run: tuple[Path, Path], reference_weights: Path, tmp_path: Path
) -> None:
    index, matches = trained_run
    write_report(build_report(index, matches), tmp_path / "r", "reference")
    sha = hashlib.sha256(reference_weights.read_bytes()).hexdigest()
    prov = json.loads((tmp_path / "r" / "report.json").read_text())["provenance"]
    _made_just_now(prov)
    assert prov["command"].startswith("python ")  # from the Python API: this process
    model = prov["model"]
    assert model["weights"] == "reference.pth.tar" and model["weights_sha256"] == sha
    assert Path(model["weights_path"]) == reference_weights.resolve()
    assert model["random_init"] is False and model["random_seed"] is None
    assert model["projection"] == "official-nclt"  # the released layout's own
    md = _head((tmp_path / "r" / "report.md").read_text(), "| query | database | mode |")
    assert f"| reference | cvtnet | reference.pth.tar | {sha} | official-nclt |" in md
    assert "RANDOM" not in md and "untrained" not in md
    page = _head((tmp_path / "r" / "report.html").read_text(), "<h2>Summary</h2>")
    assert f"<td>reference.pth.tar</td><td>{sha}</td><td>official-nclt</td>" in page
    assert "class='warning'" not in page


def test_models_side_by_side_each_carry_their_provenance_and_only_random_ones_a_warning(
    random_run: tuple[Path, Path], trained_run: tuple[Path, Path], reference_weights: Path,
    tmp_path: Path,
) -> None:  # fmt: skip
    from cvtstream.models.embedder import RANDOM_SEED

    run = ["report", "--index", str(random_run[0]),
           "--matches", str(random_run[1]), "--index", str(trained_run[0]), "--matches",
           str(trained_run[1]), "--out", str(tmp_path)]  # fmt: skip
    done = run_cli(*run)
    assert done.returncode == 0, done.stderr
    sha = hashlib.sha256(reference_weights.read_bytes()).hexdigest()
    for text in ((tmp_path / "report.md").read_text(), done.stdout):
        head = _head(text, "| query | database | idx-0 | idx-1 |")
        assert f"| idx-0 | cvtnet | random, seed {RANDOM_SEED} (untrained) | – | vlp16 |" in head
        assert f"| idx-1 | cvtnet | reference.pth.tar | {sha} | official-nclt |" in head
        assert "idx-0 is a RANDOMLY INITIALISED" in head and "idx-1 is a RANDOM" not in head
    page = _head((tmp_path / "report.html").read_text(), "<h2>Summary</h2>")
    assert page.count("<p class='warning'>") == 1 and "idx-0 is a RANDOMLY" in page
    assert f"<td>idx-1</td><td>cvtnet</td><td>reference.pth.tar</td><td>{sha}</td>" in page
    for name in ("idx-0", "idx-1"):
        assert json.loads((tmp_path / name / "report.json").read_text())["provenance"]


def test_scan_context_is_named_handcrafted_with_its_settings(
    matched: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = matched
    write_report(build_report(index, matches), tmp_path, "ctx")
    model = json.loads((tmp_path / "report.json").read_text())["provenance"]["model"]
    assert model["name"].startswith("scancontext") and model["weights"] == "none (handcrafted)"
    assert model["weights_sha256"] is None and model["random_init"] is None
    assert model["projection"].startswith("Scan Context: ") and model["backend"] == "numpy"
    md = (tmp_path / "report.md").read_text()
    assert f"| ctx | {model['name']} | none (handcrafted) | – | {model['projection']} |" in md
    assert "RANDOM" not in md


def test_pairs_read_query_then_database_in_md_json_and_the_terminal(
    matched: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = matched
    run = ["report", "--index", str(index), "--matches",
           str(matches), "--out", str(tmp_path), "--rotate-queries", "0:360:180"]  # fmt: skip
    done = run_cli(*run)
    assert done.returncode == 0, done.stderr
    for query in ("01-reverse", "02-lane"):  # the yaw study's progress, in the terminal
        assert f"yaw study (idx): {query} → 00-base" in done.stdout
    assert "00-base → 01-reverse" not in done.stdout
    md = (tmp_path / "report.md").read_text()
    for text in (md, done.stdout):
        assert "| query | database | mode | queries |" in text
        assert "| 02-lane | 00-base | cross | 30 |" in text
        assert "| 00-base | 00-base | loop |" in text
        assert "| query | database | 0° | 180° |" in text  # the yaw study's table
        assert "AR@1 % (rows: query, columns: database)" in text
        assert "| query \\ database | 00-base |" in text
    data = json.loads((tmp_path / "report.json").read_text())
    assert all(list(p)[:2] == ["query", "db"] for p in data["pairs"])
    m = data["ar1_matrix"]
    assert list(m) == ["query", "db", "values"] and m["db"] == ["00-base"]
    assert [len(row) for row in m["values"]] == [1, 1, 1]  # a row per query
    lane = next(p for p in data["pairs"] if p["query"] == "02-lane")
    assert m["values"][m["query"].index("02-lane")][0] == lane["ar1"]


def test_the_verification_tables_name_the_query_before_the_database() -> None:
    from cvtstream.evaluation import verification

    side = Outcome(precision=0.5, recall=0.4, f1_max=0.45)
    errors = PoseError(pairs=12, median_m=0.1, p90_m=0.3, median_deg=0.2, p90_deg=0.4,
                       edges_m=[0.0, float("inf")], counts=[12])  # fmt: skip
    checked = Verification(
        candidates=30,
        verified=12,
        unverifiable=0,
        with_true_match=30,
        before=side,
        after=side,
        kept_of_true_top1=0.9,
        pose_error=errors,
    )
    pr = PR(rule="within 15 m", f1_max=0.5, threshold=0.3, auc=0.4, thresholds=[0.3],
            precision=[0.5], recall=[0.5])  # fmt: skip
    pair = made.pair("01-reverse", "00-base", [0.5] * 25, pr, queries=30, verification=checked)
    report = made.report([pair], pr, verification=checked)
    md = verification.markdown_lines(report.total.verification, [pair])
    assert md[3].startswith("| query | database | top-1s checked |")
    assert md[5].startswith("| 01-reverse | 00-base | 30 | 12 |")
    page = "".join(verification.html_table({"ctx": report}))
    assert "<th>model</th><th>query</th><th>database</th>" in page
    assert "<td>ctx</td><td>01-reverse</td><td>00-base</td>" in page
