"""Reading a log record by record, for logs with no summary, an unusable one, or damage.

It skips what it cannot trust (a chunk with a bad CRC, an unknown record); where the framing
breaks (truncation, garbage, a corrupt length) it resumes at the next record that is verifiably
a chunk, and stops, saying where and why, only when there is none.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from mcap.records import Channel, Schema

from cvtstream.sources.mcap_log.chunks import chunk_messages
from cvtstream.sources.mcap_log.damage import DamagedRecord, DamageLog
from cvtstream.sources.mcap_log.records import (
    CHUNK_FIXED,
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_SCHEMA,
    RECORD_HEADER,
    LogMessage,
    message,
    opcode_name,
    parse,
)

__all__ = ["StreamScan"]

_COMPRESSIONS = (b"", b"zstd", b"lz4")
#: Bytes a chunk header needs for :meth:`StreamScan._is_chunk_header`: record header, fixed
#: fields, name length, the longest name, records length.
_CHUNK_PROBE = 9 + 28 + 4 + 8 + 8


class StreamScan:
    """One record-by-record pass over the data section of ``path`` (``size`` bytes), damage
    going to ``damage``; records over ``limit`` bytes are refused."""

    def __init__(
        self, path: Path, size: int, limit: int, damage: DamageLog, *, footer_missing: bool
    ) -> None:
        self.path = path
        self.size = size
        self.limit = limit
        self.damage = damage
        #: The file has no footer: a DataEnd record is then the end of a truncated file.
        self.footer_missing = footer_missing

    def messages(self) -> Iterator[LogMessage]:
        """Every message that can be trusted, in file order, each chunk's sorted by log time."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with self.path.open("rb") as f:
            f.seek(len(MAGIC))
            for offset, opcode, body in self._framed_records(f):
                try:
                    if opcode == OP_SCHEMA:
                        schema = parse(Schema, body, offset)
                        schemas[schema.id] = schema
                    elif opcode == OP_CHANNEL:
                        channel = parse(Channel, body, offset)
                        channels[channel.id] = channel
                    elif opcode == OP_MESSAGE:
                        msg = message(body, offset, schemas, channels)
                        if msg is not None:
                            yield msg
                        else:
                            self.damage.orphan(offset)
                    elif opcode == OP_CHUNK:
                        yield from sorted(
                            chunk_messages(
                                body, offset, schemas, channels, self.limit, self.damage
                            ),
                            key=lambda m: m.log_time,
                        )
                    elif opcode in (OP_DATA_END, OP_FOOTER):
                        if self.footer_missing:
                            self.damage.report(
                                offset,
                                "file ends after the data section without a footer (truncated "
                                "summary); every message was read",
                                stopped=False,
                            )
                        return  # summary records repeat what the data section held
                except DamagedRecord as exc:
                    self.damage.report(exc.offset, exc.reason, stopped=False)

    def _framed_records(self, f: IO[bytes]) -> Iterator[tuple[int, int, memoryview]]:
        """Records of the data section. Where the framing breaks (a corrupt length, garbage)
        it skips ahead to the next record that is verifiably a chunk; it stops, and reports,
        only when there is none."""
        offset = len(MAGIC)
        while True:
            head = f.read(9)
            body = b""
            if not head:
                self.damage.report(
                    offset, "ends without a DataEnd or Footer (truncated)", stopped=True
                )
                return
            problem = None
            if len(head) < 9:
                problem = f"truncated: {len(head)} stray bytes, not a record"
            else:
                opcode, length = RECORD_HEADER.unpack(head)
                remaining = self.size - offset - 9
                if opcode == 0:
                    problem = "invalid opcode 0x00 (garbage or corruption)"
                elif length > remaining:
                    problem = (
                        f"{opcode_name(opcode)} record claims {length} bytes but only "
                        f"{remaining} remain (truncated or corrupt length)"
                    )
                elif length > self.limit:
                    problem = (
                        f"{opcode_name(opcode)} record of {length} bytes exceeds the limit of "
                        f"{self.limit}"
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
                    self.damage.report(offset, problem, stopped=True)
                    return
                self.damage.report(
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
        if fixed + CHUNK_FIXED.size + 4 > len(buf) or buf[at] != OP_CHUNK:
            return False
        (length,) = struct.unpack_from("<Q", buf, at + 1)
        if length > min(self.size - offset - 9, self.limit):
            return False
        uncompressed_size = CHUNK_FIXED.unpack_from(buf, fixed)[2]
        (name_len,) = struct.unpack_from("<I", buf, fixed + CHUNK_FIXED.size)
        name_at = fixed + CHUNK_FIXED.size + 4
        if name_len > 8 or uncompressed_size > self.limit:
            return False
        if name_at + name_len + 8 > len(buf) or buf[name_at : name_at + name_len] not in (
            _COMPRESSIONS
        ):
            return False
        (records_len,) = struct.unpack_from("<Q", buf, name_at + name_len)
        return bool(records_len == length - CHUNK_FIXED.size - 4 - name_len - 8)
