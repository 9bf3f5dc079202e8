"""Faults made on purpose for the fuzz tests: byte mutations, and limits that turn a hang or
an allocation sized by a damaged length field into a failure (damaged copies of whole logs
are in :mod:`cvtstream.testing.damage`).

``CVTSTREAM_FUZZ_EXAMPLES`` sets the examples per fuzz test (CI runs the default);
``benchmarks/bench_reliability.py`` runs many more and reads :data:`CASES` for its table.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
from collections.abc import Iterator
from types import FrameType

import numpy as np
from hypothesis import strategies as st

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
