"""The summary section: found through the footer, trusted only when sound (its CRC, every
channel's schema, chunk indexes that point at chunks), and what it tells without reading data."""

from __future__ import annotations

import itertools
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, ChunkIndex, Schema, Statistics

from cvtstream.sources.mcap_log.damage import Damage, DamagedRecord
from cvtstream.sources.mcap_log.records import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_FOOTER,
    OP_SCHEMA,
    OP_STATISTICS,
    RECORD_HEADER,
    crc32,
    iter_records,
    opcode_name,
    parse,
)

__all__ = ["ChunkSpan", "Summary", "SummaryCheck", "check_summary", "chunk_spans"]

FOOTER_LEN = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


@dataclass(frozen=True)
class ChunkSpan:
    """One chunk as the summary describes it: where, when, how big, how many of each topic."""

    start_ns: int
    end_ns: int
    offset: int
    compressed_bytes: int
    messages: dict[str, int]


@dataclass
class Summary:
    """What a sound summary section says: enough to plan reading without touching the data."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    statistics: Statistics | None = None


@dataclass
class SummaryCheck:
    """A log's summary, if it has a usable one, and why not otherwise."""

    summary: Summary | None = None
    #: Why the summary is not used (informational: a log may simply have none).
    problem: str | None = None
    #: Set when a summary exists but cannot be trusted: that is damage, not a choice.
    damage: Damage | None = None
    #: Chunks whose record header is damaged but whose summary entry (CRC-checked) is sound:
    #: they are read by the summary's bounds, and reported.
    header_damage: list[Damage] = field(default_factory=list)
    verified: bool = False  # the summary CRC was there and matched
    footer_missing: bool = False
    #: The summary can plan the reading: the indexed strategy may be used.
    indexable: bool = False

    def damaged(self, offset: int, reason: str) -> None:
        self.problem = reason
        self.damage = Damage(offset, reason, stopped=False)


def check_summary(path: Path, size: int, limit: int) -> SummaryCheck:
    """Read the summary of the MCAP file ``path`` (``size`` bytes) and decide whether it can
    be trusted; a section over ``limit`` bytes is not read."""
    check = SummaryCheck()
    _load(check, path, size, limit)
    check.indexable = _indexable(check, path, size)
    return check


def _load(check: SummaryCheck, path: Path, size: int, limit: int) -> None:
    if size < len(MAGIC) * 2 + FOOTER_LEN:
        check.problem = "file too short for a footer"
        return
    with path.open("rb") as f:
        f.seek(size - len(MAGIC) - FOOTER_LEN)
        tail = f.read(FOOTER_LEN + len(MAGIC))
        if tail[-len(MAGIC) :] != MAGIC:
            check.problem = "no footer magic at the end (truncated or garbage appended)"
            check.footer_missing = True
            return
        opcode, length = RECORD_HEADER.unpack_from(tail, 0)
        if opcode != OP_FOOTER or length != 20:
            check.problem = "no footer record before the end magic"
            return
        summary_start, _offset_start, summary_crc = struct.unpack_from("<QQI", tail, 9)
        if summary_start == 0:
            check.problem = "no summary section"
            return
        footer_at = size - len(MAGIC) - FOOTER_LEN
        if not len(MAGIC) <= summary_start <= footer_at:
            check.damaged(
                footer_at, f"footer points at summary offset {summary_start}, outside the file"
            )
            return
        if footer_at - summary_start > limit:
            check.problem = "summary section larger than the record size limit"
            return
        f.seek(summary_start)
        section = f.read(footer_at - summary_start)
    if summary_crc != 0:
        # The CRC covers the summary section and the footer up to the crc field itself.
        crc = crc32(tail[: 9 + 16], crc32(section))
        if crc != summary_crc:
            check.damaged(summary_start, "summary CRC mismatch; summary ignored")
            return
        check.verified = True
    summary = Summary()
    try:
        for offset, opcode, body in iter_records(section, summary_start):
            if opcode == OP_SCHEMA:
                schema = parse(Schema, body, offset)
                summary.schemas[schema.id] = schema
            elif opcode == OP_CHANNEL:
                channel = parse(Channel, body, offset)
                summary.channels[channel.id] = channel
            elif opcode == OP_CHUNK_INDEX:
                summary.chunk_indexes.append(parse(ChunkIndex, body, offset))
            elif opcode == OP_STATISTICS:
                summary.statistics = parse(Statistics, body, offset)
    except DamagedRecord as exc:
        check.damaged(exc.offset, f"summary damaged ({exc.reason}); summary ignored")
        return
    check.summary = summary


def _indexable(check: SummaryCheck, path: Path, size: int) -> bool:
    summary = check.summary
    if summary is None or not summary.chunk_indexes:
        return False
    for channel in summary.channels.values():
        if channel.schema_id != 0 and channel.schema_id not in summary.schemas:
            check.problem = (
                f"summary lists channel {channel.id} but not its schema {channel.schema_id}"
            )
            return False
    # A summary that lies about chunk offsets is caught here, before anything is yielded.
    # A few chunks whose own header is damaged do not discredit a CRC-checked summary:
    # those chunks are read by the summary's bounds (their body has its own CRC).
    mismatched: list[Damage] = []
    with path.open("rb") as f:
        for index in summary.chunk_indexes:
            start, length = index.chunk_start_offset, index.chunk_length
            if start < len(MAGIC) or start + length > size or length < 9:
                check.damaged(
                    start, "summary's chunk index points outside the file; summary ignored"
                )
                return False
            f.seek(start)
            opcode, body_len = RECORD_HEADER.unpack(f.read(9))
            if opcode != OP_CHUNK or body_len + 9 != length:
                mismatched.append(
                    Damage(
                        start,
                        f"Chunk record header damaged ({opcode_name(opcode)}, length "
                        f"{body_len}); read by the summary's chunk index",
                        stopped=False,
                    )
                )
    if mismatched and not (check.verified and 2 * len(mismatched) < len(summary.chunk_indexes)):
        check.damaged(
            mismatched[0].offset or 0,  # always set: these are MCAP records
            "summary's chunk index does not point at a chunk; summary ignored",
        )
        return False
    check.header_damage = sorted(mismatched, key=lambda d: d.offset or 0)
    return True


def chunk_spans(summary: Summary) -> list[ChunkSpan] | None:
    """The chunks in log-time order with their message counts per topic, from the summary
    alone (message index lengths give the counts; nothing is decompressed).

    None when that cannot be trusted: a chunk without message indexes, or chunks that overlap
    in time (then a time range is not a chunk range).
    """
    channels = summary.channels
    spans = []
    for index in sorted(
        summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)
    ):
        offsets = sorted(index.message_index_offsets.items(), key=lambda kv: kv[1])
        if not offsets and index.uncompressed_size > 0:
            return None
        end = index.chunk_start_offset + index.chunk_length + index.message_index_length
        counts: dict[str, int] = {}
        for k, (channel_id, offset) in enumerate(offsets):
            stop = offsets[k + 1][1] if k + 1 < len(offsets) else end
            entries, rest = divmod(stop - offset - 15, 16)  # header 9, id 2, length 4
            channel = channels.get(channel_id)
            if rest or entries < 0 or channel is None:
                return None
            counts[channel.topic] = counts.get(channel.topic, 0) + entries
        spans.append(
            ChunkSpan(
                index.message_start_time,
                index.message_end_time,
                index.chunk_start_offset,
                index.compressed_size,
                counts,
            )
        )
    if any(a.end_ns >= b.start_ns for a, b in itertools.pairwise(spans)):
        return None
    return spans
