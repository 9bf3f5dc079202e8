"""PCD importer: a folder of ``.pcd`` files (PCL's format, VERSION 0.7), one scan per file.

Many tools (PCL, Autoware, drivers' test data) dump scans as PCD, so this is the catch-all way
into a session. Only the fields CVTNet needs are kept: x, y, z and, when present, intensity.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from cvtstream.errors import ConfigError, SourceError
from cvtstream.sources.datasets._common import (
    Frame,
    SkipHandler,
    list_scan_files,
    natural_key,
    pose_at,
    report_skip,
)
from cvtstream.sources.pose_files import read_pose_file
from cvtstream.sources.trajectory import StampedTrajectory

__all__ = ["FRAME_ID", "LIDAR_TOPIC", "iter_frames", "read_pcd", "stamp_from_stem"]

log = logging.getLogger(__name__)

LIDAR_TOPIC = "/points"
FRAME_ID = "lidar"

_MAX_HEADER_LINES = 64
_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}


def _header(path: Path, f: BinaryIO) -> dict[str, list[str]]:
    """Header keys -> values; leaves ``f`` at the first data byte."""
    fields: dict[str, list[str]] = {}
    for _ in range(_MAX_HEADER_LINES):
        raw = f.readline()
        if not raw:
            break
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise SourceError(path, "unparsable PCD header: non-text bytes before DATA") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields
    raise SourceError(path, "unparsable PCD header: no DATA line")


def _ints(path: Path, header: dict[str, list[str]], key: str, n: int | None) -> list[int]:
    values = header.get(key)
    if values is None:
        raise SourceError(path, f"unparsable PCD header: no {key} line")
    try:
        out = [int(v) for v in values]
    except ValueError:
        raise SourceError(path, f"unparsable PCD header: {key} {' '.join(values)}") from None
    if n is not None and len(out) != n:
        raise SourceError(path, f"unparsable PCD header: {key} has {len(out)} values, FIELDS {n}")
    if any(v < 0 for v in out):
        raise SourceError(path, f"unparsable PCD header: negative {key}")
    return out


def read_pcd(path: str | Path) -> npt.NDArray[np.float32]:
    """x, y, z[, intensity] of a PCD file as float32 [N, 3 or 4] (DATA ascii or binary).

    Non-finite points are kept (organised clouds mark missing returns with NaN); the session
    writer drops them. ``binary_compressed`` is refused with a SourceError.
    """
    p = Path(path)
    try:
        with p.open("rb") as f:
            header = _header(p, f)
            body = f.read()
    except OSError as exc:
        raise SourceError(p, f"cannot read PCD: {exc.strerror}") from exc
    names = header.get("FIELDS")
    if not names:
        raise SourceError(p, "unparsable PCD header: no FIELDS line")
    n = len(names)
    sizes = _ints(p, header, "SIZE", n)
    counts = _ints(p, header, "COUNT", n) if "COUNT" in header else [1] * n
    types = header.get("TYPE")
    if types is None or len(types) != n:
        raise SourceError(p, "unparsable PCD header: TYPE missing or not one per field")
    width = _ints(p, header, "WIDTH", 1)[0]
    height = _ints(p, header, "HEIGHT", 1)[0] if "HEIGHT" in header else 1
    points = _ints(p, header, "POINTS", 1)[0] if "POINTS" in header else width * height
    if points != width * height:
        raise SourceError(p, f"unparsable PCD header: POINTS {points} != WIDTH x HEIGHT")
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise SourceError(p, f"PCD has no {axis} field (FIELDS {' '.join(names)})")
    dtypes: list[str] = []
    for name, t, s in zip(names, types, sizes, strict=True):
        dt = _TYPES.get((t.upper(), s))
        if dt is None:
            raise SourceError(p, f"unparsable PCD header: field {name} has TYPE {t} SIZE {s}")
        dtypes.append(dt)
    # column of each field's first element in a flattened row
    first_col: dict[str, int] = {}
    col = 0
    for name, c in zip(names, counts, strict=True):
        first_col.setdefault(name, col)
        col += c
    wanted = ["x", "y", "z"] + (["intensity"] if "intensity" in names else [])

    data_kind = (header["DATA"] or [""])[0].lower()
    if data_kind == "ascii":
        table = _ascii_table(p, body, points, col)
        out = np.empty((points, len(wanted)), dtype=np.float32)
        for k, name in enumerate(wanted):
            out[:, k] = table[:, first_col[name]]
        return out
    if data_kind == "binary":
        record = np.dtype(
            {
                "names": [f"f{i}" for i in range(n)],
                "formats": [
                    dt if c == 1 else (dt, (c,)) for dt, c in zip(dtypes, counts, strict=True)
                ],
            }
        )
        need = points * record.itemsize
        if len(body) < need:
            raise SourceError(
                p, f"truncated PCD: {len(body)} data bytes, header needs {need} ({points} points)"
            )
        rec = np.frombuffer(body, dtype=record, count=points)
        out = np.empty((points, len(wanted)), dtype=np.float32)
        for k, name in enumerate(wanted):
            i = names.index(name)
            values = rec[f"f{i}"]
            out[:, k] = values if counts[i] == 1 else values[:, 0]
        return out
    if data_kind == "binary_compressed":
        raise SourceError(p, "binary_compressed PCD not supported (re-save as binary or ascii)")
    raise SourceError(p, f"unparsable PCD header: DATA {data_kind!r}")


def _ascii_table(p: Path, body: bytes, points: int, cols: int) -> npt.NDArray[np.float64]:
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError:
        raise SourceError(p, "ascii PCD data contains a value that is not a number") from None
    if values.size != points * cols:
        raise SourceError(p, f"ascii PCD has {values.size} values, header needs {points} x {cols}")
    return values.reshape(points, cols)


def stamp_from_stem(stem: str) -> int | None:
    """Stamp in ns from an integer file stem, unit by magnitude (ns, us, ms, s); else None."""
    if not stem.isdigit():
        return None
    value = int(stem)
    if value > 10**17:
        return value
    if value > 10**14:
        return value * 1_000
    if value > 10**11:
        return value * 1_000_000
    return value * 1_000_000_000


def iter_frames(
    src: str | Path,
    *,
    poses: str | Path | None = None,
    rate: float = 10.0,
    start_ns: int = 0,
    on_skip: SkipHandler | None = None,
) -> Iterator[Frame]:
    """Frames of a PCD folder in time order, read one file at a time.

    Stamps come from the file stems when every stem is an integer (unit by magnitude, see
    :func:`stamp_from_stem`); otherwise files are taken in natural name order at ``rate`` Hz
    from ``start_ns``. ``poses`` (world_from_sensor, used as given) are looked up by stamp, or
    by position in that order for a KITTI file without times. Bad files are skipped with a
    warning.
    """
    if rate <= 0:
        raise ConfigError(f"rate must be positive: {rate}")
    folder = Path(src)
    files = list_scan_files(folder, ".pcd")
    stamps = [stamp_from_stem(f.stem) for f in files]
    if all(s is not None for s in stamps):
        pairs = sorted(
            ((int(s), f) for s, f in zip(stamps, files, strict=True) if s is not None),
            key=lambda sf: (sf[0], natural_key(sf[1].name)),
        )
    else:
        ordered = sorted(files, key=lambda f: natural_key(f.name))
        pairs = [(start_ns + round(i * 1e9 / rate), f) for i, f in enumerate(ordered)]
    trajectory: StampedTrajectory | None = None
    by_index: npt.NDArray[np.float64] | None = None
    if poses is not None:
        pf = read_pose_file(poses)
        trajectory, by_index = pf.trajectory, pf.by_index
    return _frames(pairs, trajectory, by_index, on_skip)


def _frames(
    pairs: list[tuple[int, Path]],
    trajectory: StampedTrajectory | None,
    by_index: npt.NDArray[np.float64] | None,
    on_skip: SkipHandler | None,
) -> Iterator[Frame]:
    for index, (stamp, path) in enumerate(pairs):
        try:
            points = read_pcd(path)
        except SourceError as err:
            report_skip(log, err, on_skip)
            continue
        pose = pose_at(by_index, trajectory, index, stamp)
        yield Frame(stamp_ns=stamp, points=points, pose=pose, name=path.name)
