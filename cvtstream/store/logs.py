"""Where an index's logs are: the ``log`` column as stored, and the one rule that finds it.

An index stores each log's path relative to the index folder (``../fleet/day1/a.mcap``), so a
fleet moved or copied with its index still opens; where no relative path exists (another
drive) it stores the absolute path. ``logs.json`` records where the index folder was when it
was first written, so an index copied alone (its logs left where they were) opens too.

:func:`resolve_log` turns a stored path into the file to open:

* without ``logs``: an absolute path as it is; a relative one joined to the index folder,
  then (if not there) to the folder the index was written in;
* with ``logs`` (``--logs ROOT``: the folder that now holds the logs), and only then: the
  log's absolute path when it was indexed (the stored path joined to where the index was first
  written, else to where it is), cut from the left one folder at a time and put under ROOT,
  longest first; the first that exists wins. ``../fleet/day1/a.mcap`` (from ``/data/idx``) is
  looked for at ``ROOT/data/fleet/day1/a.mcap``, ``ROOT/fleet/day1/a.mcap``,
  ``ROOT/day1/a.mcap``, then ``ROOT/a.mcap``: ROOT is the moved fleet folder (whatever its
  name now), or a folder above it that holds it under its old name.

Indexes written before relative paths (absolute ``log`` values) resolve by the same rule.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from cvtstream.atomic import write_text_atomic
from cvtstream.errors import LogNotFoundError
from cvtstream.sources.rosbag_log import is_rosbag2_folder

__all__ = ["LOGS_FILE", "record_location", "resolve_log", "resolve_logs", "stored_log_path"]

#: The file in an index folder that records where the folder was first written.
LOGS_FILE = "logs.json"


def stored_log_path(log: str | Path, index_dir: str | Path) -> str:
    """How the index at ``index_dir`` stores ``log``: relative to the index folder (both real
    paths) where one exists, else absolute."""
    real = os.path.realpath(log)
    try:
        return os.path.relpath(real, os.path.realpath(index_dir))
    except ValueError:  # another drive (Windows): no relative path
        return real


def record_location(index_dir: str | Path) -> None:
    """Record where the index folder is, once (the caller holds its lock): the fallback for
    relative log paths when the index alone is copied elsewhere."""
    path = Path(index_dir) / LOGS_FILE
    if not path.exists():
        text = json.dumps({"written_in": os.path.realpath(index_dir)}, indent=1)
        write_text_atomic(path, text)


def _written_in(index_dir: str | Path) -> str | None:
    try:
        value = json.loads((Path(index_dir) / LOGS_FILE).read_text()).get("written_in")
    except (OSError, ValueError, AttributeError):
        return None  # an index from before logs.json, or one imported: no fallback
    return value if isinstance(value, str) else None


def _candidates(stored: str, index_dir: str | Path, logs: str | Path | None) -> list[Path]:
    here = os.path.realpath(index_dir)
    then = _written_in(index_dir)
    if logs is None:
        if os.path.isabs(stored):
            return [Path(stored)]
        tried = [os.path.normpath(os.path.join(here, stored))]
        if then is not None and then != here:
            tried.append(os.path.normpath(os.path.join(then, stored)))
        return [Path(p) for p in tried]
    known = Path(os.path.normpath(os.path.join(then or here, stored)))  # abs stays abs
    parts = known.parts[1:] if known.anchor else known.parts
    return [Path(logs).joinpath(*parts[k:]) for k in range(len(parts))]


def _not_found(stored: str, tried: list[Path], logs: object, others: int = 0) -> LogNotFoundError:
    where = ", ".join(map(str, tried)) if len(tried) <= 2 else f"{tried[0]} down to {tried[-1]}"
    nor = f", nor any of the other {others} logs the index names" if others else ""
    hint = ("is --logs the folder that holds them now?" if logs is not None
            else "if the logs moved, pass --logs with the folder that holds them now")  # fmt: skip
    return LogNotFoundError(stored, f"log not found{nor} (looked at {where}); {hint}", tried)


def resolve_log(stored: str, index_dir: str | Path, logs: str | Path | None = None) -> Path:
    """The log a ``log`` value of the index at ``index_dir`` names (a file, or a rosbag2 bag's
    folder; the rule is the module's);
    :class:`LogNotFoundError` naming the stored path and where it was looked for when none
    exists."""
    tried = _candidates(stored, index_dir, logs)
    for path in tried:
        if path.is_file() or is_rosbag2_folder(path):
            return path
    raise _not_found(stored, tried, logs)


def resolve_logs(
    stored: Iterable[str], index_dir: str | Path, logs: str | Path | None = None
) -> dict[str, Path]:
    """Each stored log's file. One not found maps to where it was looked for first (its scans
    then read back as a log not found, the others go on); none found at all means the fleet
    moved, and that is raised, once."""
    out: dict[str, Path] = {}
    missing: list[LogNotFoundError] = []
    for log in dict.fromkeys(stored):
        try:
            out[log] = resolve_log(log, index_dir, logs)
        except LogNotFoundError as exc:
            missing.append(exc)
            out[log] = exc.tried[0]
    if missing and len(missing) == len(out):
        first = missing[0]
        raise _not_found(first.path, first.tried, logs, len(missing) - 1)
    return out
