"""An index folder: what it holds (its identity), who is writing it (a lock), what is done.

Layout::

    OUT/index.json                              identity: schema, descriptor model, projection
    OUT/logs.json                               where OUT was first written (store/logs.py)
    OUT/descriptors/NAME/part-UNIT.parquet      NAME: the session (also a column)
    OUT/manifest/UNIT.json                      one per finished unit of work
    OUT/search/                                 the search index built from the table
    OUT/.lock                                   held while a run writes

Exactly-once without a database: a unit's rows go into one part file named by the unit, so
redoing a unit replaces its part instead of adding to the table; the manifest entry is written
after the part, so a unit without one is simply done again. Every file is written beside its
name and renamed (after fsync), so a run killed at any moment leaves whole files only.

Session folders are named plainly, not hive-style (``session=NAME``, as earlier indexes
did): with a hive folder and the ``session`` column in the files, pandas and pyarrow refused
the folder (a string column against a dictionary partition key). Older indexes are renamed to
the plain layout by the first run that writes them, and read either way until then.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from filelock import lock_descriptor, unlock_descriptor

from cvtstream.atomic import fsync_dir, write_text_atomic
from cvtstream.errors import ConfigError, SourceError

__all__ = ["IndexDir", "IndexLockedError", "check_session", "plain_partitions"]

#: How session folders were named before the plain layout.
HIVE_PREFIX = "session="


def plain_partitions(table: Path, prefix: str) -> None:
    """Rename ``table/<prefix>NAME`` folders to ``table/NAME`` (the caller holds the lock).
    Each rename is atomic; a folder whose plain name exists already has its files moved."""
    if not table.is_dir():
        return
    moved = False
    for old in sorted(table.glob(f"{prefix}*")):
        new = table / old.name.removeprefix(prefix)
        if not old.is_dir():
            continue
        if not new.exists():
            old.rename(new)
        else:
            for item in old.iterdir():
                item.rename(new / item.name)
            old.rmdir()
        moved = True
    if moved:
        fsync_dir(table)


def check_session(name: str) -> None:
    """A session names its folder: no separators, no hidden names, and no '=' (which Parquet
    readers would take for a hive partition key)."""
    bad = ("/", "\\", "\0", "=")
    if not name or any(c in name for c in bad) or name.startswith((".", "_")):
        raise ConfigError(f"session name {name!r} cannot name a partition folder")


def _folder_session(folder: Path, prefix: str) -> str:
    return folder.name.removeprefix(prefix)


def _holder(lock: IO[str]) -> str:
    """Who holds the lock, as the holder wrote it ("pid N"); Windows refuses to read a locked
    byte range, so there it is "another process"."""
    try:
        lock.seek(0)
        return lock.read().strip() or "another process"
    except OSError:
        return "another process"


class IndexLockedError(ConfigError):
    """Another run holds the index folder."""


class IndexDir:
    """The folder of one descriptor index; use as a context manager to hold its lock."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.descriptors = self.root / "descriptors"
        self.manifest = self.root / "manifest"
        self.search = self.root / "search"
        self._lock: IO[str] | None = None

    # -------------------------------------------------------------------- lock
    def __enter__(self) -> IndexDir:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            lock = (self.root / ".lock").open("a+")
        except OSError as exc:
            raise SourceError(self.root, f"cannot write the index folder: {exc.strerror}") from exc
        # An OS lock on the open file (flock on Unix, LockFileEx on Windows): the OS drops it
        # when the holder dies, so a run killed with SIGKILL never leaves a stale lock.
        try:
            taken = lock_descriptor(lock.fileno(), blocking=False)
        except OSError as exc:
            lock.close()
            raise SourceError(self.root, f"cannot lock the index folder: {exc.strerror or exc}"
                              ) from exc  # fmt: skip
        if not taken:
            holder = _holder(lock)
            lock.close()
            raise IndexLockedError(
                f"{self.root}: another run is writing this index ({holder}); wait for it or "
                "use another --out"
            ) from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()}")
        lock.flush()
        self._lock = lock
        self._sweep_temporaries()
        try:
            plain_partitions(self.descriptors, HIVE_PREFIX)
        except OSError as exc:
            raise SourceError(self.descriptors, f"cannot rename the session folders: "
                              f"{exc.strerror}") from exc  # fmt: skip
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._lock is not None:
            with contextlib.suppress(OSError):  # closing it releases the lock anyway
                unlock_descriptor(self._lock.fileno())
            self._lock.close()
            self._lock = None

    def _sweep_temporaries(self) -> None:
        """Remove what killed runs left half-written (only ever under a name starting '.')."""
        for folder in (self.descriptors, self.manifest, self.search):
            if folder.is_dir():
                for stale in folder.rglob(".*.tmp"):
                    with contextlib.suppress(OSError):
                        stale.unlink()

    # ---------------------------------------------------------------- identity
    @property
    def identity_path(self) -> Path:
        return self.root / "index.json"

    def identity(self) -> dict[str, Any] | None:
        if not self.identity_path.exists():
            return None
        try:
            value: dict[str, Any] = json.loads(self.identity_path.read_text())
        except (OSError, ValueError) as exc:
            raise SourceError(self.identity_path, f"unreadable index identity: {exc}") from exc
        return value

    def claim(self, identity: dict[str, Any]) -> None:
        """Record what this index holds, or refuse when it already holds something else."""
        identity = json.loads(json.dumps(identity, sort_keys=True))  # compare as stored
        known = self.identity()
        if known is None:
            write_text_atomic(self.identity_path, json.dumps(identity, indent=1, sort_keys=True))
            return
        ours, theirs = _leaves(identity), _leaves(known)
        differ = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        if differ:
            detail = "; ".join(
                f"{key}: index has {_short(theirs.get(key))}, this run {_short(ours.get(key))}"
                for key in differ[:4]
            )
            more = f" (and {len(differ) - 4} more)" if len(differ) > 4 else ""
            raise ConfigError(
                f"{self.root} holds descriptors of another model or configuration ({detail}"
                f"{more}); one table never mixes them: use another --out"
            )

    # ---------------------------------------------------------------- manifest
    def _entry(self, unit: str) -> Path:
        return self.manifest / f"{unit}.json"

    def done(self, unit: str) -> dict[str, Any] | None:
        """The manifest entry of a finished unit, or None."""
        path = self._entry(unit)
        if not path.exists():
            return None
        try:
            value: dict[str, Any] = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # unreadable: do the unit again
        return value

    def entries(self) -> list[dict[str, Any]]:
        if not self.manifest.is_dir():
            return []
        out = []
        for path in sorted(self.manifest.glob("*.json")):
            entry = self.done(path.stem)
            if entry is not None:
                out.append(entry)
        return out

    def finish(self, unit: str, entry: dict[str, Any]) -> None:
        write_text_atomic(self._entry(unit), json.dumps(entry, indent=1, sort_keys=True))

    def part_path(self, session: str, unit: str) -> Path:
        return self.descriptors / session / f"part-{unit}.parquet"

    def recorded_part(self, relative: str) -> Path:
        """A part path as a manifest entry records it, in today's layout (entries written
        before the plain layout name ``descriptors/session=NAME/...``)."""
        parts = Path(relative).parts
        if len(parts) == 3 and parts[0] == "descriptors":
            return self.descriptors / parts[1].removeprefix(HIVE_PREFIX) / parts[2]
        return self.root / relative

    def sessions(self) -> dict[str, list[Path]]:
        """Each session's finished part files, by session name (in name order)."""
        if not self.descriptors.is_dir():
            raise SourceError(self.root, "not a descriptor index (no descriptors/ folder)")
        out: dict[str, list[Path]] = {}
        for folder in sorted(p for p in self.descriptors.iterdir() if p.is_dir()):
            if folder.name.startswith((".", "_")):
                continue
            parts = sorted(p for p in folder.glob("*.parquet") if not p.name.startswith((".", "_")))
            if parts:
                name = _folder_session(folder, HIVE_PREFIX)
                out[name] = sorted([*out.get(name, []), *parts])
        return dict(sorted(out.items()))


def _leaves(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mappings flattened to ``a.b.c`` keys, so a difference names its field."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_leaves(item, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): value}


def _short(value: Any) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 80 else text[:77] + "..."
