"""The work of one unit: read its scans, project them, embed them in batches, return rows.

Reading and projecting run in a helper thread one batch ahead of the model (numpy, zstd and
torch release the GIL for their heavy parts, so the two overlap on two cores); the queue
between them holds two batches, so a slow model holds the reader back instead of letting it
buffer the log.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cvtstream.descriptors import Embedding
from cvtstream.descriptors.base import SIGNATURE_ROWS
from cvtstream.errors import SourceError
from cvtstream.geometry import matrix_to_quat
from cvtstream.indexing.plan import Unit
from cvtstream.indexing.spec import IndexSpec
from cvtstream.models.base import PlaceModel
from cvtstream.sources.read_report import LogReport
from cvtstream.sources.scans import Scan, read_scans
from cvtstream.store.schema import SCHEMA_VERSION, table_schema

__all__ = ["DescriptorJob", "UnitOutput", "embed_unit", "release_memory"]


@dataclass
class DescriptorJob:
    """What a worker holds: the settings, the descriptor they load (made once per worker), and
    how its rows are written."""

    spec: IndexSpec
    embedding: Embedding

    @classmethod
    def load(cls, spec: IndexSpec) -> DescriptorJob:
        return cls(spec, spec.load())

    @property
    def model(self) -> PlaceModel:
        return self.embedding.model

    @property
    def schema(self) -> pa.Schema:
        signature = SIGNATURE_ROWS * self.embedding.signature_columns
        return table_schema("descriptors", dim=self.model.dim, signature=signature)

    def identity(self) -> dict[str, Any]:
        """What must be equal for two runs' descriptors to share a table."""
        meta = self.model.metadata
        keep = ("model", "dim", "input_shape", "weights_sha256", "random_seed", "bev_head",
                "retrieval")  # fmt: skip
        return {
            "schema": {"table": "descriptors", "version": SCHEMA_VERSION},
            "descriptor": {k: meta.get(k) for k in keep},
            "projection": self.embedding.projection,
        }

    def metadata(self) -> dict[str, Any]:
        from cvtstream import __version__

        return {
            "schema": {"table": "descriptors", "version": SCHEMA_VERSION},
            "tool_version": __version__,
            "descriptor": self.model.metadata,
            "projection": self.embedding.projection,
            "yaw_signature": self.embedding.yaw_signature(),
        }


@dataclass
class UnitOutput:
    """One unit's rows (in scan order) and what reading its log found."""

    unit: Unit
    table: pa.Table
    report: LogReport


_END = object()
_TRIM_EVERY = 8  # batches


@functools.cache
def _libc_trim() -> Callable[[], None]:
    """glibc's malloc_trim(0), or a no-op where there is none (macOS, musl)."""
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return lambda: None

    def run() -> None:
        trim(0)

    return run


def release_memory() -> None:
    """Give freed heap back to the system. Scans, images and activations are megabytes each
    and vary in size, so glibc's heap fragments and a long run's RSS creeps up (measured:
    +330 MB over 1,200 scans); trimming every few batches keeps it flat at a cost within
    the noise. Arrow's own pool is asked to let go too."""
    pa.default_memory_pool().release_unused()
    _libc_trim()()


def _batches(scans: Iterator[Scan], size: int, images: Callable[..., np.ndarray]) -> Iterator[Any]:
    """(scans, images) batches made in a helper thread, at most two ahead."""
    out: queue.Queue[Any] = queue.Queue(maxsize=2)
    stop = threading.Event()

    def produce() -> None:
        try:
            batch: list[Scan] = []
            for scan in scans:
                if stop.is_set():
                    return
                batch.append(scan)
                if len(batch) == size:
                    out.put((batch, images([s.points for s in batch])))
                    batch = []
            if batch:
                out.put((batch, images([s.points for s in batch])))
            out.put(_END)
        except BaseException as exc:  # handed to the consumer, raised there
            out.put(exc)

    thread = threading.Thread(target=produce, name="cvtstream-reader", daemon=True)
    thread.start()
    try:
        while True:
            item = out.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            with contextlib.suppress(queue.Empty):
                out.get(timeout=0.1)


def _rows(
    unit: Unit,
    scans: list[Scan],
    descriptors: np.ndarray,
    signatures: np.ndarray,
    schema: pa.Schema,
) -> pa.Table:
    n = len(scans)
    pose = np.full((n, 7), np.nan)
    has = np.zeros(n, dtype=bool)
    for i, scan in enumerate(scans):
        if scan.pose is not None:
            q, t = matrix_to_quat(scan.pose)
            pose[i, :3], pose[i, 3:] = t, q
            has[i] = True
    columns: dict[str, Any] = {
        "session": [s.session for s in scans],
        "log": [unit.log] * n,
        "topic": [s.topic for s in scans],
        "seq": [s.seq for s in scans],
        "stamp_ns": [s.stamp_ns for s in scans],
        "log_time_ns": [s.log_time_ns for s in scans],
        "frame_id": [s.frame_id for s in scans],
        "num_points": [s.num_points for s in scans],
    }
    for k, name in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
        columns[name] = pa.array(pose[:, k], mask=~has)
    dim = descriptors.shape[1]
    flat = pa.array(np.ascontiguousarray(descriptors, dtype=np.float32).reshape(-1))
    columns["descriptor"] = pa.FixedSizeListArray.from_arrays(flat, dim)
    columns["yaw_signature"] = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(signatures).reshape(-1)), signatures.shape[1]
    )
    return pa.Table.from_pydict(columns, schema=schema)


def embed_unit(
    unit: Unit, job: DescriptorJob, progress: Callable[[int], None] | None = None
) -> UnitOutput:
    """Read, project and embed one unit; rows come back as one table (scan order)."""
    spec = job.spec
    reader = read_scans(
        [unit.path],
        topic=unit.topic,
        session=unit.session,
        start_ns=unit.start_ns,
        end_ns=unit.end_ns,
        poses=spec.poses,
        world_frame=spec.world_frame,
        quiet=True,  # the run lists every problem once, at its end
    )
    schema = job.schema
    tables = []
    topics: set[str] = set()
    batches = _batches(iter(reader), spec.batch_size, job.embedding.images)
    for n, (scans, images) in enumerate(batches):
        topics.update(s.topic for s in scans)
        if unit.topic is None and len(topics) > 1:  # no summary said so when it was planned
            raise SourceError(
                Path(unit.path), f"point clouds on several topics ({', '.join(sorted(topics))}) "
                "and no summary to plan one session per topic by: pass --topic, once per topic",
            )  # fmt: skip
        signatures = job.embedding.signatures([s.points for s in scans], images)
        tables.append(_rows(unit, scans, job.model.embed(images), signatures, schema))
        del images
        if progress is not None:
            progress(len(scans))
        if n % _TRIM_EVERY == _TRIM_EVERY - 1:
            release_memory()
    table = pa.concat_tables(tables) if tables else schema.empty_table()
    logs = reader.report.logs
    report = logs[0] if logs else LogReport(unit.path, unit.session, error="log was not read")
    release_memory()
    return UnitOutput(unit, table, report)
