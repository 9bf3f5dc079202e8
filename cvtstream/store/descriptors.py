"""The descriptor table read back one session at a time, in time order, with only the columns
a reader needs: the search index, reports and studies never hold a whole fleet's table.

Time order is the order of every session's rows downstream (search index rows, loop-closure
windows): header stamp, then log, topic and seq for scans stamped alike.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.dataset as ds

from cvtstream.errors import SourceError
from cvtstream.geometry import rotations_from_quats
from cvtstream.store.parquet import part_metadata

__all__ = [
    "KEY_COLUMNS",
    "TIME_ORDER",
    "SessionRows",
    "descriptor_matrix",
    "pose_matrices",
    "read_session",
    "retrieval_spec",
    "session_rows",
    "signature_array",
    "signature_shape",
]

TIME_ORDER = [("stamp_ns", "ascending"), ("log", "ascending"), ("topic", "ascending"),
              ("seq", "ascending")]  # fmt: skip
#: What a scan's row is known by downstream: its key, its time and its position.
KEY_COLUMNS = ["seq", "stamp_ns", "x", "y", "z"]


def read_session(parts: Sequence[Path], columns: Sequence[str] | None = None) -> pa.Table:
    """One session's rows from its part files, in time order, with ``columns`` (all: None)."""
    keys = [name for name, _ in TIME_ORDER]
    wanted = None if columns is None else list(dict.fromkeys([*columns, *keys]))
    table = ds.dataset([str(p) for p in parts], format="parquet").to_table(columns=wanted)
    return table.sort_by(TIME_ORDER)


@dataclass
class SessionRows:
    """One session's scans in time order: keys and positions (NaN without a pose)."""

    session: str
    seq: npt.NDArray[np.int64]
    stamp_ns: npt.NDArray[np.int64]
    position: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    @functools.cached_property
    def _by_seq(self) -> npt.NDArray[np.int64]:
        order: npt.NDArray[np.int64] = np.argsort(self.seq, kind="stable")
        return order

    def rows_of(self, seq: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """The row (time order) of each of the session's ``seq``."""
        wanted = np.asarray(seq, dtype=np.int64)
        order = self._by_seq
        at = np.clip(np.searchsorted(self.seq[order], wanted), 0, max(len(order) - 1, 0))
        if wanted.size and (not len(order) or not (self.seq[order][at] == wanted).all()):
            raise SourceError(Path(self.session), "the matches name scans the index does not hold")
        rows: npt.NDArray[np.int64] = order[at]
        return rows


def session_rows(session: str, table: pa.Table) -> SessionRows:
    """The keys and positions of a table :func:`read_session` returned."""
    position = np.stack(
        [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in "xyz"], axis=1
    ).reshape(-1, 3)
    return SessionRows(
        session=session,
        seq=table.column("seq").to_numpy().astype(np.int64),
        stamp_ns=table.column("stamp_ns").to_numpy().astype(np.int64),
        position=position,
    )


def descriptor_matrix(table: pa.Table) -> npt.NDArray[np.float32]:
    """[N, dim] float32, C-contiguous (what FAISS takes)."""
    dim = table.schema.field("descriptor").type.list_size
    flat = table.column("descriptor").combine_chunks().flatten().to_numpy()
    return np.ascontiguousarray(flat.reshape(-1, dim), dtype=np.float32)


def signature_shape(part: Path) -> tuple[int, int] | None:
    """(rows, columns) of the yaw signatures a part file keeps, or None without them."""
    shape = part_metadata(part).get("yaw_signature") or {}
    rows, columns = int(shape.get("rows", 0)), int(shape.get("columns", 0))
    return (rows, columns) if rows and columns else None


def retrieval_spec(part: Path) -> dict[str, Any] | None:
    """The retrieval method a part's descriptors name (None: squared L2 on the descriptors).

    Scan Context descriptors written before it was searched as published (flattened and
    L2-normalised, no method named) are refused: their ring keys would not be the method's.
    """
    descriptor = part_metadata(part).get("descriptor") or {}
    spec: dict[str, Any] | None = descriptor.get("retrieval")
    if spec is None and descriptor.get("model") == "scancontext":
        raise SourceError(part, "Scan Context descriptors of an older cvtstream (flattened "
                          "and L2-normalised, not searchable as published): index the logs "
                          "again")  # fmt: skip
    return spec


def signature_array(table: pa.Table, shape: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """[N, rows, columns] uint8 yaw signatures."""
    flat = table.column("yaw_signature").combine_chunks().flatten().to_numpy()
    return np.ascontiguousarray(flat.reshape(len(table), *shape), dtype=np.uint8)


def pose_matrices(
    table: pa.Table, prefix: str = ""
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """[N, 4, 4] poses from the ``x y z qx qy qz qw`` columns (named ``prefix + x``...), the
    identity where a row has none, and which rows have one: all seven values finite and a
    quaternion that is not zero (normalised here)."""
    names = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    values = np.stack(
        [table.column(prefix + n).to_numpy(zero_copy_only=False).astype(np.float64) for n in names],
        axis=1,
    ).reshape(-1, 7)
    ok = np.isfinite(values).all(axis=1)
    ok[ok] = np.linalg.norm(values[ok, 3:], axis=1) > 0
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    if ok.any():
        poses[ok, :3, :3] = rotations_from_quats(values[ok, 3:])
        poses[ok, :3, 3] = values[ok, :3]
    return poses, ok
