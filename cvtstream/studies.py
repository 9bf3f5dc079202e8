"""Studies that need the scans again, not only the tables: Recall@1 under query rotation.

The paper's yaw study (Section IV-E): every query scan is turned by an angle about the sensor's
vertical axis, projected and embedded again with the index's own model and projection, and
matched against the database; Recall@1 per angle shows whether the descriptor is
yaw-invariant. The scans are read back from the logs the index names, streaming, one batch
at a time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cvtstream.descriptors import Embedding
from cvtstream.errors import ConfigError
from cvtstream.evaluation.ground_truth import SpatialIndex
from cvtstream.evaluation.types import Pair, Report, YawStudy
from cvtstream.indexing.spec import IndexSpec
from cvtstream.retrieval import FleetIndex, load_sessions
from cvtstream.retrieval.matching import nearest
from cvtstream.sources.pose_source import NoPoses
from cvtstream.sources.scans import read_scans
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_log

__all__ = ["parse_angles", "rotation_study", "with_yaw_study"]


def parse_angles(text: str) -> list[float]:
    """``start:stop:step`` degrees (stop excluded), as ``0:360:30``; or a comma list."""
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if step <= 0 or stop <= start:
                raise ValueError
            return [float(a) for a in np.arange(start, stop, step)]
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"angles must be start:stop:step or a comma list, not {text!r}") from None


def _turn(points: np.ndarray, degrees: float) -> np.ndarray:
    """The cloud the sensor would have measured turned by ``degrees`` (counter-clockwise)."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    out = points.copy()
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    out[:, 0] = c * x + s * y
    out[:, 1] = -s * x + c * y
    return out


def _top1_hits(
    embedding: Embedding,
    fleet: FleetIndex,
    db: str,
    pending: list[tuple[int, np.ndarray]],
    query_xyz: np.ndarray,
    radius: float,
    hits: np.ndarray,
) -> None:
    """Embed a batch of (query row, turned cloud) and mark whose top-1 is a true match."""
    desc = embedding.embed([cloud for _, cloud in pending])
    found, _ = nearest(fleet, np.ascontiguousarray(desc, dtype=np.float32), 1, fleet.ranges([db]))
    for (i, _), j in zip(pending, found.ids[:, 0], strict=True):
        gap = float(np.linalg.norm(fleet.rows["xyz"][j] - query_xyz[i])) if j >= 0 else np.inf
        hits[i] = bool(np.isfinite(gap) and gap <= radius)


def rotation_study(
    index_dir: str | Path,
    *,
    db: str,
    query: str,
    angles: Sequence[float],
    radius: float,
    batch: int = 8,
    backend: str = "auto",
    logs: str | Path | None = None,
) -> YawStudy:
    """Recall@1 of ``query`` against ``db`` with every query scan turned by each angle, embedded
    again by the index's own model (on ``backend``: the index does not record one, since both
    give descriptors within the same bound). The scans are read from the logs the index names
    (under ``logs``, the folder holding them now, when given)."""
    root = Path(index_dir)
    embedding = IndexSpec.of_index(root, backend).load()
    base, q = load_sessions(root, [db, query])
    fleet = FleetIndex.open(root)  # exact search, ranked as match ranks (as released)
    has = SpatialIndex(base.position).any_within(q.position, radius)
    table = read_session(IndexDir(root).sessions()[query], ["log", "topic", "seq"])  # as loaded
    keys = list(zip(*(table.column(c).to_pylist() for c in ("log", "topic", "seq")), strict=True))
    row_of = {key: i for i, key in enumerate(keys)}
    paths = {log: str(resolve_log(log, root, logs)) for log in sorted({k[0] for k in keys})}
    stored = {path: log for log, path in paths.items()}  # a scan names the file it came from
    topics = {topic for _, topic, _ in keys}
    topic = next(iter(topics)) if len(topics) == 1 else None  # a session per topic: read one
    recall = []
    for angle in angles:
        hits = np.zeros(len(q), dtype=bool)
        pending: list[tuple[int, np.ndarray]] = []
        for scan in read_scans(list(paths.values()), topic=topic, session=query, poses=NoPoses()):
            row = row_of.get((stored.get(scan.log, scan.log), scan.topic, scan.seq))
            if row is None:
                continue
            pending.append((row, _turn(scan.points, angle)))
            if len(pending) == batch:
                _top1_hits(embedding, fleet, db, pending, q.position, radius, hits)
                pending = []
        if pending:
            _top1_hits(embedding, fleet, db, pending, q.position, radius, hits)
        recall.append(float(hits[has].mean()) if has.any() else None)
    return YawStudy(angles_deg=[float(a) for a in angles], recall_at_1=recall)


def with_yaw_study(
    report: Report,
    index_dir: str | Path,
    angles: Sequence[float],
    *,
    backend: str = "auto",
    on_pair: Callable[[Pair], None] | None = None,
    logs: str | Path | None = None,
) -> Report:
    """``report`` with the yaw study of each of its cross pairs (``on_pair`` is told of each
    before it runs), judged by the report's radius."""
    studies = {}
    for i, pair in enumerate(report.pairs):
        if pair.mode == "cross":
            if on_pair is not None:
                on_pair(pair)
            studies[i] = rotation_study(index_dir, db=pair.db, query=pair.query, angles=angles,
                                        radius=report.radius_m, backend=backend,
                                        logs=logs)  # fmt: skip
    return report.with_yaw_studies(studies)
