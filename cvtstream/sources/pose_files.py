"""Pose files (ground truth, SLAM output): read as an alternative pose source for scans, and
written (:func:`write_pose_file`) as the trajectories evo and other tools take.

Formats: KITTI (12 numbers a line, 3x4 row-major world_from_frame, one line per scan in
sequence order), KITTI with times (13 numbers, seconds first), TUM (``t tx ty tz qx qy qz qw``)
and CSV with a header row. Pose files are small (thousands of lines), so each is read whole;
every rejection names the file and the line, because these files are hand-made or converted
and the user has to find the bad line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.atomic import write_lines_atomic
from cvtstream.errors import InvalidArgumentError, PoseFileError
from cvtstream.geometry import matrix_to_quat, pose_from_quat
from cvtstream.sources.trajectory import StampedTrajectory

FORMATS = ("kitti", "kitti-times", "tum", "csv")
#: What :func:`write_pose_file` writes: TUM (stamped) and plain KITTI (3x4 a line, no time).
WRITE_FORMATS = ("tum", "kitti")

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_SPLIT = re.compile(r"[,\s]+")

_NS_TIME_COLUMNS = ("stamp_ns", "timestamp_ns", "time_ns")
_S_TIME_COLUMNS = ("timestamp", "time", "t", "stamp")
_POSITION_COLUMNS = (("x", "y", "z"), ("tx", "ty", "tz"))
_QUAT_COLUMNS = ("qx", "qy", "qz", "qw")

# A KITTI 3x4 must be a rotation to this tolerance: KITTI ground truth prints 7 significant
# digits (errors ~1e-7); 12 arbitrary numbers fail it, which catches a mis-detected format.
_ROTATION_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class PoseFile:
    """A parsed pose file: a time-stamped ``trajectory`` or, for plain KITTI, ``by_index``.

    ``by_index[i]`` is the pose of scan i of the sequence (KITTI numbers scans, not times).
    """

    path: str
    format: str
    trajectory: StampedTrajectory | None
    by_index: npt.NDArray[np.float64] | None


def _seconds_to_ns(token: str) -> int:
    """Decimal seconds to integer ns without float rounding (1317354005.390861 stays exact)."""
    return int((Decimal(token) * 1_000_000_000).to_integral_value())


def _content_lines(text: str) -> list[tuple[int, list[str]]]:
    """(1-based line number, fields) of every non-blank, non-comment line."""
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        out.append((number, [f for f in _SPLIT.split(line) if f]))
    return out


class _Parser:
    """Turns fields into numbers, raising PoseFileError that names file, line and column."""

    def __init__(self, path: str) -> None:
        self.path = path

    def error(self, line: int, what: str) -> PoseFileError:
        return PoseFileError(self.path, f"line {line}: {what}")

    def number(self, line: int, column: int, token: str) -> float:
        if not _NUMBER.fullmatch(token):
            raise self.error(line, f"column {column} is not a number: {token!r}")
        value = float(token)
        if not math.isfinite(value):
            raise self.error(line, f"column {column} is out of range: {token!r}")
        return value

    def seconds(self, line: int, column: int, token: str) -> int:
        if not _NUMBER.fullmatch(token):
            raise self.error(line, f"column {column} (time in seconds) is not a number: {token!r}")
        try:
            return _seconds_to_ns(token)
        except (InvalidOperation, ValueError, OverflowError) as exc:
            raise self.error(line, f"column {column} is not a time: {token!r}") from exc

    def nanoseconds(self, line: int, column: int, token: str) -> int:
        if not re.fullmatch(r"[+-]?\d+", token):
            raise self.error(
                line, f"column {column} (time in integer nanoseconds) is not an integer: {token!r}"
            )
        return int(token)

    def count(self, line: int, fields: list[str], expected: int, what: str) -> None:
        if len(fields) != expected:
            raise self.error(line, f"expected {expected} values ({what}), found {len(fields)}")

    def quat_pose(self, line: int, q: list[float], t: list[float]) -> npt.NDArray[np.float64]:
        m = pose_from_quat(q[0], q[1], q[2], q[3], t[0], t[1], t[2])
        if m is None:
            raise self.error(line, f"quaternion {q} has zero length")
        return m


def _detect(parser: _Parser, lines: list[tuple[int, list[str]]]) -> str:
    number, fields = lines[0]
    numeric = [bool(_NUMBER.fullmatch(f)) for f in fields]
    if not any(numeric):
        return "csv"
    if not all(numeric):
        # numbers with a stray word: a broken data line, not a header (which names columns)
        column = numeric.index(False)
        raise parser.error(number, f"column {column + 1} is not a number: {fields[column]!r}")
    by_count = {12: "kitti", 13: "kitti-times", 8: "tum"}
    fmt = by_count.get(len(fields))
    if fmt is None:
        raise parser.error(
            number,
            f"cannot tell the format: {len(fields)} numbers, expected 12 (KITTI), 13 (KITTI "
            "with times) or 8 (TUM), or a header row naming the columns",
        )
    return fmt


def _check_rotations(parser: _Parser, numbers: list[int], mats: npt.NDArray[np.float64]) -> None:
    r = mats[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    bad = np.flatnonzero((err > _ROTATION_TOL) | (np.abs(det - 1.0) > _ROTATION_TOL))
    if bad.size:
        k = int(bad[0])
        raise parser.error(
            numbers[k],
            f"the 3x3 part is not a rotation (|R^T R - I| = {err[k]:.3g}, det = {det[k]:.6g})",
        )


def _parse_kitti(
    parser: _Parser, lines: list[tuple[int, list[str]]], with_times: bool
) -> tuple[list[int], npt.NDArray[np.float64]]:
    expected = 13 if with_times else 12
    what = "time and 3x4 pose" if with_times else "3x4 pose, row-major"
    stamps: list[int] = []
    mats = np.zeros((len(lines), 4, 4), dtype=np.float64)
    mats[:, 3, 3] = 1.0
    for k, (number, fields) in enumerate(lines):
        parser.count(number, fields, expected, what)
        offset = 0
        if with_times:
            stamps.append(parser.seconds(number, 1, fields[0]))
            offset = 1
        values = [parser.number(number, offset + c + 1, f) for c, f in enumerate(fields[offset:])]
        mats[k, :3, :] = np.asarray(values, dtype=np.float64).reshape(3, 4)
    _check_rotations(parser, [n for n, _ in lines], mats)
    return stamps, mats


def _parse_tum(
    parser: _Parser, lines: list[tuple[int, list[str]]]
) -> tuple[list[int], npt.NDArray[np.float64]]:
    stamps: list[int] = []
    mats = np.zeros((len(lines), 4, 4), dtype=np.float64)
    for k, (number, fields) in enumerate(lines):
        parser.count(number, fields, 8, "timestamp tx ty tz qx qy qz qw")
        stamps.append(parser.seconds(number, 1, fields[0]))
        v = [parser.number(number, c + 2, f) for c, f in enumerate(fields[1:])]
        mats[k] = parser.quat_pose(number, v[3:7], v[0:3])
    return stamps, mats


def _parse_csv(
    parser: _Parser, lines: list[tuple[int, list[str]]]
) -> tuple[list[int], npt.NDArray[np.float64]]:
    header_line, header = lines[0]
    names = [h.strip().strip("\"'").lower() for h in header]
    index = {}
    for c, name in enumerate(names):
        if name in index:
            raise parser.error(header_line, f"header names column {name!r} twice")
        index[name] = c

    times = [n for n in (*_NS_TIME_COLUMNS, *_S_TIME_COLUMNS) if n in index]
    if len(times) != 1:
        if not times:
            raise parser.error(
                header_line,
                "header row names no time column (one of "
                f"{', '.join(_NS_TIME_COLUMNS + _S_TIME_COLUMNS)}); got {header}",
            )
        raise parser.error(header_line, f"ambiguous: several time columns {times}")
    time_name = times[0]
    in_ns = time_name in _NS_TIME_COLUMNS
    positions = [p for p in _POSITION_COLUMNS if all(n in index for n in p)]
    if len(positions) != 1:
        if not positions:
            raise parser.error(
                header_line, f"header row lacks position columns x,y,z (or tx,ty,tz); got {header}"
            )
        raise parser.error(header_line, "ambiguous: both x,y,z and tx,ty,tz columns")
    missing = [n for n in _QUAT_COLUMNS if n not in index]
    if missing:
        raise parser.error(header_line, f"header row lacks quaternion columns {missing}")
    t_col = index[time_name]
    p_cols = [index[n] for n in positions[0]]
    q_cols = [index[n] for n in _QUAT_COLUMNS]

    body = lines[1:]
    stamps: list[int] = []
    mats = np.zeros((len(body), 4, 4), dtype=np.float64)
    for k, (number, fields) in enumerate(body):
        parser.count(number, fields, len(header), "one per header column")
        token = fields[t_col]
        if in_ns:
            stamps.append(parser.nanoseconds(number, t_col + 1, token))
        else:
            stamps.append(parser.seconds(number, t_col + 1, token))
        p = [parser.number(number, c + 1, fields[c]) for c in p_cols]
        q = [parser.number(number, c + 1, fields[c]) for c in q_cols]
        mats[k] = parser.quat_pose(number, q, p)
    return stamps, mats


def read_pose_file(path: str | Path, *, format: str = "auto", time_offset_ns: int = 0) -> PoseFile:
    """Parse a pose file; ``format`` "auto" tells KITTI / KITTI-times / TUM / CSV apart.

    Auto-detection looks at the first non-comment line: a header row (no numbers) means CSV;
    else 12, 13 or 8 numbers mean KITTI, KITTI with times or TUM. Times in seconds are parsed
    as decimals (exact to the ns), then ``time_offset_ns`` is added (KITTI times start at 0;
    the offset places them on the log's clock). Raises PoseFileError naming file and line.
    """
    name = str(path)
    parser = _Parser(name)
    if format != "auto" and format not in FORMATS:
        raise PoseFileError(
            name, f"unknown pose file format {format!r} (expected auto, {', '.join(FORMATS)})"
        )
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PoseFileError(name, f"not a text file ({exc.reason} at byte {exc.start})") from exc
    except OSError as exc:
        raise PoseFileError(name, f"cannot read: {exc.strerror or exc}") from exc
    lines = _content_lines(text)
    if not lines:
        what = "file is empty" if not text.strip() else "only comments and blank lines"
        raise PoseFileError(name, f"no poses ({what})")
    fmt = _detect(parser, lines) if format == "auto" else format
    if fmt == "csv" and all(_NUMBER.fullmatch(f) for f in lines[0][1]):
        if len(lines[0][1]) == 12:
            fmt = "kitti"  # a headerless 12-column .csv is KITTI (as scancontext ships it)
        else:
            raise parser.error(lines[0][0], "CSV pose files need a header row naming the columns")

    if fmt == "kitti":
        _, mats = _parse_kitti(parser, lines, with_times=False)
        return PoseFile(name, fmt, None, mats)
    if fmt == "kitti-times":
        stamps, mats = _parse_kitti(parser, lines, with_times=True)
    elif fmt == "tum":
        stamps, mats = _parse_tum(parser, lines)
    else:
        stamps, mats = _parse_csv(parser, lines)
        if not stamps:
            raise parser.error(lines[0][0], "header row but no poses")
    offset = int(time_offset_ns)
    shifted = [s + offset for s in stamps]
    for (number, _), stamp in zip(lines[1:] if fmt == "csv" else lines, shifted, strict=True):
        if not -(2**63) <= stamp < 2**63:
            raise parser.error(number, f"time {stamp} ns does not fit in 64 bits")
    trajectory = StampedTrajectory(np.asarray(shifted, dtype=np.int64), mats)
    return PoseFile(name, fmt, trajectory, None)


def _number(value: float) -> str:
    return repr(float(value))  # shortest round-trip form: reading back gives the same floats


def stamp_seconds(ns: int) -> str:
    """Nanoseconds as decimal seconds, exact (TUM's time column)."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def tum_fields(pose: npt.NDArray[np.float64]) -> str:
    """``x y z qx qy qz qw`` of a 4x4 pose (TUM's and g2o's order)."""
    q, t = matrix_to_quat(pose)
    return " ".join(_number(v) for v in (*t, *q))


def _pose_lines(
    stamps_ns: npt.NDArray[np.int64], poses: npt.NDArray[np.float64], fmt: str
) -> Iterator[str]:
    for ns, pose in zip(stamps_ns.tolist(), poses, strict=True):
        if fmt == "tum":
            yield f"{stamp_seconds(ns)} {tum_fields(pose)}\n"
        else:
            yield " ".join(_number(v) for v in pose[:3, :].reshape(-1)) + "\n"


def write_pose_file(
    path: str | Path, stamps_ns: npt.ArrayLike, poses: npt.ArrayLike, *, format: str = "tum"
) -> Path:
    """One trajectory as a pose file, whole or not at all: ``tum`` (``t x y z qx qy qz qw``,
    seconds exact to the ns) or ``kitti`` (the 3x4 ``world_from_sensor`` row-major a line; the
    stamps are not written). :func:`read_pose_file` reads either back to the same floats."""
    if format not in WRITE_FORMATS:
        raise InvalidArgumentError(
            f"format {format!r}: pose files are written as {' or '.join(WRITE_FORMATS)}"
        )
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    mats = np.asarray(poses, dtype=np.float64)
    if mats.ndim != 3 or mats.shape[1:] != (4, 4) or len(mats) != len(stamps):
        raise InvalidArgumentError(
            f"poses: expected [{len(stamps)}, 4, 4] beside {len(stamps)} stamps, got {mats.shape}"
        )
    if not np.isfinite(mats).all():
        raise InvalidArgumentError("poses: every pose must be finite (leave unposed scans out)")
    return write_lines_atomic(path, _pose_lines(stamps, mats, format))
