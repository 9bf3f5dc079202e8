"""Pose sources parsed once from the user's string, and written back exactly as given."""

from __future__ import annotations

from pathlib import Path

import pytest

from cvtstream.errors import ConfigError
from cvtstream.sources.pose_source import (
    Auto,
    FromFile,
    NavSatFix,
    NoPoses,
    PoseSource,
    Tf,
    Topic,
    parse_pose_source,
)
from cvtstream.sources.scans import read_scans


@pytest.mark.parametrize(
    ("text", "source"),
    [
        ("auto", Auto()),
        ("tf", Tf()),
        ("none", NoPoses()),
        ("topic:/odom", Topic("/odom")),
        ("topic:odom", Topic("odom")),
        ("navsatfix:/gps/fix", NavSatFix("/gps/fix")),
        ("file:gt.txt", FromFile("gt.txt", prefixed=True)),
        ("file:", FromFile("", prefixed=True)),  # refused by the pose file reader, naming it
    ],
)
def test_each_spelling_parses_and_writes_back(text: str, source: PoseSource) -> None:
    assert parse_pose_source(text) == source
    assert str(source) == text
    assert parse_pose_source(source) is source  # already typed: kept


def test_an_existing_file_is_a_pose_file_whatever_its_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gt = tmp_path / "poses.txt"
    gt.write_text("0 0 0 0 0 0 0 1\n")
    assert parse_pose_source(str(gt)) == FromFile(str(gt))
    assert str(parse_pose_source(str(gt))) == str(gt)
    assert parse_pose_source(gt) == FromFile(str(gt))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tf").write_text("")
    assert parse_pose_source("tf") == FromFile("tf")  # a file named like a keyword is the file


@pytest.mark.parametrize("bad", ["", "topic:", "navsatfix:", "gps:/fix", "TF", "Auto", " tf"])
def test_unknown_sources_are_refused_with_the_choices(bad: str) -> None:
    with pytest.raises(ConfigError, match="expected 'auto', 'tf', 'topic:/name'"):
        parse_pose_source(bad)


def test_the_reader_refuses_a_bad_source_before_reading(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="pose source 'odom'"):
        read_scans(tmp_path / "missing.mcap", poses="odom")
