"""Pieces every dataset importer shares: the Frame record, folder listing, skipping, time parsing.

Kept apart from the package ``__init__`` so the format modules can import it without a cycle
through the registry.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.errors import SourceError
from cvtstream.sources.trajectory import StampedTrajectory

__all__ = [
    "Frame",
    "SkipHandler",
    "check_rigid",
    "list_scan_files",
    "natural_key",
    "pose_at",
    "read_records",
    "read_times_file",
    "report_skip",
    "seconds_to_ns",
]

SkipHandler = Callable[[SourceError], None]
"""Called with the error of every scan file an importer skips (after it logged a warning)."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One scan as an importer yields it, ready for :meth:`SessionWriter.write_scan`.

    ``points`` is [N, 3 or 4] float32 (x, y, z[, intensity]) in the sensor frame; ``pose`` is
    world_from_sensor (4x4 float64) or None when the pose source has nothing at this stamp.
    """

    stamp_ns: int
    points: npt.NDArray[np.float32]
    pose: npt.NDArray[np.float64] | None
    name: str


def report_skip(logger: logging.Logger, err: SourceError, on_skip: SkipHandler | None) -> None:
    """Log a skipped scan file and tell the caller, so a conversion can count what it lost."""
    logger.warning("skipping %s", err)
    if on_skip is not None:
        on_skip(err)


def list_scan_files(folder: Path, suffix: str) -> list[Path]:
    """Regular files in ``folder`` ending in ``suffix`` (any case); raises if there are none."""
    if not folder.exists():
        raise SourceError(folder, "no such folder")
    if not folder.is_dir():
        raise SourceError(folder, "not a folder")
    files = [p for p in folder.iterdir() if p.suffix.lower() == suffix and p.is_file()]
    if not files:
        raise SourceError(folder, f"no {suffix} files in this folder")
    return files


_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple[tuple[int, int | str], ...]:
    """Sort key that orders ``scan_2`` before ``scan_10``."""
    return tuple((0, int(p)) if p.isdigit() else (1, p) for p in _DIGITS.split(name) if p)


def seconds_to_ns(token: str) -> int:
    """Exact nanoseconds of a decimal seconds string (floats would lose ns at 1e9 s)."""
    try:
        value = Decimal(token.strip())
    except InvalidOperation:
        raise ValueError(f"not a number: {token!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a finite time: {token!r}")
    return int((value * 1_000_000_000).to_integral_value())


def read_records(path: Path, dtype: np.dtype[Any], what: str) -> npt.NDArray[Any]:
    """A scan file of fixed-size ``dtype`` records; SourceError if it is unreadable or malformed.

    ``what`` names a record's contents for the size error ("x, y, z, intensity float32").
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise SourceError(path, f"cannot read scan: {exc.strerror}") from exc
    if size == 0:
        raise SourceError(path, "empty scan file")
    if size % dtype.itemsize:
        raise SourceError(
            path, f"size {size} bytes is not a multiple of {dtype.itemsize} ({what} per point)"
        )
    try:
        return np.fromfile(path, dtype=dtype)
    except OSError as exc:
        raise SourceError(path, f"cannot read scan: {exc}") from exc


def read_times_file(path: Path, offset_ns: int = 0) -> list[int]:
    """A KITTI-style times file (one time in seconds per line) as stamps in ns plus offset."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(path, f"cannot read times file: {exc}") from exc
    stamps: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        token = line.strip()
        if not token or token.startswith("#"):
            continue
        try:
            stamps.append(seconds_to_ns(token.split()[0]) + offset_ns)
        except ValueError as exc:
            raise SourceError(path, f"line {lineno}: {exc}") from None
    if not stamps:
        raise SourceError(path, "times file has no times")
    return stamps


def check_rigid(m: npt.NDArray[np.float64], path: Path, what: str) -> None:
    """Reject a transform that is not a rotation plus translation (a typo in a calib file)."""
    r = m[:3, :3]
    if not np.isfinite(m).all() or not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
        raise SourceError(path, f"{what} is not a rigid transform")
    if float(np.linalg.det(r)) < 0:
        raise SourceError(path, f"{what} is a reflection, not a rotation")


def pose_at(
    by_index: npt.NDArray[np.float64] | None,
    trajectory: StampedTrajectory | None,
    index: int,
    stamp_ns: int,
) -> npt.NDArray[np.float64] | None:
    """A frame's pose: row ``index`` of an index-keyed pose file, else the trajectory at the stamp.

    None when the file has no row for this index or the stamp is outside the trajectory's span
    (poses are never extrapolated).
    """
    if by_index is not None:
        if 0 <= index < by_index.shape[0]:
            return np.array(by_index[index], dtype=np.float64)
        return None
    if trajectory is not None:
        return trajectory.at(stamp_ns)
    return None
