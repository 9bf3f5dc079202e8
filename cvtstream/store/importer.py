"""Descriptors made elsewhere (another network, an in-house method) written as a cvtstream index.

Teams compare their own descriptors with CVTNet on their own fleet: an imported table becomes
an index folder in the layout ``cvtstream index`` writes (``index.json``, a part file per
session, a manifest entry per import), so ``match``, ``report``, the Python API and, where
the table gives the logs and orientations, verification and the pose graph read it as any
index. What cvtstream cannot know is left null: imported rows have no yaw signature (their
matches have no yaw), and no log unless the table names it.

Retrieval ranks by squared L2. Descriptors compared by cosine are L2-normalised here: for unit
vectors the squared L2 distance is 2 - 2 cos, the same ranking, and the distance is recorded
in the metadata and the identity.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Final, get_args

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cvtstream.choices import Distance
from cvtstream.descriptors import DESCRIPTORS
from cvtstream.errors import ConfigError, SourceError
from cvtstream.store.index_dir import IndexDir, check_session
from cvtstream.store.parquet import PartWriter, part_metadata
from cvtstream.store.schema import SCHEMA_VERSION, table_schema

__all__ = [
    "DISTANCES",
    "REQUIRED_COLUMNS",
    "Distance",
    "ImportResult",
    "import_descriptors",
    "imported",
    "normalise",
]

DISTANCES: Final[tuple[str, ...]] = get_args(Distance)
REQUIRED_COLUMNS: Final = ("session", "seq", "stamp_ns", "x", "y", "z", "descriptor")
QUATERNION: Final = ("qx", "qy", "qz", "qw")
#: Optional columns besides the quaternion: where each scan lives, for verification.
OPTIONAL_COLUMNS: Final = ("log", "topic", "log_time_ns", "frame_id", "num_points")
ROW_GROUP = 4096  # rows per row group, as index runs write them
UNIT = "import"  # the part of an imported session: descriptors/NAME/part-import.parquet


@dataclass
class ImportResult:
    """What an import wrote: rows per session, and which sessions it replaced."""

    index: Path
    model: str
    distance: str
    dim: int
    sessions: dict[str, int]
    replaced: list[str] = field(default_factory=list)
    ignored_columns: list[str] = field(default_factory=list)

    @property
    def rows(self) -> int:
        return sum(self.sessions.values())

    def summary(self) -> dict[str, Any]:
        """What ``import --json`` ends with."""
        return {"out": self.index, "model": self.model, "distance": self.distance,
                "dim": self.dim, "sessions": self.sessions, "replaced": self.replaced,
                "ignored_columns": self.ignored_columns}  # fmt: skip


def imported(part: str | Path) -> dict[str, Any] | None:
    """The import record of a part file (source, logs, orientation), or None for a part that
    ``cvtstream index`` wrote."""
    record = part_metadata(part).get("import")
    return dict(record) if isinstance(record, dict) else None


def normalise(descriptors: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Rows scaled to unit length (cosine descriptors as squared L2 ranks them); a zero row
    has no direction and is refused."""
    values = np.asarray(descriptors, dtype=np.float64)
    norms = np.linalg.norm(values, axis=-1, keepdims=True)
    if not (norms > 0).all():
        raise ValueError("a descriptor of all zeros has no direction to compare by cosine")
    return np.ascontiguousarray(values / norms, dtype=np.float32)


def import_descriptors(
    source: pa.Table | str | Path,
    out: str | Path,
    *,
    model: str,
    distance: Distance = "l2",
    name: str | None = None,
) -> ImportResult:
    """Write ``source`` (a Parquet file, or a table; ``name`` says what to call it in errors)
    into the index folder ``out``. Each session's rows replace that session's earlier import;
    other sessions are kept. Bad input is refused before anything is written."""
    if distance not in DISTANCES:
        raise ConfigError(f"distance must be one of {', '.join(DISTANCES)}, not {distance!r}")
    _check_model_name(model)
    if isinstance(source, pa.Table):
        table, where, digest = source, name or "the descriptor table", None
    else:
        path = Path(source)
        table, where, digest = _read(path), name or str(path), _sha256(path)
    rows, dim, ignored = _validated(table, where, distance)
    root = Path(out)
    with IndexDir(root) as index:
        _claim(index, model, dim, distance)
        before = index.sessions() if index.descriptors.is_dir() else {}
        result = ImportResult(root, model, distance, dim, {}, ignored_columns=ignored)
        for session in _unique(rows.column("session")):
            mine = rows.filter(pc.equal(rows.column("session"), session))
            mine = mine.sort_by([("stamp_ns", "ascending"), ("seq", "ascending")])
            record = {
                "source": where, "source_sha256": digest, "session": session,
                "rows": mine.num_rows, "logs": mine.column("log").null_count == 0,
                "orientation": mine.column("qw").null_count < mine.num_rows,
            }  # fmt: skip
            _write_session(index, mine, model, dim, distance, record)
            result.sessions[session] = mine.num_rows
            if session in before:
                result.replaced.append(session)
    return result


# --------------------------------------------------------------------------- checks
def _check_model_name(model: str) -> None:
    if not model or not model.isprintable() or len(model) > 100 or model != model.strip():
        raise ConfigError(f"model name {model!r}: give a short printable name (e.g. logg3d-net)")
    if model in DESCRIPTORS:
        raise ConfigError(f"model name {model!r} is a model cvtstream runs itself; name the "
                          f"method you import (e.g. {model}-ours)")  # fmt: skip


def _read(path: Path) -> pa.Table:
    if not path.exists():
        raise SourceError(path, "no such file")
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise SourceError(path, f"not a readable Parquet table ({exc})") from exc


def _sha256(path: Path) -> str | None:
    if not path.is_file():
        return None  # a folder of parts: no one file to hash
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _claim(index: IndexDir, model: str, dim: int, distance: str) -> None:
    """Refuse an index of another model first in plain words, then anything else that
    differs (dimension, distance) as :meth:`IndexDir.claim` words it."""
    known = index.identity()
    if known is not None:
        theirs = known.get("descriptor") or {}
        if not theirs.get("imported") or theirs.get("model") != model:
            how = "imported" if theirs.get("imported") else "made by cvtstream index"
            raise ConfigError(
                f"{index.root} holds descriptors of model {theirs.get('model')!r} ({how}), not "
                f"{model!r}; one index holds one model: import into another --out"
            )
    index.claim(_identity(model, dim, distance))


def _identity(model: str, dim: int, distance: str) -> dict[str, Any]:
    descriptor = {"model": model, "dim": dim, "distance": distance, "imported": True}
    return {"schema": {"table": "descriptors", "version": SCHEMA_VERSION},
            "descriptor": descriptor, "projection": None}  # fmt: skip


def _unique(column: pa.ChunkedArray) -> list[str]:
    return sorted(str(v) for v in pc.unique(column).to_pylist())


def _text(kind: pa.DataType) -> bool:
    """Strings, also dictionary-encoded (as pandas categories and hive keys come)."""
    if pa.types.is_dictionary(kind):
        kind = kind.value_type
    return bool(pa.types.is_string(kind) or pa.types.is_large_string(kind))


def _whole(kind: pa.DataType) -> bool:
    return bool(pa.types.is_integer(kind))


def _number(kind: pa.DataType) -> bool:
    return bool(pa.types.is_integer(kind) or pa.types.is_floating(kind))


def _first(table: pa.Table, mask: npt.NDArray[np.bool_]) -> str:
    """Where the first offending row is, as a user finds it in their table."""
    at = int(np.flatnonzero(mask)[0])
    session, seq = table.column("session")[at].as_py(), table.column("seq")[at].as_py()
    return f"{int(mask.sum())} row(s), the first at row {at} (session {session}, seq {seq})"


def _validated(table: pa.Table, where: str, distance: str) -> tuple[pa.Table, int, list[str]]:
    """The rows in the descriptor table's schema (without yaw signatures), the dimension and
    the columns that were not used; one-line :class:`SourceError` for anything wrong."""

    def fail(reason: str) -> SourceError:
        return SourceError(where, reason)

    names = set(table.column_names)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        needs = ", ".join(REQUIRED_COLUMNS)
        raise fail(f"missing column(s) {', '.join(missing)} (a descriptor table needs {needs}; "
                   "qx qy qz qw, log and topic are optional)")  # fmt: skip
    some = [c for c in QUATERNION if c in names]
    if some and len(some) < len(QUATERNION):
        lacking = [c for c in QUATERNION if c not in names]
        raise fail(f"missing column(s) {', '.join(lacking)}: a quaternion needs all of "
                   "qx, qy, qz, qw")  # fmt: skip
    if ("log" in names) != ("topic" in names):
        raise fail("log and topic come together (where each scan can be read back)")
    if not table.num_rows:
        raise fail("no rows")
    used = [*REQUIRED_COLUMNS, *QUATERNION, *OPTIONAL_COLUMNS]
    ignored = [c for c in table.column_names if c not in used]
    n = table.num_rows

    def column(name: str, kind: pa.DataType, check: Any) -> pa.ChunkedArray:
        col = table.column(name)
        if not check(col.type):
            raise fail(f"column {name} is {col.type}, not {kind}")
        try:
            return col.cast(kind)
        except pa.ArrowException as exc:
            raise fail(f"column {name} does not convert to {kind}: {exc}") from exc

    def required(name: str, col: pa.ChunkedArray) -> None:
        if col.null_count:
            nulls = pc.is_null(col).to_numpy(zero_copy_only=False)
            raise fail(f"column {name} is null in {_first(table, nulls)}")

    out: dict[str, Any] = {}
    out["session"] = column("session", pa.string(), _text)
    out["seq"] = column("seq", pa.int64(), _whole)
    out["stamp_ns"] = column("stamp_ns", pa.int64(), _whole)
    for name in ("session", "seq", "stamp_ns"):
        required(name, out[name])
    for session in _unique(out["session"]):
        try:
            check_session(session)
        except ConfigError as exc:
            raise fail(str(exc)) from None
    _no_duplicates(table, out["session"], out["seq"], fail)
    for group in (("x", "y", "z"), QUATERNION if some else ()):
        values = [column(c, pa.float64(), _number) for c in group]
        if not values:
            continue
        nulls = np.stack([pc.is_null(v).to_numpy(zero_copy_only=False) for v in values], axis=1)
        partly = np.asarray(nulls.any(axis=1) & ~nulls.all(axis=1), dtype=bool)
        if partly.any():
            raise fail(f"{' '.join(group)}: some null and some not in {_first(table, partly)}; "
                       "a scan without a pose has all of them null")  # fmt: skip
        numbers = np.stack([pc.fill_null(v, 0.0).to_numpy() for v in values], axis=1)
        bad = ~np.isfinite(numbers).all(axis=1)
        if bad.any():
            raise fail(f"{' '.join(group)}: non-finite values in {_first(table, bad)}; leave a "
                       "scan without a pose null")  # fmt: skip
        if group == QUATERNION:
            zero = ~nulls.all(axis=1) & (np.linalg.norm(numbers, axis=1) == 0)
            if zero.any():
                raise fail(f"qx qy qz qw: a zero quaternion in {_first(table, zero)}")
        out.update(zip(group, values, strict=True))
    if not some:
        out.update({c: pa.nulls(n, pa.float64()) for c in QUATERNION})
    descriptors = _descriptors(table, fail, distance)
    dim = descriptors.shape[1]
    if "log" in names:
        out["log"] = column("log", pa.string(), _text)
        out["topic"] = column("topic", pa.string(), _text)
        odd = (pc.is_null(out["log"]).to_numpy(zero_copy_only=False)
               != pc.is_null(out["topic"]).to_numpy(zero_copy_only=False))  # fmt: skip
        if odd.any():
            raise fail(f"log and topic: one null and the other not in {_first(table, odd)}")
    else:
        out["log"] = out["topic"] = pa.nulls(n, pa.string())
    if "log_time_ns" in names:
        out["log_time_ns"] = column("log_time_ns", pa.int64(), _whole)
    else:  # recorders that log each cloud at its header stamp; give log_time_ns otherwise
        out["log_time_ns"] = pc.if_else(
            pc.is_null(out["log"]), pa.scalar(None, pa.int64()), out["stamp_ns"]
        )
    out["frame_id"] = (column("frame_id", pa.string(), _text) if "frame_id" in names
                       else pa.nulls(n, pa.string()))  # fmt: skip
    out["num_points"] = (column("num_points", pa.int32(), _whole) if "num_points" in names
                         else pa.nulls(n, pa.int32()))  # fmt: skip
    out["descriptor"] = pa.FixedSizeListArray.from_arrays(pa.array(descriptors.reshape(-1)), dim)
    schema = _schema(dim)
    return pa.table({f.name: out[f.name] for f in schema}, schema=schema), dim, ignored


def _no_duplicates(table: pa.Table, session: pa.ChunkedArray, seq: pa.ChunkedArray,
                   fail: Any) -> None:  # fmt: skip
    codes = session.combine_chunks().dictionary_encode().indices.to_numpy().astype(np.int64)
    keys = np.stack([codes, seq.to_numpy()], axis=1)
    _, first, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        again = np.ones(len(keys), dtype=bool)
        again[first] = False
        raise fail(f"duplicate (session, seq): {_first(table, again)} repeat an earlier row; "
                   "each scan needs its own seq within its session")  # fmt: skip


def _descriptors(table: pa.Table, fail: Any, distance: str) -> npt.NDArray[np.float32]:
    """[N, dim] float32 from a fixed-size list or a list of floats of one length."""
    col = table.column("descriptor").combine_chunks()
    kind = col.type
    lists = (pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind)
             or pa.types.is_large_list(kind))  # fmt: skip
    if not lists or not pa.types.is_floating(kind.value_type):
        raise fail(f"column descriptor is {kind}, not a list of floats (fixed_size_list<float> "
                   "or list<float>, one length for every row)")  # fmt: skip
    if col.null_count:
        nulls = pc.is_null(col).to_numpy(zero_copy_only=False)
        raise fail(f"column descriptor is null in {_first(table, nulls)}")
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False).astype(np.int64)
    dim = int(lengths[0])
    if (lengths != dim).any():
        where = _first(table, lengths != dim)
        raise fail(f"descriptors of varying length ({lengths.min()} to {lengths.max()} values; "
                   f"not {dim} in {where}); every row needs one length")  # fmt: skip
    if dim < 1:
        raise fail("descriptors of length 0")
    flat = col.flatten()
    if flat.null_count:
        raise fail("column descriptor holds null values; every value must be a number")
    values = flat.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, dim)
    if not np.isfinite(values).all():
        raise fail(f"non-finite descriptor values in "
                   f"{_first(table, ~np.isfinite(values).all(axis=1))}")  # fmt: skip
    if distance == "cosine":
        zero = np.linalg.norm(values, axis=1) == 0
        if zero.any():
            raise fail(f"a descriptor of all zeros in {_first(table, zero)}: it has no "
                       "direction to compare by cosine")  # fmt: skip
        return normalise(values)
    with np.errstate(over="ignore"):  # what does not fit is refused below
        out = values.astype(np.float32)
    if not np.isfinite(out).all():
        raise fail(f"descriptor values beyond float32 in "
                   f"{_first(table, ~np.isfinite(out).all(axis=1))}")  # fmt: skip
    return np.ascontiguousarray(out)


# ---------------------------------------------------------------------------- write
def _schema(dim: int) -> pa.Schema:
    """The descriptor table's schema without the yaw signature cvtstream cannot make."""
    schema = table_schema("descriptors", dim=dim, signature=1)
    for name in OPTIONAL_COLUMNS:  # nullable in the schema file; said here too, so that a
        at = schema.get_field_index(name)  # package holding an older file still writes them
        schema = schema.set(at, schema.field(at).with_nullable(True))
    return schema.remove(schema.get_field_index("yaw_signature"))


def _metadata(model: str, dim: int, distance: str, record: dict[str, Any]) -> dict[str, Any]:
    from cvtstream import __version__

    return {
        "schema": {"table": "descriptors", "version": SCHEMA_VERSION},
        "tool_version": __version__,
        "descriptor": {
            "model": model,
            "dim": dim,
            "distance": distance,
            "imported": True,
            "normalised": distance == "cosine",
        },
        "projection": None,
        "import": record,
    }


def _write_session(index: IndexDir, rows: pa.Table, model: str, dim: int, distance: str,
                   record: dict[str, Any]) -> None:  # fmt: skip
    """The session's part (renamed over an earlier import's), then its manifest entry; parts
    of the session under other names go (the session is replaced, not added to)."""
    session = str(record["session"])
    path = index.part_path(session, UNIT)
    with PartWriter(path, _schema(dim), _metadata(model, dim, distance, record)) as writer:
        for batch in rows.combine_chunks().to_batches(max_chunksize=ROW_GROUP):
            writer.write(pa.Table.from_batches([batch]))
    for other in _other_parts(path):
        other.unlink(missing_ok=True)
    index.finish(f"{UNIT}-{session}", {
        "unit": {"id": f"{UNIT}-{session}", "kind": UNIT, "session": session},
        "rows": rows.num_rows,
        "part": str(path.relative_to(index.root)),
        "import": record,
        "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    })  # fmt: skip


def _other_parts(path: Path) -> Sequence[Path]:
    return [p for p in path.parent.glob("*.parquet") if p != path and not p.name.startswith(".")]
