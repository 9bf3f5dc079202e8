"""The MCAP format as read here: magic, record framing, opcodes, checksums, and record bodies
parsed into mcap's record classes or :class:`LogMessage`, any failure a :class:`DamagedRecord`."""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Schema

from cvtstream.sources.mcap_log.damage import DamagedRecord

try:  # ISA-L's CRC32 is the faster one; same polynomial, same values as zlib's
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal ships wheels for the usual platforms
    from zlib import crc32

__all__ = [
    "MAGIC",
    "MAX_RECORD_BYTES",
    "LogMessage",
    "crc32",
    "iter_records",
    "message",
    "opcode_name",
    "parse",
]

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = struct.Struct("<BQ")
MESSAGE_HEADER = struct.Struct("<HIQQ")
CHUNK_FIXED = struct.Struct("<QQQI")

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
    """The record type's name, for reports."""
    return _OPCODE_NAMES.get(opcode, f"opcode 0x{opcode:02x}")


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


def parse(cls: Any, body: bytes | memoryview, offset: int) -> Any:
    """Parse a record body with the mcap record class; any failure is damage, never a crash."""
    try:
        return cls.read(ReadDataStream(io.BytesIO(bytes(body))))
    except Exception as exc:  # struct.error, EndOfFile, UnicodeDecodeError, ...
        detail = str(exc) or type(exc).__name__
        raise DamagedRecord(offset, f"malformed {cls.__name__} record ({detail})") from exc


def message(
    body: memoryview, offset: int, schemas: dict[int, Schema], channels: dict[int, Channel]
) -> LogMessage | None:
    """The message a Message record holds; None when its channel was never defined."""
    if len(body) < MESSAGE_HEADER.size:
        raise DamagedRecord(
            offset, f"Message record of {len(body)} bytes is shorter than its header"
        )
    channel_id, sequence, log_time, publish_time = MESSAGE_HEADER.unpack_from(body, 0)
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
        data=body[MESSAGE_HEADER.size :],
    )


def iter_records(
    buf: bytes | memoryview, base_offset: int
) -> Iterator[tuple[int, int, memoryview]]:
    """Records packed in a buffer (a summary section or a decompressed chunk)."""
    view = memoryview(buf)
    pos = 0
    while pos < len(view):
        if pos + 9 > len(view):
            raise DamagedRecord(
                base_offset + pos, "record header cut off at the end of its section"
            )
        opcode, length = RECORD_HEADER.unpack_from(view, pos)
        if length > len(view) - pos - 9:
            raise DamagedRecord(
                base_offset + pos,
                f"{opcode_name(opcode)} record claims {length} bytes, "
                f"only {len(view) - pos - 9} left in its section",
            )
        yield base_offset + pos, opcode, view[pos + 9 : pos + 9 + length]
        pos += 9 + length
