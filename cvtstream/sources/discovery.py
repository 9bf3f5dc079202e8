"""Which logs a list of paths, folders and globs names, and which session each belongs to.

Logs are MCAP files (``.mcap``), ROS 1 bags (``.bag``) and rosbag2 SQLite bags: a folder with
``metadata.yaml`` and its ``.db3`` files is one log, named by the folder (as a split MCAP bag
is one session named by its folder). A ``.db3`` file named on its own stands for its bag when
its folder is one (a part alone lacks the others' messages), else for itself.
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cvtstream.errors import SourceError
from cvtstream.sources.rosbag_log import BAG_SUFFIX, DB3_SUFFIX, is_rosbag2_folder

_GLOB_CHARS = re.compile(r"[*?\[]")
_SPLIT_SUFFIX = re.compile(r"^(?P<stem>.+)_(?P<index>\d+)$")


@dataclass(frozen=True)
class LogFile:
    path: Path
    session: str


def topic_session(session: str, topic: str) -> str:
    """The session of one topic of a log with several point cloud topics (one per LiDAR):
    ``drive@ouster.front.points`` for ``/ouster/front/points`` of ``drive``."""
    return f"{session}@{topic.strip('/').replace('/', '.')}"


def session_name(path: Path) -> str:
    """The file stem, or the folder name for a split bag or a rosbag2 SQLite bag.

    rosbag2 writes a split bag as ``NAME/NAME_0.mcap, NAME/NAME_1.mcap, ...`` beside a
    ``metadata.yaml``: its parts are one session. A ``.db3`` bag is its folder, read whole.
    """
    if is_rosbag2_folder(path):
        return path.name
    folder = path.parent
    if (folder / "metadata.yaml").is_file():
        return folder.name
    match = _SPLIT_SUFFIX.match(path.stem)
    if match and match.group("stem") == folder.name:
        return folder.name
    return path.stem


def _split_index(path: Path) -> tuple[str, int]:
    match = _SPLIT_SUFFIX.match(path.stem)
    if match:
        return (str(path.parent / match.group("stem")), int(match.group("index")))
    return (str(path.with_suffix("")), -1)


def is_glob(text: str) -> bool:
    """Whether a source argument is a pattern (``*``, ``?`` or ``[``) rather than a path."""
    return bool(_GLOB_CHARS.search(text))


_LOG_SUFFIXES = (".mcap", BAG_SUFFIX, DB3_SUFFIX)  # .db3 outside a bag folder: read alone


def _as_log(path: Path) -> Path:
    """A ``.db3`` part stands for its rosbag2 bag (the folder); any other file for itself."""
    if path.suffix == DB3_SUFFIX and is_rosbag2_folder(path.parent):
        return path.parent
    return path


def _walk(folder: Path) -> tuple[list[Path], list[SourceError]]:
    """Logs under ``folder`` (``.mcap``, ``.bag`` and lone ``.db3`` files, rosbag2 bag
    folders), and one error per folder that cannot be listed (``Path.rglob`` passes over those
    in silence, which would lose their logs unreported)."""
    unreadable: list[SourceError] = []

    def report(exc: OSError) -> None:
        unreadable.append(SourceError(exc.filename, f"cannot list folder: {exc.strerror}"))

    if is_rosbag2_folder(folder):
        return [folder], unreadable
    files: list[Path] = []
    for root, dirs, names in os.walk(folder, onerror=report):
        bags = [d for d in dirs if is_rosbag2_folder(Path(root) / d)]
        files.extend(Path(root) / d for d in bags)
        dirs[:] = sorted(d for d in dirs if d not in bags)  # a bag's own files are not logs
        files.extend(
            Path(root) / name
            for name in names
            if name.endswith(_LOG_SUFFIXES) and (Path(root) / name).is_file()
        )
    return files, unreadable


def expand_paths(paths: Iterable[str | Path]) -> tuple[list[LogFile], list[SourceError]]:
    """Logs named by files, folders (searched recursively for ``.mcap`` and ``.bag`` files and
    rosbag2 ``.db3`` bags) and globs.

    Returns the logs in a stable order and one error per path that names nothing, so a caller
    can report it and go on with the rest.
    """
    found: list[Path] = []
    problems: list[SourceError] = []
    for raw in [paths] if isinstance(paths, str | Path) else paths:
        text = str(raw)
        if is_glob(text) and not Path(text).exists():
            files = [
                _as_log(Path(m))
                for m in glob.glob(text, recursive=True)
                if Path(m).is_file() or is_rosbag2_folder(Path(m))
            ]
            if not files:
                problems.append(SourceError(text, "pattern matches no file"))
        elif Path(text).is_dir():
            files, unreadable = _walk(Path(text))
            problems.extend(unreadable)
            if not files and not unreadable:
                problems.append(
                    SourceError(text, "folder holds no .mcap, .bag or rosbag2 .db3 log")
                )
        elif Path(text).exists():
            files = [_as_log(Path(text))]
        else:
            problems.append(SourceError(text, "no such file or folder"))
            files = []
        # Arguments keep the caller's order; what one argument expands to is sorted, with
        # split-bag parts in index order (drive_2 before drive_10).
        found.extend(sorted(files, key=_split_index))
    unique = list(dict.fromkeys(found))
    return [LogFile(p, session_name(p)) for p in unique], problems
