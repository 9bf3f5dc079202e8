"""Files appear complete or not at all: write beside the target, fsync, rename, fsync the folder.

A crash at any moment leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, TypeVar

from cvtstream.errors import OutputError


def fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable."""
    with contextlib.suppress(OSError):  # some filesystems refuse to open folders
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


W = TypeVar("W", bound="CommitOnExit")

_FULL = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}


def output_error(path: Path, exc: OSError) -> OutputError:
    """The one-line error for a failed write, saying that nothing partial was left."""
    why = exc.strerror or str(exc)
    if exc.filename and Path(exc.filename) != path:  # a folder on the way, say which
        why = f"{exc.filename}: {why}"
    if exc.errno in _FULL:
        why += " (disk full or over a file size limit)"
    return OutputError(path, f"cannot write: {why}; nothing partial was left, a re-run continues")


class CommitOnExit(ABC):
    """A writer used in ``with``: :meth:`close` (commit) when the block ends normally,
    :meth:`abort` (leave nothing) when it raises."""

    @abstractmethod
    def close(self) -> None:
        """Finish and make the output visible."""

    @abstractmethod
    def abort(self) -> None:
        """Drop what was written."""

    def __enter__(self: W) -> W:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class AtomicFile:
    """A temporary file beside ``path`` that takes its name only on :meth:`commit`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
            )
        except OSError as exc:
            raise output_error(self.path, exc) from exc
        self.temp_path = Path(tmp)
        self.file: IO[bytes] = os.fdopen(fd, "wb")
        self.done = False

    def commit(self) -> None:
        """Flush, fsync and rename onto the target; on any failure nothing is left behind."""
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            os.chmod(self.temp_path, 0o644)  # mkstemp's 0600 is too strict for shared logs
            os.replace(self.temp_path, self.path)
        except OSError as exc:
            self.abort()
            raise output_error(self.path, exc) from exc
        except BaseException:
            self.abort()
            raise
        self.done = True
        fsync_dir(self.path.parent)

    def abort(self) -> None:
        """Drop what was written; the target is left as it was."""
        self.done = True
        with contextlib.suppress(OSError):
            self.file.close()
        self.temp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[IO[bytes]]:
    """Binary file object whose contents replace ``path`` only when the block succeeds."""
    out = AtomicFile(path)
    try:
        yield out.file
    except OSError as exc:
        out.abort()
        raise output_error(out.path, exc) from exc
    except BaseException:
        out.abort()
        raise
    out.commit()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_file(path) as f:
        f.write(text.encode("utf-8"))


def write_lines_atomic(path: str | Path, lines: Iterable[str], batch: int = 4096) -> Path:
    """Text lines to ``path``, whole or not at all, ``batch`` lines a write: a pose graph of a
    million edges is never one string in memory."""
    target = Path(path)
    with atomic_file(target) as f:
        pending: list[str] = []
        for line in lines:
            pending.append(line)
            if len(pending) >= batch:
                f.write("".join(pending).encode("utf-8"))
                pending.clear()
        f.write("".join(pending).encode("utf-8"))
    return target
