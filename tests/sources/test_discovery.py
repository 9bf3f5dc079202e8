"""Paths, folders and globs to logs, and session names (split bags are one session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cvtstream.sources.discovery import expand_paths, session_name
from tests.conftest import unprivileged


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_file_folder_and_glob(tmp_path: Path) -> None:
    a = _touch(tmp_path / "a.mcap")
    b = _touch(tmp_path / "sub" / "b.mcap")
    _touch(tmp_path / "sub" / "notes.txt")
    logs, problems = expand_paths([tmp_path])
    assert [log.path for log in logs] == [a, b]
    assert problems == []
    logs, _ = expand_paths([str(tmp_path / "**" / "*.mcap")])
    assert {log.path for log in logs} == {a, b}
    logs, _ = expand_paths([a, a])
    assert [log.path for log in logs] == [a]


def test_missing_paths_are_reported_not_raised(tmp_path: Path) -> None:
    a = _touch(tmp_path / "a.mcap")
    logs, problems = expand_paths([a, tmp_path / "nope.mcap", str(tmp_path / "x*.mcap")])
    assert [log.path for log in logs] == [a]
    assert len(problems) == 2
    assert "nope.mcap" in str(problems[0]) and "no such file" in str(problems[0])
    assert "matches no file" in str(problems[1])
    empty = tmp_path / "empty"
    empty.mkdir()
    _, problems = expand_paths([empty])
    assert "no .mcap" in str(problems[0])


def test_split_bag_is_one_session_in_part_order(tmp_path: Path) -> None:
    bag = tmp_path / "drive"
    parts = [_touch(bag / f"drive_{i}.mcap") for i in (10, 2, 0, 1)]
    logs, _ = expand_paths([bag])
    assert [log.path.name for log in logs] == [
        "drive_0.mcap",
        "drive_1.mcap",
        "drive_2.mcap",
        "drive_10.mcap",
    ]
    assert {log.session for log in logs} == {"drive"}
    assert session_name(parts[0]) == "drive"


def test_rosbag2_folder_with_metadata_is_one_session(tmp_path: Path) -> None:
    bag = tmp_path / "rosbag2_2024_05_01"
    _touch(bag / "metadata.yaml")
    part = _touch(bag / "rosbag2_2024_05_01_0.mcap")
    assert session_name(part) == "rosbag2_2024_05_01"


def test_plain_file_session_is_its_stem(tmp_path: Path) -> None:
    assert session_name(tmp_path / "logs" / "run_7.mcap") == "run_7"
    assert session_name(tmp_path / "kitti00_sessionA.mcap") == "kitti00_sessionA"


def test_arguments_keep_their_order(tmp_path: Path) -> None:
    b = _touch(tmp_path / "b.mcap")
    a = _touch(tmp_path / "a.mcap")
    logs, _ = expand_paths([b, a])
    assert [log.path for log in logs] == [b, a]


@pytest.mark.parametrize("locked", ["fleet/locked", "fleet"])
def test_a_folder_that_cannot_be_listed_is_reported_not_passed_over(
    world_tmp: Path, locked: str
) -> None:
    """Not silently skipped (as ``rglob`` does), and a locked top folder is not "empty"."""
    root, folder = world_tmp / "fleet", world_tmp / locked
    _touch(root / "a.mcap")
    _touch(root / "locked" / "b.mcap")
    folder.chmod(0o000)
    try:
        logs, problems = unprivileged(lambda: expand_paths([root]))
    finally:
        folder.chmod(0o755)
    assert [log.path.name for log in logs] == ([] if folder == root else ["a.mcap"])
    assert [str(p) for p in problems] == [f"{folder}: cannot list folder: Permission denied"]


def test_a_folder_of_mixed_formats(tmp_path: Path) -> None:
    """MCAP files, ROS 1 bags and rosbag2 SQLite folders (one log each, split or not) are found
    together; a rosbag2 folder of MCAP parts stays one log per part."""
    a = _touch(tmp_path / "a.mcap")
    b = _touch(tmp_path / "sub" / "b.bag")
    drive = tmp_path / "sub" / "drive"
    for name in ("metadata.yaml", "drive_0.db3", "drive_1.db3", "drive_10.db3"):
        _touch(drive / name)
    lone = _touch(tmp_path / "other" / "lone.db3")  # no metadata.yaml: a storage file alone
    mcap_bag = tmp_path / "mcapbag"
    parts = [_touch(mcap_bag / "mcapbag_0.mcap"), _touch(mcap_bag / "mcapbag_1.mcap")]
    _touch(mcap_bag / "metadata.yaml")
    _touch(tmp_path / "sub" / "notes.txt")
    logs, problems = expand_paths([tmp_path])
    assert problems == []
    assert {(log.path, log.session) for log in logs} == {
        (a, "a"),
        (b, "b"),
        (drive, "drive"),
        (lone, "lone"),
        (parts[0], "mcapbag"),
        (parts[1], "mcapbag"),
    }
    # The bag folder itself, one of its parts, or a glob over them: the same single log.
    for named in ([drive], [drive / "drive_1.db3"], [str(drive / "*.db3")]):
        found, problems = expand_paths(named)
        assert [(log.path, log.session) for log in found] == [(drive, "drive")], named
        assert problems == []
    found, _ = expand_paths([str(tmp_path / "**" / "*.bag"), b])
    assert [log.path for log in found] == [b]
    empty = tmp_path / "empty"
    empty.mkdir()
    _, problems = expand_paths([empty])
    assert "holds no .mcap, .bag or rosbag2 .db3 log" in str(problems[0])
