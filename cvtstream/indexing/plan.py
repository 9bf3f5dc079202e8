"""Units of indexing work: one per (log, point cloud topic, part of the log).

A unit is what one worker does in one go and what the manifest records as done. Large logs
are cut at chunk boundaries into parts of about ``split_bytes`` compressed bytes, so two
workers can share one log; scans are numbered as in the whole log whatever part reads them
(see :class:`~cvtstream.sources.scans.ScanReader`).

A log with several point cloud topics (a vehicle with several LiDARs) gives one session per
topic, named ``<session>@<topic>`` with the topic's slashes as dots (``drive@ouster.front.points``
for ``/ouster/front/points``): a scan's key stays (session, seq) everywhere downstream, and
each sensor is matched against its own kind. ``--topic`` picks one and keeps the plain name.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cvtstream.errors import CvtstreamError
from cvtstream.sources.discovery import LogFile, expand_paths, topic_session
from cvtstream.sources.logs import AnyLog, open_log
from cvtstream.sources.mcap_log import ChunkSpan
from cvtstream.sources.messages import POINT_CLOUD_SCHEMAS
from cvtstream.store.logs import stored_log_path

__all__ = ["DEFAULT_SPLIT_BYTES", "Plan", "Unit", "fingerprint", "plan_units"]

DEFAULT_SPLIT_BYTES = 256 * 1024 * 1024
_PROBE = 1024 * 1024


@dataclass(frozen=True)
class Unit:
    """One piece of work: scans of ``topic`` (None: every cloud topic) with log time in
    [start_ns, end_ns) (None: open) of one log. ``log`` is the log as the index stores it
    (relative to the index folder, see :mod:`cvtstream.store.logs`), ``path`` where it is read
    now."""

    id: str
    log: str
    session: str
    topic: str | None
    start_ns: int | None
    end_ns: int | None
    part: int
    parts: int
    expected_scans: int | None
    fingerprint: str
    path: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def record(self) -> dict[str, Any]:
        """What the manifest keeps: everything but ``path``, which says where the log was
        read, not where it is once the fleet moves."""
        out = self.as_dict()
        del out["path"]
        return out


@dataclass
class Plan:
    """The units of a set of inputs, and the inputs that gave none (with why)."""

    units: list[Unit]
    failed: list[str]  # inputs that could not be read at all
    empty: list[str]  # logs without point clouds: reported, not failures


def fingerprint(path: Path) -> str:
    """Size plus the first and last MiB: cheap, and changes whenever a recorder appends to a
    log, rewrites it or a copy is cut short (the summary and footer live at the end). A rosbag2
    folder is fingerprinted over its files, in name order."""
    digest = hashlib.sha256()
    if path.is_dir():
        for part in sorted(p for p in path.iterdir() if p.is_file()):
            digest.update(f"{part.name}\0{fingerprint(part)}\0".encode())
        return digest.hexdigest()[:32]
    size = path.stat().st_size
    digest.update(str(size).encode())
    with path.open("rb") as f:
        digest.update(f.read(_PROBE))
        if size > _PROBE:
            f.seek(max(size - _PROBE, _PROBE))
            digest.update(f.read(_PROBE))
    return digest.hexdigest()[:32]


def _unit_id(log: str, topic: str | None, start: int | None, end: int | None) -> str:
    key = f"{log}\0{topic}\0{start}\0{end}".encode()
    return hashlib.sha256(key).hexdigest()[:20]


def _splits(
    spans: list[ChunkSpan] | None, split_bytes: int
) -> list[tuple[int | None, int | None, list[ChunkSpan] | None]]:
    """Log-time ranges cut at chunk starts, each about ``split_bytes`` compressed."""
    if not spans or sum(s.compressed_bytes for s in spans) <= split_bytes:
        return [(None, None, spans)]
    groups: list[list[ChunkSpan]] = [[]]
    size = 0
    for span in spans:
        if groups[-1] and size + span.compressed_bytes > split_bytes:
            groups.append([])
            size = 0
        groups[-1].append(span)
        size += span.compressed_bytes
    out: list[tuple[int | None, int | None, list[ChunkSpan] | None]] = []
    for k, group in enumerate(groups):
        start = None if k == 0 else group[0].start_ns
        end = groups[k + 1][0].start_ns if k + 1 < len(groups) else None
        out.append((start, end, group))
    return out


def _cloud_topics(mcap: AnyLog) -> list[str] | None:
    """Point cloud topics the summary names; None without a summary (read to find out)."""
    if mcap.summary is None or mcap.mode != "indexed":
        return None
    schemas = mcap.summary.schemas
    return sorted(
        {
            c.topic
            for c in mcap.summary.channels.values()
            if c.schema_id in schemas and schemas[c.schema_id].name in POINT_CLOUD_SCHEMAS
        }
    )


def plan_units(
    paths: Iterable[str | Path],
    *,
    topic: str | None = None,
    session: str | None = None,
    split_bytes: int = DEFAULT_SPLIT_BYTES,
    start_ns: int | None = None,
    end_ns: int | None = None,
    index_dir: str | Path | None = None,
) -> Plan:
    """The units for files, folders and globs, in input order; ``start_ns``/``end_ns`` keep
    the scans of that log time only (start inclusive, end exclusive), as ``read_scans``.
    With ``index_dir``, a unit's ``log`` (and id) is the log's path as that index stores it;
    without, its absolute path."""
    logs, missing = expand_paths(list(paths))
    plan = Plan(units=[], failed=[str(e) for e in missing], empty=[])
    window = (start_ns, end_ns)
    for logfile in logs:
        try:
            plan.units.extend(
                _log_units(logfile, topic, session, split_bytes, plan, window, index_dir)
            )
        except CvtstreamError as exc:
            plan.failed.append(str(exc))
        except OSError as exc:
            plan.failed.append(f"{logfile.path}: cannot read: {exc.strerror or exc}")
    return plan


def _within(
    start: int | None, end: int | None, window: tuple[int | None, int | None]
) -> tuple[int | None, int | None] | None:
    """A part's log-time range cut to the window; None when nothing is left."""
    lo = start if window[0] is None else (window[0] if start is None else max(start, window[0]))
    hi = end if window[1] is None else (window[1] if end is None else min(end, window[1]))
    return None if lo is not None and hi is not None and lo >= hi else (lo, hi)


def _log_units(
    logfile: LogFile,
    topic: str | None,
    session: str | None,
    split_bytes: int,
    plan: Plan,
    window: tuple[int | None, int | None] = (None, None),
    index_dir: str | Path | None = None,
) -> list[Unit]:
    path = logfile.path.resolve()
    log = stored_log_path(path, index_dir) if index_dir is not None else str(path)
    mcap = open_log(path)
    found = _cloud_topics(mcap)
    if found is not None and not found:
        plan.empty.append(f"{path}: no point cloud topics")
        return []
    if topic is not None:
        if found is not None and topic not in found:
            plan.empty.append(f"{path}: no point clouds on {topic} (has {', '.join(found)})")
            return []
        topics: list[str | None] = [topic]
    else:
        topics = list(found) if found is not None else [None]
    digest = fingerprint(path)
    splits = _splits(mcap.chunk_spans(), split_bytes)
    base = session or logfile.session
    several = len(topics) > 1
    units = []
    for t in topics:
        for k, (part_start, part_end, spans) in enumerate(splits):
            cut = _within(part_start, part_end, window)
            if cut is None or (
                spans
                and _within(
                    min(c.start_ns for c in spans), max(c.end_ns for c in spans) + 1, window
                )
                is None
            ):
                continue  # this part of the log lies outside the window
            start, end = cut
            whole = (start, end) == (part_start, part_end)
            expected = (
                None if spans is None or t is None or not whole
                else sum(s.messages.get(t, 0) for s in spans)
            )  # fmt: skip
            units.append(
                Unit(
                    id=_unit_id(log, t, start, end),
                    log=log,
                    session=topic_session(base, t) if several and t is not None else base,
                    topic=t,
                    start_ns=start,
                    end_ns=end,
                    part=k,
                    parts=len(splits),
                    expected_scans=expected,
                    fingerprint=digest,
                    path=str(path),
                )
            )
    return units
