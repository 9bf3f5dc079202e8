"""MCAP container reading that never loads a whole log and never gives up on a damaged one.

Two strategies, chosen per file by :class:`McapLog`:

* ``indexed`` (:mod:`~cvtstream.sources.mcap_log.indexed`): the summary is sound (CRC, chunk
  indexes pointing at chunks, every channel's schema present). Chunks are decompressed one at a
  time in log-time order, merged through a heap only where chunks overlap in time.
* ``stream`` (:mod:`~cvtstream.sources.mcap_log.stream`): no summary, an unusable one, or
  damage. A record-by-record scan of the data section that skips what it cannot trust and
  stops at the first record whose framing is broken, saying where and why.

The mcap package's own readers are not used for iteration: its indexed reader raises KeyError on
summaries without schemas, its ``log_time_order=False`` path decompresses the whole file first,
and a truncated file surfaces as a bare ``struct.error``. Its record classes are used for
parsing record bodies.
"""

from __future__ import annotations

from cvtstream.sources.mcap_log.damage import Damage
from cvtstream.sources.mcap_log.reader import McapLog
from cvtstream.sources.mcap_log.records import MAGIC, MAX_RECORD_BYTES, LogMessage, opcode_name
from cvtstream.sources.mcap_log.summary import ChunkSpan, Summary

__all__ = [
    "MAGIC",
    "MAX_RECORD_BYTES",
    "ChunkSpan",
    "Damage",
    "LogMessage",
    "McapLog",
    "Summary",
    "opcode_name",
]
