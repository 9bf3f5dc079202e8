"""The HTML report in a real headless Chromium: it renders, no console errors, plots visible."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.evaluation.html import write_html
from cvtstream.evaluation.report import build_report, write_report
from cvtstream.evaluation.types import PR, Histogram, PairPlot, Plots, Report, YawStudy
from cvtstream.retrieval import search, write_matches
from tests.conftest import copy_index
from tests.evaluation import made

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


@contextlib.contextmanager
def _page(html_file: Path, errors: list[str] | None = None, width: int = 1200) -> Iterator[Any]:
    """``html_file`` loaded in headless Chromium at ``width`` x 900; console and page errors go
    to ``errors`` when given."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        page = browser.new_page(viewport={"width": width, "height": 900})
        if errors is not None:
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(html_file.as_uri())
        page.wait_for_load_state("load")
        try:
            yield page
        finally:
            browser.close()


@pytest.fixture(scope="module")
def report_html(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> Path:
    root = tmp_path_factory.mktemp("html")
    index = copy_index(context_index, root / "idx")
    found = search(index, queries=["01-reverse", "02-lane"], db=["00-base"], top_k=25)
    found |= search(index, queries=["00-base"], loop=True, top_k=5, exclude_frames=10)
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
    errors: list[str] = []
    with _page(report_html, errors) as page:
        images = page.eval_on_selector_all(
            "img",
            "els => els.map(e => [e.complete, e.naturalWidth, e.getBoundingClientRect().width])",
        )
        rows = page.eval_on_selector_all("table tr", "els => els.length")
        title = page.title()
        shot = Path(os.environ.get("CVTSTREAM_SCREENSHOT", tmp_path / "report.png"))
        page.screenshot(path=str(shot), full_page=True)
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
    assert len(report.pairs) == 40 * 39 and len(report.sessions) == 40
    assert len(report.plots.pairs) == 4  # the two worst and the two best pairs
    write_report(report, tmp_path / "r", "wide")
    text = (tmp_path / "r" / "report.html").read_text()
    assert len(text) < 2_000_000
    assert "the worst and best of 1560 pairs are listed; report.json holds every one" in text
    assert text.count("data:image/png;base64,") == 1 + 1 + 1 + 1 + 2 * 4  # recall, PR,
    # matrix, pooled histogram, a map and a histogram for each plotted pair
    numbers = json.loads((tmp_path / "r" / "report.json").read_text())
    assert len(numbers["pairs"]) == 1560 and all(p["pr"]["f1_max"] >= 0 for p in numbers["pairs"])


LAPS = [f"lap{i}" for i in range(1, 11)]  # ten queries against one database: a strip of a matrix
MODELS = ("alpha", "beta-net")


def _pr(shift: float) -> PR:
    recall = np.linspace(0.0, 1.0, 40)
    precision = 1.0 - (0.2 + shift) * recall**2
    f1 = 2 * precision * recall / np.maximum(precision + recall, 1e-12)
    return PR(rule="within 10 m", f1_max=float(f1.max()), threshold=0.3 + shift,
              auc=float(precision.mean()), thresholds=np.linspace(0, 1, 40).tolist(),
              precision=precision.tolist(), recall=recall.tolist())  # fmt: skip


def _straight_report(shift: float) -> Report:
    """A report as build_report gives it, over a straight 300 m route run east (the first map)
    and north (the last): every seventh query's top-1 false, 120 m along the same road."""
    rng = np.random.default_rng(0)
    db = np.stack([np.arange(300.0), np.zeros(300)], axis=1)
    q = np.stack([np.arange(0.0, 300.0, 2.0), np.full(150, 0.5)], axis=1)
    true = np.arange(150) % 7 != 0
    to = q + np.array([3.0, -0.5])
    to[~true, 0] = (q[~true, 0] + 120.0) % 300.0
    distance = np.where(true, rng.uniform(0.1, 0.4, 150), rng.uniform(0.3, 0.8, 150))
    at_n = [min(1.0, 0.6 - shift + 0.02 * n) for n in range(25)]
    rotation = YawStudy(angles_deg=[0, 90, 180, 270], recall_at_1=[0.9 - shift, 0.5, 0.4, 0.6])
    pairs = [made.pair(name, "base", [v - 0.01 * i for v in at_n], _pr(shift + 0.02 * i),
                       rotation=rotation if i < 2 else None)
             for i, name in enumerate(LAPS)]  # fmt: skip
    edges = np.linspace(0, 1, 41)

    # The second model's top-1s were put to registration: every false one and every fifth true
    # one rejected.
    said = np.where(true & (np.arange(150) % 5 != 0), "verified", "rejected").astype(object)
    status = said if shift else None

    def plot(axes: list[int]) -> PairPlot:
        return PairPlot(db_xy=db[:, axes], query_xy=q[:, axes], top1_from=q[:, axes],
                        top1_to=to[:, axes], top1_true=true, top1_distance=distance,
                        connect=True, top1_status=status)  # fmt: skip

    pooled = Histogram(edges=edges.tolist(), true=np.histogram(distance[true], edges)[0].tolist(),
                       false=np.histogram(distance[~true], edges)[0].tolist())  # fmt: skip
    plots = Plots(pooled=pooled, pairs={0: plot([0, 1]), len(pairs) - 1: plot([1, 0])})
    return made.report(pairs, _pr(shift), plots=plots)


def _straight_reports() -> dict[str, Report]:
    return {model: _straight_report(0.1 * i) for i, model in enumerate(MODELS)}


@pytest.fixture(scope="module")
def straight_html(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_html(_straight_reports(), tmp_path_factory.mktemp("straight") / "report.html")


@pytest.fixture(scope="module")
def figures() -> Iterator[list[Any]]:
    """Every figure of a straight-route page, kept open to be measured."""
    import matplotlib.pyplot as plt

    from cvtstream.evaluation import html

    kept: list[Any] = []

    def keep(fig: Any, *_: Any) -> str:
        kept.append(fig)
        return ""

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(html, "_png", keep)
        html.render_html(_straight_reports())
    yield kept
    for fig in kept:
        plt.close(fig)


def _titled(figures: list[Any], start: str) -> list[Any]:
    return [f.axes[0] for f in figures if f.axes[0].get_title().startswith(start)]


def _alts(text: str) -> list[str]:
    alts: list[str] = []

    class Images(HTMLParser):
        def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
            if tag == "img":
                alts.append(dict(attrs).get("alt") or "")

    Images().feed(text)
    return alts


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt install chromium)")
def test_no_plot_of_a_straight_route_is_a_sliver_in_headless_chromium(
    straight_html: Path, tmp_path: Path
) -> None:
    with _page(straight_html) as page:
        images = page.eval_on_selector_all(
            "img",
            "els => els.map(e => [e.alt, e.naturalWidth, e.naturalHeight,"
            " e.getBoundingClientRect().width, e.getBoundingClientRect().height])",
        )
        shot = Path(os.environ.get("CVTSTREAM_SCREENSHOT_STRAIGHT", tmp_path / "straight.png"))
        page.screenshot(path=str(shot), full_page=True)
    assert len(images) == 3 + 3 + 1 + 2 * (1 + 1 + 2 * 2)  # recall and PR pooled and of each
    # model's pairs, yaw; per model a matrix, a pooled histogram, and a map and a histogram for
    # each of two pairs
    for alt, width, height, shown_w, shown_h in images:
        assert width > 100 and 1 / 4 <= width / height <= 4, (alt, width, height)
        assert shown_w > 100 and 1 / 4 <= shown_w / shown_h <= 4, (alt, shown_w, shown_h)
    maps = [(w, h) for alt, w, h, _, _ in images if "trajectory map" in alt]
    # The maps take the route's shape: the east one wide, the north one tall, neither thin.
    assert len(maps) == 4 and all(w > 1.5 * h for w, h in maps[0::2])
    assert all(h > 1.5 * w for w, h in maps[1::2])
    assert shot.stat().st_size > 20_000


def test_every_image_says_what_it_shows_and_for_which_model(straight_html: Path) -> None:
    alts = _alts(straight_html.read_text())
    assert len(alts) == 19 and all(alts)
    assert all(any(m in alt for m in MODELS) for alt in alts), alts
    assert not [alt for alt in alts if alt.strip().lower() in {"plot", "image", "figure"}]
    assert len(set(alts)) == len(alts)  # each tells its plot apart from the others
    for model in MODELS:
        mine = [alt for alt in alts if alt.startswith(f"{model}: ")]
        (heat,) = [alt for alt in mine if "heat map of AR@1" in alt]
        assert heat.endswith("over 10 queries x 1 database (rows: query, columns: database)")
        pairs = [alt for alt in mine if "trajectory map" in alt or "→" in alt]
        assert {a.split(":")[1].split(",")[0].split(" of ")[-1].strip() for a in pairs} == {
            "lap1 → base",  # query → database
            "lap10 → base",
        }
    assert "Recall@N" in alts[0] and "Precision against recall" in alts[1]


def test_legends_lie_outside_the_axes(figures: list[Any]) -> None:
    checked = 0
    for fig in figures:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            legend = ax.get_legend()
            if legend is not None:
                box, axes_box = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
                assert not box.overlaps(axes_box), ax.get_title()
                checked += 1
    assert checked == 7 + 2 * (1 + 2 * 2)  # 3 recall, 3 PR, yaw; histograms and maps of each
    # model


def test_each_model_keeps_one_line_style_in_every_plot(figures: list[Any]) -> None:
    lines: dict[str, set[str]] = {m: set() for m in MODELS}
    markers: dict[str, set[str]] = {m: set() for m in MODELS}
    for title in ("ecall@N", "recision and recall", "Yaw study"):
        axes = [f.axes[0] for f in figures if title in f.axes[0].get_title()]
        assert len(axes) == (1 if title == "Yaw study" else 3)  # pooled, and each model's pairs
        for line in [line for ax in axes for line in ax.get_lines()]:
            model = line.get_label().split(":")[0]
            if model in lines:
                lines[model].add(line.get_linestyle())
                if title != "recision and recall":  # PR curves: a marker at F1max only
                    markers[model].add(line.get_marker())
    assert all(len(s) == 1 for s in [*lines.values(), *markers.values()]), (lines, markers)
    assert lines["alpha"] != lines["beta-net"] and markers["alpha"] != markers["beta-net"]


def test_the_f1max_of_each_curve_is_in_the_legend_not_crowded_at_its_point(
    figures: list[Any],
) -> None:
    (pooled,) = _titled(figures, "Precision and recall: all pairs pooled")
    assert [t.get_text().split(",")[0] for t in pooled.get_legend().get_texts()] == [
        f"{m}: all pairs" for m in MODELS
    ]
    for model in MODELS:  # a plot of each model's pairs: a legend of 11 lines, not of 22
        (ax,) = _titled(figures, f"{model}: precision and recall of each pair")
        assert not ax.texts  # no label at the points, where the curves end together
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert len(labels) == 1 + len(LAPS) and all("F1max 0." in t for t in labels)
        assert all(t.startswith(f"{model}: ") for t in labels)
        assert ax.get_legend().get_texts()[0].get_fontsize() >= 9  # readable type


def test_false_matches_along_a_straight_route_are_drawn_off_it(figures: list[Any]) -> None:
    import matplotlib.colors

    red = matplotlib.colors.to_rgba("tab:red")
    (ax, *_) = _titled(figures, "alpha: lap1 → base")
    assert ax.get_aspect() == 1.0  # equal aspect still: metres are metres both ways
    ys = [y for line in ax.get_lines() if matplotlib.colors.to_rgba(line.get_color()) == red
          for y in line.get_ydata()]  # fmt: skip
    for c in ax.collections:
        if any(tuple(e) == red for e in c.get_edgecolor()):
            ys += [y for path in c.get_paths() for y in path.vertices[:, 1]]
    assert ys and max(abs(y) for y in ys) > 10  # the route runs along y = 0 to 0.5 m


def test_the_ar1_heat_map_has_a_row_per_query_and_a_column_per_database(
    figures: list[Any],
) -> None:
    for model in MODELS:
        (ax,) = _titled(figures, f"{model}: AR@1 (%)")
        assert ax.get_ylabel() == "query (rows)" and ax.get_xlabel() == "database (columns)"
        assert [t.get_text() for t in ax.get_yticklabels()] == LAPS
        assert [t.get_text() for t in ax.get_xticklabels()] == ["base"]
        assert ax.get_images()[0].get_array().shape == (len(LAPS), 1)


def test_tables_name_the_query_before_the_database(straight_html: Path) -> None:
    text = straight_html.read_text()
    assert "<th>model</th><th>query</th><th>database</th><th>mode</th>" in text
    assert "<td>alpha</td><td>lap1</td><td>base</td><td>cross</td>" in text


def test_the_report_opens_with_its_provenance(report_html: Path) -> None:
    text = report_html.read_text()
    head = text[: text.index("<h2>Summary</h2>")]
    assert "<section id='provenance'><h2>Provenance</h2>" in head
    assert "<td>scancontext</td><td>scancontext</td><td>none (handcrafted)</td><td>–</td>" in head
    assert "Made by cvtstream " in head and "class='warning'" not in head


@pytest.fixture(scope="module")
def random_html(tmp_path_factory: pytest.TempPathFactory, random_run: tuple[Path, Path]) -> Path:
    out = tmp_path_factory.mktemp("random-html")
    write_report(build_report(*random_run), out, "cvtnet-random")
    return out / "report.html"


def test_a_random_model_s_page_says_so_before_any_number(random_html: Path) -> None:
    from cvtstream.models.embedder import RANDOM_SEED

    text = random_html.read_text()
    head = text[: text.index("<h2>Summary</h2>")]
    assert (f"<p class='warning'><b>Warning: cvtnet-random is a RANDOMLY INITIALISED (untrained) "
            f"model (random, seed {RANDOM_SEED})") in head  # fmt: skip
    row = f"<td>cvtnet-random</td><td>cvtnet</td><td>random, seed {RANDOM_SEED} (untrained)</td>"
    assert row in head


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt install chromium)")
def test_a_random_model_s_warning_is_shown_first_in_headless_chromium(random_html: Path) -> None:
    with _page(random_html) as page:
        warning = page.locator(".warning")
        shown = warning.is_visible()
        said = warning.inner_text()
        top = warning.bounding_box()
        first_table = page.locator("h2:has-text('Summary') + table").bounding_box()
    assert shown and "RANDOMLY INITIALISED (untrained)" in said and "seed" in said
    assert top is not None and first_table is not None
    assert top["y"] + top["height"] <= first_table["y"]  # above every number
    assert top["y"] < 900  # on the first screen, not scrolled to


def test_maps_of_verified_matches_tell_verified_from_rejected(figures: list[Any]) -> None:
    (plain, *_) = _titled(figures, "alpha: lap1 → base")  # not verified: no word of it
    assert [t.get_text() for t in plain.get_legend().get_texts()][2:] == [
        "top-1 true (128)",
        "top-1 false (22)",
    ]
    (ax, *_) = _titled(figures, "beta-net: lap1 → base")
    labels = [t.get_text() for t in ax.get_legend().get_texts()][2:]
    # 128 true top-1s, every fifth rejected (25 of them); all 22 false ones rejected
    assert labels == [
        "top-1 true, verified (103)",
        "top-1 true, rejected (25)",
        "top-1 false, rejected (22)",
    ]
    dotted = [c for c in ax.collections if c.get_label().endswith(("rejected (25)", "(22)"))]
    solid = [c for c in ax.collections if c.get_label().endswith("verified (103)")]
    assert len(dotted) == 2 and all(c.get_linestyle()[0][1] for c in dotted)  # dashes
    assert len(solid) == 1 and solid[0].get_linestyle()[0][1] is None


def test_the_page_links_the_outputs_that_exist_by_relative_paths(tmp_path: Path) -> None:
    from dataclasses import replace

    from cvtstream.evaluation import html

    matches = tmp_path / "run"
    matches.mkdir()
    (matches / "view.mcap").write_bytes(b"")  # where `cvtstream foxglove --out` writes it
    reports = {m: replace(r, matches=str(matches)) for m, r in _straight_reports().items()}
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text("# report")  # report.json is not there: not linked
    (out / "alpha").mkdir()
    (out / "alpha" / "report.json").write_text("{}")
    page = write_html(reports, out / "report.html").read_text()
    links = html._links(reports, out / "report.html")
    assert links == {
        "report.md": "report.md",
        "alpha/report.json": "alpha/report.json",
        "alpha: Foxglove view view.mcap": "../run/view.mcap",
        "beta-net: Foxglove view view.mcap": "../run/view.mcap",
    }
    hrefs = re.findall(r"href='([^'#][^']*)'", page)
    assert hrefs == list(links.values())
    assert all((out / h).resolve().is_file() for h in hrefs)


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt install chromium)")
@pytest.mark.parametrize(("width", "tallest"), [(1280, 6_000), (800, 9_000)])
def test_the_page_fits_its_width_leads_to_every_section_and_folds_in_headless_chromium(
    straight_html: Path, tmp_path: Path, width: int, tallest: int
) -> None:
    """Before the grid, contents and folding, this page was 7,326 px tall at 1280 px and
    1,009 px wide at 800 px."""
    with _page(straight_html, width=width) as page:
        contents = page.eval_on_selector_all(
            "nav#contents a",
            "els => els.map(a => a.getAttribute('href'))"
            ".map(h => [h, !!document.querySelector(h + ':is(section, details)')])",
        )
        rights = page.eval_on_selector_all(
            "img", "els => els.map(e => e.getBoundingClientRect().right)"
        )
        wide = page.evaluate("document.documentElement.scrollWidth")
        tall = page.evaluate("document.documentElement.scrollHeight")
        opened = page.eval_on_selector_all("details[open]", "els => els.map(e => e.id)")
        (key, *_) = opened
        pictures = page.locator(f"#{key} img")
        before = pictures.first.is_visible()
        page.locator(f"#{key} > summary").click()
        folded = pictures.first.is_visible()
        shorter = page.evaluate("document.documentElement.scrollHeight")
        page.locator(f"#{key} > summary").click()
        again = pictures.first.is_visible()
        page.locator("nav#contents a[href='#matrix']").click()
        top = page.locator("#matrix").bounding_box()
        shot = tmp_path / f"report-{width}.png"
        page.screenshot(path=str(shot), full_page=True)
    sections = [
        "#provenance",
        "#summary",
        "#sessions",
        "#curves",
        "#yaw",
        "#matrix",
        "#distances",
        "#maps",
    ]
    assert [h for h, _ in contents][: len(sections)] == sections
    assert len(contents) == len(sections) + 2 * 2 and all(found for _, found in contents)
    assert opened == ["pair-0-9", "pair-1-9"]  # each model's worst pair (lap10) open, the rest
    # folded
    assert before and not folded and again and shorter < tall
    assert top is not None and abs(top["y"]) < 100  # the contents lead to the section
    assert len(rights) == 19 and max(rights) <= width  # no plot wider than the viewport
    assert wide <= width  # nor any table: they scroll within themselves
    assert tall < tallest
    assert shot.stat().st_size > 20_000


def test_a_report_of_verified_matches_maps_what_registration_said(
    tmp_path: Path, context_index: Path
) -> None:
    """build_report hands each plotted top-1's verify_status to the map, read from the matches
    as `match --verify` writes them (here: a true top-1 verified, a false one rejected)."""
    import pyarrow as pa

    from cvtstream.retrieval import Matches

    index = copy_index(context_index, tmp_path / "idx")
    found = search(index, queries=["01-reverse"], db=["00-base"], top_k=5)
    for name, m in found.items():
        t = m.table
        top = np.asarray(t.column("rank")) == 0
        true = np.asarray(t.column("is_true").to_pylist(), dtype=bool)
        said = np.where(top, np.where(true, "verified", "rejected"), None)
        at = t.schema.get_field_index("verify_status")
        found[name] = Matches(t.set_column(at, "verify_status", pa.array(said, pa.string())),
                              m.metadata)  # fmt: skip
    write_matches(tmp_path / "m", found, {})
    report = build_report(index, tmp_path / "m")
    (plot,) = report.plots.pairs.values()
    assert plot.top1_status is not None
    assert list(plot.top1_status) == ["verified" if t else "rejected" for t in plot.top1_true]
    alt = next(a for a in _alts(write_html({"ctx": report}, tmp_path / "r.html").read_text())
               if "trajectory map" in a)  # fmt: skip
    verified = int(plot.top1_true.sum())
    assert alt.endswith(f"; {verified} verified by registration (solid) and "
                        f"{len(plot.top1_true) - verified} rejected (dotted)")  # fmt: skip
