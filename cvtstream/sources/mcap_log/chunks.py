"""Chunk records: decompressed with memory bounded by what they really hold, checked against
their CRC, and unpacked into messages (a chunk that cannot be trusted gives none, reported)."""

from __future__ import annotations

import io
import struct
from typing import Any

from mcap.records import Channel, Schema

from cvtstream.sources.mcap_log.damage import DamagedRecord, DamageLog
from cvtstream.sources.mcap_log.records import (
    CHUNK_FIXED,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    LogMessage,
    crc32,
    iter_records,
    message,
    parse,
)

__all__ = ["chunk_messages", "decompress_chunk"]


def chunk_messages(
    body: bytes | memoryview,
    offset: int,
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    limit: int,
    damage: DamageLog,
) -> list[LogMessage]:
    """Every message of one chunk, or none (reported) when the chunk cannot be trusted."""
    try:
        records = decompress_chunk(body, offset, limit)
        out: list[LogMessage] = []
        for _, opcode, inner in iter_records(records, 0):
            where = offset  # inner offsets are relative to the decompressed records
            if opcode == OP_SCHEMA:
                schema = parse(Schema, inner, where)
                schemas[schema.id] = schema
            elif opcode == OP_CHANNEL:
                channel = parse(Channel, inner, where)
                channels[channel.id] = channel
            elif opcode == OP_MESSAGE:
                msg = message(inner, where, schemas, channels)
                if msg is None:
                    damage.orphan(offset)
                else:
                    out.append(msg)
        return out
    except DamagedRecord as exc:
        damage.report(exc.offset, exc.reason, stopped=False)
        return []


def decompress_chunk(body: bytes | memoryview, offset: int, limit: int) -> bytes | memoryview:
    """A chunk's records, decompressed and CRC-checked; at most ``limit`` bytes are accepted."""
    view = memoryview(body)
    if len(view) < CHUNK_FIXED.size + 4:
        raise DamagedRecord(offset, "Chunk record too short for its header")
    _start, _end, uncompressed_size, uncompressed_crc = CHUNK_FIXED.unpack_from(view, 0)
    pos = CHUNK_FIXED.size
    (name_len,) = struct.unpack_from("<I", view, pos)
    pos += 4
    if name_len > 64 or pos + name_len + 8 > len(view):
        raise DamagedRecord(offset, "Chunk record has a malformed compression field")
    compression = bytes(view[pos : pos + name_len]).decode("utf-8", "replace")
    pos += name_len
    (records_len,) = struct.unpack_from("<Q", view, pos)
    pos += 8
    if records_len > len(view) - pos:
        raise DamagedRecord(
            offset, f"Chunk claims {records_len} record bytes, holds {len(view) - pos}"
        )
    if uncompressed_size > limit:
        raise DamagedRecord(
            offset, f"Chunk claims {uncompressed_size} uncompressed bytes (over limit)"
        )
    compressed = view[pos : pos + records_len]
    if compression not in ("", "zstd", "lz4"):
        raise DamagedRecord(offset, f"Chunk uses unsupported compression {compression!r}")
    data: bytes | memoryview
    try:
        data = (
            compressed
            if compression == ""
            else _inflate(compression, compressed, uncompressed_size)
        )
    except Exception as exc:
        raise DamagedRecord(offset, f"Chunk does not decompress ({compression}: {exc})") from exc
    if len(data) != uncompressed_size:
        raise DamagedRecord(
            offset, f"Chunk decompressed to {len(data)} bytes, header says {uncompressed_size}"
        )
    if uncompressed_crc != 0 and crc32(data) != uncompressed_crc:
        raise DamagedRecord(offset, "Chunk CRC mismatch (corrupt data)")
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
