"""Scans read back out of their logs by the index's keys: what verification and views need.

An index row names a scan by (log, topic, seq) and keeps its log time and header stamp. Reading
one back seeks by log time through the MCAP chunk index, so a few scans of a long log cost a
few chunks, not a pass. Scans close in log time are read in one window. Every scan asked for
gets either its points or the one-line reason it cannot be had (the log moved, was damaged or
rewritten since it was indexed); the caller decides what an unreadable scan means.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.errors import CvtstreamError, MessageDecodeError
from cvtstream.sources.logs import open_log
from cvtstream.sources.messages import POINT_CLOUD_SCHEMAS, MessageDecoder, decode_cloud

__all__ = ["ScanRef", "Unreadable", "read_back"]

#: Scans this close in log time are read in one window (a 10 Hz sensor: 20 sweeps).
WINDOW_NS = 2_000_000_000


@dataclass(frozen=True)
class ScanRef:
    """Where an indexed scan lives, as the descriptor table records it."""

    log: str
    topic: str
    seq: int
    stamp_ns: int
    log_time_ns: int


@dataclass(frozen=True)
class Unreadable:
    """Why a scan could not be read back (one line, naming the log)."""

    reason: str


Points = npt.NDArray[np.float32]


def read_back(refs: Sequence[ScanRef]) -> list[Points | Unreadable]:
    """Each scan's points (float32 [N, C], x, y, z first, in the sensor frame) or why not,
    in the order asked. Each log is opened once."""
    out: list[Points | Unreadable | None] = [None] * len(refs)
    by_log: dict[tuple[str, str], list[int]] = defaultdict(list)
    for i, ref in enumerate(refs):
        if not ref.log:  # descriptors imported without their logs (cvtstream import)
            out[i] = Unreadable(f"#{ref.seq}: the index names no log for this scan (its "
                                "descriptors were imported without their logs)")  # fmt: skip
            continue
        by_log[(ref.log, ref.topic)].append(i)
    for (path, topic), wanted in by_log.items():
        for i, got in zip(wanted, _read_log(path, topic, [refs[i] for i in wanted]), strict=True):
            out[i] = got
    return [x if x is not None else Unreadable("not read") for x in out]


def _windows(refs: Sequence[ScanRef]) -> list[list[int]]:
    """Indexes of ``refs`` in log-time order, cut where the gap exceeds ``WINDOW_NS``."""
    order = sorted(range(len(refs)), key=lambda i: refs[i].log_time_ns)
    groups: list[list[int]] = []
    for i in order:
        if groups and refs[i].log_time_ns - refs[groups[-1][-1]].log_time_ns <= WINDOW_NS:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _read_log(path: str, topic: str, refs: Sequence[ScanRef]) -> list[Points | Unreadable]:
    found: list[Points | Unreadable | None] = [None] * len(refs)
    if not Path(path).is_file():
        return [Unreadable(f"{path}: log not found (moved or deleted since it was indexed)")] * len(
            refs
        )
    try:
        mcap = open_log(path)
        decoder = MessageDecoder()
        for group in _windows(refs):
            at: dict[int, list[int]] = defaultdict(list)
            for i in group:
                at[refs[i].log_time_ns].append(i)
            start, end = refs[group[0]].log_time_ns, refs[group[-1]].log_time_ns + 1
            for msg in mcap.messages(topics=[topic], start_ns=start, end_ns=end):
                schema = msg.schema.name if msg.schema is not None else ""
                if msg.log_time not in at or schema not in POINT_CLOUD_SCHEMAS:
                    continue
                for i in at[msg.log_time]:
                    if found[i] is None:
                        found[i] = _decode(path, refs[i], schema, decoder, msg)
    except (CvtstreamError, OSError) as exc:
        reason = str(exc) if str(exc).startswith(path) else f"{path}: {exc}"
        return [f if f is not None else Unreadable(reason) for f in found]
    why = (f"the log is damaged ({mcap.damage[0]})" if mcap.damage
           else "the log changed since it was indexed")  # fmt: skip
    return [
        f if f is not None
        else Unreadable(f"{path}: no {topic} scan at log time {r.log_time_ns} (#{r.seq}): {why}")
        for f, r in zip(found, refs, strict=True)
    ]  # fmt: skip


def _decode(
    path: str, ref: ScanRef, schema: str, decoder: MessageDecoder, msg: object
) -> Points | Unreadable:
    where = f"{path}: {ref.topic} #{ref.seq} (log time {ref.log_time_ns})"
    try:
        stamp, _, decoded = decode_cloud(schema, decoder.decode(msg))  # type: ignore[arg-type]
    except MessageDecodeError as exc:
        return Unreadable(f"{where}: {exc}")
    if stamp != ref.stamp_ns:
        return Unreadable(f"{where}: stamp {stamp}, but the index says {ref.stamp_ns}: the log "
                          "changed since it was indexed")  # fmt: skip
    points: Points = decoded.points
    return points
