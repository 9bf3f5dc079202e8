"""Reading a log by its sound summary: only the chunks a request needs, one at a time, merged
into log-time order through a heap only where chunks overlap in time."""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from pathlib import Path

from mcap.records import ChunkIndex

from cvtstream.sources.mcap_log.chunks import chunk_messages
from cvtstream.sources.mcap_log.damage import DamageLog
from cvtstream.sources.mcap_log.records import LogMessage
from cvtstream.sources.mcap_log.summary import Summary

__all__ = ["indexed_messages"]


def indexed_messages(
    path: Path,
    summary: Summary,
    wanted: set[str] | None,
    start_ns: int | None,
    end_ns: int | None,
    limit: int,
    damage: DamageLog,
) -> Iterator[LogMessage]:
    """Messages of the chunks that can hold ``wanted`` topics in ``[start_ns, end_ns)``, in
    log-time order; the caller filters the messages themselves."""
    schemas = dict(summary.schemas)
    channels = dict(summary.channels)
    wanted_ids = (
        {c.id for c in channels.values() if c.topic in wanted} if wanted is not None else None
    )

    def needed(index: ChunkIndex) -> bool:
        if start_ns is not None and index.message_end_time < start_ns:
            return False
        if end_ns is not None and index.message_start_time >= end_ns:
            return False
        # Without message indexes a chunk's channels are unknown: it must be read.
        if wanted_ids is not None and index.message_index_offsets:
            return not wanted_ids.isdisjoint(index.message_index_offsets)
        return True

    chunks = sorted(
        (c for c in summary.chunk_indexes if needed(c)),
        key=lambda c: (c.message_start_time, c.chunk_start_offset),
    )
    heap: list[tuple[int, int, int, LogMessage]] = []
    next_chunk = 0
    with path.open("rb") as f:
        while next_chunk < len(chunks) or heap:
            while next_chunk < len(chunks) and (
                not heap or chunks[next_chunk].message_start_time <= heap[0][0]
            ):
                index = chunks[next_chunk]
                f.seek(index.chunk_start_offset + 9)
                body = f.read(index.chunk_length - 9)
                for position, msg in enumerate(
                    chunk_messages(body, index.chunk_start_offset, schemas, channels, limit, damage)
                ):
                    heapq.heappush(heap, (msg.log_time, next_chunk, position, msg))
                next_chunk += 1
            if heap:
                yield heapq.heappop(heap)[3]
