"""Faults made on purpose, for the tests and ``benchmarks/bench_reliability.py``: damaged
copies of a log with what must survive them, byte mutations for fuzzing, and limits that turn
a hang or an allocation sized by a damaged length field into a failure.

``CVTSTREAM_FUZZ_EXAMPLES`` sets the examples per fuzz test (CI runs the default);
``benchmarks/bench_reliability.py`` runs many more and reads :data:`CASES` for its table.
"""

from __future__ import annotations

import contextlib
import os
import random
import resource
import signal
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import numpy as np
from hypothesis import strategies as st

from cvtstream.sources.mcap_log import MAGIC, McapLog

EXAMPLES = int(os.environ.get("CVTSTREAM_FUZZ_EXAMPLES", "300"))
#: No example may take longer than this: more is a hang.
EXAMPLE_SECONDS = 20
#: Address space allowed beyond what the process uses when the examples start.
HEADROOM = 1 << 30
#: Examples run in this process, per target.
CASES: dict[str, int] = {}

#: Values a corrupt length field likes to hold.
HUGE = [0, 1, 7, 2**31 - 1, 2**32 - 1, 2**32, 2**40, 2**60, 2**63, 2**64 - 1]

Mutation = tuple[str, float, int]

mutations = st.lists(
    st.tuples(
        st.sampled_from(["flip", "byte", "u64", "u32", "cut", "insert", "delete"]),
        st.floats(0.0, 1.0),
        st.integers(0, 2**16),
    ),
    min_size=1,
    max_size=6,
)


def mutate(data: bytes, changes: list[Mutation]) -> bytes:
    """Apply bit flips, byte sets, huge length fields, cuts, insertions and deletions."""
    out = bytearray(data)
    for kind, where, value in changes:
        if not out:
            break
        at = min(int(where * len(out)), len(out) - 1)
        if kind == "flip":
            out[at] ^= 1 << (value % 8)
        elif kind == "byte":
            out[at] = value % 256
        elif kind in ("u64", "u32"):
            size = 8 if kind == "u64" else 4
            number = HUGE[value % len(HUGE)] % (1 << (8 * size))
            out[at : at + size] = number.to_bytes(size, "little")
        elif kind == "cut":
            del out[at:]
        elif kind == "insert":
            out[at:at] = np.random.default_rng(value).bytes(value % 64 + 1)
        else:
            del out[at : at + value % 512 + 1]
    return bytes(out)


class HangError(Exception):
    """An example ran past :data:`EXAMPLE_SECONDS`."""


def _alarm(signum: int, frame: FrameType | None) -> None:
    raise HangError(f"one example ran past {EXAMPLE_SECONDS} s: a hang")


@contextlib.contextmanager
def bounded_memory() -> Iterator[None]:
    """Cap the address space at what is used now plus :data:`HEADROOM`, and undo it after."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as f:
        used = int(f.read().split()[0]) * resource.getpagesize()
    cap = used + HEADROOM if hard == resource.RLIM_INFINITY else min(hard, used + HEADROOM)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    previous = signal.signal(signal.SIGALRM, _alarm)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@contextlib.contextmanager
def one_example(target: str) -> Iterator[None]:
    """Count one example of ``target`` and fail it if it runs past the time limit."""
    CASES[target] = CASES.get(target, 0) + 1
    signal.alarm(EXAMPLE_SECONDS)
    try:
        yield
    finally:
        signal.alarm(0)


# ------------------------------------------------------------------- damaged logs


@dataclass(frozen=True)
class Chunk:
    start: int
    end: int  # one past the record
    scans: int


def chunks(path: Path, topic: str = "/velodyne_points") -> list[Chunk]:
    """The chunks of a sound log in file order, with how many scans of ``topic`` each holds."""
    log = McapLog(path)
    spans = log.chunk_spans()
    assert log.summary is not None and spans is not None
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
