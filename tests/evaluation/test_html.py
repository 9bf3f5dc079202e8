"""The HTML report in a real headless Chromium: it renders, no console errors, plots visible."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from cvtstream.evaluation.report import build_report, write_report
from cvtstream.indexing.worker import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.retrieval import search, write_matches

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# No sandbox (CI runs as root), and none of Chromium's background services, which would try
# the network at start.
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def report_html(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> Path:
    root = tmp_path_factory.mktemp("html")
    index = root / "idx"
    assert index_logs([small_fleet], index, IndexSpec(descriptor="scancontext")).exit_code == 0
    found = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], k=25)
    found |= search(index, queries=["00-base"], loop=True, k=5, exclude_frames=10)
    write_matches(root / "m", found, {})
    write_report(build_report(index, root / "m"), root / "r", "scancontext")
    return root / "r" / "report.html"


def test_the_report_is_one_self_contained_file(report_html: Path) -> None:
    text = report_html.read_text()
    assert text.startswith("<!doctype html>") and "</html>" in text
    assert text.count("data:image/png;base64,") >= 1 + 1 + 1 + 2 * 3  # recall, PR, matrix, maps
    assert "http://" not in text and "https://" not in text  # nothing fetched from anywhere


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt install chromium)")
def test_the_report_renders_in_headless_chromium(report_html: Path, tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    errors: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(report_html.as_uri())
        page.wait_for_load_state("load")
        images = page.eval_on_selector_all(
            "img",
            "els => els.map(e => [e.complete, e.naturalWidth, e.getBoundingClientRect().width])",
        )
        rows = page.eval_on_selector_all("table tr", "els => els.length")
        title = page.title()
        shot = Path(os.environ.get("CVTSTREAM_SCREENSHOT", tmp_path / "report.png"))
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert not errors, errors
    assert title == "cvtstream place recognition report"
    assert rows >= 4  # a header and the three pairs
    assert len(images) >= 9 and all(
        done and width > 100 and shown > 100 for done, width, shown in images
    )
    assert shot.stat().st_size > 20_000  # a real page, not a blank one


def test_a_report_over_many_pairs_stays_small_and_plots_the_worst_and_best(
    wide_index: Path, tmp_path: Path
) -> None:
    from cvtstream.pipeline import MatchStage, match_index

    match_index(wide_index, MatchStage(out=tmp_path / "m", queries=["*"], db=["*"], top_k=3))
    report = build_report(wide_index, tmp_path / "m")
    assert len(report["pairs"]) == 40 * 39 and len(report["sessions"]) == 40
    assert len(report["_plots"]) == 4  # the two worst and the two best pairs
    write_report(report, tmp_path / "r", "wide")
    text = (tmp_path / "r" / "report.html").read_text()
    assert len(text) < 2_000_000
    assert "the worst and best of 1560 pairs are listed; report.json holds every one" in text
    assert text.count("data:image/png;base64,") == 1 + 1 + 1 + 1 + 2 * 4  # recall, PR,
    # matrix, pooled histogram, a map and a histogram for each plotted pair
    numbers = json.loads((tmp_path / "r" / "report.json").read_text())
    assert len(numbers["pairs"]) == 1560 and all(p["pr"]["f1_max"] >= 0 for p in numbers["pairs"])
