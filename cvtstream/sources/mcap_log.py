"""MCAP container reading that never loads a whole log and never gives up on a damaged one.

Two strategies, chosen per file:

* ``indexed``: the summary is sound (CRC, chunk indexes pointing at chunks, every channel's
  schema present). Chunks are decompressed one at a time in log-time order, merged through a
  heap only where chunks overlap in time.
* ``stream``: no summary, an unusable one, or damage. A record-by-record scan of the data
  section that skips what it cannot trust (a chunk with a bad CRC, an unknown record) and stops
  at the first record whose framing is broken (truncation, garbage), saying where and why.

The mcap package's own readers are not used for iteration: its indexed reader raises KeyError on
summaries without schemas, its ``log_time_order=False`` path decompresses the whole file first,
and a truncated file surfaces as a bare ``struct.error``. Its record classes are used for
parsing record bodies.
"""

from __future__ import annotations

import heapq
import io
import itertools
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, ChunkIndex, Schema, Statistics

from cvtstream.errors import NotMcapError, SourceError

try:  # ISA-L's CRC32 runs ~7x faster than zlib's; same polynomial, same values
    from isal.isal_zlib import crc32 as _crc32
except ImportError:  # pragma: no cover - isal ships wheels for the usual platforms
    from zlib import crc32 as _crc32

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
_MESSAGE_HEADER = struct.Struct("<HIQQ")
_CHUNK_FIXED = struct.Struct("<QQQI")
_FOOTER_LEN = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_COMPRESSIONS = (b"", b"zstd", b"lz4")
#: Bytes a chunk header needs for :meth:`McapLog._is_chunk_header`: record header, fixed
#: fields, name length, the longest name, records length.
_CHUNK_PROBE = 9 + 28 + 4 + 8 + 8

#: Records larger than this are refused rather than allocated (a damaged length field can
#: claim anything up to 2**64). Raise it for logs with bigger chunks or attachments.
MAX_RECORD_BYTES = 1 << 31

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_CHUNK_INDEX = 0x08
OP_STATISTICS = 0x0B
OP_DATA_END = 0x0F

_OPCODE_NAMES = {
    0x01: "Header",
    0x02: "Footer",
    0x03: "Schema",
    0x04: "Channel",
    0x05: "Message",
    0x06: "Chunk",
    0x07: "MessageIndex",
    0x08: "ChunkIndex",
    0x09: "Attachment",
    0x0A: "AttachmentIndex",
    0x0B: "Statistics",
    0x0C: "Metadata",
    0x0D: "MetadataIndex",
    0x0E: "SummaryOffset",
    0x0F: "DataEnd",
}


def opcode_name(opcode: int) -> str:
    return _OPCODE_NAMES.get(opcode, f"opcode 0x{opcode:02x}")


class _Damaged(Exception):
    """Internal: a record cannot be trusted. Carries the byte offset for the report."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


@dataclass(frozen=True)
class Damage:
    """One problem found in a log, where it is, and whether reading stopped there."""

    offset: int
    reason: str
    stopped: bool

    def __str__(self) -> str:
        what = "reading stopped" if self.stopped else "skipped"
        return f"byte {self.offset}: {self.reason} ({what})"


@dataclass(frozen=True)
class LogMessage:
    """One message with the channel and schema it belongs to; ``data`` is not decoded."""

    channel: Channel
    schema: Schema | None
    log_time: int
    publish_time: int
    sequence: int
    data: memoryview

    @property
    def topic(self) -> str:
        return self.channel.topic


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


def _parse(cls: Any, body: bytes | memoryview, offset: int) -> Any:
    """Parse a record body with the mcap record class; any failure is damage, never a crash."""
    try:
        return cls.read(ReadDataStream(io.BytesIO(bytes(body))))
    except Exception as exc:  # struct.error, EndOfFile, UnicodeDecodeError, ...
        detail = str(exc) or type(exc).__name__
        raise _Damaged(offset, f"malformed {cls.__name__} record ({detail})") from exc


class McapLog:
    """One MCAP file, read with bounded memory whatever state it is in.

    ``damage`` fills while ``messages()`` runs; ``mode`` says which strategy was used.
    """

    def __init__(self, path: str | Path, *, max_record_bytes: int = MAX_RECORD_BYTES) -> None:
        self.path = Path(path)
        self.max_record_bytes = max_record_bytes
        if self.path.is_dir():
            raise NotMcapError(self.path, "is a directory, not an MCAP file")
        try:
            self.size = self.path.stat().st_size
            with self.path.open("rb") as f:
                head = f.read(len(MAGIC))
        except OSError as exc:
            raise SourceError(self.path, f"cannot read: {exc.strerror or exc}") from exc
        if self.size == 0:
            raise NotMcapError(self.path, "empty file (0 bytes)")
        if head != MAGIC:
            raise NotMcapError(
                self.path, f"not an MCAP file (starts with {head[:8]!r}, expected MCAP magic)"
            )
        self.damage: list[Damage] = []
        self.summary: Summary | None = None
        #: Why the summary is not used (informational: a log may simply have none).
        self.summary_problem: str | None = None
        #: Set when a summary exists but cannot be trusted: that is damage, not a choice.
        self.summary_damage: Damage | None = None
        #: Chunks whose record header is damaged but whose summary entry (CRC-checked) is
        #: sound: they are read by the summary's bounds, and reported.
        self.header_damage: list[Damage] = []
        self._summary_verified = False
        self._orphans: tuple[int, int | None] = (0, None)  # messages on unknown channels
        self._footer_missing = False
        self._load_summary()
        self.mode = "indexed" if self._indexable() else "stream"

    # ----------------------------------------------------------------- summary
    def _load_summary(self) -> None:
        if self.size < len(MAGIC) * 2 + _FOOTER_LEN:
            self.summary_problem = "file too short for a footer"
            return
        with self.path.open("rb") as f:
            f.seek(self.size - len(MAGIC) - _FOOTER_LEN)
            tail = f.read(_FOOTER_LEN + len(MAGIC))
            if tail[-len(MAGIC) :] != MAGIC:
                self.summary_problem = "no footer magic at the end (truncated or garbage appended)"
                self._footer_missing = True
                return
            opcode, length = _RECORD_HEADER.unpack_from(tail, 0)
            if opcode != OP_FOOTER or length != 20:
                self.summary_problem = "no footer record before the end magic"
                return
            summary_start, _offset_start, summary_crc = struct.unpack_from("<QQI", tail, 9)
            if summary_start == 0:
                self.summary_problem = "no summary section"
                return
            footer_at = self.size - len(MAGIC) - _FOOTER_LEN
            if not len(MAGIC) <= summary_start <= footer_at:
                self._summary_damaged(
                    footer_at, f"footer points at summary offset {summary_start}, outside the file"
                )
                return
            if footer_at - summary_start > self.max_record_bytes:
                self.summary_problem = "summary section larger than the record size limit"
                return
            f.seek(summary_start)
            section = f.read(footer_at - summary_start)
        if summary_crc != 0:
            # The CRC covers the summary section and the footer up to the crc field itself.
            crc = _crc32(tail[: 9 + 16], _crc32(section))
            if crc != summary_crc:
                self._summary_damaged(summary_start, "summary CRC mismatch; summary ignored")
                return
            self._summary_verified = True
        summary = Summary()
        try:
            for offset, opcode, body in _iter_records(section, summary_start):
                if opcode == OP_SCHEMA:
                    schema = _parse(Schema, body, offset)
                    summary.schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = _parse(Channel, body, offset)
                    summary.channels[channel.id] = channel
                elif opcode == OP_CHUNK_INDEX:
                    summary.chunk_indexes.append(_parse(ChunkIndex, body, offset))
                elif opcode == OP_STATISTICS:
                    summary.statistics = _parse(Statistics, body, offset)
        except _Damaged as exc:
            self._summary_damaged(exc.offset, f"summary damaged ({exc.reason}); summary ignored")
            return
        self.summary = summary

    def _summary_damaged(self, offset: int, reason: str) -> None:
        self.summary_problem = reason
        self.summary_damage = Damage(offset, reason, stopped=False)

    def _indexable(self) -> bool:
        summary = self.summary
        if summary is None or not summary.chunk_indexes:
            return False
        for channel in summary.channels.values():
            if channel.schema_id != 0 and channel.schema_id not in summary.schemas:
                self.summary_problem = (
                    f"summary lists channel {channel.id} but not its schema {channel.schema_id}"
                )
                return False
        # A summary that lies about chunk offsets is caught here, before anything is yielded.
        # A few chunks whose own header is damaged do not discredit a CRC-checked summary:
        # those chunks are read by the summary's bounds (their body has its own CRC).
        mismatched: list[Damage] = []
        with self.path.open("rb") as f:
            for index in summary.chunk_indexes:
                start, length = index.chunk_start_offset, index.chunk_length
                if start < len(MAGIC) or start + length > self.size or length < 9:
                    self._summary_damaged(
                        start, "summary's chunk index points outside the file; summary ignored"
                    )
                    return False
                f.seek(start)
                opcode, body_len = _RECORD_HEADER.unpack(f.read(9))
                if opcode != OP_CHUNK or body_len + 9 != length:
                    mismatched.append(
                        Damage(
                            start,
                            f"Chunk record header damaged ({opcode_name(opcode)}, length "
                            f"{body_len}); read by the summary's chunk index",
                            stopped=False,
                        )
                    )
        if mismatched and not (
            self._summary_verified and 2 * len(mismatched) < len(summary.chunk_indexes)
        ):
            self._summary_damaged(
                mismatched[0].offset,
                "summary's chunk index does not point at a chunk; summary ignored",
            )
            return False
        self.header_damage = sorted(mismatched, key=lambda d: d.offset)
        return True

    def topics(self) -> dict[int, Channel]:
        """Channels known from the summary (empty for logs without one)."""
        return dict(self.summary.channels) if self.summary else {}

    def chunk_spans(self) -> list[ChunkSpan] | None:
        """The chunks in log-time order with their message counts per topic, from the summary
        alone (message index lengths give the counts; nothing is decompressed).

        None when that cannot be trusted: no usable summary, a chunk without message indexes,
        or chunks that overlap in time (then a time range is not a chunk range).
        """
        if self.mode != "indexed" or self.summary is None:
            return None
        channels = self.summary.channels
        spans = []
        for index in sorted(
            self.summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)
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

    # ---------------------------------------------------------------- messages
    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        """Messages with ``start_ns <= log_time < end_ns`` on ``topics`` (all when None).

        Indexed logs come in log-time order; stream-read logs in file order, each chunk's
        messages sorted by log time.
        """
        self.damage = [self.summary_damage] if self.summary_damage else []
        if self.mode == "indexed":
            self.damage.extend(self.header_damage)
        wanted = set(topics) if topics is not None else None
        source = (
            self._indexed(wanted, start_ns, end_ns) if self.mode == "indexed" else self._stream()
        )
        self._orphans = (0, None)
        for msg in source:
            if wanted is not None and msg.channel.topic not in wanted:
                continue
            if start_ns is not None and msg.log_time < start_ns:
                continue
            if end_ns is not None and msg.log_time >= end_ns:
                continue
            yield msg
        count, first = self._orphans
        if first is not None:
            self._report(
                first,
                f"{count} messages from here on are on channels never defined (their Channel "
                "records were in damaged or missing data); skipped",
                stopped=False,
            )

    def _report(self, offset: int, reason: str, *, stopped: bool) -> None:
        self.damage.append(Damage(offset, reason, stopped))

    def _orphan(self, offset: int) -> None:
        """A message on a channel never defined (its Channel record was in damaged data):
        counted, and reported once when reading ends."""
        count, first = self._orphans
        self._orphans = (count + 1, offset if first is None else first)

    def _indexed(
        self, wanted: set[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[LogMessage]:
        assert self.summary is not None
        summary = self.summary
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
        with self.path.open("rb") as f:
            while next_chunk < len(chunks) or heap:
                while next_chunk < len(chunks) and (
                    not heap or chunks[next_chunk].message_start_time <= heap[0][0]
                ):
                    index = chunks[next_chunk]
                    f.seek(index.chunk_start_offset + 9)
                    body = f.read(index.chunk_length - 9)
                    for position, msg in enumerate(
                        self._chunk_messages(body, index.chunk_start_offset, schemas, channels)
                    ):
                        heapq.heappush(heap, (msg.log_time, next_chunk, position, msg))
                    next_chunk += 1
                if heap:
                    yield heapq.heappop(heap)[3]

    def _stream(self) -> Iterator[LogMessage]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with self.path.open("rb") as f:
            f.seek(len(MAGIC))
            for offset, opcode, body in self._framed_records(f):
                try:
                    if opcode == OP_SCHEMA:
                        schema = _parse(Schema, body, offset)
                        schemas[schema.id] = schema
                    elif opcode == OP_CHANNEL:
                        channel = _parse(Channel, body, offset)
                        channels[channel.id] = channel
                    elif opcode == OP_MESSAGE:
                        msg = _message(body, offset, schemas, channels)
                        if msg is not None:
                            yield msg
                        else:
                            self._orphan(offset)
                    elif opcode == OP_CHUNK:
                        yield from sorted(
                            self._chunk_messages(body, offset, schemas, channels),
                            key=lambda m: m.log_time,
                        )
                    elif opcode in (OP_DATA_END, OP_FOOTER):
                        if self._footer_missing:
                            self._report(
                                offset,
                                "file ends after the data section without a footer (truncated "
                                "summary); every message was read",
                                stopped=False,
                            )
                        return  # summary records repeat what the data section held
                except _Damaged as exc:
                    self._report(exc.offset, exc.reason, stopped=False)

    def _framed_records(self, f: IO[bytes]) -> Iterator[tuple[int, int, memoryview]]:
        """Records of the data section. Where the framing breaks (a corrupt length, garbage)
        it skips ahead to the next record that is verifiably a chunk; it stops, and reports,
        only when there is none."""
        offset = len(MAGIC)
        while True:
            head = f.read(9)
            body = b""
            if not head:
                self._report(offset, "ends without a DataEnd or Footer (truncated)", stopped=True)
                return
            problem = None
            if len(head) < 9:
                problem = f"truncated: {len(head)} stray bytes, not a record"
            else:
                opcode, length = _RECORD_HEADER.unpack(head)
                remaining = self.size - offset - 9
                if opcode == 0:
                    problem = "invalid opcode 0x00 (garbage or corruption)"
                elif length > remaining:
                    problem = (
                        f"{opcode_name(opcode)} record claims {length} bytes but only "
                        f"{remaining} remain (truncated or corrupt length)"
                    )
                elif length > self.max_record_bytes:
                    problem = (
                        f"{opcode_name(opcode)} record of {length} bytes exceeds the limit of "
                        f"{self.max_record_bytes}"
                    )
                else:
                    body = f.read(length)
                    if opcode == OP_CHUNK and not self._is_chunk_header(
                        head + body[: _CHUNK_PROBE - 9], 0, offset
                    ):
                        problem = "Chunk record's lengths disagree (corrupt length field)"
            if problem is not None:
                resume = self._next_chunk(f, offset + 1)
                if resume is None:
                    self._report(offset, problem, stopped=True)
                    return
                self._report(
                    offset,
                    f"{problem}; {resume - offset} bytes skipped to the next chunk at "
                    f"byte {resume}",
                    stopped=False,
                )
                offset = resume
                f.seek(offset)
                continue
            yield offset, opcode, memoryview(body)
            if opcode in (OP_DATA_END, OP_FOOTER):
                return
            offset += 9 + length

    def _next_chunk(self, f: IO[bytes], start: int) -> int | None:
        """Offset of the first record at or after ``start`` that is certainly a chunk header
        (its lengths agree with each other to the byte), or None. Reads in bounded windows."""
        window, overlap = 1 << 20, _CHUNK_PROBE
        pos = start
        while pos < self.size:
            f.seek(pos)
            buf = f.read(window + overlap)
            at = buf.find(b"\x06")
            while 0 <= at < window:
                if self._is_chunk_header(buf, at, pos + at):
                    return pos + at
                at = buf.find(b"\x06", at + 1)
            pos += window
        return None

    def _is_chunk_header(self, buf: bytes, at: int, offset: int) -> bool:
        """Whether ``buf[at:]`` starts a chunk record whose lengths agree to the byte."""
        fixed = at + 9
        if fixed + _CHUNK_FIXED.size + 4 > len(buf) or buf[at] != OP_CHUNK:
            return False
        (length,) = struct.unpack_from("<Q", buf, at + 1)
        if length > min(self.size - offset - 9, self.max_record_bytes):
            return False
        uncompressed_size = _CHUNK_FIXED.unpack_from(buf, fixed)[2]
        (name_len,) = struct.unpack_from("<I", buf, fixed + _CHUNK_FIXED.size)
        name_at = fixed + _CHUNK_FIXED.size + 4
        if name_len > 8 or uncompressed_size > self.max_record_bytes:
            return False
        if name_at + name_len + 8 > len(buf) or buf[name_at : name_at + name_len] not in (
            _COMPRESSIONS
        ):
            return False
        (records_len,) = struct.unpack_from("<Q", buf, name_at + name_len)
        return bool(records_len == length - _CHUNK_FIXED.size - 4 - name_len - 8)

    def _chunk_messages(
        self,
        body: bytes | memoryview,
        offset: int,
        schemas: dict[int, Schema],
        channels: dict[int, Channel],
    ) -> list[LogMessage]:
        """Every message of one chunk, or none (reported) when the chunk cannot be trusted."""
        try:
            records = _decompress_chunk(body, offset, self.max_record_bytes)
            out: list[LogMessage] = []
            for _, opcode, inner in _iter_records(records, 0):
                where = offset  # inner offsets are relative to the decompressed records
                if opcode == OP_SCHEMA:
                    schema = _parse(Schema, inner, where)
                    schemas[schema.id] = schema
                elif opcode == OP_CHANNEL:
                    channel = _parse(Channel, inner, where)
                    channels[channel.id] = channel
                elif opcode == OP_MESSAGE:
                    msg = _message(inner, where, schemas, channels)
                    if msg is None:
                        self._orphan(offset)
                    else:
                        out.append(msg)
            return out
        except _Damaged as exc:
            self._report(exc.offset, exc.reason, stopped=False)
            return []


def _message(
    body: memoryview, offset: int, schemas: dict[int, Schema], channels: dict[int, Channel]
) -> LogMessage | None:
    if len(body) < _MESSAGE_HEADER.size:
        raise _Damaged(offset, f"Message record of {len(body)} bytes is shorter than its header")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(body, 0)
    channel = channels.get(channel_id)
    if channel is None:
        return None
    schema = schemas.get(channel.schema_id) if channel.schema_id else None
    return LogMessage(
        channel=channel,
        schema=schema,
        log_time=log_time,
        publish_time=publish_time,
        sequence=sequence,
        data=body[_MESSAGE_HEADER.size :],
    )


def _iter_records(
    buf: bytes | memoryview, base_offset: int
) -> Iterator[tuple[int, int, memoryview]]:
    """Records packed in a buffer (a summary section or a decompressed chunk)."""
    view = memoryview(buf)
    pos = 0
    while pos < len(view):
        if pos + 9 > len(view):
            raise _Damaged(base_offset + pos, "record header cut off at the end of its section")
        opcode, length = _RECORD_HEADER.unpack_from(view, pos)
        if length > len(view) - pos - 9:
            raise _Damaged(
                base_offset + pos,
                f"{opcode_name(opcode)} record claims {length} bytes, "
                f"only {len(view) - pos - 9} left in its section",
            )
        yield base_offset + pos, opcode, view[pos + 9 : pos + 9 + length]
        pos += 9 + length


def _decompress_chunk(body: bytes | memoryview, offset: int, limit: int) -> bytes | memoryview:
    view = memoryview(body)
    if len(view) < _CHUNK_FIXED.size + 4:
        raise _Damaged(offset, "Chunk record too short for its header")
    _start, _end, uncompressed_size, uncompressed_crc = _CHUNK_FIXED.unpack_from(view, 0)
    pos = _CHUNK_FIXED.size
    (name_len,) = struct.unpack_from("<I", view, pos)
    pos += 4
    if name_len > 64 or pos + name_len + 8 > len(view):
        raise _Damaged(offset, "Chunk record has a malformed compression field")
    compression = bytes(view[pos : pos + name_len]).decode("utf-8", "replace")
    pos += name_len
    (records_len,) = struct.unpack_from("<Q", view, pos)
    pos += 8
    if records_len > len(view) - pos:
        raise _Damaged(offset, f"Chunk claims {records_len} record bytes, holds {len(view) - pos}")
    if uncompressed_size > limit:
        raise _Damaged(offset, f"Chunk claims {uncompressed_size} uncompressed bytes (over limit)")
    compressed = view[pos : pos + records_len]
    if compression not in ("", "zstd", "lz4"):
        raise _Damaged(offset, f"Chunk uses unsupported compression {compression!r}")
    data: bytes | memoryview
    try:
        data = (
            compressed
            if compression == ""
            else _inflate(compression, compressed, uncompressed_size)
        )
    except Exception as exc:
        raise _Damaged(offset, f"Chunk does not decompress ({compression}: {exc})") from exc
    if len(data) != uncompressed_size:
        raise _Damaged(
            offset, f"Chunk decompressed to {len(data)} bytes, header says {uncompressed_size}"
        )
    if uncompressed_crc != 0 and _crc32(data) != uncompressed_crc:
        raise _Damaged(offset, "Chunk CRC mismatch (corrupt data)")
    return data


#: A stated size up to this (or up to this many times the compressed size) is allocated at
#: once; beyond it the output grows piece by piece, so a damaged size field costs at most
#: what the data really holds.
_ONE_SHOT_BYTES = 64 << 20
_ONE_SHOT_RATIO = 64
_PIECE = 8 << 20


def _inflate(compression: str, compressed: memoryview, size: int) -> bytes:
    """Decompress to at most ``size + 1`` bytes (one more shows a frame longer than stated)."""
    one_shot = size <= max(_ONE_SHOT_BYTES, _ONE_SHOT_RATIO * len(compressed))
    stream: Any
    if compression == "zstd":
        import zstandard

        if one_shot:
            return zstandard.ZstdDecompressor().decompress(compressed, max_output_size=size)
        stream = zstandard.ZstdDecompressor().stream_reader(bytes(compressed))
    else:
        import lz4.frame

        if one_shot:
            out: bytes = lz4.frame.LZ4FrameDecompressor().decompress(
                bytes(compressed), max_length=size + 1
            )
            return out
        stream = lz4.frame.LZ4FrameFile(io.BytesIO(bytes(compressed)))
    pieces, total = [], 0
    with stream:
        while total <= size:
            piece = stream.read(min(_PIECE, size + 1 - total))
            if not piece:
                break
            pieces.append(piece)
            total += len(piece)
    return b"".join(pieces)
