"""Damaged copies of a sound log, each with what must survive it: the faults the indexing
tests and ``benchmarks/bench_reliability.py`` feed the pipeline."""

from __future__ import annotations

import random
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from cvtstream.errors import InvalidArgumentError
from cvtstream.sources.mcap_log import MAGIC, McapLog

__all__ = ["DAMAGE_KINDS", "Chunk", "chunks", "damaged_copies", "no_summary",
           "recompute_summary_crc"]  # fmt: skip


@dataclass(frozen=True)
class Chunk:
    """A chunk record's byte span and how many scans it holds."""

    start: int
    end: int  # one past the record
    scans: int


def chunks(path: Path, topic: str = "/velodyne_points") -> list[Chunk]:
    """The chunks of a sound log in file order, with how many scans of ``topic`` each holds."""
    log = McapLog(path)
    spans = log.chunk_spans()
    if log.summary is None or spans is None:
        raise InvalidArgumentError(f"{path}: a sound log with a summary is needed")
    lengths = {c.chunk_start_offset: c.chunk_length for c in log.summary.chunk_indexes}
    return [Chunk(s.offset, s.offset + lengths[s.offset], s.messages.get(topic, 0)) for s in spans]


def no_summary(data: bytearray) -> bytearray:
    """The same log with its footer saying "no summary": readers must stream it."""
    footer = len(data) - len(MAGIC) - 20
    data[footer : footer + 20] = bytes(20)
    return data


def recompute_summary_crc(data: bytearray) -> None:
    """Make an edited summary's CRC right again, as a buggy writer would produce it."""
    footer = len(data) - len(MAGIC) - 29
    summary_start = struct.unpack_from("<Q", data, footer + 9)[0]
    crc = zlib.crc32(bytes(data[summary_start:footer]))
    struct.pack_into("<I", data, footer + 25, zlib.crc32(bytes(data[footer : footer + 25]), crc))


#: The kinds of damage :func:`damaged_copies` makes, one file each (cuts: three).
DAMAGE_KINDS = ("cut0", "cut1", "cut2", "flip-data", "flip-header", "bad-length", "liar")


def damaged_copies(
    source: Path, folder: Path, seed: int, prefix: str = ""
) -> dict[str, tuple[int, int | None]]:
    """Damaged copies of the sound log ``source`` (at least three chunks) in ``folder``:
    file stem -> (scans that must survive, the byte offset its report must name, or None
    where any offset is right)."""
    data = source.read_bytes()
    parts = chunks(source)
    total = sum(c.scans for c in parts)
    rng = random.Random(seed)
    expect: dict[str, tuple[int, int | None]] = {}

    def put(kind: str, content: bytes | bytearray, survivors: int, offset: int | None) -> None:
        (folder / f"{prefix}{kind}.mcap").write_bytes(bytes(content))
        expect[f"{prefix}{kind}"] = (survivors, offset)

    for k in range(3):  # copies cut short at random offsets
        cut = rng.randrange(len(data) // 10, len(data) - 1)
        put(f"cut{k}", data[:cut], sum(c.scans for c in parts if c.end <= cut), None)
    flipped = bytearray(data)  # flipped bits inside one chunk's compressed data (CRC on)
    victim = rng.choice(parts)
    for i in rng.sample(range(victim.start + 100, victim.end - 100), 8):
        flipped[i] ^= 1 << rng.randrange(8)
    put("flip-data", flipped, total - victim.scans, victim.start)
    header = bytearray(data)  # one flipped bit in a chunk's record header: the summary helps
    victim = rng.choice(parts)
    header[victim.start + rng.choice([0, 1, 2, 3])] ^= 1 << rng.randrange(8)
    put("flip-header", header, total, victim.start)
    length = no_summary(bytearray(data))  # a corrupt record length, and no summary to help
    victim = rng.choice(parts[1:-1])  # not the first: it holds the channel definitions
    struct.pack_into("<Q", length, victim.start + 1, rng.choice([1 << 60, 2**64 - 1, 7]))
    put("bad-length", length, total - victim.scans, victim.start)
    liar = bytearray(data)  # a summary whose chunk offsets are wrong, CRC recomputed
    summary_start = struct.unpack_from("<Q", liar, len(liar) - len(MAGIC) - 20)[0]
    shift = rng.randrange(1, 64)
    for c in parts:
        at = bytes(liar).rfind(struct.pack("<QQ", c.start, c.end - c.start), summary_start)
        struct.pack_into("<Q", liar, at, c.start + shift)
    recompute_summary_crc(liar)
    put("liar", liar, total, None)
    return expect
