"""The descriptor registry: a descriptor added with one module and one line is indexed, matched,
reported and searched like the built-in ones; a descriptor's own options are checked, recorded
and honoured."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cvtstream.api import Index
from cvtstream.descriptors import DESCRIPTORS
from cvtstream.errors import ConfigError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import MatchStage, ReportStage, index_logs, match_index, report_models
from cvtstream.retrieval import FleetIndex, load_sessions
from cvtstream.sources.scans import read_scans
from cvtstream.store.parquet import part_metadata
from tests.descriptors.ranges import RangeHistogram


def test_a_descriptor_of_one_module_and_one_line_is_indexed_matched_and_reported(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, small_fleet: Path
) -> None:
    monkeypatch.setitem(DESCRIPTORS, RangeHistogram.name, RangeHistogram())  # the one line
    index, matches, report = tmp_path / "idx", tmp_path / "m", tmp_path / "r"
    spec = IndexSpec(descriptor="ranges", options={"bins": 24})
    assert spec.options == {"bins": 24, "max_range": 80.0}  # completed with its defaults
    assert index_logs([small_fleet], index, spec).exit_code == 0
    (base, _, _) = load_sessions(index)
    assert base.descriptors.shape == (30, 24)
    np.testing.assert_allclose(base.descriptors.sum(axis=1), 1.0, rtol=1e-5)  # histograms
    part = next((index / "descriptors").rglob("part-*.parquet"))
    assert part_metadata(part)["projection"] == {"bins": 24, "max_range": 80.0}

    done = match_index(index, MatchStage(out=matches, queries=["*"], db=["*"], top_k=3))
    assert done.searched == 3 and done.rows == 3 * 2 * 30 * 3
    assert FleetIndex.open(index).retrieval is None  # squared L2: no re-ranker, no keys
    report_models({"ranges": (index, matches)}, ReportStage(out=report))
    written = json.loads((report / "report.json").read_text())
    assert len(written["pairs"]) == 6 and "ranges" in (report / "report.md").read_text()

    # Queries given as scans are embedded by the index's own descriptor and options.
    again = IndexSpec.of_index(index)
    assert (again.descriptor, again.options) == ("ranges", {"bins": 24, "max_range": 80.0})
    scan = next(iter(read_scans([small_fleet / "01-reverse.mcap"])))
    hits = Index.open(index).search(scan, top_k=2, exclude=["01-reverse"])
    assert hits.num_rows == 2 and set(hits.column("session").to_pylist()) <= {"00-base", "02-lane"}


def test_descriptors_and_their_options_are_checked_when_the_settings_are_made() -> None:
    with pytest.raises(ConfigError, match=r"descriptor: no descriptor 'ours' \(known: cvtnet, "):
        IndexSpec(descriptor="ours")
    with pytest.raises(ConfigError, match="options: descriptor cvtnet takes none"):
        IndexSpec(weights="random", options={"rings": 10})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="options: rings: Input should be greater than or equal"):
        IndexSpec(descriptor="scancontext", options={"rings": 0})
    with pytest.raises(ConfigError, match="options: ring: Unexpected keyword argument"):
        IndexSpec(descriptor="scancontext", options={"ring": 10})
    made = IndexSpec(descriptor="scancontext")
    assert made.options == {"rings": 20, "sectors": 60, "max_range": 80.0, "z_offset": 2.0}
    assert IndexSpec(**made.model_dump(mode="json")) == made  # as workers rebuild it


def test_scan_context_s_own_image_size_is_recorded_and_searched_with(
    tmp_path: Path, small_fleet: Path
) -> None:
    index = tmp_path / "idx"
    spec = IndexSpec(descriptor="scancontext", options={"rings": 10, "sectors": 30})
    logs = [small_fleet / "00-base.mcap", small_fleet / "01-reverse.mcap"]
    assert index_logs(logs, index, spec).exit_code == 0
    fleet = FleetIndex.open(index)
    assert (fleet.dim, fleet.key_dim) == (300, 10)  # the image, and its ring key
    assert fleet.retrieval is not None and fleet.retrieval["sectors"] == 30
    assert IndexSpec.of_index(index).options == spec.options
    done = match_index(index, MatchStage(out=tmp_path / "m", queries=["01-reverse"],
                                         db=["00-base"], top_k=2))  # fmt: skip
    assert done.rows == 30 * 2


def test_the_command_line_names_every_registered_descriptor() -> None:
    """The CLI lists descriptor names without loading the registry (numpy, pyarrow): the names
    it lists must be the registry's."""
    from typing import get_args

    from cvtstream.choices import DescriptorName

    assert set(get_args(DescriptorName)) == set(DESCRIPTORS)
